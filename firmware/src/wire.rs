//! The panel's wire protocol, the same bytes over a serial line and over a USB
//! bulk endpoint.
//!
//! # Framing
//!
//! Every frame is `0x00 COBS(payload) 0x00`. COBS removes every zero from the
//! payload, so a zero always ends a frame, and a receiver that joins
//! mid-stream, or loses or garbles bytes, is back in step at the next zero;
//! the leading zero keeps garbage before a frame out of it. Zeros between
//! frames are allowed (idle line).
//!
//! ```text
//! payload = seq:u8 | kind:u8 | body | crc:u16
//! ```
//!
//! All integers are little-endian. `crc` is CRC-16/CCITT-FALSE (polynomial
//! 0x1021, initial 0xFFFF, no reflection, no final xor) over `seq`, `kind` and
//! `body`. The host numbers its commands; the panel's answer carries the same
//! `seq`. A command repeated with the same `seq` and bytes (a retry after a
//! lost answer) is answered again without being carried out twice (see
//! [`Link`]), so retrying `Trigger` cannot skip a step.
//!
//! # Host to panel (`kind`, body)
//!
//! | kind | command | body |
//! | --- | --- | --- |
//! | 0x01 | Identify | |
//! | 0x02 | SetLed | index:u8 current_ma:u16 |
//! | 0x03 | AllOff | |
//! | 0x04 | Status | |
//! | 0x05 | Heartbeat | |
//! | 0x06 | LoadSequence | count:u8, then count x (index:u8 current_ma:u16) |
//! | 0x07 | StartSequence | |
//! | 0x08 | Trigger | |
//! | 0x09 | StopSequence | |
//! | 0x0A | Shutter | pulse_ms:u16 |
//!
//! # Panel to host
//!
//! | kind | response | body |
//! | --- | --- | --- |
//! | 0x81 | Identity | major:u8 minor:u8 patch:u8 led_count:u8 max_current_ma:u16 max_on_time_ms:u32 watchdog_ms:u32 |
//! | 0x82 | Ack | |
//! | 0x83 | Status | lit_index:u8 (0xFF: all off) lit_current_ma:u16 flags:u8 temperature_dc:i16 last_fault:error triggers:u16 steps:u8 count:u8, then count x on_time_ms:u32 |
//! | 0x84 | SequenceStopped | triggers:u16 steps:u8 |
//! | 0xE0 | Error | error |
//! | 0xE1 | Malformed | reason:u8, the [`WireError`] code of a frame whose CRC was right but that did not parse |
//!
//! Status `flags`: bit 0 watchdog tripped, bit 1 shutter output high, bit 2
//! `temperature_dc` present, bit 3 a sequence is running (`triggers` and
//! `steps` are its). `error` is 7 bytes, a code and 6 bytes of fields (unused
//! ones zero): 0 none, 1 NoSuchLed (index:u8 led_count:u8), 2 CurrentTooHigh
//! (requested_ma:u16 max_ma:u16), 3 OnTimeExceeded (index:u8
//! max_on_time_ms:u32), 4 WatchdogExpired, 5 SequenceRunning, 6 NoSequence.
//!
//! A frame whose CRC is wrong is dropped without an answer: its `seq` cannot
//! be trusted. The host times out and sends it again.

use crate::{
    Command, MAX_LEDS, MAX_SEQUENCE, Panel, PanelError, PanelLimits, PanelStatus, Response,
    Sequence, Step,
};

/// The longest payload (a Status with 64 LEDs), CRC included.
pub const MAX_PAYLOAD: usize = 2 + 19 + 1 + MAX_LEDS * 4 + 2;
/// The longest frame on the wire: COBS adds one byte per 254, plus the zeros.
pub const MAX_FRAME: usize = MAX_PAYLOAD + MAX_PAYLOAD.div_ceil(254) + 2;

/// Why received bytes are not a frame. The codes travel in `Malformed`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WireError {
    /// The bytes between two zeros are not valid COBS.
    Cobs = 1,
    /// Longer than [`MAX_FRAME`]: bytes were lost or garbled up to the next zero.
    TooLong = 2,
    /// Shorter than seq, kind and CRC.
    TooShort = 3,
    Crc = 4,
    UnknownKind = 5,
    /// The body's length does not fit the kind.
    Length = 6,
    /// A field holds a value the type cannot take.
    Value = 7,
}

