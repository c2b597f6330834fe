//! What an operator asks a session to do (a [`ScanPlan`]: the artwork, the lights, the
//! bracket, the reconstruction), and how that becomes what the capture runs on this
//! daemon's rig: the profile with the plan's grid or bracket in it, checked by the same
//! validation as a profile file, and the lights to take.

use serde::{Deserialize, Serialize};

use reflectd_core::profile::Profile;
use reflectd_reconstruct::methods;
use reflectd_reconstruct::pipeline::Recipe;

/// What the operator asks for.
#[derive(Clone, Debug, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ScanPlan {
    pub artwork: Artwork,
    /// The rig profile the plan was written for; refused when it is not this daemon's
    /// rig. Absent: the daemon's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<String>,
    /// Which light positions to take; default: all of the profile's.
    #[serde(default)]
    pub lights: LightPlan,
    /// Exposure times of each light's bracket, seconds, shortest first; absent: the
    /// profile's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bracket_s: Option<Vec<f64>>,
    /// The reconstruction method, by name: `fit` (the paintings paper's per-pixel fit;
    /// the default) or `ps` (photometric stereo).
    #[serde(default)]
    #[schema(schema_with = method_schema)]
    pub method: MethodName,
}

/// A reconstruction method's name (see `reflectd_reconstruct::methods`).
#[derive(Clone, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(transparent)]
pub struct MethodName(pub String);

impl Default for MethodName {
    fn default() -> Self {
        MethodName(Recipe::default().method.name().into())
    }
}

/// The method's schema: one of the registered methods' names.
fn method_schema() -> utoipa::openapi::Object {
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(methods::names()))
        .default(Some(MethodName::default().0.into()))
        .build()
}

#[derive(Clone, Debug, Default, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Artwork {
    pub accession_number: String,
    #[serde(default)]
    pub title: String,
    #[serde(default)]
    pub owner: String,
    #[serde(default)]
    pub notes: String,
    /// How the artwork responds to light, CIE 157:2004's category: its light budget per
    /// rolling twelve months is the daemon's for that category (`[dose.budgets_lx_h]`).
    /// Absent: the daemon's `dose.default_sensitivity` (`high` unless configured).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sensitivity: Option<crate::dose::Sensitivity>,
    /// The artwork's own light budget, lx·h per rolling twelve months, as its conservator
    /// gives it; replaces the category's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0)]
    pub light_budget_lx_h: Option<f64>,
}

/// The light positions a session takes.
#[derive(Clone, Debug, Default, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LightPlan {
    /// Every light position of the profile.
    #[default]
    All,
    /// These light positions (LEDs of a panel, or poses of an arm in the profile's
    /// order, from 0), in this order.
    Subset { lights: Vec<usize> },
    /// An arm rig only: circles at these zenith angles (degrees from the artwork's
    /// normal), each with `azimuth_steps` positions equally spaced from
    /// `azimuth_start_deg`, at the profile's distance. Checked against the arm's soft
    /// limits and keep-out like the profile's own circles.
    Grid {
        zenith_deg: Vec<f64>,
        azimuth_steps: u32,
        #[serde(default)]
        azimuth_start_deg: f64,
    },
}

/// A plan made concrete for the rig: the profile to capture with, the lights, and how
/// to reconstruct.
#[derive(Clone, Debug)]
pub struct Resolved {
    pub profile: Profile,
    /// The light positions, in order; None: all of them.
    pub lights: Option<Vec<usize>>,
    pub recipe: Recipe,
    /// The object, as the manifest and the result files name it.
    pub artwork: reflectd_core::store::metadata::Artwork,
}

impl Resolved {
    pub fn light_count(&self) -> usize {
        self.lights
            .as_ref()
            .map_or(self.profile.light_count(), Vec::len)
    }

    /// What the session flow takes.
    pub fn plan(&self) -> crate::scan::Plan<'_> {
        crate::scan::Plan {
            profile: &self.profile,
            lights: self.lights.as_deref(),
            recipe: &self.recipe,
            artwork: Some(&self.artwork),
        }
    }
}

