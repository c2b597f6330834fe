//! The panel on a board: the state machine's decisions put on pins through
//! `embedded-hal` traits, so the same code drives an RP2040 (see
//! `firmware/board-rp2040/`) and test pins on the host.
//!
//! The circuit this assumes is the usual one for an LED panel: one
//! constant-current driver whose set point is a PWM (or DAC) duty, switched to
//! one LED at a time by an enable line per LED, plus a shutter output for a
//! camera triggered by cable.

use embedded_hal::digital::OutputPin;
use embedded_hal::pwm::SetDutyCycle;

use crate::Panel;

/// Why the pins could not be set: which output refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PinError {
    Enable(u8),
    Current,
    Shutter,
}

/// The panel's outputs: `N` LED enables, the current set point and the shutter.
pub struct Board<E, C, S, const N: usize> {
    enables: [E; N],
    current: C,
    shutter: S,
    /// The current (mA) at full duty of `current`.
    full_scale_ma: u16,
    /// What the pins show now: the LED enabled and its current, and the shutter.
    shown: (Option<(u8, u16)>, bool),
}

impl<E: OutputPin, C: SetDutyCycle, S: OutputPin, const N: usize> Board<E, C, S, N> {
    /// Takes the pins and drives every output off.
    pub fn new(
        enables: [E; N],
        current: C,
        shutter: S,
        full_scale_ma: u16,
    ) -> Result<Self, PinError> {
        let mut board = Board {
            enables,
            current,
            shutter,
            full_scale_ma: full_scale_ma.max(1),
            shown: (None, false),
        };
        board.all_off()?;
        board.shutter.set_low().map_err(|_| PinError::Shutter)?;
        Ok(board)
    }

    /// Make the pins show what the panel decided at `now_ms` (call after every
    /// `Panel::handle` and `Panel::tick`). Switching LEDs goes through dark:
    /// the old LED off, then the new current, then the new LED on, so two are
    /// never lit at once and none sees another's current.
    pub fn apply(&mut self, panel: &Panel, now_ms: u64) -> Result<(), PinError> {
        let lit = panel.lit();
        if lit != self.shown.0 {
            self.all_off()?;
            if let Some((index, current_ma)) = lit {
                let max = self.current.max_duty_cycle();
                let duty = (u32::from(current_ma) * u32::from(max) / u32::from(self.full_scale_ma))
                    .min(u32::from(max)) as u16;
                self.current
                    .set_duty_cycle(duty)
                    .map_err(|_| PinError::Current)?;
                if let Some(enable) = self.enables.get_mut(usize::from(index)) {
                    enable.set_high().map_err(|_| PinError::Enable(index))?;
                    self.shown.0 = lit;
                }
            }
        }
        let shutter = panel.shutter(now_ms);
        if shutter != self.shown.1 {
            let set = if shutter {
                self.shutter.set_high()
            } else {
                self.shutter.set_low()
            };
            set.map_err(|_| PinError::Shutter)?;
            self.shown.1 = shutter;
        }
        Ok(())
    }

    /// Every enable low and the current at zero (also the first thing on
    /// power-up and after any pin error).
    pub fn all_off(&mut self) -> Result<(), PinError> {
        self.shown.0 = None;
        let mut first_error = None;
        for (i, enable) in self.enables.iter_mut().enumerate() {
            if enable.set_low().is_err() && first_error.is_none() {
                first_error = Some(PinError::Enable(i as u8));
            }
        }
        if self.current.set_duty_cycle_fully_off().is_err() && first_error.is_none() {
            first_error = Some(PinError::Current);
        }
        first_error.map_or(Ok(()), Err)
    }
}

#[cfg(test)]
mod tests {
    extern crate std;

    use super::*;
    use crate::{Command, PanelLimits};
    use core::cell::RefCell;
    use core::convert::Infallible;
    use std::rc::Rc;
    use std::vec::Vec;

    /// Every pin change, in order.
    type Log = Rc<RefCell<Vec<(&'static str, u16)>>>;

    struct Pin(&'static str, u16, Log);
    impl embedded_hal::digital::ErrorType for Pin {
        type Error = Infallible;
    }
    impl OutputPin for Pin {
        fn set_low(&mut self) -> Result<(), Infallible> {
            self.2.borrow_mut().push((self.0, self.1 * 10));
            Ok(())
        }
        fn set_high(&mut self) -> Result<(), Infallible> {
            self.2.borrow_mut().push((self.0, self.1 * 10 + 1));
            Ok(())
        }
    }

    struct Pwm(Log);
    impl embedded_hal::pwm::ErrorType for Pwm {
        type Error = Infallible;
    }
    impl SetDutyCycle for Pwm {
        fn max_duty_cycle(&self) -> u16 {
            1000
        }
        fn set_duty_cycle(&mut self, duty: u16) -> Result<(), Infallible> {
            self.0.borrow_mut().push(("duty", duty));
            Ok(())
        }
    }

    fn board(log: &Log) -> Board<Pin, Pwm, Pin, 4> {
        let enables = [0, 1, 2, 3].map(|i| Pin("led", i, log.clone()));
        Board::new(
            enables,
            Pwm(log.clone()),
            Pin("shutter", 0, log.clone()),
            1000,
        )
        .unwrap()
    }

    #[test]
    fn switching_leds_goes_through_dark_and_sets_the_current_first() {
        let log: Log = Rc::default();
        let mut b = board(&log);
        let mut panel = Panel::new(PanelLimits {
            led_count: 4,
            ..PanelLimits::default()
        });
        log.borrow_mut().clear();
        panel.handle(
            Command::SetLed {
                index: 2,
                current_ma: 350,
            },
            0,
        );
        b.apply(&panel, 0).unwrap();
        panel.handle(
            Command::SetLed {
                index: 1,
                current_ma: 500,
            },
            1,
        );
        b.apply(&panel, 1).unwrap();
        // led N low = N*10, high = N*10 + 1.
        let off = [
            ("led", 0),
            ("led", 10),
            ("led", 20),
            ("led", 30),
            ("duty", 0),
        ];
        let mut expected: Vec<_> = off.to_vec();
        expected.extend([("duty", 350), ("led", 21)]);
        expected.extend(off);
        expected.extend([("duty", 500), ("led", 11)]);
        assert_eq!(*log.borrow(), expected);
        // Nothing changed: no pin is touched.
        log.borrow_mut().clear();
        b.apply(&panel, 2).unwrap();
        assert!(log.borrow().is_empty());
    }

    #[test]
    fn the_watchdog_reaches_the_pins_and_the_shutter_pulses() {
        let log: Log = Rc::default();
        let mut b = board(&log);
        let mut panel = Panel::new(PanelLimits {
            led_count: 4,
            ..PanelLimits::default()
        });
        panel.handle(
            Command::SetLed {
                index: 3,
                current_ma: 100,
            },
            0,
        );
        panel.handle(Command::Shutter { pulse_ms: 20 }, 0);
        b.apply(&panel, 0).unwrap();
        assert!(
            log.borrow()
                .ends_with(&[("duty", 100), ("led", 31), ("shutter", 1)])
        );
        panel.tick(20);
        b.apply(&panel, 20).unwrap();
        assert_eq!(log.borrow().last(), Some(&("shutter", 0)));
        log.borrow_mut().clear();
        // The host goes silent: at 500 ms the panel decides off, and the pins follow.
        panel.tick(500);
        b.apply(&panel, 500).unwrap();
        assert_eq!(
            *log.borrow(),
            [
                ("led", 0),
                ("led", 10),
                ("led", 20),
                ("led", 30),
                ("duty", 0)
            ]
        );
    }
}
