//! LED panel controller logic for reflectd rigs.
//!
//! This crate is the one place the panel's safety rules live. The same code
//! runs in the board binary (`firmware/board-rp2040/`, pins behind
//! `embedded-hal` traits in [`board`]) and in the simulator, so what the host
//! tests here is what the board does. Hence `no_std`, no dependency but
//! `embedded-hal`, no allocation and no panics: every input, however wrong,
//! yields a [`Response`].
//!
//! [`wire`] puts [`Command`]s and [`Response`]s on the serial line (or a USB
//! bulk endpoint): COBS-framed, CRC-checked, with sequence numbers.
//!
//! # Model
//!
//! [`Panel`] is a state machine over explicit time (`now_ms`, milliseconds
//! since power-up). It models time as continuous: when a safety deadline
//! passes between two calls, the next [`Panel::tick`] switches the LED off and
//! books its on-time up to the deadline, not up to the late tick. The outcome
//! therefore does not depend on how often the board's timer ticks (on the
//! board the pin itself goes low at that tick, at most one timer period
//! late). Time that goes backwards counts as no time elapsed.
#![no_std]
#![forbid(unsafe_code)]

pub mod board;
pub mod wire;

use core::fmt;

pub const FIRMWARE_VERSION: (u8, u8, u8) = (0, 1, 0);
pub const MAX_LEDS: usize = 64;

/// Defaults of [`PanelLimits`], also what [`PanelLimits::sanitized`] falls back to.
pub const DEFAULT_LED_COUNT: u8 = 16;
pub const DEFAULT_MAX_CURRENT_MA: u16 = 700;
pub const DEFAULT_MAX_ON_TIME_MS: u32 = 30_000;
pub const DEFAULT_WATCHDOG_MS: u32 = 500;
/// The most steps a trigger sequence holds (one frame carries them all).
pub const MAX_SEQUENCE: usize = 64;

/// Limits that no command can exceed (safety lives in the firmware).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PanelLimits {
    /// Number of LEDs fitted, `1..=MAX_LEDS`.
    pub led_count: u8,
    /// Per LED. A `SetLed` above this is refused, never clamped.
    pub max_current_ma: u16,
    /// Per LED, per switch-on: the LED is forced off after this.
    pub max_on_time_ms: u32,
    /// No command from the host for this long -> all LEDs off.
    pub watchdog_ms: u32,
}

impl Default for PanelLimits {
    fn default() -> Self {
        PanelLimits {
            led_count: DEFAULT_LED_COUNT,
            max_current_ma: DEFAULT_MAX_CURRENT_MA,
            max_on_time_ms: DEFAULT_MAX_ON_TIME_MS,
            watchdog_ms: DEFAULT_WATCHDOG_MS,
        }
    }
}

/// Why a [`PanelLimits`] is not acceptable as configured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LimitsError {
    /// `led_count` outside `1..=MAX_LEDS`.
    LedCount { led_count: u8, max: u8 },
    /// A zero current limit means no LED can ever be lit.
    ZeroCurrent,
    /// A zero on-time limit means every LED goes off as soon as it is lit.
    ZeroOnTime,
    /// A zero watchdog would trip between any two commands.
    ZeroWatchdog,
}

impl fmt::Display for LimitsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            LimitsError::LedCount { led_count, max } => {
                write!(f, "led_count {led_count} is outside 1..={max}")
            }
            LimitsError::ZeroCurrent => f.write_str("max_current_ma must be above 0"),
            LimitsError::ZeroOnTime => f.write_str("max_on_time_ms must be above 0"),
            LimitsError::ZeroWatchdog => f.write_str("watchdog_ms must be above 0"),
        }
    }
}

impl core::error::Error for LimitsError {}

impl PanelLimits {
    /// Strict check, for the host to reject a bad configuration before use.
    /// Reports the first problem in field order.
    pub fn validate(&self) -> Result<(), LimitsError> {
        if self.led_count == 0 || usize::from(self.led_count) > MAX_LEDS {
            return Err(LimitsError::LedCount {
                led_count: self.led_count,
                max: MAX_LEDS as u8,
            });
        }
        if self.max_current_ma == 0 {
            return Err(LimitsError::ZeroCurrent);
        }
        if self.max_on_time_ms == 0 {
            return Err(LimitsError::ZeroOnTime);
        }
        if self.watchdog_ms == 0 {
            return Err(LimitsError::ZeroWatchdog);
        }
        Ok(())
    }

    /// What [`Panel::new`] actually runs with: the board must come up with
    /// *some* limits, so instead of failing it
    /// - clamps `led_count` into `1..=MAX_LEDS`,
    /// - replaces `watchdog_ms == 0` with [`DEFAULT_WATCHDOG_MS`] (0 usually
    ///   means "unset"; a watchdog can never be disabled),
    /// - keeps `max_current_ma == 0` and `max_on_time_ms == 0`: they only make
    ///   the panel refuse to light (or switch off at once), which is safe,
    ///   whereas inventing a larger limit could overdrive the LEDs.
    pub fn sanitized(self) -> PanelLimits {
        PanelLimits {
            led_count: self.led_count.clamp(1, MAX_LEDS as u8),
            watchdog_ms: if self.watchdog_ms == 0 {
                DEFAULT_WATCHDOG_MS
            } else {
                self.watchdog_ms
            },
            ..self
        }
    }
}