/// Why a plan cannot run on this rig; each says what to change.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    #[error("artwork.accession_number is required: the museum's number for the object")]
    NoAccessionNumber,
    #[error("the plan is for profile {asked:?}; this daemon's rig is {rig:?}")]
    WrongProfile { asked: String, rig: String },
    #[error("lights.lights: {0}")]
    Subset(String),
    #[error(
        "lights: a grid of zenith circles needs an arm rig; this rig's {0} LEDs are fixed, so give a subset of them"
    )]
    GridOnPanel(usize),
    #[error("the plan breaks the rig's limits: {}", .0.join("; "))]
    Violations(Vec<String>),
    #[error("method: {0}")]
    Method(#[from] methods::UnknownMethod),
    /// The method cannot reconstruct what the plan takes (the session flow's check).
    #[error("{0}")]
    Recipe(String),
    #[error(
        "artwork.light_budget_lx_h is {0}; give the artwork's light budget in lx·h per twelve months, 0 or more"
    )]
    BadBudget(f64),
    /// The profile has no illuminance, so a budget cannot be kept.
    #[error(
        "the rig profile gives no illuminance for its lights (lights.leds[i].lux, or lights.lamp_lux on an arm), so this scan's light dose cannot be known before it runs, and artwork {accession_number:?} has a budget of {budget_lx_h} lx·h per twelve months; measure the lights (README, \"Light dose\") and add them to the profile, or give the artwork sensitivity \"irresponsive\" if it has no budget"
    )]
    NoIlluminance {
        accession_number: String,
        budget_lx_h: f64,
    },
    /// The plan's predicted dose is more than the artwork's budget has left.
    #[error(
        "the plan would give artwork {accession_number:?} {needed_lx_h:.4} lx·h of light and {left_lx_h:.4} lx·h is left of its budget ({budget_lx_h} lx·h per twelve months, {used_lx_h:.4} lx·h used in the last twelve months): {fits}"
    )]
    OverBudget {
        accession_number: String,
        needed_lx_h: f64,
        left_lx_h: f64,
        budget_lx_h: f64,
        used_lx_h: f64,
        /// Which plan would fit, in words.
        fits: String,
    },
    /// The ledger could not be read, so the budget cannot be checked.
    #[error("{0}")]
    Ledger(String),
}

/// The fewest lights a reconstruction can use: photometric stereo needs three.
const MIN_LIGHTS: usize = 3;

impl ScanPlan {
    /// The plan on `rig` (the daemon's profile).
    pub fn resolve(&self, rig: &Profile) -> Result<Resolved, PlanError> {
        if self.artwork.accession_number.trim().is_empty() {
            return Err(PlanError::NoAccessionNumber);
        }
        if let Some(budget) = self
            .artwork
            .light_budget_lx_h
            .filter(|b| !(b.is_finite() && *b >= 0.0))
        {
            return Err(PlanError::BadBudget(budget));
        }
        if let Some(asked) = &self.profile {
            if *asked != rig.name {
                return Err(PlanError::WrongProfile {
                    asked: asked.clone(),
                    rig: rig.name.clone(),
                });
            }
        }
        let mut profile = rig.clone();
        if let Some(bracket) = &self.bracket_s {
            profile.bracket.exposures = bracket.clone();
        }
        let lights = match &self.lights {
            LightPlan::All => None,
            LightPlan::Subset { lights } => Some(check_subset(lights, rig.light_count())?),
            LightPlan::Grid {
                zenith_deg,
                azimuth_steps,
                azimuth_start_deg,
            } => {
                let Some(arm) = profile.arm.as_mut() else {
                    return Err(PlanError::GridOnPanel(rig.light_count()));
                };
                arm.zenith_deg = zenith_deg.clone();
                arm.azimuth_steps = *azimuth_steps;
                arm.azimuth_start_deg = *azimuth_start_deg;
                None
            }
        };
        // The profile's own validation: bracket ranges, circles, soft limits, keep-out.
        let violations = profile.violations();
        if !violations.is_empty() {
            return Err(PlanError::Violations(
                violations
                    .iter()
                    .map(|v| format!("{v} (from the plan)"))
                    .collect(),
            ));
        }
        let recipe = Recipe {
            method: methods::find(&self.method.0)?,
            ..Recipe::default()
        };
        let resolved = Resolved {
            profile,
            lights,
            recipe,
            artwork: reflectd_core::store::metadata::Artwork {
                accession_number: self.artwork.accession_number.trim().to_string(),
                title: self.artwork.title.clone(),
            },
        };
        resolved
            .plan()
            .check()
            .map_err(|e| PlanError::Recipe(e.to_string()))?;
        Ok(resolved)
    }
}

