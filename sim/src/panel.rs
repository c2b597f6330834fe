//! The simulated LED panel: the firmware's own state machine, plus what the firmware
//! cannot know: where each LED sits and how bright it really is. Real LEDs of one lot
//! differ by several percent; the simulated ones differ by up to `intensity_spread`,
//! seeded, and the reconstruction is not told.

use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reflectd_firmware::{Command, Panel, PanelLimits, Response};

use crate::camera::PointLight;

pub struct SimLedPanel {
    panel: Panel,
    positions: Vec<DVec3>,
    /// True radiant intensity of each LED at `reference_current_ma`, W/sr.
    true_intensity: Vec<f64>,
    reference_current_ma: u16,
}

impl SimLedPanel {
    /// `nominal_intensity` (W/sr) is what the datasheet says at `reference_current_ma`.
    pub fn new(
        limits: PanelLimits,
        positions: Vec<DVec3>,
        nominal_intensity: f64,
        reference_current_ma: u16,
        intensity_spread: f64,
        seed: u64,
    ) -> SimLedPanel {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let true_intensity = positions
            .iter()
            .map(|_| {
                let deviation = if intensity_spread > 0.0 {
                    rng.random_range(-intensity_spread..=intensity_spread)
                } else {
                    0.0
                };
                nominal_intensity * (1.0 + deviation)
            })
            .collect();
        SimLedPanel {
            panel: Panel::new(limits),
            positions,
            true_intensity,
            reference_current_ma: reference_current_ma.max(1),
        }
    }

    /// Each LED's true radiant intensity at the reference current (W/sr): what a rig
    /// whose LEDs were each measured would know, and the simulated firmware does not.
    pub fn true_intensities(&self) -> &[f64] {
        &self.true_intensity
    }

    pub fn handle(&mut self, command: Command, now_ms: u64) -> Response {
        self.panel.handle(command, now_ms)
    }

    pub fn tick(&mut self, now_ms: u64) {
        self.panel.tick(now_ms)
    }

    pub fn panel(&self) -> &Panel {
        &self.panel
    }

    /// The firmware state machine itself, for a wire link that drives it.
    pub fn panel_mut(&mut self) -> &mut Panel {
        &mut self.panel
    }

    /// The LEDs emitting now, with their true intensity (linear in drive current).
    pub fn emitting(&self) -> Vec<PointLight> {
        self.panel
            .lit()
            .and_then(|(index, current_ma)| {
                let i = index as usize;
                let position = *self.positions.get(i)?;
                let scale = current_ma as f64 / self.reference_current_ma as f64;
                Some(PointLight {
                    position,
                    intensity: self.true_intensity[i] * scale,
                })
            })
            .into_iter()
            .collect()
    }

    pub fn true_intensity(&self, index: usize) -> Option<f64> {
        self.true_intensity.get(index).copied()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn panel(spread: f64) -> SimLedPanel {
        let positions = (0..16).map(|i| DVec3::new(i as f64, 0.0, 0.3)).collect();
        SimLedPanel::new(PanelLimits::default(), positions, 2.0, 350, spread, 7)
    }

    #[test]
    fn only_the_lit_led_emits_at_its_true_intensity() {
        let mut p = panel(0.1);
        assert!(p.emitting().is_empty());
        p.handle(
            Command::SetLed {
                index: 3,
                current_ma: 175,
            },
            0,
        );
        let lights = p.emitting();
        assert_eq!(lights.len(), 1);
        assert_eq!(lights[0].position, DVec3::new(3.0, 0.0, 0.3));
        let truth = p.true_intensity(3).unwrap();
        assert!((lights[0].intensity - truth * 0.5).abs() < 1e-12);
        assert!((truth / 2.0 - 1.0).abs() <= 0.1);
        p.handle(Command::AllOff, 1);
        assert!(p.emitting().is_empty());
    }

    #[test]
    fn spread_is_seeded_and_bounded() {
        let (a, b) = (panel(0.1), panel(0.1));
        let devs: Vec<f64> = (0..16)
            .map(|i| a.true_intensity(i).unwrap() / 2.0 - 1.0)
            .collect();
        assert!(devs.iter().all(|d| d.abs() <= 0.1));
        assert!(
            devs.iter().any(|d| d.abs() > 0.03),
            "LEDs should really differ: {devs:?}"
        );
        assert_eq!(a.true_intensity(5), b.true_intensity(5));
        assert_eq!(panel(0.0).true_intensity(5), Some(2.0));
    }
}
