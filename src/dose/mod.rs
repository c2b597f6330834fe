//! Light dose: what a scan spends of an artwork's light budget, known before a session
//! starts and never over it.
//!
//! - A light's illuminance at the artwork comes from the rig's calibration: the profile's
//!   `lights.leds[i].lux` (or an arm's `lights.lamp_lux`), a lux meter's reading at the
//!   artwork's centre at the nominal current, scaled linearly by the frame's current and
//!   by how much brighter the frame's brightest point is than its centre: from the
//!   white-board flat field where one was captured ([`flat_peak`]), else from the light's
//!   geometry, cos(incidence) / distance² over the camera's view ([`geometric_peak`]). A
//!   frame's dose is so at the brightest point of the object.
//! - A frame's dose is that illuminance times the on-time the light's controller itself
//!   accounts (the firmware's per-LED on-time counter, read before and after the
//!   bracket; the simulated clock in simulation; the GRBL lamp's driver), not the
//!   computer's clock: [`Meter`], which the capture runner asks before each light goes
//!   on and tells after it goes off.
//! - Budgets per rolling twelve months come from an artwork's sensitivity category
//!   ([`Budgets`]) or an explicit value; the [`ledger`] keeps every frame's dose per
//!   artwork, durably, across sessions and restarts.

pub mod ledger;

use serde::{Deserialize, Serialize};

use crate::capture::plan::Place;
use crate::capture::{Step, plan};
use reflectd_core::image::Image;
use reflectd_core::profile::Profile;

/// Lux-seconds in a lux-hour.
pub const LUX_S_PER_LUX_H: f64 = 3600.0;

/// What a bracket's on-time is predicted to exceed its exposures by, per exposure, before
/// a capture has measured any (the camera's readout and the commands between): seconds
/// (the default of `[dose] allowance_s_per_exposure`). Once a bracket of the capture has
/// been measured, the largest overhead measured so far is used instead.
pub const ALLOWANCE_S_PER_EXPOSURE: f64 = 0.05;

/// How an artwork responds to light: the four categories of CIE 157:2004, *Control of
/// damage to museum objects by optical radiation*, §3.1.1 (the categories are tied to
/// the ISO Blue Wool ratings there).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize, utoipa::ToSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Sensitivity {
    /// High responsivity: most textiles, watercolours, prints and drawings, dyes.
    High,
    /// Medium responsivity: e.g. pastels, works on paper with stable media.
    Medium,
    /// Low responsivity: most oil and tempera paintings, undyed leather, horn.
    Low,
    /// Irresponsive: stone, glass, ceramics, most metals.
    Irresponsive,
}

impl Sensitivity {
    pub fn name(self) -> &'static str {
        match self {
            Sensitivity::High => "high",
            Sensitivity::Medium => "medium",
            Sensitivity::Low => "low",
            Sensitivity::Irresponsive => "irresponsive",
        }
    }
}

/// The light budget of each sensitivity category, lx·h per rolling twelve months (the
/// daemon's configuration, `[dose.budgets_lx_h]`; a category left out of `irresponsive`
/// is unlimited).
///
/// The defaults are CIE 157:2004's limiting annual exposures as commonly cited (its
/// table of limiting illuminances and exposures, §3.1.1 and §3.2): high responsivity
/// 15,000 lx·h per year, medium 150,000, low 600,000, irresponsive no limit. The
/// National Gallery's lux allowance calculator (github.com/jpadfield/Lux-Allowance-Calculator,
/// `build/lightallowance.json`) uses the same 150,000 and 600,000 lx·h per year for its
/// light-sensitive and stable artworks.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Budgets {
    #[serde(default = "default_high")]
    pub high: f64,
    #[serde(default = "default_medium")]
    pub medium: f64,
    #[serde(default = "default_low")]
    pub low: f64,
    /// Absent: unlimited.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub irresponsive: Option<f64>,
}

fn default_high() -> f64 {
    15_000.0
}
fn default_medium() -> f64 {
    150_000.0
}
fn default_low() -> f64 {
    600_000.0
}