#[expect(
    clippy::large_enum_variant,
    reason = "no_std without alloc: a sequence is sent by value"
)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    /// Answered with [`Response::Identity`].
    Identify,
    /// Leaves exactly this LED lit at `current_ma` (any other LED is switched
    /// off first). `current_ma == 0` leaves the panel all off. Re-sending it
    /// for the LED already lit changes the current but continues the same
    /// switch-on, so it cannot be used to dodge the on-time limit.
    SetLed {
        index: u8,
        current_ma: u16,
    },
    AllOff,
    /// Answered with [`Response::Status`].
    Status,
    /// Keeps the watchdog fed, changes nothing.
    Heartbeat,
    /// Replace the trigger sequence (every step is checked against the limits
    /// now). Refused while a sequence runs.
    LoadSequence(Sequence),
    /// Arm the loaded sequence: all off, then each trigger (the trigger input,
    /// or [`Command::Trigger`]) lights the next step; a trigger past the last
    /// step switches all off and is counted.
    StartSequence,
    /// A trigger sent by the host, as a pulse on the trigger input would be.
    Trigger,
    /// All off; answered with [`Response::SequenceStopped`], whose trigger
    /// count tells the host whether the camera took every frame.
    StopSequence,
    /// Drive the camera shutter output high for `pulse_ms` (a camera
    /// triggered by cable; in bulb mode the pulse is the exposure).
    Shutter {
        pulse_ms: u16,
    },
}

/// One step of a trigger sequence: the LED to light and its current (0: a
/// dark frame, all off).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Step {
    pub index: u8,
    pub current_ma: u16,
}

/// An ordered list of at most [`MAX_SEQUENCE`] steps (fixed storage: no heap
/// on the board).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Sequence {
    len: u8,
    steps: [Step; MAX_SEQUENCE],
}

impl Sequence {
    /// None when `steps` is longer than [`MAX_SEQUENCE`].
    pub fn new(steps: &[Step]) -> Option<Sequence> {
        if steps.len() > MAX_SEQUENCE {
            return None;
        }
        let mut sequence = Sequence {
            len: steps.len() as u8,
            steps: [Step::default(); MAX_SEQUENCE],
        };
        sequence.steps[..steps.len()].copy_from_slice(steps);
        Some(sequence)
    }

    pub fn steps(&self) -> &[Step] {
        &self.steps[..usize::from(self.len)]
    }
}

// No heap on the board, so no Box; 272 bytes on the stack is fine on an RP2040.
#[expect(
    clippy::large_enum_variant,
    reason = "no_std without alloc: Status is sent by value"
)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Response {
    /// `limits` are the ones in force, i.e. after [`PanelLimits::sanitized`].
    Identity {
        firmware_version: (u8, u8, u8),
        limits: PanelLimits,
    },
    Ack,
    Status(PanelStatus),
    /// The sequence stopped: `triggers` seen since it started (those past the
    /// last step included), of its `steps`.
    SequenceStopped {
        triggers: u16,
        steps: u8,
    },
    Error(PanelError),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PanelStatus {
    /// Which LED is on and at what current; `None` = all off.
    pub lit: Option<(u8, u16)>,
    /// Accumulated on-time per LED since power-up, including the current
    /// switch-on up to the time asked; saturates at `u32::MAX` (~49 days).
    /// Only the first `led_count` entries are meaningful (the rest stay 0).
    pub on_time_ms: [u32; MAX_LEDS],
    /// Set when the watchdog switched the LEDs off; cleared by the next
    /// accepted `SetLed`.
    pub watchdog_tripped: bool,
    /// The last safety action (watchdog or on-time limit); never cleared.
    pub last_fault: Option<PanelError>,
    /// A running trigger sequence: triggers seen so far and its length.
    pub sequence: Option<(u16, u8)>,
    /// Whether the shutter output is high.
    pub shutter: bool,
    /// Board temperature in tenths of a degree Celsius, where it has a sensor.
    pub temperature_dc: Option<i16>,
}

impl PanelStatus {
    /// On-time of one LED, `None` if `index` is beyond [`MAX_LEDS`].
    pub fn on_time(&self, index: u8) -> Option<u32> {
        self.on_time_ms.get(usize::from(index)).copied()
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PanelError {
    NoSuchLed {
        index: u8,
        led_count: u8,
    },
    CurrentTooHigh {
        requested_ma: u16,
        max_ma: u16,
    },
    OnTimeExceeded {
        index: u8,
        max_on_time_ms: u32,
    },
    WatchdogExpired,
    /// `LoadSequence` while a sequence runs.
    SequenceRunning,
    /// `StartSequence` with no sequence loaded, or `Trigger` with none started.
    NoSequence,
}

impl fmt::Display for PanelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PanelError::NoSuchLed { index, led_count } => {
                write!(
                    f,
                    "no LED {index}: the panel has {led_count} (0..{led_count})"
                )
            }
            PanelError::CurrentTooHigh {
                requested_ma,
                max_ma,
            } => write!(f, "{requested_ma} mA requested, the limit is {max_ma} mA"),
            PanelError::OnTimeExceeded {
                index,
                max_on_time_ms,
            } => write!(
                f,
                "LED {index} switched off after its {max_on_time_ms} ms limit"
            ),
            PanelError::WatchdogExpired => {
                f.write_str("watchdog expired: no command from the host, LEDs switched off")
            }
            PanelError::SequenceRunning => {
                f.write_str("a trigger sequence is running: stop it before loading another")
            }
            PanelError::NoSequence => f.write_str("no trigger sequence is loaded and started"),
        }
    }
}

impl core::error::Error for PanelError {}

/// The LED now lit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Lit {
    index: u8,
    current_ma: u16,
    /// Start of this switch-on, for the on-time limit and accounting.
    since_ms: u64,
}

/// The panel state machine. Time is passed in explicitly (milliseconds since
/// power-up, monotonic), so it runs identically on the board and in host tests.
#[derive(Clone, Debug)]
pub struct Panel {
    limits: PanelLimits,
    lit: Option<Lit>,
    /// On-time of finished switch-ons; the running one is added on demand.
    on_time_ms: [u32; MAX_LEDS],
    /// Latest time seen, so that time going backwards counts as no time.
    seen_ms: u64,
    last_command_ms: u64,
    watchdog_tripped: bool,
    last_fault: Option<PanelError>,
    sequence: Option<Sequence>,
    /// Triggers seen since the sequence started; None when none runs.
    triggers: Option<u16>,
    /// The shutter output is high until then.
    shutter_until_ms: u64,
    temperature_dc: Option<i16>,
}