fn check_subset(lights: &[usize], available: usize) -> Result<Vec<usize>, PlanError> {
    if lights.len() < MIN_LIGHTS {
        return Err(PlanError::Subset(format!(
            "has {} light positions; a reconstruction needs at least {MIN_LIGHTS}",
            lights.len()
        )));
    }
    let mut seen = vec![false; available];
    for &light in lights {
        let Some(taken) = seen.get_mut(light) else {
            return Err(PlanError::Subset(format!(
                "there is no light position {light}: this rig has {available}, numbered from 0"
            )));
        };
        if *taken {
            return Err(PlanError::Subset(format!(
                "light position {light} is listed twice"
            )));
        }
        *taken = true;
    }
    Ok(lights.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(lights: LightPlan) -> ScanPlan {
        ScanPlan {
            artwork: Artwork {
                accession_number: "1".into(),
                ..Artwork::default()
            },
            lights,
            ..ScanPlan::default()
        }
    }

    fn arm_rig() -> Profile {
        let text = include_str!("../../rig-profiles/sim-arm-halogen.toml");
        Profile::from_toml(text, std::path::Path::new("sim-arm-halogen.toml")).unwrap()
    }

    #[test]
    fn a_subset_is_checked_against_the_rig() {
        let rig = Profile::embedded_default();
        let ok = plan(LightPlan::Subset {
            lights: vec![0, 5, 10, 15],
        });
        assert_eq!(ok.resolve(&rig).unwrap().lights, Some(vec![0, 5, 10, 15]));
        for (lights, says) in [
            (vec![0, 1], "at least 3"),
            (vec![0, 1, 16], "no light position 16: this rig has 16"),
            (vec![0, 1, 1], "listed twice"),
        ] {
            let e = plan(LightPlan::Subset { lights })
                .resolve(&rig)
                .unwrap_err();
            assert!(e.to_string().contains(says), "{e}");
        }
    }

    #[test]
    fn a_grid_needs_an_arm_and_its_limits() {
        let grid = |zenith_deg: Vec<f64>| {
            plan(LightPlan::Grid {
                zenith_deg,
                azimuth_steps: 8,
                azimuth_start_deg: 0.0,
            })
        };
        let e = grid(vec![30.0])
            .resolve(&Profile::embedded_default())
            .unwrap_err();
        assert!(e.to_string().contains("needs an arm rig"), "{e}");
        let resolved = grid(vec![20.0, 45.0]).resolve(&arm_rig()).unwrap();
        assert_eq!(resolved.light_count(), 16);
        assert_eq!(
            resolved.profile.arm.as_ref().unwrap().zenith_deg,
            [20.0, 45.0]
        );
        // Low enough to come within the keep-out of the artwork's plane.
        let e = grid(vec![20.0, 89.0]).resolve(&arm_rig()).unwrap_err();
        assert!(e.to_string().contains("from the plan"), "{e}");
    }

    #[test]
    fn a_bracket_and_a_profile_name_are_checked() {
        let rig = Profile::embedded_default();
        let mut p = plan(LightPlan::All);
        p.bracket_s = Some(vec![0.01, 0.04]);
        assert_eq!(
            p.resolve(&rig).unwrap().profile.bracket.exposures,
            [0.01, 0.04]
        );
        p.bracket_s = Some(vec![0.01, 120.0]);
        let e = p.resolve(&rig).unwrap_err().to_string();
        assert!(e.contains("bracket.exposures[1]"), "{e}");
        p.bracket_s = None;
        p.profile = Some("museum-led16".into());
        let e = p.resolve(&rig).unwrap_err().to_string();
        assert!(e.contains("this daemon's rig is \"sim-led16\""), "{e}");
    }
}