impl Default for Budgets {
    fn default() -> Self {
        Budgets {
            high: default_high(),
            medium: default_medium(),
            low: default_low(),
            irresponsive: None,
        }
    }
}

impl Budgets {
    /// The category's budget, lx·h per twelve months; None: unlimited.
    pub fn of(&self, sensitivity: Sensitivity) -> Option<f64> {
        match sensitivity {
            Sensitivity::High => Some(self.high),
            Sensitivity::Medium => Some(self.medium),
            Sensitivity::Low => Some(self.low),
            Sensitivity::Irresponsive => self.irresponsive,
        }
    }

    /// What is wrong with the table (each budget a finite number of lx·h, 0 or more).
    pub fn problems(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (name, value) in [
            ("high", Some(self.high)),
            ("medium", Some(self.medium)),
            ("low", Some(self.low)),
            ("irresponsive", self.irresponsive),
        ] {
            if let Some(v) = value.filter(|v| !(v.is_finite() && *v >= 0.0)) {
                out.push(format!(
                    "dose.budgets_lx_h.{name} is {v}; give lx·h per twelve months, 0 or more (leave irresponsive out for no limit)"
                ));
            }
        }
        out
    }
}

/// The light dose settings of the daemon's configuration (`[dose]`).
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DoseConfig {
    /// The ledger's SQLite file; absent: `.reflectd-daemon/dose.sqlite` in the data
    /// folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub database: Option<std::path::PathBuf>,
    /// The category of an artwork whose plan gives neither a category nor a budget.
    #[serde(default = "default_sensitivity")]
    pub default_sensitivity: Sensitivity,
    #[serde(default)]
    pub budgets_lx_h: Budgets,
    /// What a bracket's on-time is predicted to exceed its exposures by, seconds per
    /// exposure, before a capture has measured one (see [`ALLOWANCE_S_PER_EXPOSURE`]).
    #[serde(default = "default_allowance")]
    pub allowance_s_per_exposure: f64,
}

fn default_allowance() -> f64 {
    ALLOWANCE_S_PER_EXPOSURE
}

fn default_sensitivity() -> Sensitivity {
    // Not known: treated as the most responsive, as a conservator would.
    Sensitivity::High
}

impl Default for DoseConfig {
    fn default() -> Self {
        DoseConfig {
            database: None,
            default_sensitivity: default_sensitivity(),
            budgets_lx_h: Budgets::default(),
            allowance_s_per_exposure: ALLOWANCE_S_PER_EXPOSURE,
        }
    }
}

/// How much brighter the frame's brightest point is than its centre under a point light
/// at `position`, from geometry alone (a point source: irradiance ∝ cos(incidence) /
/// distance²), over a grid of the camera's view on the surface plane. With `facing` the
/// centre's reference is the irradiance square to the light (an arm's lamp, metered
/// facing it), otherwise on the surface plane (an LED, metered lying flat).
pub fn geometric_peak(profile: &Profile, position: glam::DVec3, facing: bool) -> f64 {
    let camera = profile.camera_model();
    let surface = profile.surface;
    let n = surface.normal.normalize_or_zero();
    let irradiance = |x: glam::DVec3| {
        let to = position - x;
        let d2 = to.length_squared();
        (to.normalize_or_zero().dot(n)).max(0.0) / d2
    };
    let Some(basis) = camera.basis() else {
        return 1.0;
    };
    let at = |u: f64, v: f64| {
        surface.intersect(camera.pose.position, camera.ray_direction(&basis, u, v))
    };
    let k = camera.intrinsics;
    let Some(centre) = at(k.cx, k.cy) else {
        return 1.0;
    };
    let reference = match facing {
        true => 1.0 / (position - centre).length_squared(),
        false => irradiance(centre),
    };
    if reference.is_nan() || reference <= 0.0 {
        return 1.0;
    }
    const STEPS: u32 = 32;
    // An LED's centre is itself a point of the frame (1); a lamp metered square to it
    // may light every point of an oblique frame less than that.
    let mut peak: f64 = if facing { 0.0 } else { 1.0 };
    for j in 0..=STEPS {
        for i in 0..=STEPS {
            let u = camera.width as f64 * i as f64 / STEPS as f64;
            let v = camera.height as f64 * j as f64 / STEPS as f64;
            if let Some(x) = at(u, v) {
                peak = peak.max(irradiance(x) / reference);
            }
        }
    }
    if peak > 0.0 { peak } else { 1.0 }
}

