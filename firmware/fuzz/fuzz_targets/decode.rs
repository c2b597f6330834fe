//! Any bytes into the panel's end of the line: the decoder, the parsers and the panel
//! itself must never panic, every reply must fit a frame, and no LED may end up lit
//! beyond the panel's limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use reflectd_firmware::Panel;
use reflectd_firmware::wire::{Decoder, Link, MAX_FRAME, parse_command, parse_reply};

fuzz_target!(|data: &[u8]| {
    let mut decoder = Decoder::default();
    for &b in data {
        if let Some(Ok(payload)) = decoder.push(b) {
            let _ = parse_command(&payload);
            let _ = parse_reply(&payload);
        }
    }
    let mut panel = Panel::default();
    let mut link = Link::default();
    let mut out = [0u8; MAX_FRAME];
    for (t, &b) in data.iter().enumerate() {
        if let Some(n) = link.receive(&mut panel, b, t as u64, &mut out) {
            assert!(n <= MAX_FRAME);
        }
        if let Some((index, current)) = panel.lit() {
            let limits = panel.limits();
            assert!(index < limits.led_count && current <= limits.max_current_ma);
        }
    }
});
