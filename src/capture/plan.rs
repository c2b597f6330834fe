//! Planning is pure: a profile (and which lights) in, the ordered list of device steps
//! out. Tested as data; the runner only walks it.

use glam::DVec3;

use crate::store::manifest::LightSpec;
use reflectd_core::geometry::LampPose;
use reflectd_core::profile::Profile;

#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Home the arm: the start of every arm capture (the runner parks it on every exit).
    Home,
    /// Take the lamp to light position `light`'s pose, with every light off.
    Move {
        light: usize,
        pose: LampPose,
    },
    /// Turn on `source` (an LED of the panel, or 0 for an arm's lamp) for light `light`.
    LightOn {
        light: usize,
        source: usize,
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

/// One light position of the rig: an LED of the panel, or a pose of the arm's lamp.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Place {
    Led(usize),
    /// A pose of the lamp, and where that puts it in the world frame.
    Pose {
        pose: LampPose,
        position: DVec3,
    },
}

/// The rig's light positions, numbered as plans and frames number them.
pub fn places(profile: &Profile) -> Vec<Place> {
    match &profile.arm {
        Some(arm) => {
            let geometry = arm.geometry(profile.surface);
            arm.poses()
                .into_iter()
                .map(|pose| Place::Pose {
                    pose,
                    position: geometry.lamp_position(&pose),
                })
                .collect()
        }
        None => (0..profile.lights.leds.len()).map(Place::Led).collect(),
    }
}

/// Steps for capturing `lights` (light positions, in order; None = all of them). An
/// arm capture homes first and moves between brackets with the lamp off.
pub fn plan(profile: &Profile, lights: Option<&[usize]>) -> Vec<Step> {
    let places = places(profile);
    let all: Vec<usize> = (0..places.len()).collect();
    let lights = lights.unwrap_or(&all);
    let current_ma = profile.lights.drive_current_ma;
    let home = profile.arm.is_some().then_some(Step::Home);
    let per_light = lights
        .iter()
        .filter_map(|&light| Some((light, *places.get(light)?)));
    home.into_iter()
        .chain(per_light.flat_map(|(light, place)| {
            let (source, moved) = match place {
                Place::Led(led) => (led, None),
                Place::Pose { pose, .. } => (0, Some(Step::Move { light, pose })),
            };
            moved
                .into_iter()
                .chain([Step::LightOn {
                    light,
                    source,
                    current_ma,
                }])
                .chain(
                    profile
                        .bracket
                        .exposures
                        .iter()
                        .map(move |&exposure_s| Step::Expose { light, exposure_s }),
                )
                .chain([Step::LightOff { light }, Step::Merge { light }])
        }))
        .collect()
}

/// The light each `Merge` step's frame is taken under, as the manifest lists it: an LED's
/// position and its profile intensity (nominal x gain; the truth may differ), or the
/// lamp's position at its pose.
pub fn light_spec(profile: &Profile, place: Place) -> LightSpec {
    match place {
        Place::Led(led) => LightSpec::Point {
            position: profile.lights.leds[led].position,
            intensity: Some(profile.led_intensity(led)),
        },
        Place::Pose { position, .. } => LightSpec::Point {
            position,
            intensity: Some(profile.lights.nominal_intensity),
        },
    }
}

/// Every frame's light, in the order the plan takes them.
pub fn planned_lights(profile: &Profile, steps: &[Step]) -> Vec<LightSpec> {
    let places = places(profile);
    steps
        .iter()
        .filter_map(|s| match s {
            Step::Merge { light } => Some(light_spec(profile, places[*light])),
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
                    source: 0,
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