/// Side of the blocks a flat field is averaged over before its brightest block is
/// compared with its centre's, pixels (so one noisy pixel is not the peak).
const FLAT_BLOCK: u32 = 8;

/// How much brighter the brightest point of a white-board flat field is than its centre
/// (block means of the luminance, Rec. 709 weights); None for an empty or dark frame.
pub fn flat_peak(flat: &Image) -> Option<f64> {
    let (w, h) = (flat.width, flat.height);
    if w == 0 || h == 0 || flat.channels == 0 {
        return None;
    }
    let luminance = |p: &[f32]| -> f64 {
        match p {
            [r, g, b, ..] => 0.2126 * *r as f64 + 0.7152 * *g as f64 + 0.0722 * *b as f64,
            [y, ..] => *y as f64,
            [] => 0.0,
        }
    };
    let block = FLAT_BLOCK.min(w).min(h);
    let mean = |bx: u32, by: u32| -> f64 {
        let mut sum = 0.0;
        let mut count = 0.0;
        for y in by..(by + block).min(h) {
            for x in bx..(bx + block).min(w) {
                let v = luminance(flat.pixel((y * w + x) as usize));
                if v.is_finite() {
                    sum += v;
                    count += 1.0;
                }
            }
        }
        if count > 0.0 { sum / count } else { 0.0 }
    };
    let centre = mean(
        (w / 2).saturating_sub(block / 2),
        (h / 2).saturating_sub(block / 2),
    );
    if centre.is_nan() || centre <= 0.0 {
        return None;
    }
    let mut peak: f64 = 0.0;
    for by in (0..h).step_by(block as usize) {
        for bx in (0..w).step_by(block as usize) {
            peak = peak.max(mean(bx, by));
        }
    }
    Some((peak / centre).max(1.0))
}

/// Each light position's illuminance at the brightest point of the frame at the
/// profile's drive current, lux, from its metered `lux` and geometry; None where the
/// profile gives no illuminance.
pub fn peak_lux(profile: &Profile) -> Option<Vec<f64>> {
    if !profile.has_lux() {
        return None;
    }
    let facing = profile.arm.is_some();
    crate::capture::plan::places(profile)
        .into_iter()
        .enumerate()
        .map(|(light, place)| {
            let position = match place {
                Place::Led(led) => profile.lights.leds[led].position,
                Place::Pose { position, .. } => position,
            };
            Some(profile.centre_lux(light)? * geometric_peak(profile, position, facing))
        })
        .collect()
}

/// A light's illuminance at `current_ma`: linear in the current from its value at the
/// profile's drive current.
pub fn at_current(lux: f64, current_ma: u16, drive_current_ma: u16) -> f64 {
    lux * current_ma as f64 / drive_current_ma.max(1) as f64
}

/// A plan's predicted dose, light by light, before it runs.
#[derive(Clone, Debug, PartialEq)]
pub struct Prediction {
    /// Each light position the plan takes of the artwork, in order: (light, lx·s).
    pub lights: Vec<(usize, f64)>,
    /// Each light's predicted on-time, seconds (the bracket plus its allowance).
    pub on_s: f64,
}

impl Prediction {
    pub fn total_lux_s(&self) -> f64 {
        self.lights.iter().map(|(_, d)| d).sum()
    }
}