impl WireError {
    fn from_code(code: u8) -> WireError {
        match code {
            1 => WireError::Cobs,
            2 => WireError::TooLong,
            3 => WireError::TooShort,
            4 => WireError::Crc,
            5 => WireError::UnknownKind,
            6 => WireError::Length,
            _ => WireError::Value,
        }
    }
}

impl core::fmt::Display for WireError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            WireError::Cobs => "not a COBS frame",
            WireError::TooLong => "frame too long",
            WireError::TooShort => "frame too short",
            WireError::Crc => "CRC mismatch",
            WireError::UnknownKind => "unknown frame kind",
            WireError::Length => "wrong body length for the kind",
            WireError::Value => "field value out of range",
        })
    }
}

impl core::error::Error for WireError {}

/// CRC-16/CCITT-FALSE.
pub fn crc16(bytes: &[u8]) -> u16 {
    let mut crc: u16 = 0xFFFF;
    for &b in bytes {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// A frame's payload being built or read, fixed-size (no heap).
#[derive(Clone, Copy)]
pub struct Payload {
    bytes: [u8; MAX_PAYLOAD],
    len: usize,
}

impl core::fmt::Debug for Payload {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.debug_list().entries(&self.bytes[..self.len]).finish()
    }
}

impl PartialEq for Payload {
    fn eq(&self, other: &Payload) -> bool {
        self.bytes[..self.len] == other.bytes[..other.len]
    }
}

impl Payload {
    fn new(seq: u8, kind: u8) -> Payload {
        let mut p = Payload {
            bytes: [0; MAX_PAYLOAD],
            len: 0,
        };
        p.put(&[seq, kind]);
        p
    }

    fn put(&mut self, bytes: &[u8]) {
        // Bodies are sized by construction; past the end would be a bug here.
        let end = (self.len + bytes.len()).min(MAX_PAYLOAD);
        self.bytes[self.len..end].copy_from_slice(&bytes[..end - self.len]);
        self.len = end;
    }

    pub fn seq(&self) -> u8 {
        self.bytes[0]
    }

    pub fn kind(&self) -> u8 {
        self.bytes[1]
    }

    /// The body: after seq and kind, before the CRC.
    pub fn body(&self) -> &[u8] {
        &self.bytes[2..self.len - 2]
    }

    /// The bytes the CRC covers.
    fn covered(&self) -> &[u8] {
        &self.bytes[..self.len - 2]
    }

    /// Append the CRC and COBS-encode into `out` with the closing zero; returns
    /// the length written.
    fn finish(mut self, out: &mut [u8; MAX_FRAME]) -> usize {
        let crc = crc16(&self.bytes[..self.len]);
        self.put(&crc.to_le_bytes());
        cobs_encode(&self.bytes[..self.len], out)
    }
}

/// COBS-encode `data` into `out` between the frame's zeros.
fn cobs_encode(data: &[u8], out: &mut [u8]) -> usize {
    out[0] = 0;
    let mut code_at = 1;
    let mut w = 2;
    let mut code: u8 = 1;
    for &b in data {
        if b == 0 {
            out[code_at] = code;
            code_at = w;
            w += 1;
            code = 1;
        } else {
            out[w] = b;
            w += 1;
            code += 1;
            if code == 0xFF {
                out[code_at] = code;
                code_at = w;
                w += 1;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    out[w] = 0;
    w + 1
}

/// Decode the COBS bytes of one frame (no zero) into `out`.
fn cobs_decode(data: &[u8], out: &mut [u8]) -> Result<usize, WireError> {
    let (mut r, mut w) = (0, 0);
    while r < data.len() {
        let code = data[r];
        if code == 0 {
            return Err(WireError::Cobs);
        }
        r += 1;
        let run = usize::from(code) - 1;
        if r + run > data.len() || w + run > out.len() {
            return Err(WireError::Cobs);
        }
        out[w..w + run].copy_from_slice(&data[r..r + run]);
        w += run;
        r += run;
        if code != 0xFF && r < data.len() {
            if w >= out.len() {
                return Err(WireError::Cobs);
            }
            out[w] = 0;
            w += 1;
        }
    }
    Ok(w)
}

/// Reassembles frames from a byte stream, one byte at a time (as a UART
/// interrupt delivers them).
pub struct Decoder {
    buf: [u8; MAX_FRAME],
    len: usize,
    overflow: bool,
}

impl Default for Decoder {
    fn default() -> Self {
        Decoder {
            buf: [0; MAX_FRAME],
            len: 0,
            overflow: false,
        }
    }
}

impl Decoder {
    /// Feed one byte; at the end of a frame, its checked payload or why it is
    /// not one. Nothing is lost for good: after any error the next frame
    /// decodes.
    pub fn push(&mut self, byte: u8) -> Option<Result<Payload, WireError>> {
        if byte != 0 {
            if self.len < self.buf.len() {
                self.buf[self.len] = byte;
                self.len += 1;
            } else {
                self.overflow = true;
            }
            return None;
        }
        let (len, overflow) = (self.len, self.overflow);
        self.len = 0;
        self.overflow = false;
        if overflow {
            return Some(Err(WireError::TooLong));
        }
        if len == 0 {
            return None;
        }
        let mut payload = Payload {
            bytes: [0; MAX_PAYLOAD],
            len: 0,
        };
        Some(
            cobs_decode(&self.buf[..len], &mut payload.bytes).and_then(|n| {
                if n < 4 {
                    return Err(WireError::TooShort);
                }
                payload.len = n;
                let crc = u16::from_le_bytes([payload.bytes[n - 2], payload.bytes[n - 1]]);
                if crc16(payload.covered()) != crc {
                    return Err(WireError::Crc);
                }
                Ok(payload)
            }),
        )
    }
}

/// Reads a body field by field.
struct Reader<'a> {
    bytes: &'a [u8],
}

impl Reader<'_> {
    fn u8(&mut self) -> Result<u8, WireError> {
        let (&b, rest) = self.bytes.split_first().ok_or(WireError::Length)?;
        self.bytes = rest;
        Ok(b)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        if self.bytes.len() < N {
            return Err(WireError::Length);
        }
        let (head, rest) = self.bytes.split_at(N);
        self.bytes = rest;
        let mut a = [0; N];
        a.copy_from_slice(head);
        Ok(a)
    }

    fn u16(&mut self) -> Result<u16, WireError> {
        self.array().map(u16::from_le_bytes)
    }

    fn i16(&mut self) -> Result<i16, WireError> {
        self.array().map(i16::from_le_bytes)
    }

    fn u32(&mut self) -> Result<u32, WireError> {
        self.array().map(u32::from_le_bytes)
    }

    /// The body must be used up.
    fn end(&self) -> Result<(), WireError> {
        if self.bytes.is_empty() {
            Ok(())
        } else {
            Err(WireError::Length)
        }
    }
}

mod kind {
    pub const IDENTIFY: u8 = 0x01;
    pub const SET_LED: u8 = 0x02;
    pub const ALL_OFF: u8 = 0x03;
    pub const STATUS: u8 = 0x04;
    pub const HEARTBEAT: u8 = 0x05;
    pub const LOAD_SEQUENCE: u8 = 0x06;
    pub const START_SEQUENCE: u8 = 0x07;
    pub const TRIGGER: u8 = 0x08;
    pub const STOP_SEQUENCE: u8 = 0x09;
    pub const SHUTTER: u8 = 0x0A;
    pub const IDENTITY: u8 = 0x81;
    pub const ACK: u8 = 0x82;
    pub const STATUS_REPLY: u8 = 0x83;
    pub const SEQUENCE_STOPPED: u8 = 0x84;
    pub const ERROR: u8 = 0xE0;
    pub const MALFORMED: u8 = 0xE1;
}

/// Encode a command as a frame into `out`; returns its length.
pub fn encode_command(seq: u8, command: &Command, out: &mut [u8; MAX_FRAME]) -> usize {
    let simple = |k| Payload::new(seq, k);
    let p = match *command {
        Command::Identify => simple(kind::IDENTIFY),
        Command::SetLed { index, current_ma } => {
            let mut p = simple(kind::SET_LED);
            p.put(&[index]);
            p.put(&current_ma.to_le_bytes());
            p
        }
        Command::AllOff => simple(kind::ALL_OFF),
        Command::Status => simple(kind::STATUS),
        Command::Heartbeat => simple(kind::HEARTBEAT),
        Command::LoadSequence(sequence) => {
            let mut p = simple(kind::LOAD_SEQUENCE);
            p.put(&[sequence.len]);
            for step in sequence.steps() {
                p.put(&[step.index]);
                p.put(&step.current_ma.to_le_bytes());
            }
            p
        }
        Command::StartSequence => simple(kind::START_SEQUENCE),
        Command::Trigger => simple(kind::TRIGGER),
        Command::StopSequence => simple(kind::STOP_SEQUENCE),
        Command::Shutter { pulse_ms } => {
            let mut p = simple(kind::SHUTTER);
            p.put(&pulse_ms.to_le_bytes());
            p
        }
    };
    p.finish(out)
}

/// The command a checked payload carries, and its sequence number.
pub fn parse_command(payload: &Payload) -> Result<(u8, Command), WireError> {
    let mut r = Reader {
        bytes: payload.body(),
    };
    let command = match payload.kind() {
        kind::IDENTIFY => Command::Identify,
        kind::SET_LED => Command::SetLed {
            index: r.u8()?,
            current_ma: r.u16()?,
        },
        kind::ALL_OFF => Command::AllOff,
        kind::STATUS => Command::Status,
        kind::HEARTBEAT => Command::Heartbeat,
        kind::LOAD_SEQUENCE => {
            let count = usize::from(r.u8()?);
            if count > MAX_SEQUENCE {
                return Err(WireError::Value);
            }
            let mut steps = [Step::default(); MAX_SEQUENCE];
            for step in &mut steps[..count] {
                *step = Step {
                    index: r.u8()?,
                    current_ma: r.u16()?,
                };
            }
            Command::LoadSequence(Sequence::new(&steps[..count]).ok_or(WireError::Value)?)
        }
        kind::START_SEQUENCE => Command::StartSequence,
        kind::TRIGGER => Command::Trigger,
        kind::STOP_SEQUENCE => Command::StopSequence,
        kind::SHUTTER => Command::Shutter { pulse_ms: r.u16()? },
        _ => return Err(WireError::UnknownKind),
    };
    r.end()?;
    Ok((payload.seq(), command))
}

fn put_error(p: &mut Payload, error: Option<PanelError>) {
    let mut e = [0u8; 7];
    match error {
        None => {}
        Some(PanelError::NoSuchLed { index, led_count }) => {
            e[..3].copy_from_slice(&[1, index, led_count]);
        }
        Some(PanelError::CurrentTooHigh {
            requested_ma,
            max_ma,
        }) => {
            e[0] = 2;
            e[1..3].copy_from_slice(&requested_ma.to_le_bytes());
            e[3..5].copy_from_slice(&max_ma.to_le_bytes());
        }
        Some(PanelError::OnTimeExceeded {
            index,
            max_on_time_ms,
        }) => {
            e[..2].copy_from_slice(&[3, index]);
            e[2..6].copy_from_slice(&max_on_time_ms.to_le_bytes());
        }
        Some(PanelError::WatchdogExpired) => e[0] = 4,
        Some(PanelError::SequenceRunning) => e[0] = 5,
        Some(PanelError::NoSequence) => e[0] = 6,
    }
    p.put(&e);
}

fn read_error(r: &mut Reader<'_>) -> Result<Option<PanelError>, WireError> {
    let e: [u8; 7] = r.array()?;
    let u16_at = |i: usize| u16::from_le_bytes([e[i], e[i + 1]]);
    Ok(match e[0] {
        0 => None,
        1 => Some(PanelError::NoSuchLed {
            index: e[1],
            led_count: e[2],
        }),
        2 => Some(PanelError::CurrentTooHigh {
            requested_ma: u16_at(1),
            max_ma: u16_at(3),
        }),
        3 => Some(PanelError::OnTimeExceeded {
            index: e[1],
            max_on_time_ms: u32::from_le_bytes([e[2], e[3], e[4], e[5]]),
        }),
        4 => Some(PanelError::WatchdogExpired),
        5 => Some(PanelError::SequenceRunning),
        6 => Some(PanelError::NoSequence),
        _ => return Err(WireError::Value),
    })
}

/// What the panel answers, or that a frame it received did not parse.
#[expect(
    clippy::large_enum_variant,
    reason = "no_std without alloc: Status is sent by value"
)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reply {
    Response(Response),
    Malformed(WireError),
}

/// Encode the panel's reply as a frame into `out`; returns its length.
pub fn encode_reply(seq: u8, reply: &Reply, out: &mut [u8; MAX_FRAME]) -> usize {
    let simple = |k| Payload::new(seq, k);
    let p = match reply {
        Reply::Malformed(error) => {
            let mut p = simple(kind::MALFORMED);
            p.put(&[*error as u8]);
            p
        }
        Reply::Response(Response::Identity {
            firmware_version: (major, minor, patch),
            limits,
        }) => {
            let mut p = simple(kind::IDENTITY);
            p.put(&[*major, *minor, *patch, limits.led_count]);
            p.put(&limits.max_current_ma.to_le_bytes());
            p.put(&limits.max_on_time_ms.to_le_bytes());
            p.put(&limits.watchdog_ms.to_le_bytes());
            p
        }
        Reply::Response(Response::Ack) => simple(kind::ACK),
        Reply::Response(Response::Status(s)) => {
            let mut p = simple(kind::STATUS_REPLY);
            let (index, current) = s.lit.unwrap_or((0xFF, 0));
            p.put(&[index]);
            p.put(&current.to_le_bytes());
            let flags = u8::from(s.watchdog_tripped)
                | u8::from(s.shutter) << 1
                | u8::from(s.temperature_dc.is_some()) << 2
                | u8::from(s.sequence.is_some()) << 3;
            p.put(&[flags]);
            p.put(&s.temperature_dc.unwrap_or(0).to_le_bytes());
            put_error(&mut p, s.last_fault);
            let (triggers, steps) = s.sequence.unwrap_or((0, 0));
            p.put(&triggers.to_le_bytes());
            p.put(&[steps]);
            // Only the LEDs fitted: the rest are always zero.
            let count = s
                .on_time_ms
                .iter()
                .rposition(|t| *t != 0)
                .map_or(0, |i| i + 1);
            p.put(&[count as u8]);
            for t in &s.on_time_ms[..count] {
                p.put(&t.to_le_bytes());
            }
            p
        }
        Reply::Response(Response::SequenceStopped { triggers, steps }) => {
            let mut p = simple(kind::SEQUENCE_STOPPED);
            p.put(&triggers.to_le_bytes());
            p.put(&[*steps]);
            p
        }
        Reply::Response(Response::Error(error)) => {
            let mut p = simple(kind::ERROR);
            put_error(&mut p, Some(*error));
            p
        }
    };
    p.finish(out)
}

/// The reply a checked payload carries, and its sequence number.
pub fn parse_reply(payload: &Payload) -> Result<(u8, Reply), WireError> {
    let mut r = Reader {
        bytes: payload.body(),
    };
    let reply = match payload.kind() {
        kind::IDENTITY => {
            let version = (r.u8()?, r.u8()?, r.u8()?);
            let limits = PanelLimits {
                led_count: r.u8()?,
                max_current_ma: r.u16()?,
                max_on_time_ms: r.u32()?,
                watchdog_ms: r.u32()?,
            };
            Reply::Response(Response::Identity {
                firmware_version: version,
                limits,
            })
        }
        kind::ACK => Reply::Response(Response::Ack),
        kind::STATUS_REPLY => {
            let index = r.u8()?;
            let current = r.u16()?;
            let flags = r.u8()?;
            let temperature = r.i16()?;
            let last_fault = read_error(&mut r)?;
            let (triggers, steps) = (r.u16()?, r.u8()?);
            let count = usize::from(r.u8()?);
            if count > MAX_LEDS {
                return Err(WireError::Value);
            }
            let mut on_time_ms = [0; MAX_LEDS];
            for t in &mut on_time_ms[..count] {
                *t = r.u32()?;
            }
            Reply::Response(Response::Status(PanelStatus {
                lit: (index != 0xFF).then_some((index, current)),
                on_time_ms,
                watchdog_tripped: flags & 1 != 0,
                last_fault,
                sequence: (flags & 8 != 0).then_some((triggers, steps)),
                shutter: flags & 2 != 0,
                temperature_dc: (flags & 4 != 0).then_some(temperature),
            }))
        }
        kind::SEQUENCE_STOPPED => Reply::Response(Response::SequenceStopped {
            triggers: r.u16()?,
            steps: r.u8()?,
        }),
        kind::ERROR => Reply::Response(Response::Error(
            read_error(&mut r)?.ok_or(WireError::Value)?,
        )),
        kind::MALFORMED => Reply::Malformed(WireError::from_code(r.u8()?)),
        _ => return Err(WireError::UnknownKind),
    };
    r.end()?;
    Ok((payload.seq(), reply))
}

/// The panel's end of the line: bytes in, the panel driven, reply frames out.
/// It answers a repeated command (same `seq`, same CRC) from memory, without
/// carrying it out again; the repeat still feeds the watchdog.
#[derive(Default)]
pub struct Link {
    decoder: Decoder,
    /// The last command's seq and CRC, and the reply it got.
    last: Option<(u8, u16, Reply)>,
    /// Frames dropped for a bad CRC or COBS, or for length.
    pub dropped: u32,
}

impl Link {
    /// Feed one received byte at `now_ms`; where it ends a frame that needs an
    /// answer, the reply frame is written to `out` and its length returned.
    pub fn receive(
        &mut self,
        panel: &mut Panel,
        byte: u8,
        now_ms: u64,
        out: &mut [u8; MAX_FRAME],
    ) -> Option<usize> {
        let payload = match self.decoder.push(byte)? {
            Ok(payload) => payload,
            Err(_) => {
                self.dropped = self.dropped.saturating_add(1);
                return None;
            }
        };
        let seq = payload.seq();
        let crc = crc16(payload.covered());
        if let Some((last_seq, last_crc, reply)) = self.last {
            if (last_seq, last_crc) == (seq, crc) {
                panel.handle(Command::Heartbeat, now_ms);
                return Some(encode_reply(seq, &reply, out));
            }
        }
        let reply = match parse_command(&payload) {
            Ok((_, command)) => Reply::Response(panel.handle(command, now_ms)),
            Err(error) => Reply::Malformed(error),
        };
        self.last = Some((seq, crc, reply));
        Some(encode_reply(seq, &reply, out))
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    fn frame_of_command(seq: u8, command: &Command) -> Vec<u8> {
        let mut out = [0; MAX_FRAME];
        let n = encode_command(seq, command, &mut out);
        out[..n].to_vec()
    }

    fn frame_of_reply(seq: u8, reply: &Reply) -> Vec<u8> {
        let mut out = [0; MAX_FRAME];
        let n = encode_reply(seq, reply, &mut out);
        out[..n].to_vec()
    }

    /// Every payload the bytes end, in order (errors included).
    fn decode_all(bytes: &[u8]) -> Vec<Result<Payload, WireError>> {
        let mut decoder = Decoder::default();
        bytes.iter().filter_map(|b| decoder.push(*b)).collect()
    }

    #[test]
    fn the_crc_is_ccitt_false() {
        assert_eq!(crc16(b"123456789"), 0x29B1);
    }

    /// Golden bytes, computed independently (CRC-16/CCITT-FALSE and COBS by
    /// hand in Python) from the layout in the module doc.
    #[test]
    fn frames_have_the_documented_bytes() {
        let set = Command::SetLed {
            index: 3,
            current_ma: 350,
        };
        assert_eq!(
            frame_of_command(7, &set),
            [0, 8, 7, 2, 3, 94, 1, 113, 255, 0]
        );
        assert_eq!(
            frame_of_command(0, &Command::AllOff),
            [0, 1, 4, 3, 108, 45, 0]
        );
        assert_eq!(
            frame_of_reply(9, &Reply::Response(Response::Ack)),
            [0, 5, 9, 130, 93, 22, 0]
        );
        let refused = Reply::Response(Response::Error(PanelError::CurrentTooHigh {
            requested_ma: 800,
            max_ma: 700,
        }));
        assert_eq!(
            frame_of_reply(1, &refused),
            [0, 8, 1, 224, 2, 32, 3, 188, 2, 1, 3, 210, 232, 0]
        );
    }

    fn sequence() -> Sequence {
        let steps: Vec<Step> = (0..16)
            .map(|i| Step {
                index: i,
                current_ma: 100 + u16::from(i),
            })
            .collect();
        Sequence::new(&steps).unwrap()
    }

    fn every_command() -> Vec<Command> {
        std::vec![
            Command::Identify,
            Command::SetLed {
                index: 15,
                current_ma: 700,
            },
            Command::AllOff,
            Command::Status,
            Command::Heartbeat,
            Command::LoadSequence(sequence()),
            Command::LoadSequence(Sequence::new(&[Step::default(); MAX_SEQUENCE]).unwrap()),
            Command::StartSequence,
            Command::Trigger,
            Command::StopSequence,
            Command::Shutter { pulse_ms: 65535 },
        ]
    }

    fn every_reply() -> Vec<Reply> {
        let mut status = PanelStatus {
            lit: Some((4, 350)),
            on_time_ms: [0; MAX_LEDS],
            watchdog_tripped: true,
            last_fault: Some(PanelError::OnTimeExceeded {
                index: 4,
                max_on_time_ms: 30_000,
            }),
            sequence: Some((3, 16)),
            shutter: true,
            temperature_dc: Some(-125),
        };
        for (i, t) in status.on_time_ms.iter_mut().enumerate() {
            *t = u32::MAX - i as u32;
        }
        std::vec![
            Reply::Response(Response::Identity {
                firmware_version: (1, 2, 3),
                limits: PanelLimits::default(),
            }),
            Reply::Response(Response::Ack),
            Reply::Response(Response::Status(status)),
            Reply::Response(Response::Status(PanelStatus {
                lit: None,
                on_time_ms: [0; MAX_LEDS],
                watchdog_tripped: false,
                last_fault: None,
                sequence: None,
                shutter: false,
                temperature_dc: None,
            })),
            Reply::Response(Response::SequenceStopped {
                triggers: 17,
                steps: 16,
            }),
            Reply::Response(Response::Error(PanelError::NoSuchLed {
                index: 20,
                led_count: 16,
            })),
            Reply::Response(Response::Error(PanelError::WatchdogExpired)),
            Reply::Response(Response::Error(PanelError::SequenceRunning)),
            Reply::Response(Response::Error(PanelError::NoSequence)),
            Reply::Malformed(WireError::UnknownKind),
        ]
    }

    #[test]
    fn every_command_and_reply_round_trips() {
        for (seq, command) in every_command().iter().enumerate() {
            let bytes = frame_of_command(seq as u8, command);
            assert!(bytes.len() <= MAX_FRAME);
            let [Ok(payload)] = decode_all(&bytes)[..] else {
                panic!("{command:?} did not decode");
            };
            assert_eq!(parse_command(&payload), Ok((seq as u8, *command)));
        }
        for (seq, reply) in every_reply().iter().enumerate() {
            let bytes = frame_of_reply(200 + seq as u8, reply);
            assert!(bytes.len() <= MAX_FRAME);
            let [Ok(payload)] = decode_all(&bytes)[..] else {
                panic!("{reply:?} did not decode");
            };
            assert_eq!(parse_reply(&payload), Ok((200 + seq as u8, *reply)));
        }
    }

    #[test]
    fn a_flipped_bit_is_caught_and_the_next_frame_still_decodes() {
        let good = frame_of_command(1, &Command::Status);
        for byte in 1..good.len() - 1 {
            for bit in 0..8 {
                let mut bad = good.clone();
                bad[byte] ^= 1 << bit;
                bad.extend_from_slice(&good);
                let decoded = decode_all(&bad);
                assert!(
                    decoded[..decoded.len() - 1].iter().all(|d| d.is_err()),
                    "byte {byte} bit {bit}: {:?}",
                    decoded
                        .iter()
                        .map(|d| d.map(|p| p.kind()))
                        .collect::<Vec<_>>()
                );
                let last = decoded.last().unwrap().as_ref().unwrap();
                assert_eq!(parse_command(last), Ok((1, Command::Status)));
            }
        }
    }

    #[test]
    fn malformed_bodies_are_typed_errors() {
        // A SetLed one byte short, with a good CRC.
        let mut p = Payload::new(3, 0x02);
        p.put(&[1, 2]);
        let mut out = [0; MAX_FRAME];
        let n = p.finish(&mut out);
        let [Ok(payload)] = decode_all(&out[..n])[..] else {
            panic!()
        };
        assert_eq!(parse_command(&payload), Err(WireError::Length));
        let p = Payload::new(3, 0x7F);
        let n = p.finish(&mut out);
        let [Ok(payload)] = decode_all(&out[..n])[..] else {
            panic!()
        };
        assert_eq!(parse_command(&payload), Err(WireError::UnknownKind));
        // Too long: a run of non-zero bytes past any frame.
        let mut long = std::vec![0x55u8; MAX_FRAME + 10];
        long.push(0);
        assert_eq!(decode_all(&long), [Err(WireError::TooLong)]);
    }

    #[test]
    fn a_retried_command_is_answered_again_not_carried_out_twice() {
        let mut panel = Panel::default();
        let mut link = Link::default();
        let mut out = [0; MAX_FRAME];
        let mut send = |link: &mut Link, panel: &mut Panel, bytes: &[u8], now| {
            let mut replies = Vec::new();
            for b in bytes {
                if let Some(n) = link.receive(panel, *b, now, &mut out) {
                    replies.push(out[..n].to_vec());
                }
            }
            replies
        };
        for (seq, command) in [
            Command::LoadSequence(sequence()),
            Command::StartSequence,
            Command::Trigger,
        ]
        .iter()
        .enumerate()
        {
            send(
                &mut link,
                &mut panel,
                &frame_of_command(seq as u8, command),
                10,
            );
        }
        assert_eq!(panel.lit(), Some((0, 100)));
        // The answer to Trigger was lost; the host sends the same frame again.
        let again = send(
            &mut link,
            &mut panel,
            &frame_of_command(2, &Command::Trigger),
            20,
        );
        assert_eq!(again.len(), 1);
        assert_eq!(panel.lit(), Some((0, 100)), "the retry must not advance");
        // A new Trigger (next seq) does.
        send(
            &mut link,
            &mut panel,
            &frame_of_command(3, &Command::Trigger),
            30,
        );
        assert_eq!(panel.lit(), Some((1, 101)));
        // The retry fed the watchdog: 20 + 500 ms has not passed at 519.
        panel.tick(529);
        assert_eq!(panel.lit(), Some((1, 101)));
    }

    proptest! {
        /// Any bytes at all: the decoder never panics, and nothing it returns
        /// is longer than a payload.
        #[test]
        fn any_bytes_decode_without_panic(bytes in proptest::collection::vec(any::<u8>(), 0..2000)) {
            for payload in decode_all(&bytes).into_iter().flatten() {
                prop_assert!(payload.len <= MAX_PAYLOAD);
                let _ = parse_command(&payload);
                let _ = parse_reply(&payload);
            }
        }

        /// Garbage of any kind before a frame never costs that frame.
        #[test]
        fn a_frame_after_garbage_is_never_lost(
            garbage in proptest::collection::vec(any::<u8>(), 0..600),
            seq in any::<u8>(),
            which in 0usize..11,
        ) {
            let command = every_command()[which];
            let mut bytes = garbage;
            bytes.extend(frame_of_command(seq, &command));
            let decoded = decode_all(&bytes);
            let last = decoded.last().expect("the frame's zero ends something");
            let payload = last.as_ref().expect("the frame itself decodes");
            prop_assert_eq!(parse_command(payload), Ok((seq, command)));
        }
    }
}
