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
    /// The museum's number for the object: not empty, and not only white space.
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
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum LightPlan {
    /// Every light position of the profile. (A struct variant, so that the enum's
    /// `deny_unknown_fields` refuses other keys beside `"kind": "all"`; serde ignores
    /// them for a unit variant.)
    All {},
    /// These light positions (LEDs of a panel, or poses of an arm in the profile's
    /// order, from 0), in this order.
    Subset {
        #[serde(deserialize_with = "whole_numbers")]
        lights: Vec<usize>,
    },
    /// An arm rig only: circles at these zenith angles (degrees from the artwork's
    /// normal), each with `azimuth_steps` positions equally spaced from
    /// `azimuth_start_deg`, at the profile's distance. Checked against the arm's soft
    /// limits and keep-out like the profile's own circles.
    Grid {
        zenith_deg: Vec<f64>,
        #[serde(deserialize_with = "whole_number")]
        azimuth_steps: u32,
        #[serde(default)]
        azimuth_start_deg: f64,
    },
}

/// A JSON number as JSON Schema's integers count it: 13 and 13.0 alike (serde's own
/// integers take only the first), so the document's `"type": "integer"` is what is
/// taken.
fn whole<E: serde::de::Error>(n: &serde_json::Number) -> Result<u64, E> {
    /// Beyond this an f64 no longer holds every whole number.
    const EXACT: f64 = 9_007_199_254_740_992.0;
    n.as_u64()
        .or_else(|| {
            n.as_f64()
                .filter(|f| f.fract() == 0.0 && (0.0..=EXACT).contains(f))
                .map(|f| f as u64)
        })
        .ok_or_else(|| E::custom(format!("{n} is not a whole number from 0")))
}

fn whole_numbers<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<usize>, D::Error> {
    Vec::<serde_json::Number>::deserialize(d)?
        .iter()
        .map(|n| {
            let n = whole::<D::Error>(n)?;
            usize::try_from(n).map_err(|_| serde::de::Error::custom(format!("{n} is too large")))
        })
        .collect()
}

fn whole_number<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u32, D::Error> {
    let n = whole::<D::Error>(&serde_json::Number::deserialize(d)?)?;
    u32::try_from(n).map_err(|_| serde::de::Error::custom(format!("{n} is too large")))
}

impl Default for LightPlan {
    fn default() -> Self {
        LightPlan::All {}
    }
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
    #[error("artwork.{field} has {chars} characters; at most {MAX_TEXT} are kept")]
    TooLong { field: &'static str, chars: usize },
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
        "the plan would give artwork {accession_number:?} {needed_lx_h:.4} lx·h of light and {left_lx_h:.4} lx·h is left of its budget ({budget_lx_h} lx·h per twelve months, {used_lx_h:.4} lx·h used in the last twelve months{held}): {fits}"
    )]
    OverBudget {
        accession_number: String,
        needed_lx_h: f64,
        /// The budget less what was used and what is held for the artwork's other
        /// sessions.
        left_lx_h: f64,
        budget_lx_h: f64,
        used_lx_h: f64,
        /// What is held for the artwork's other sessions not yet ended, in words (empty:
        /// none).
        held: String,
        /// Which plan would fit, in words.
        fits: String,
    },
    /// The ledger could not be read, so the budget cannot be checked.
    #[error("{0}")]
    Ledger(String),
}

/// The fewest lights a reconstruction can use: photometric stereo needs three.
const MIN_LIGHTS: usize = 3;

/// The longest text of an artwork's fields, characters (so that a plan is well inside
/// the daemon's body limit, even with every character escaped).
pub const MAX_TEXT: usize = 1000;