/// The dose `profile` (with the plan's bracket or grid in it) is predicted to give the
/// artwork when it takes `lights` (None: all), from each light's illuminance at the
/// brightest point, its current, and the bracket with `allowance_s` per exposure
/// ([`ALLOWANCE_S_PER_EXPOSURE`] by default); None where the profile gives no
/// illuminance.
pub fn predict(
    profile: &Profile,
    lights: Option<&[usize]>,
    allowance_s: f64,
) -> Option<Prediction> {
    let lux = peak_lux(profile)?;
    let steps = plan(profile, lights);
    let mut out = Vec::new();
    let mut on_s = 0.0;
    let mut current: Option<(usize, u16)> = None;
    let mut exposures: Vec<f64> = Vec::new();
    for step in &steps {
        match *step {
            Step::LightOn {
                light, current_ma, ..
            } => {
                current = Some((light, current_ma));
                exposures.clear();
            }
            Step::Expose { exposure_s, .. } => exposures.push(exposure_s),
            Step::LightOff { .. } => {
                if let Some((light, current_ma)) = current.take() {
                    let t = predicted_on_s(&exposures, None, allowance_s);
                    on_s = t;
                    let l = at_current(lux[light], current_ma, profile.lights.drive_current_ma);
                    out.push((light, l * t));
                }
            }
            _ => {}
        }
    }
    Some(Prediction { lights: out, on_s })
}

/// How [`what_fits`] words a plan: as the daemon's scan plan (JSON keys), or as the
/// profile `reflectd scan` runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FitsAs {
    Plan,
    Profile,
}

/// Which plans would fit `left_lux_s`, in words for the operator: the first light
/// positions of the plan that fit (at least three, for a reconstruction), and the
/// plan's bracket without its longest exposures that fits with every light.
pub fn what_fits(
    profile: &Profile,
    lights: Option<&[usize]>,
    left_lux_s: f64,
    allowance_s: f64,
    said_as: FitsAs,
) -> String {
    let mut options = Vec::new();
    if let Some(prediction) = predict(profile, lights, allowance_s) {
        let mut sum = 0.0;
        let fit: Vec<usize> = prediction
            .lights
            .iter()
            .take_while(|(_, d)| {
                sum += d;
                sum <= left_lux_s
            })
            .map(|(l, _)| *l)
            .collect();
        if fit.len() >= 3 {
            options.push(match said_as {
                FitsAs::Plan => format!(
                    "fewer lights: the plan's first {} light positions fit, \"lights\": {{\"kind\": \"subset\", \"lights\": {:?}}}",
                    fit.len(),
                    fit
                ),
                FitsAs::Profile => format!(
                    "fewer lights: the first {} light positions fit ({:?}; a daemon plan takes them as a subset)",
                    fit.len(),
                    fit
                ),
            });
        }
    }
    let mut shorter = profile.clone();
    while shorter.bracket.exposures.len() > 1 {
        shorter.bracket.exposures.pop();
        if let Some(p) = predict(&shorter, lights, allowance_s) {
            if p.total_lux_s() <= left_lux_s {
                let key = match said_as {
                    FitsAs::Plan => "\"bracket_s\":",
                    FitsAs::Profile => "the profile's bracket.exposures =",
                };
                options.push(format!(
                    "a shorter bracket: {key} {:?} with every light, {:.4} lx·h",
                    shorter.bracket.exposures,
                    p.total_lux_s() / LUX_S_PER_LUX_H
                ));
                break;
            }
        }
    }
    if options.is_empty() {
        "no plan on this rig fits what is left; wait until earlier doses leave the twelve-month window, or ask the artwork's conservator for a larger budget (artwork.light_budget_lx_h)".into()
    } else {
        format!("a plan that fits: {}", options.join("; or "))
    }
}

/// A bracket's predicted on-time: its exposures plus the overhead measured so far in
/// the capture (seconds per bracket), or before any, `allowance_s` per exposure.
pub fn predicted_on_s(
    exposures: &[f64],
    measured_overhead_s: Option<f64>,
    allowance_s: f64,
) -> f64 {
    let sum: f64 = exposures.iter().sum();
    sum + measured_overhead_s
        .unwrap_or(allowance_s * exposures.len() as f64)
        .max(0.0)
}