impl Default for Panel {
    fn default() -> Self {
        Panel::new(PanelLimits::default())
    }
}

impl Panel {
    /// Powers up all off, with `limits.sanitized()` (see there); use
    /// [`Panel::try_new`] to refuse questionable limits instead.
    pub fn new(limits: PanelLimits) -> Panel {
        Panel {
            limits: limits.sanitized(),
            lit: None,
            on_time_ms: [0; MAX_LEDS],
            seen_ms: 0,
            last_command_ms: 0,
            watchdog_tripped: false,
            last_fault: None,
            sequence: None,
            triggers: None,
            shutter_until_ms: 0,
            temperature_dc: None,
        }
    }

    /// Like [`Panel::new`], but fails on anything [`PanelLimits::validate`] rejects.
    pub fn try_new(limits: PanelLimits) -> Result<Panel, LimitsError> {
        limits.validate()?;
        Ok(Panel::new(limits))
    }

    /// The limits in force (sanitized).
    pub fn limits(&self) -> PanelLimits {
        self.limits
    }

    /// Handle one valid command from the host at time `now_ms`: runs
    /// `tick(now_ms)`, feeds the watchdog (any command does, even one that is
    /// answered with an error: the host is alive), then acts.
    pub fn handle(&mut self, command: Command, now_ms: u64) -> Response {
        self.tick(now_ms);
        let now = self.seen_ms;
        self.last_command_ms = now;
        let response = match command {
            Command::Identify => Response::Identity {
                firmware_version: FIRMWARE_VERSION,
                limits: self.limits,
            },
            Command::SetLed { index, current_ma } => match self.set_led(index, current_ma, now) {
                Ok(()) => Response::Ack,
                Err(e) => Response::Error(e),
            },
            Command::AllOff => {
                self.switch_off(now);
                Response::Ack
            }
            Command::Status => Response::Status(self.snapshot()),
            Command::Heartbeat => Response::Ack,
            Command::LoadSequence(sequence) => match self.load_sequence(sequence) {
                Ok(()) => Response::Ack,
                Err(e) => Response::Error(e),
            },
            Command::StartSequence => match self.sequence {
                Some(_) => {
                    self.switch_off(now);
                    self.triggers = Some(0);
                    Response::Ack
                }
                None => Response::Error(PanelError::NoSequence),
            },
            Command::Trigger => match self.trigger(now) {
                Ok(()) => Response::Ack,
                Err(e) => Response::Error(e),
            },
            Command::StopSequence => {
                self.switch_off(now);
                let triggers = self.triggers.take().unwrap_or(0);
                Response::SequenceStopped {
                    triggers,
                    steps: self.sequence.map_or(0, |s| s.len),
                }
            }
            Command::Shutter { pulse_ms } => {
                self.shutter_until_ms = now.saturating_add(u64::from(pulse_ms));
                Response::Ack
            }
        };
        // Applies a deadline that is already due (max_on_time_ms == 0), so
        // the LED is never left lit past its limit even for one tick.
        self.tick(now);
        response
    }

    /// Advance time with no command: enforces the watchdog and the per-LED
    /// on-time limit (switches the LED off, records the fault). Call it from
    /// the board's timer and before every command.
    ///
    /// The watchdog only acts while an LED is lit: an idle, dark panel has
    /// nothing to make safe, so it records no fault. If both deadlines have
    /// passed, the earlier one is the cause; on a tie the watchdog wins, as
    /// a silent host is the more important thing to report.
    pub fn tick(&mut self, now_ms: u64) {
        self.seen_ms = self.seen_ms.max(now_ms);
        let Some(lit) = self.lit else { return };
        let watchdog_at = self
            .last_command_ms
            .saturating_add(u64::from(self.limits.watchdog_ms));
        let on_time_at = lit
            .since_ms
            .saturating_add(u64::from(self.limits.max_on_time_ms));
        let (at, fault) = if watchdog_at <= on_time_at {
            (watchdog_at, PanelError::WatchdogExpired)
        } else {
            (
                on_time_at,
                PanelError::OnTimeExceeded {
                    index: lit.index,
                    max_on_time_ms: self.limits.max_on_time_ms,
                },
            )
        };
        if at > self.seen_ms {
            return;
        }
        self.switch_off(at);
        self.watchdog_tripped |= fault == PanelError::WatchdogExpired;
        self.last_fault = Some(fault);
    }

    /// A pulse on the trigger input (the board's interrupt): advances a
    /// running sequence like [`Command::Trigger`], but is not the host, so it
    /// does not feed the watchdog. Ignored when no sequence runs.
    pub fn trigger_input(&mut self, now_ms: u64) {
        self.tick(now_ms);
        let now = self.seen_ms;
        let _ = self.trigger(now);
        self.tick(now);
    }

    /// Whether the shutter output is high at `now_ms` (for the board's pin).
    pub fn shutter(&self, now_ms: u64) -> bool {
        now_ms.max(self.seen_ms) < self.shutter_until_ms
    }

    /// The board's temperature sensor reading, tenths of a degree Celsius.
    pub fn set_temperature(&mut self, temperature_dc: Option<i16>) {
        self.temperature_dc = temperature_dc;
    }

    /// The LED now lit and its current, or None. This is the state of the
    /// pins: a deadline passed since the last `tick` is not applied yet.
    pub fn lit(&self) -> Option<(u8, u16)> {
        self.lit.map(|l| (l.index, l.current_ma))
    }

