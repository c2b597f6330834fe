//! Planning is pure: a profile (and which lights) in, the ordered list of device steps
//! out. Tested as data; the runner only walks it.

use crate::profile::Profile;
use crate::store::manifest::LightSpec;

#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    LightOn {
        light: usize,
        current_ma: u16,
    },
    Expose {
        light: usize,
        exposure_s: f64,
    },
    LightOff {
        light: usize,
    },
    /// Merge the bracket just taken, write the frame, hand it on. After `LightOff`, so the
    /// artwork is not lit while the computer works.
    Merge {
        light: usize,
    },
}

/// Steps for capturing `lights` (LED indices, in order; None = every LED).
pub fn plan(profile: &Profile, lights: Option<&[usize]>) -> Vec<Step> {
    let all: Vec<usize> = (0..profile.lights.leds.len()).collect();
    let lights = lights.unwrap_or(&all);
    let current_ma = profile.lights.drive_current_ma;
    lights
        .iter()
        .flat_map(|&light| {
            std::iter::once(Step::LightOn { light, current_ma })
                .chain(
                    profile
                        .bracket
                        .exposures
                        .iter()
                        .map(move |&exposure_s| Step::Expose { light, exposure_s }),
                )
                .chain([Step::LightOff { light }, Step::Merge { light }])
        })
        .collect()
}

/// The light each `Merge` step's frame is taken under, as the manifest lists it: the LED's
/// position and its profile intensity (nominal x gain; the truth may differ).
pub fn light_spec(profile: &Profile, led: usize) -> LightSpec {
    LightSpec::Point {
        position: profile.lights.leds[led].position,
        intensity: Some(profile.led_intensity(led)),
    }
}

/// Every frame's light, in the order the plan takes them.
pub fn planned_lights(profile: &Profile, steps: &[Step]) -> Vec<LightSpec> {
    steps
        .iter()
        .filter_map(|s| match s {
            Step::Merge { light } => Some(light_spec(profile, *light)),
            _ => None,
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_light_is_bracketed_between_on_and_off() {
        let p = Profile::embedded_default();
        let steps = plan(&p, None);
        let per_light = p.bracket.exposures.len() + 3;
        assert_eq!(steps.len(), p.lights.leds.len() * per_light);
        assert_eq!(
            &steps[..per_light],
            &[
                Step::LightOn {
                    light: 0,
                    current_ma: 350
                },
                Step::Expose {
                    light: 0,
                    exposure_s: 0.001
                },
                Step::Expose {
                    light: 0,
                    exposure_s: 0.004
                },
                Step::Expose {
                    light: 0,
                    exposure_s: 0.016
                },
                Step::Expose {
                    light: 0,
                    exposure_s: 0.064
                },
                Step::LightOff { light: 0 },
                Step::Merge { light: 0 },
            ]
        );
        assert_eq!(steps.last(), Some(&Step::Merge { light: 15 }));
    }

    #[test]
    fn a_subset_keeps_its_order() {
        let p = Profile::embedded_default();
        let steps = plan(&p, Some(&[5, 2]));
        let ons: Vec<usize> = steps
            .iter()
            .filter_map(|s| match s {
                Step::LightOn { light, .. } => Some(*light),
                _ => None,
            })
            .collect();
        assert_eq!(ons, vec![5, 2]);
    }
}