/// A session's light dose, as its view, its report and the page show it (lx·h at the
/// artwork's brightest point).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SessionDose {
    /// What the plan was predicted to give the artwork before it ran, lx·h; absent: not
    /// known (the profile gives no illuminance).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_lx_h: Option<f64>,
    /// What this session has given the artwork so far, lx·h: every bracket that lit it
    /// (retakes included), from the controller's on-time.
    #[serde(default)]
    pub session_lx_h: f64,
    /// Brackets that lit the artwork.
    #[serde(default)]
    pub frames: u64,
    /// The artwork's budget, lx·h per rolling twelve months; absent: unlimited.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub budget_lx_h: Option<f64>,
    /// Where the budget comes from: `sensitivity NAME` (the category's) or `plan` (the
    /// artwork's `light_budget_lx_h`).
    #[serde(default)]
    pub budget_from: String,
    /// The artwork's dose over the last twelve months, this session's included, lx·h.
    #[serde(default)]
    pub used_lx_h: f64,
    /// What is left of the budget, lx·h; absent: unlimited.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left_lx_h: Option<f64>,
}

impl SessionDose {
    /// A frame's dose accrued: the session's, and the artwork's, account.
    pub fn add(&mut self, lux_s: f64) {
        let lx_h = lux_s / LUX_S_PER_LUX_H;
        self.session_lx_h += lx_h;
        self.frames += 1;
        self.used_lx_h += lx_h;
        if let Some(left) = &mut self.left_lx_h {
            *left = (*left - lx_h).max(0.0);
        }
    }
}

/// Add the session's dose to its `results/report.json` (as `light_dose`), where the
/// reconstruction wrote one; rewritten atomically.
pub fn add_to_report(dir: &std::path::Path, dose: &SessionDose) -> Result<(), String> {
    let path = dir.join("results").join("report.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let mut report: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    let Some(all) = report.as_object_mut() else {
        return Err(format!("{} is not a JSON object", path.display()));
    };
    all.insert(
        "light_dose".into(),
        serde_json::to_value(dose).map_err(|e| e.to_string())?,
    );
    let json = serde_json::to_vec_pretty(&report).map_err(|e| e.to_string())?;
    crate::store::write_atomic(&path, &json).map_err(|e| e.to_string())
}

/// One frame's dose as it accrued: what the ledger records.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrameDose {
    /// The light position.
    pub light: usize,
    /// The light's illuminance at the frame's brightest point, at the frame's current.
    pub lux: f64,
    /// The controller's own on-time for the bracket, seconds.
    pub on_s: f64,
    /// lux × on_s.
    pub lux_s: f64,
    /// Whether the on-time is the controller's (false: it could not be read and the
    /// computer's clock was used).
    pub controller_clock: bool,
}

/// Where a [`Meter`] commits each frame's dose as it accrues (the daemon's ledger); an
/// error stops the capture, dark.
pub trait DoseSink: Send {
    fn record(&mut self, dose: &FrameDose) -> Result<(), String>;

    /// The session ended (`outcome`: completed, aborted or failed), for a sink that
    /// keeps sessions (the CLI's ledger; the daemon's ends its own with the state).
    fn end(&mut self, _outcome: &str) -> Result<(), String> {
        Ok(())
    }
}

/// The capture runner's account of the dose: each light position's illuminance at the
/// brightest point, the budget it may spend, and where each frame's dose is committed.
pub struct Meter {
    /// Illuminance at the brightest point per light position at the drive current,
    /// from geometry; replaced light by light by the flat field's where one was captured.
    lux: Vec<f64>,
    /// The light positions whose flat field has been looked at.
    flat_checked: Vec<bool>,
    facing: bool,
    drive_current_ma: u16,
    /// What this capture may still spend, lx·s (None: no limit).
    left_lux_s: Option<f64>,
    /// What it has spent.
    spent_lux_s: f64,
    /// The largest bracket overhead measured (on-time less exposures), seconds.
    overhead_s: Option<f64>,
    /// The overhead allowed per exposure before one is measured, seconds.
    allowance_s: f64,
    sink: Option<Box<dyn DoseSink>>,
    /// The controller's on-time counters as last read (ms per source).
    counters: Option<Vec<u32>>,
    /// The light now on the artwork, not yet accounted.
    pending: Option<Pending>,
}