    /// The status as it will be at `now_ms`, i.e. as if `tick(now_ms)` ran
    /// first, without changing the panel (so it does not feed the watchdog).
    pub fn status(&self, now_ms: u64) -> PanelStatus {
        let mut ahead = self.clone();
        ahead.tick(now_ms);
        ahead.snapshot()
    }

    /// Status at `self.seen_ms`, which the caller has just ticked to.
    fn snapshot(&self) -> PanelStatus {
        let mut on_time_ms = self.on_time_ms;
        if let Some(lit) = self.lit {
            if let Some(slot) = on_time_ms.get_mut(usize::from(lit.index)) {
                *slot = slot.saturating_add(elapsed_ms(lit.since_ms, self.seen_ms));
            }
        }
        PanelStatus {
            lit: self.lit(),
            on_time_ms,
            watchdog_tripped: self.watchdog_tripped,
            last_fault: self.last_fault,
            sequence: self
                .triggers
                .map(|t| (t, self.sequence.map_or(0, |s| s.len))),
            shutter: self.shutter(self.seen_ms),
            temperature_dc: self.temperature_dc,
        }
    }

    fn load_sequence(&mut self, sequence: Sequence) -> Result<(), PanelError> {
        if self.triggers.is_some() {
            return Err(PanelError::SequenceRunning);
        }
        for step in sequence.steps() {
            self.check(step.index, step.current_ma)?;
        }
        self.sequence = Some(sequence);
        Ok(())
    }

    /// Light the next step of the running sequence (all off past its end).
    fn trigger(&mut self, now: u64) -> Result<(), PanelError> {
        let (Some(sequence), Some(triggers)) = (self.sequence, self.triggers) else {
            return Err(PanelError::NoSequence);
        };
        self.triggers = Some(triggers.saturating_add(1));
        match sequence.steps().get(usize::from(triggers)) {
            Some(step) => self.set_led(step.index, step.current_ma, now),
            None => {
                self.switch_off(now);
                Ok(())
            }
        }
    }

    /// Whether LED `index` may be lit at `current_ma`.
    fn check(&self, index: u8, current_ma: u16) -> Result<(), PanelError> {
        if index >= self.limits.led_count {
            return Err(PanelError::NoSuchLed {
                index,
                led_count: self.limits.led_count,
            });
        }
        if current_ma > self.limits.max_current_ma {
            return Err(PanelError::CurrentTooHigh {
                requested_ma: current_ma,
                max_ma: self.limits.max_current_ma,
            });
        }
        Ok(())
    }

    fn set_led(&mut self, index: u8, current_ma: u16, now: u64) -> Result<(), PanelError> {
        self.check(index, current_ma)?;
        self.watchdog_tripped = false;
        match self.lit.as_mut() {
            Some(lit) if lit.index == index && current_ma > 0 => lit.current_ma = current_ma,
            _ => {
                self.switch_off(now);
                if current_ma > 0 {
                    self.lit = Some(Lit {
                        index,
                        current_ma,
                        since_ms: now,
                    });
                }
            }
        }
        Ok(())
    }

    /// Switches the lit LED (if any) off at `at_ms`, booking its on-time.
    fn switch_off(&mut self, at_ms: u64) {
        if let Some(lit) = self.lit.take() {
            if let Some(slot) = self.on_time_ms.get_mut(usize::from(lit.index)) {
                *slot = slot.saturating_add(elapsed_ms(lit.since_ms, at_ms));
            }
        }
    }
}