/// The document's schemas of a plan for `rig` (`ScanPlan`, `Artwork`): every check
/// [`ScanPlan::resolve`] makes that JSON Schema can say, from the same limits, so a
/// plan the document allows is one this daemon runs (201), and one it refuses (400)
/// breaks the document.
///
/// - The methods, each with the light counts its own check takes (probed here from
///   `Method::check` itself), grouped: the plan is `oneOf` a branch per group, each
///   naming its methods, so a method that needs six lights is never offered three.
/// - `profile` is this rig's name; a `subset` is unique light positions of this rig;
///   a `grid` is offered on an arm rig only.
/// - A bracket is 1 to [`MAX_EXPOSURES`] unique times in the profile's range, in any
///   order (taken shortest first; see `resolve`).
///
/// What it cannot say: an arm grid's poses against the soft limits and keep-out, and
/// its light count (circles times steps) against a method's; the document's
/// description says so, and the 400 names what to change.
pub fn schemas(rig: &Profile) -> [(&'static str, serde_json::Value); 2] {
    use serde_json::json;
    let count = rig.light_count();
    let default = MethodName::default().0;
    let variants = |subset: Option<(usize, usize)>, all: bool| {
        let mut variants = Vec::new();
        if all {
            variants.push(json!({
                "type": "object",
                "description": "Every light position of the profile.",
                "required": ["kind"],
                "properties": { "kind": { "type": "string", "enum": ["all"] } },
                "additionalProperties": false,
            }));
        }
        if let Some((lo, hi)) = subset {
            variants.push(json!({
                "type": "object",
                "description": format!("These light positions ({} of this rig, numbered from 0), each once, in the order to take them.", if rig.arm.is_some() { "poses of the arm's grid" } else { "LEDs" }),
                "required": ["kind", "lights"],
                "properties": {
                    "kind": { "type": "string", "enum": ["subset"] },
                    "lights": {
                        "type": "array",
                        "items": { "type": "integer", "minimum": 0, "maximum": count - 1 },
                        "minItems": lo,
                        "maxItems": hi,
                        "uniqueItems": true,
                    },
                },
                "additionalProperties": false,
            }));
        }
        if let Some(arm) = &rig.arm {
            let [zlo, zhi] = arm.zenith_travel_deg;
            let (slo, shi) = reflectd_core::profile::AZIMUTH_START_RANGE_DEG;
            variants.push(json!({
                "type": "object",
                "description": "Circles at these zenith angles (degrees from the artwork's normal), each with azimuth_steps positions equally spaced from azimuth_start_deg, at the profile's distance. Not said here, and checked with a 400 that names the pose: each pose against the arm's soft limits and keep-out, and the light count (circles x steps) against the method's.",
                "required": ["kind", "zenith_deg", "azimuth_steps"],
                "properties": {
                    "kind": { "type": "string", "enum": ["grid"] },
                    "zenith_deg": {
                        "type": "array",
                        "items": { "type": "number", "minimum": zlo, "maximum": zhi },
                        "minItems": 1,
                        "maxItems": reflectd_core::profile::MAX_CIRCLES,
                    },
                    "azimuth_steps": {
                        "type": "integer",
                        "minimum": reflectd_core::profile::AZIMUTH_STEPS.start(),
                        "maximum": reflectd_core::profile::AZIMUTH_STEPS.end(),
                    },
                    "azimuth_start_deg": { "type": "number", "minimum": slo, "maximum": shi, "default": 0.0 },
                },
                "additionalProperties": false,
            }));
        }
        variants
    };
    // Each method's light counts on this rig: a subset's (from MIN_LIGHTS to every
    // light position) and whether it takes them all.
    /// The methods that take the same lights: a subset's count range, whether all.
    struct Group {
        subset: Option<(usize, usize)>,
        all: bool,
        names: Vec<&'static str>,
    }
    let mut groups: Vec<Group> = Vec::new();
    for name in methods::names() {
        let method = methods::find(name).expect("a registered method");
        let ok: Vec<usize> = (MIN_LIGHTS..=count)
            .filter(|&c| method.check(c).is_ok())
            .collect();
        // A method's check is a range of counts; where it is not, no subset is offered
        // rather than one the daemon refuses.
        let subset = match (ok.first(), ok.last()) {
            (Some(&lo), Some(&hi)) if ok.len() == hi - lo + 1 => Some((lo, hi)),
            _ => None,
        };
        let all = method.check(count).is_ok();
        match groups
            .iter_mut()
            .find(|g| g.subset == subset && g.all == all)
        {
            Some(group) => group.names.push(name),
            None => groups.push(Group {
                subset,
                all,
                names: vec![name],
            }),
        }
    }
    let (lo, hi) = reflectd_core::profile::EXPOSURE_RANGE_S;
    let branches: Vec<serde_json::Value> = groups
        .into_iter()
        .filter_map(|Group { subset, all, names }| {
            let lights = variants(subset, all);
            if lights.is_empty() {
                return None;
            }
            let has_default = names.contains(&default.as_str());
            let mut required = vec!["artwork"];
            if !has_default {
                required.push("method");
            }
            if !all {
                required.push("lights");
            }
            let mut method = json!({
                "type": "string",
                "enum": names,
                "description": "The reconstruction method, by name (fit: the paintings paper's per-pixel fit; ps: photometric stereo; sampling: the photometric-sampling paper's characterisation, arm grids; ward-bump: a Ward lobe and bump map).",
            });
            if has_default {
                method["default"] = json!(default);
            }
            Some(json!({
                "type": "object",
                "required": required,
                "properties": {
                    "artwork": { "$ref": "#/components/schemas/Artwork" },
                    "profile": {
                        "type": ["string", "null"],
                        "enum": [rig.name, null],
                        "description": "The rig profile the plan was written for: this daemon's. Absent: the daemon's.",
                    },
                    "lights": {
                        "oneOf": lights,
                        "description": "Which light positions to take; default: all of the profile's.",
                    },
                    "bracket_s": {
                        "type": ["array", "null"],
                        "items": { "type": "number", "minimum": lo, "maximum": hi },
                        "minItems": 1,
                        "maxItems": reflectd_core::profile::MAX_EXPOSURES,
                        "uniqueItems": true,
                        "description": "Exposure times of each light's bracket, seconds, each once, in any order (they are taken, and shown, shortest first); absent: the profile's.",
                    },
                    "method": method,
                },
                "additionalProperties": false,
            }))
        })
        .collect();
    let description = "What the operator asks for: one branch per group of methods that take the same lights on this rig.";
    let plan = match <[serde_json::Value; 1]>::try_from(branches) {
        Ok([one]) => one,
        Err(branches) => json!({ "oneOf": branches, "description": description }),
    };
    let text = |what: &str| json!({ "type": "string", "maxLength": MAX_TEXT, "description": what });
    let mut accession =
        text("The museum's number for the object: not empty, and not only white space.");
    accession["minLength"] = json!(1);
    accession["pattern"] = json!(not_blank_pattern());
    let artwork = json!({
        "type": "object",
        "description": "The object, as the manifest and every result file name it.",
        "required": ["accession_number"],
        "properties": {
            "accession_number": accession,
            "title": text("The object's title."),
            "owner": text("Who holds it."),
            "notes": text("Anything the operator wants kept with the session."),
            "sensitivity": {
                "type": ["string", "null"],
                "enum": ["high", "medium", "low", "irresponsive", null],
                "description": "How the artwork responds to light (CIE 157:2004's categories): its light budget per rolling twelve months is the daemon's for that category. Absent: the daemon's default category.",
            },
            "light_budget_lx_h": {
                "type": ["number", "null"],
                "minimum": 0,
                "description": "The artwork's own light budget, lx·h per rolling twelve months; replaces its category's.",
            },
        },
        "additionalProperties": false,
    });
    [("ScanPlan", plan), ("Artwork", artwork)]
}

impl ScanPlan {
    /// The plan on `rig` (the daemon's profile).
    pub fn resolve(&self, rig: &Profile) -> Result<Resolved, PlanError> {
        if is_blank(&self.artwork.accession_number) {
            return Err(PlanError::NoAccessionNumber);
        }
        let a = &self.artwork;
        for (field, text) in [
            ("accession_number", &a.accession_number),
            ("title", &a.title),
            ("owner", &a.owner),
            ("notes", &a.notes),
        ] {
            // Characters as JSON Schema's maxLength counts them: code points.
            let chars = text.chars().count();
            if chars > MAX_TEXT {
                return Err(PlanError::TooLong { field, chars });
            }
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
            // Taken shortest first whatever order the plan gives them in: JSON Schema
            // cannot say "increasing", but it can say "unique" (the document's
            // `uniqueItems`), and a unique list sorted is increasing, so what the
            // document allows and what runs agree exactly.
            profile.bracket.exposures = sorted(bracket);
        }
        let lights = match &self.lights {
            LightPlan::All {} => None,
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

/// A bracket shortest first.
fn sorted(bracket: &[f64]) -> Vec<f64> {
    let mut bracket = bracket.to_vec();
    bracket.sort_by(f64::total_cmp);
    bracket
}

impl ScanPlan {
    /// The plan as the session keeps and shows it: its bracket shortest first, as it is
    /// taken.
    pub fn normalised(mut self) -> ScanPlan {
        if let Some(bracket) = &mut self.bracket_s {
            *bracket = sorted(bracket);
        }
        self
    }
}

/// The characters `str::trim` takes away (Unicode's White_Space), as ranges: an
/// accession number of only these is blank. The document's pattern for it is built
/// from the same list ([`not_blank_pattern`]), and a test checks the list against
/// `char::is_whitespace` over every code point.
const WHITE_SPACE: [(char, char); 10] = [
    ('\u{9}', '\u{d}'),
    (' ', ' '),
    ('\u{85}', '\u{85}'),
    ('\u{a0}', '\u{a0}'),
    ('\u{1680}', '\u{1680}'),
    ('\u{2000}', '\u{200a}'),
    ('\u{2028}', '\u{2029}'),
    ('\u{202f}', '\u{202f}'),
    ('\u{205f}', '\u{205f}'),
    ('\u{3000}', '\u{3000}'),
];

fn is_blank(text: &str) -> bool {
    text.chars()
        .all(|c| WHITE_SPACE.iter().any(|(lo, hi)| (*lo..=*hi).contains(&c)))
}

/// A pattern (ECMA-262, as JSON Schema's; the same in Python's `re` and Rust's
/// `regex`) that a string matches where it holds a character that is not white
/// space: an accession number that is not blank.
pub fn not_blank_pattern() -> String {
    let class: String = WHITE_SPACE
        .iter()
        .map(|(lo, hi)| match lo == hi {
            true => format!("\\u{:04x}", *lo as u32),
            false => format!("\\u{:04x}-\\u{:04x}", *lo as u32, *hi as u32),
        })
        .collect();
    format!("[^{class}]")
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
    fn blank_is_what_trim_takes_away() {
        for c in (0..=0x10ffff).filter_map(char::from_u32) {
            assert_eq!(
                is_blank(&c.to_string()),
                c.is_whitespace(),
                "U+{:04X}",
                c as u32
            );
        }
        assert_eq!(
            not_blank_pattern(),
            "[^\\u0009-\\u000d\\u0020\\u0085\\u00a0\\u1680\\u2000-\\u200a\\u2028-\\u2029\\u202f\\u205f\\u3000]"
        );
    }

    #[test]
    fn a_bracket_is_taken_shortest_first_and_texts_are_bounded() {
        let rig = Profile::embedded_default();
        let mut p = plan(LightPlan::All {});
        p.bracket_s = Some(vec![0.04, 0.01, 0.02]);
        assert_eq!(
            p.resolve(&rig).unwrap().profile.bracket.exposures,
            [0.01, 0.02, 0.04]
        );
        assert_eq!(
            p.clone().normalised().bracket_s.unwrap(),
            [0.01, 0.02, 0.04]
        );
        p.bracket_s = Some(vec![0.04, 0.01, 0.04]);
        let e = p.resolve(&rig).unwrap_err().to_string();
        assert!(e.contains("must increase strictly"), "{e}");
        p.bracket_s = None;
        p.artwork.title = "x".repeat(MAX_TEXT + 1);
        let e = p.resolve(&rig).unwrap_err().to_string();
        assert!(e.contains("artwork.title has 1001 characters"), "{e}");
    }

    #[test]
    fn light_positions_are_whole_numbers_as_json_schema_counts_them() {
        let subset: LightPlan =
            serde_json::from_str(r#"{"kind": "subset", "lights": [1, 13.0, 2]}"#).unwrap();
        assert_eq!(
            subset,
            LightPlan::Subset {
                lights: vec![1, 13, 2]
            }
        );
        for bad in ["1.5", "-1", "1e300"] {
            let text = format!(r#"{{"kind": "subset", "lights": [1, {bad}, 2]}}"#);
            assert!(serde_json::from_str::<LightPlan>(&text).is_err(), "{bad}");
        }
        let e = serde_json::from_str::<LightPlan>(r#"{"kind": "all", "lights": [1]}"#);
        assert!(e.unwrap_err().to_string().contains("unknown field"));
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
        let mut p = plan(LightPlan::All {});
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