/// A light on the artwork whose dose is not yet accounted.
#[derive(Clone, Debug)]
struct Pending {
    light: usize,
    source: usize,
    current_ma: u16,
    exposures: Vec<f64>,
    /// The source's counter when it went on, ms.
    counter_ms: Option<u32>,
    since: tokio::time::Instant,
}

/// The longest on-time a counter difference is believed for, ms (beyond it the counter
/// was reset or wrapped, and the computer's clock is used).
const MAX_BELIEVED_MS: u32 = 3_600_000;

/// Why the meter stops a capture before a light goes on.
#[derive(Clone, Debug, PartialEq)]
pub struct OverBudget {
    pub light: usize,
    /// The frame's predicted dose, lx·s.
    pub needed_lux_s: f64,
    /// What was left of the budget, lx·s.
    pub left_lux_s: f64,
    /// What this capture had spent, lx·s.
    pub spent_lux_s: f64,
}

impl Meter {
    /// A meter for `profile`, `left_lux_s` of budget (None: unlimited), committing each
    /// frame's dose to `sink`; None where the profile gives no illuminance.
    pub fn new(
        profile: &Profile,
        left_lux_s: Option<f64>,
        sink: Option<Box<dyn DoseSink>>,
        allowance_s: f64,
    ) -> Option<Meter> {
        let lux = peak_lux(profile)?;
        Some(Meter {
            flat_checked: vec![false; lux.len()],
            lux,
            facing: profile.arm.is_some(),
            drive_current_ma: profile.lights.drive_current_ma,
            left_lux_s,
            spent_lux_s: 0.0,
            overhead_s: None,
            allowance_s,
            sink,
            counters: None,
            pending: None,
        })
    }

    /// Whether the controller's counters have not been read yet (read them before the
    /// next light goes on).
    pub fn needs_counters(&self) -> bool {
        self.counters.is_none()
    }

    /// The controller's on-time counters now (ms per source), read with every light off.
    pub fn observe(&mut self, on_time_ms: &[u32]) {
        self.counters = Some(on_time_ms.to_vec());
    }

    /// Light `light` (the controller's `source`) went on at `current_ma` on the artwork
    /// for a bracket of `exposures`.
    pub fn lit(&mut self, light: usize, source: usize, current_ma: u16, exposures: &[f64]) {
        let counter_ms = self.counters.as_ref().and_then(|c| c.get(source).copied());
        self.pending = Some(Pending {
            light,
            source,
            current_ma,
            exposures: exposures.to_vec(),
            counter_ms,
            since: tokio::time::Instant::now(),
        });
    }

    /// The light is off: account its dose from the controller's counters now
    /// (`on_time_ms`, None where they could not be read: the computer's clock instead),
    /// committed to the sink. None when no light was on the artwork.
    pub fn settle(&mut self, on_time_ms: Option<&[u32]>) -> Result<Option<FrameDose>, String> {
        let after = on_time_ms.map(<[u32]>::to_vec);
        let Some(p) = self.pending.take() else {
            if after.is_some() {
                self.counters = after;
            }
            return Ok(None);
        };
        let counted = match (p.counter_ms, after.as_ref().and_then(|a| a.get(p.source))) {
            (Some(before), Some(&now)) => {
                Some(now.wrapping_sub(before)).filter(|ms| *ms <= MAX_BELIEVED_MS)
            }
            _ => None,
        };
        // Unread counters are read again before the next light.
        self.counters = after;
        let (on_s, controller_clock) = match counted {
            Some(ms) => (ms as f64 / 1000.0, true),
            None => {
                tracing::warn!(
                    light = p.light,
                    "the light's controller did not account its on-time; the dose uses the computer's clock"
                );
                (p.since.elapsed().as_secs_f64(), false)
            }
        };
        self.accrue(p.light, p.current_ma, &p.exposures, on_s, controller_clock)
            .map(Some)
    }