/// `to - from` in ms, 0 if time went backwards, saturated to `u32`.
fn elapsed_ms(from: u64, to: u64) -> u32 {
    u32::try_from(to.saturating_sub(from)).unwrap_or(u32::MAX)
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use std::vec::Vec;

    const LIMITS: PanelLimits = PanelLimits {
        led_count: 16,
        max_current_ma: 700,
        max_on_time_ms: 30_000,
        watchdog_ms: 500,
    };

    fn set(index: u8, current_ma: u16) -> Command {
        Command::SetLed { index, current_ma }
    }

    fn status_of(panel: &mut Panel, now: u64) -> PanelStatus {
        match panel.handle(Command::Status, now) {
            Response::Status(s) => s,
            other => panic!("expected Status, got {other:?}"),
        }
    }

    #[test]
    fn default_limits_are_the_documented_ones() {
        assert_eq!(
            PanelLimits::default(),
            PanelLimits {
                led_count: 16,
                max_current_ma: 700,
                max_on_time_ms: 30_000,
                watchdog_ms: 500,
            }
        );
        assert_eq!(PanelLimits::default().validate(), Ok(()));
    }

    #[test]
    fn identify_reports_version_and_limits_in_force() {
        let mut p = Panel::new(PanelLimits {
            watchdog_ms: 0,
            ..LIMITS
        });
        assert_eq!(
            p.handle(Command::Identify, 0),
            Response::Identity {
                firmware_version: (0, 1, 0),
                limits: LIMITS,
            }
        );
    }

    #[test]
    fn powers_up_dark_and_clean() {
        let p = Panel::new(LIMITS);
        let s = p.status(0);
        assert_eq!(p.lit(), None);
        assert_eq!(s.lit, None);
        assert_eq!(s.on_time_ms, [0; MAX_LEDS]);
        assert!(!s.watchdog_tripped);
        assert_eq!(s.last_fault, None);
    }

    #[test]
    fn set_led_lights_exactly_one_led() {
        let mut p = Panel::new(LIMITS);
        assert_eq!(p.handle(set(3, 350), 10), Response::Ack);
        assert_eq!(p.lit(), Some((3, 350)));
        assert_eq!(p.handle(set(7, 200), 110), Response::Ack);
        assert_eq!(p.lit(), Some((7, 200)));
        let s = status_of(&mut p, 160);
        assert_eq!(s.lit, Some((7, 200)));
        assert_eq!(s.on_time(3), Some(100));
        assert_eq!(s.on_time(7), Some(50));
    }

    #[test]
    fn no_such_led_is_refused_and_changes_nothing() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(2, 100), 0);
        let before = p.status(40);
        assert_eq!(
            p.handle(set(16, 100), 40),
            Response::Error(PanelError::NoSuchLed {
                index: 16,
                led_count: 16
            })
        );
        assert_eq!(
            p.handle(set(255, 0), 40),
            Response::Error(PanelError::NoSuchLed {
                index: 255,
                led_count: 16
            })
        );
        assert_eq!(p.status(40), before);
        assert_eq!(p.lit(), Some((2, 100)));
    }

    #[test]
    fn current_above_limit_is_refused_not_clamped() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(1, 100), 0);
        assert_eq!(
            p.handle(set(4, 701), 5),
            Response::Error(PanelError::CurrentTooHigh {
                requested_ma: 701,
                max_ma: 700
            })
        );
        assert_eq!(p.lit(), Some((1, 100)));
        assert_eq!(p.handle(set(4, 700), 6), Response::Ack);
        assert_eq!(p.lit(), Some((4, 700)));
    }

    #[test]
    fn index_is_checked_before_current() {
        let mut p = Panel::new(LIMITS);
        assert_eq!(
            p.handle(set(20, 5000), 0),
            Response::Error(PanelError::NoSuchLed {
                index: 20,
                led_count: 16
            })
        );
    }

    #[test]
    fn zero_current_leaves_the_panel_dark() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(5, 300), 0);
        assert_eq!(p.handle(set(5, 0), 20), Response::Ack);
        assert_eq!(p.lit(), None);
        // For another LED too: SetLed means "only this LED, at this current".
        p.handle(set(6, 300), 30);
        assert_eq!(p.handle(set(9, 0), 45), Response::Ack);
        assert_eq!(p.lit(), None);
        let s = p.status(1000);
        assert_eq!(s.on_time(5), Some(20));
        assert_eq!(s.on_time(6), Some(15));
        assert_eq!(s.on_time(9), Some(0));
    }

    #[test]
    fn all_off_switches_off_and_books_on_time() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(0, 700), 100);
        assert_eq!(p.handle(Command::AllOff, 350), Response::Ack);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(10_000).on_time(0), Some(250));
        assert_eq!(p.handle(Command::AllOff, 400), Response::Ack);
    }

    #[test]
    fn on_time_accumulates_over_switch_ons_and_includes_the_running_one() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(2, 100), 0);
        p.handle(Command::AllOff, 300);
        p.handle(set(2, 100), 400);
        let s = status_of(&mut p, 650);
        assert_eq!(s.on_time(2), Some(300 + 250));
        assert_eq!(s.lit, Some((2, 100)));
        // status() is a pure look: the same answer again, nothing booked twice.
        assert_eq!(p.status(650).on_time(2), Some(550));
        assert_eq!(p.status(700).on_time(2), Some(600));
    }

    #[test]
    fn on_time_limit_switches_off_at_the_limit() {
        let limits = PanelLimits {
            max_on_time_ms: 1000,
            watchdog_ms: 10_000,
            ..LIMITS
        };
        let mut p = Panel::new(limits);
        p.handle(set(4, 500), 100);
        p.tick(1099);
        assert_eq!(p.lit(), Some((4, 500)));
        assert_eq!(p.status(1099).last_fault, None);
        p.tick(1100);
        assert_eq!(p.lit(), None);
        let s = p.status(1100);
        assert_eq!(s.on_time(4), Some(1000));
        assert!(!s.watchdog_tripped);
        assert_eq!(
            s.last_fault,
            Some(PanelError::OnTimeExceeded {
                index: 4,
                max_on_time_ms: 1000
            })
        );
        // It may be lit again: the limit is per switch-on.
        assert_eq!(p.handle(set(4, 500), 1200), Response::Ack);
        assert_eq!(p.lit(), Some((4, 500)));
    }

    #[test]
    fn resending_set_led_does_not_restart_the_on_time_limit() {
        let limits = PanelLimits {
            max_on_time_ms: 1000,
            ..LIMITS
        };
        let mut p = Panel::new(limits);
        p.handle(set(1, 100), 0);
        for t in (300..=900).step_by(300) {
            assert_eq!(p.handle(set(1, 200), t), Response::Ack);
        }
        assert_eq!(p.lit(), Some((1, 200)));
        p.handle(Command::Heartbeat, 999);
        assert_eq!(p.lit(), Some((1, 200)));
        p.handle(Command::Heartbeat, 1000);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(1000).on_time(1), Some(1000));
    }

    #[test]
    fn late_tick_books_on_time_up_to_the_deadline() {
        let limits = PanelLimits {
            max_on_time_ms: 1000,
            watchdog_ms: 10_000,
            ..LIMITS
        };
        let mut p = Panel::new(limits);
        p.handle(set(0, 100), 0);
        p.tick(5000);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(5000).on_time(0), Some(1000));
    }

    #[test]
    fn outcome_does_not_depend_on_tick_rate() {
        let script: [(u64, Command); 6] = [
            (0, set(3, 100)),
            (400, Command::Heartbeat),
            (800, set(5, 300)),
            (1200, Command::Heartbeat),
            (1500, set(5, 400)),
            (4000, Command::Status),
        ];
        let limits = PanelLimits {
            max_on_time_ms: 1000,
            ..LIMITS
        };
        let mut sparse = Panel::new(limits);
        let mut dense = Panel::new(limits);
        let mut t = 0;
        for (at, cmd) in script {
            while t < at {
                dense.tick(t);
                t += 1;
            }
            assert_eq!(sparse.handle(cmd, at), dense.handle(cmd, at));
        }
        let s = sparse.status(4000);
        assert_eq!(s, dense.status(4000));
        // 3: 0..800; 5: 800..1800 (on-time limit, before the watchdog at 2000).
        assert_eq!(s.on_time(3), Some(800));
        assert_eq!(s.on_time(5), Some(1000));
        assert_eq!(
            s.last_fault,
            Some(PanelError::OnTimeExceeded {
                index: 5,
                max_on_time_ms: 1000
            })
        );
    }

    #[test]
    fn watchdog_trips_after_silence() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(8, 250), 1000);
        p.tick(1499);
        assert_eq!(p.lit(), Some((8, 250)));
        p.tick(1500);
        assert_eq!(p.lit(), None);
        let s = p.status(1500);
        assert!(s.watchdog_tripped);
        assert_eq!(s.last_fault, Some(PanelError::WatchdogExpired));
        assert_eq!(s.on_time(8), Some(500));
    }

    #[test]
    fn every_command_feeds_the_watchdog() {
        let commands = [
            Command::Heartbeat,
            Command::Status,
            Command::Identify,
            set(99, 1),    // refused, but the host is alive
            set(0, 60000), // refused too
        ];
        for cmd in commands {
            let mut p = Panel::new(LIMITS);
            p.handle(set(0, 100), 0);
            p.handle(cmd, 400);
            p.tick(899);
            assert_eq!(p.lit(), Some((0, 100)), "{cmd:?} did not feed the watchdog");
            p.tick(900);
            assert_eq!(p.lit(), None, "{cmd:?}");
        }
    }

    #[test]
    fn heartbeats_keep_the_led_lit_until_the_on_time_limit() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(2, 100), 0);
        let mut t = 0;
        while t + 450 < 30_000 {
            t += 450;
            assert_eq!(p.handle(Command::Heartbeat, t), Response::Ack);
            assert_eq!(p.lit(), Some((2, 100)), "at {t} ms");
        }
        p.handle(Command::Heartbeat, 30_000);
        assert_eq!(p.lit(), None);
        let s = p.status(30_000);
        assert!(!s.watchdog_tripped);
        assert_eq!(s.on_time(2), Some(30_000));
    }

    #[test]
    fn watchdog_flag_clears_on_the_next_accepted_set_led_only() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(1, 100), 0);
        p.tick(600);
        assert!(p.status(600).watchdog_tripped);
        p.handle(Command::Heartbeat, 700);
        p.handle(Command::AllOff, 710);
        p.handle(set(1, 800), 720);
        p.handle(set(40, 100), 730);
        assert!(p.status(730).watchdog_tripped);
        p.handle(set(1, 100), 740);
        let s = p.status(740);
        assert!(!s.watchdog_tripped);
        // The fault stays recorded.
        assert_eq!(s.last_fault, Some(PanelError::WatchdogExpired));
    }

    #[test]
    fn a_dark_panel_records_no_watchdog_fault() {
        let mut p = Panel::new(LIMITS);
        p.tick(100_000);
        p.handle(set(0, 100), 100_100);
        p.handle(Command::AllOff, 100_200);
        p.tick(200_000);
        let s = p.status(200_000);
        assert!(!s.watchdog_tripped);
        assert_eq!(s.last_fault, None);
    }

    #[test]
    fn watchdog_wins_a_tie_and_the_earlier_deadline_wins_otherwise() {
        // Tie: lit at 0, on-time limit 500 = watchdog 500.
        let mut p = Panel::new(PanelLimits {
            max_on_time_ms: 500,
            ..LIMITS
        });
        p.handle(set(0, 100), 0);
        p.tick(10_000);
        let s = p.status(10_000);
        assert_eq!(s.last_fault, Some(PanelError::WatchdogExpired));
        assert!(s.watchdog_tripped);
        assert_eq!(s.on_time(0), Some(500));

        // On-time limit first, watchdog would follow: only the on-time fault.
        let mut p = Panel::new(PanelLimits {
            max_on_time_ms: 300,
            ..LIMITS
        });
        p.handle(set(0, 100), 0);
        p.tick(10_000);
        let s = p.status(10_000);
        assert_eq!(
            s.last_fault,
            Some(PanelError::OnTimeExceeded {
                index: 0,
                max_on_time_ms: 300
            })
        );
        assert!(!s.watchdog_tripped);
        assert_eq!(s.on_time(0), Some(300));
    }

    #[test]
    fn status_looks_ahead_without_changing_the_panel() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(3, 100), 0);
        let s = p.status(2000);
        assert_eq!(s.lit, None);
        assert!(s.watchdog_tripped);
        assert_eq!(s.on_time(3), Some(500));
        // Pins unchanged until tick, and looking did not feed the watchdog.
        assert_eq!(p.lit(), Some((3, 100)));
        p.tick(500);
        assert_eq!(p.lit(), None);
    }

    #[test]
    fn time_going_backwards_counts_as_no_time() {
        let mut p = Panel::new(LIMITS);
        p.handle(set(1, 100), 1000);
        assert_eq!(p.handle(Command::Heartbeat, 1200), Response::Ack);
        // Clock jumps back: nothing elapses, nothing underflows.
        p.tick(5);
        assert_eq!(p.status(0).on_time(1), Some(200));
        assert_eq!(p.handle(set(2, 100), 100), Response::Ack);
        let s = p.status(0);
        assert_eq!(s.on_time(1), Some(200));
        assert_eq!(s.on_time(2), Some(0));
        // The command at "100" counted as at 1200, so the watchdog is due at 1700.
        p.tick(1699);
        assert_eq!(p.lit(), Some((2, 100)));
        p.tick(1700);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(1700).on_time(2), Some(500));
    }

    #[test]
    fn extreme_times_and_limits_saturate() {
        let limits = PanelLimits {
            led_count: 64,
            max_current_ma: u16::MAX,
            max_on_time_ms: u32::MAX,
            watchdog_ms: u32::MAX,
        };
        let mut p = Panel::new(limits);
        let max = u64::from(u32::MAX);
        p.handle(set(63, u16::MAX), 0);
        p.handle(Command::Heartbeat, max - 1);
        p.tick(max);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(max).on_time(63), Some(u32::MAX));
        p.handle(set(63, 1), max + 1);
        assert_eq!(p.status(max + 11).on_time(63), Some(u32::MAX));
        // Near the end of u64 time: deadlines saturate at u64::MAX instead of
        // wrapping to the past, so the LED still goes off, at the last instant.
        p.handle(set(0, 1), u64::MAX - 10);
        p.tick(u64::MAX - 1);
        assert_eq!(p.lit(), Some((0, 1)));
        p.tick(u64::MAX);
        assert_eq!(p.lit(), None);
        assert_eq!(p.status(u64::MAX).on_time(0), Some(10));
        assert_eq!(p.handle(Command::Heartbeat, u64::MAX), Response::Ack);
    }

    #[test]
    fn validate_reports_each_bad_field() {
        let ok = LIMITS;
        let cases = [
            (
                PanelLimits { led_count: 0, ..ok },
                LimitsError::LedCount {
                    led_count: 0,
                    max: 64,
                },
            ),
            (
                PanelLimits {
                    led_count: 65,
                    ..ok
                },
                LimitsError::LedCount {
                    led_count: 65,
                    max: 64,
                },
            ),
            (
                PanelLimits {
                    max_current_ma: 0,
                    ..ok
                },
                LimitsError::ZeroCurrent,
            ),
            (
                PanelLimits {
                    max_on_time_ms: 0,
                    ..ok
                },
                LimitsError::ZeroOnTime,
            ),
            (
                PanelLimits {
                    watchdog_ms: 0,
                    ..ok
                },
                LimitsError::ZeroWatchdog,
            ),
        ];
        for (limits, err) in cases {
            assert_eq!(limits.validate(), Err(err));
            assert_eq!(Panel::try_new(limits).err(), Some(err));
        }
        assert_eq!(
            PanelLimits {
                led_count: 64,
                ..ok
            }
            .validate(),
            Ok(())
        );
        assert!(Panel::try_new(ok).is_ok());
    }

    #[test]
    fn new_sanitizes_limits() {
        let p = Panel::new(PanelLimits {
            led_count: 200,
            max_current_ma: 0,
            max_on_time_ms: 0,
            watchdog_ms: 0,
        });
        assert_eq!(
            p.limits(),
            PanelLimits {
                led_count: 64,
                max_current_ma: 0,
                max_on_time_ms: 0,
                watchdog_ms: 500,
            }
        );
        assert_eq!(
            Panel::new(PanelLimits {
                led_count: 0,
                ..LIMITS
            })
            .limits()
            .led_count,
            1
        );
        assert_eq!(Panel::new(LIMITS).limits(), LIMITS);
        assert_eq!(Panel::default().limits(), PanelLimits::default());
    }

    #[test]
    fn zero_watchdog_behaves_as_500_ms() {
        let mut p = Panel::new(PanelLimits {
            watchdog_ms: 0,
            ..LIMITS
        });
        p.handle(set(0, 100), 0);
        p.tick(499);
        assert_eq!(p.lit(), Some((0, 100)));
        p.tick(500);
        assert_eq!(p.lit(), None);
    }

    #[test]
    fn sanitized_zero_limits_keep_the_panel_dark() {
        let mut p = Panel::new(PanelLimits {
            max_current_ma: 0,
            ..LIMITS
        });
        assert_eq!(
            p.handle(set(0, 1), 0),
            Response::Error(PanelError::CurrentTooHigh {
                requested_ma: 1,
                max_ma: 0
            })
        );
        assert_eq!(p.lit(), None);

        let mut p = Panel::new(PanelLimits {
            max_on_time_ms: 0,
            ..LIMITS
        });
        assert_eq!(p.handle(set(0, 100), 10), Response::Ack);
        assert_eq!(p.lit(), None);
        let s = p.status(10);
        assert_eq!(s.on_time(0), Some(0));
        assert_eq!(
            s.last_fault,
            Some(PanelError::OnTimeExceeded {
                index: 0,
                max_on_time_ms: 0
            })
        );
    }

    #[test]
    fn highest_led_is_addressable_and_one_past_is_not() {
        let mut p = Panel::new(PanelLimits {
            led_count: 64,
            ..LIMITS
        });
        assert_eq!(p.handle(set(63, 100), 0), Response::Ack);
        assert_eq!(
            p.handle(set(64, 100), 1),
            Response::Error(PanelError::NoSuchLed {
                index: 64,
                led_count: 64
            })
        );
        assert_eq!(p.lit(), Some((63, 100)));
        assert_eq!(p.status(0).on_time(64), None);
    }

    #[test]
    fn errors_display_their_numbers() {
        use std::string::ToString;
        assert_eq!(
            PanelError::CurrentTooHigh {
                requested_ma: 900,
                max_ma: 700
            }
            .to_string(),
            "900 mA requested, the limit is 700 mA"
        );
        assert_eq!(
            PanelError::NoSuchLed {
                index: 16,
                led_count: 16
            }
            .to_string(),
            "no LED 16: the panel has 16 (0..16)"
        );
        assert_eq!(
            LimitsError::LedCount {
                led_count: 0,
                max: 64
            }
            .to_string(),
            "led_count 0 is outside 1..=64"
        );
    }

    /// Seeded random command streams, with time jumping forwards and back:
    /// no panic, and the safety invariants hold after every step.
    #[test]
    fn random_streams_keep_the_invariants() {
        let mut rng: u64 = 0x5eed_1234_abcd_0001;
        let mut next = move || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            rng
        };
        for _ in 0..200 {
            let limits = PanelLimits {
                led_count: (next() % 70) as u8,
                max_current_ma: (next() % 1000) as u16,
                max_on_time_ms: (next() % 3000) as u32,
                watchdog_ms: (next() % 1000) as u32,
            };
            let mut p = Panel::new(limits);
            let l = p.limits();
            let mut now: u64 = 0;
            let mut prev_on: Vec<u32> = Vec::from([0; MAX_LEDS]);
            for _ in 0..500 {
                now = match next() % 10 {
                    0 => now.saturating_sub(next() % 2000),
                    1 => now.saturating_add(next() % 5000),
                    _ => now.saturating_add(next() % 200),
                };
                let cmd = match next() % 6 {
                    0 => Command::Identify,
                    1 | 2 => set((next() % 80) as u8, (next() % 1200) as u16),
                    3 => Command::AllOff,
                    4 => Command::Status,
                    _ => Command::Heartbeat,
                };
                if next() % 3 == 0 {
                    p.tick(now);
                } else {
                    let r = p.handle(cmd, now);
                    if let (Command::SetLed { index, current_ma }, Response::Ack) = (cmd, r) {
                        assert!(index < l.led_count && current_ma <= l.max_current_ma);
                    }
                }
                let s = p.status(now);
                // Just ticked: no deadline is pending, pins and status agree.
                assert_eq!(s.lit, p.lit());
                if let Some((i, c)) = p.lit() {
                    assert!(i < l.led_count, "{i} >= {}", l.led_count);
                    assert!(c > 0 && c <= l.max_current_ma);
                }
                for (i, (&t, prev)) in s.on_time_ms.iter().zip(prev_on.iter_mut()).enumerate() {
                    assert!(t >= *prev, "on-time of {i} went down");
                    assert!(i < usize::from(l.led_count) || t == 0);
                    *prev = t;
                }
            }
        }
    }

    fn steps(n: u8) -> Sequence {
        let steps: Vec<Step> = (0..n)
            .map(|i| Step {
                index: i,
                current_ma: 200,
            })
            .collect();
        Sequence::new(&steps).unwrap()
    }

    #[test]
    fn a_trigger_sequence_lights_each_step_and_counts_every_trigger() {
        let mut p = Panel::new(LIMITS);
        assert_eq!(
            p.handle(Command::StartSequence, 0),
            Response::Error(PanelError::NoSequence)
        );
        assert_eq!(p.handle(Command::LoadSequence(steps(3)), 0), Response::Ack);
        assert_eq!(p.handle(Command::StartSequence, 1), Response::Ack);
        assert_eq!(p.lit(), None, "armed, dark until the first trigger");
        p.trigger_input(2);
        assert_eq!(p.lit(), Some((0, 200)));
        assert_eq!(p.handle(Command::Trigger, 3), Response::Ack);
        assert_eq!(p.lit(), Some((1, 200)));
        assert_eq!(
            p.handle(Command::LoadSequence(steps(2)), 4),
            Response::Error(PanelError::SequenceRunning)
        );
        assert_eq!(status_of(&mut p, 5).sequence, Some((2, 3)));
        p.trigger_input(6);
        assert_eq!(p.lit(), Some((2, 200)));
        // One trigger too many (the camera fired twice): all off, and counted.
        p.trigger_input(7);
        assert_eq!(p.lit(), None);
        assert_eq!(
            p.handle(Command::StopSequence, 8),
            Response::SequenceStopped {
                triggers: 4,
                steps: 3
            }
        );
        // Stopped: triggers are ignored.
        p.trigger_input(9);
        assert_eq!(p.lit(), None);
        assert_eq!(
            p.handle(Command::Trigger, 10),
            Response::Error(PanelError::NoSequence)
        );
    }

    #[test]
    fn a_sequence_cannot_carry_a_step_beyond_the_limits() {
        let mut p = Panel::new(LIMITS);
        let hot = Sequence::new(&[Step {
            index: 2,
            current_ma: 701,
        }])
        .unwrap();
        assert_eq!(
            p.handle(Command::LoadSequence(hot), 0),
            Response::Error(PanelError::CurrentTooHigh {
                requested_ma: 701,
                max_ma: 700
            })
        );
        let missing = Sequence::new(&[Step {
            index: 16,
            current_ma: 10,
        }])
        .unwrap();
        assert_eq!(
            p.handle(Command::LoadSequence(missing), 0),
            Response::Error(PanelError::NoSuchLed {
                index: 16,
                led_count: 16
            })
        );
        assert!(Sequence::new(&[Step::default(); MAX_SEQUENCE + 1]).is_none());
    }

    #[test]
    fn the_trigger_input_does_not_feed_the_watchdog() {
        let mut p = Panel::new(LIMITS);
        p.handle(Command::LoadSequence(steps(16)), 0);
        p.handle(Command::StartSequence, 0);
        for t in (100..=400).step_by(100) {
            p.trigger_input(t);
        }
        assert_eq!(p.lit(), Some((3, 200)));
        // The host went silent at 0: off at 500 whatever the triggers do.
        p.trigger_input(499);
        assert!(p.lit().is_some());
        p.tick(500);
        assert_eq!(p.lit(), None);
        assert!(status_of(&mut p, 501).watchdog_tripped);
    }

    #[test]
    fn the_shutter_output_pulses_for_the_asked_time() {
        let mut p = Panel::new(LIMITS);
        assert!(!p.shutter(0));
        assert_eq!(
            p.handle(Command::Shutter { pulse_ms: 40 }, 100),
            Response::Ack
        );
        assert!(p.shutter(100) && p.shutter(139));
        assert!(!p.shutter(140));
        assert!(status_of(&mut p, 120).shutter);
        p.set_temperature(Some(312));
        assert_eq!(status_of(&mut p, 150).temperature_dc, Some(312));
    }
}