    /// The session ended (`outcome`: how): its sink hears it.
    pub fn end(&mut self, outcome: &str) -> Result<(), String> {
        match &mut self.sink {
            Some(sink) => sink.end(outcome),
            None => Ok(()),
        }
    }

    /// What this capture has spent, lx·s.
    pub fn spent_lux_s(&self) -> f64 {
        self.spent_lux_s
    }

    /// Use light position `light`'s white-board flat field (once): the frame's brightest
    /// point over its centre, measured. For an arm's lamp (metered facing it) the
    /// flat field's ratio is taken with the geometric ratio of the centre's incidence.
    pub fn flat_field(&mut self, profile: &Profile, light: usize, flat: &Image) {
        let Some(checked) = self.flat_checked.get_mut(light) else {
            return;
        };
        if *checked {
            return;
        }
        *checked = true;
        let Some(ratio) = flat_peak(flat) else {
            return;
        };
        let Some(centre) = profile.centre_lux(light) else {
            return;
        };
        let factor = match self.facing {
            // The lamp's metered value is square to it; on the plane the centre gets
            // cos(incidence) of it, which the geometric ratio at the centre gives.
            true => ratio * centre_cosine(profile, light),
            false => ratio,
        };
        self.lux[light] = centre * factor;
    }

    /// Whether the flat field of `light` was already looked at.
    pub fn has_flat(&self, light: usize) -> bool {
        self.flat_checked.get(light).copied().unwrap_or(true)
    }

    /// The light's illuminance at the brightest point at `current_ma`, lux.
    pub fn lux(&self, light: usize, current_ma: u16) -> f64 {
        at_current(
            self.lux.get(light).copied().unwrap_or(0.0),
            current_ma,
            self.drive_current_ma,
        )
    }

    /// Before light `light` goes on at `current_ma` for a bracket of `exposures`: the
    /// predicted dose fits what is left, or the capture stops here, dark.
    pub fn allow(
        &self,
        light: usize,
        current_ma: u16,
        exposures: &[f64],
    ) -> Result<(), OverBudget> {
        let Some(left) = self.left_lux_s else {
            return Ok(());
        };
        let needed = self.lux(light, current_ma)
            * predicted_on_s(exposures, self.overhead_s, self.allowance_s);
        let remaining = left - self.spent_lux_s;
        if needed > remaining {
            return Err(OverBudget {
                light,
                needed_lux_s: needed,
                left_lux_s: remaining.max(0.0),
                spent_lux_s: self.spent_lux_s,
            });
        }
        Ok(())
    }

    /// After the light went off: `on_s` of on-time (the controller's, where
    /// `controller_clock`) for a bracket of `exposures`. Committed to the sink before
    /// this returns; the frame's dose.
    pub fn accrue(
        &mut self,
        light: usize,
        current_ma: u16,
        exposures: &[f64],
        on_s: f64,
        controller_clock: bool,
    ) -> Result<FrameDose, String> {
        let lux = self.lux(light, current_ma);
        let dose = FrameDose {
            light,
            lux,
            on_s,
            lux_s: lux * on_s,
            controller_clock,
        };
        self.spent_lux_s += dose.lux_s;
        let overhead = on_s - exposures.iter().sum::<f64>();
        self.overhead_s = Some(self.overhead_s.map_or(overhead, |o| o.max(overhead)));
        if let Some(sink) = &mut self.sink {
            sink.record(&dose)?;
        }
        Ok(dose)
    }
}

/// cos(incidence) at the frame's centre of light position `light` (an arm's pose).
fn centre_cosine(profile: &Profile, light: usize) -> f64 {
    let places = crate::capture::plan::places(profile);
    let Some(Place::Pose { position, .. }) = places.get(light).copied() else {
        return 1.0;
    };
    let camera = profile.camera_model();
    let Some(basis) = camera.basis() else {
        return 1.0;
    };
    let k = camera.intrinsics;
    let Some(centre) = profile.surface.intersect(
        camera.pose.position,
        camera.ray_direction(&basis, k.cx, k.cy),
    ) else {
        return 1.0;
    };
    (position - centre)
        .normalize_or_zero()
        .dot(profile.surface.normal.normalize_or_zero())
        .clamp(0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_rigs_predicted_dose_is_its_lux_times_the_bracket() {
        let p = Profile::embedded_default();
        let lux = peak_lux(&p).unwrap();
        // LED 0 at 25 degrees: 792 lx at the centre; the frame's nearest edge, at a
        // steeper incidence and nearer, nearly twice that.
        assert!(lux[0] > 792.0 * 1.8 && lux[0] < 792.0 * 2.0, "{}", lux[0]);
        let prediction = predict(&p, None, ALLOWANCE_S_PER_EXPOSURE).unwrap();
        assert_eq!(prediction.lights.len(), 16);
        // 1 + 4 + 16 + 64 ms, and 4 x 50 ms of allowance.
        assert!((prediction.on_s - 0.285).abs() < 1e-12);
        assert!((prediction.lights[0].1 - lux[0] * 0.285).abs() < 1e-9);
    }

    #[test]
    fn a_lamp_metered_square_to_it_lights_an_oblique_frame_less() {
        let text = include_str!("../../rig-profiles/sim-arm-halogen.toml");
        let p = Profile::from_toml(text, std::path::Path::new("sim-arm-halogen.toml")).unwrap();
        let d = p.arm.as_ref().unwrap().distance_m;
        // Straight above the centre: the centre is the brightest point, and square to it.
        let overhead = geometric_peak(&p, glam::DVec3::new(0.0, 0.0, d), true);
        assert!((overhead - 1.0).abs() < 1e-9, "{overhead}");
        // At 60 degrees the centre gets cos 60 of the metered value; the near edge more,
        // but less than square-on.
        let (s, c) = 60f64.to_radians().sin_cos();
        let oblique = geometric_peak(&p, glam::DVec3::new(d * s, 0.0, d * c), true);
        assert!(oblique > 0.5 && oblique < 1.0, "{oblique}");
        // Every pose's brightest point: near the metered value for the steep circles (a
        // point of the frame nearer the lamp than the centre up to a tenth above it),
        // well below it for the low ones.
        let lamp = p.lights.lamp_lux.unwrap();
        let lux = peak_lux(&p).unwrap();
        assert!(
            lux.iter().all(|l| *l > 0.3 * lamp && *l < 1.15 * lamp),
            "{lux:?}"
        );
        assert!(lux[0] > lamp, "{}", lux[0]);
        assert!(lux[lux.len() - 1] < 0.6 * lamp, "{}", lux[lux.len() - 1]);
    }

    #[test]
    fn a_flat_fields_peak_is_its_brightest_block_over_its_centre() {
        let mut img = Image::new(64, 48, 3);
        for v in img.data.iter_mut() {
            *v = 1.0;
        }
        // A brighter corner block.
        for y in 0..8 {
            for x in 0..8 {
                let i = (y * 64 + x) * 3;
                img.data[i..i + 3].copy_from_slice(&[2.0, 2.0, 2.0]);
            }
        }
        assert!((flat_peak(&img).unwrap() - 2.0).abs() < 1e-9);
        assert_eq!(flat_peak(&Image::new(16, 16, 3)), None);
    }

    #[test]
    fn the_meter_stops_before_the_frame_that_would_exceed() {
        let p = Profile::embedded_default();
        let mut m = Meter::new(&p, Some(1000.0), None, ALLOWANCE_S_PER_EXPOSURE).unwrap();
        let bracket = &p.bracket.exposures;
        let lux = m.lux(0, 350);
        let per_frame = lux * 0.087;
        let mut taken = 0;
        while m.allow(0, 350, bracket).is_ok() {
            m.accrue(0, 350, bracket, 0.087, true).unwrap();
            taken += 1;
            assert!(taken < 1000);
        }
        assert!(m.spent_lux_s() <= 1000.0);
        assert!(m.spent_lux_s() + per_frame > 1000.0);
        assert_eq!(taken, (1000.0 / per_frame).floor() as usize);
    }
}
