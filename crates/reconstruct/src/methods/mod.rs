//! Reconstruction methods as plug-ins. Each is one module with one entry point,
//! [`Method::reconstruct`]: it gets the stack's bands, the recipe and a listener, and
//! returns its maps (normal, albedo and residual for every method, then its own named
//! [`channels`](crate::Maps::channels)), the masks it wants written, and its own section
//! of `report.json` ([`MethodReport`]). The pipeline around it reads the stack, integrates
//! the height map, compares with ground truth and writes the files, the same for every
//! method.
//!
//! Adding a method: its module here, its variant of [`MethodReport`], and its entry in
//! [`METHODS`]. Nothing else in the pipeline changes.

pub(crate) mod paintings_fit;
mod photometric_sampling;
mod photometric_stereo;
pub mod ward_bump;

pub use paintings_fit::{FitReport, FitSummary, PaintingsFit};
pub use photometric_sampling::PhotometricSampling;
pub use photometric_stereo::PhotometricStereo;
pub use ward_bump::{WardBump, WardReport};

use std::path::PathBuf;

use serde::Serialize;

use crate::bands::Bands;
use crate::fit::Solver;
use crate::{Maps, ReconstructError};
use reflectd_core::store::manifest::Stack;

/// Every method, by the name sessions, the CLI and reports use.
pub static METHODS: &[&dyn Method] = &[
    &PaintingsFit,
    &PhotometricStereo,
    &PhotometricSampling,
    &WardBump,
];

/// The method called `name`.
pub fn find(name: &str) -> Result<&'static dyn Method, UnknownMethod> {
    METHODS
        .iter()
        .copied()
        .find(|m| m.name() == name)
        .ok_or_else(|| UnknownMethod(name.to_string()))
}

/// Every method's name, in [`METHODS`] order.
pub fn names() -> Vec<&'static str> {
    METHODS.iter().map(|m| m.name()).collect()
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("no reconstruction method {0:?}; the methods are: {names}", names = names().join(", "))]
pub struct UnknownMethod(pub String);

/// Where a reconstruction has got to, for whoever is watching (the daemon's events).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "stage", rename_all = "kebab-case")]
pub enum Stage {
    /// Choosing the reflectance model on a sample of pixels.
    ModelSelection,
    /// The per-pixel fit (or photometric stereo): pixels done, of all the frame's.
    Fit { done: usize, total: usize },
    /// Finding the varnished region.
    GlossyDetection,
    /// The uniform-specular correction (§5.3).
    Correction,
    /// Integrating the height map.
    Height,
    /// The photometric-sampling SVD: pixels decomposed, of all the frame's.
    Svd { done: usize, total: usize },
    /// Reflectance transference: matching the target's normals with the source's.
    Correspondence,
    /// Reflectance transference: the altered luminance matrices (Eqs. 7–8).
    Transference,
    /// Writing the maps, previews and report.
    Writing,
}

/// Which reflectance model the fit uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ModelChoice {
    /// The paintings paper's simplified Torrance–Sparrow model (Eq. 7).
    Paper,
    /// Beckmann + dielectric Fresnel + Smith shadowing, Fresnel-attenuated diffuse.
    Microfacet,
    /// Fit both on a sample of pixels and use the one with the lower residual.
    Auto,
}

impl ModelChoice {
    /// Every choice by its name, as the CLI and the daemon take it.
    pub const NAMES: [(&'static str, ModelChoice); 3] = [
        ("paper", ModelChoice::Paper),
        ("microfacet", ModelChoice::Microfacet),
        ("auto", ModelChoice::Auto),
    ];
}

impl std::str::FromStr for ModelChoice {
    type Err = String;
    fn from_str(name: &str) -> Result<ModelChoice, String> {
        Self::NAMES
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, m)| *m)
            .ok_or_else(|| format!("no model {name:?}: paper, microfacet or auto"))
    }
}

/// How to reconstruct a stack: the method, and the options of the methods that take them.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Recipe {
    /// One of [`METHODS`].
    pub method: &'static dyn Method,
    pub model: ModelChoice,
    /// Where the §5.3 correction applies.
    pub glossy: GlossyRegion,
    /// The optimiser of the per-pixel fit.
    pub solver: Solver,
    /// Reconstruct a stack on disk a band of this many rows at a time; None: only when
    /// the stack would not fit in memory (see `pipeline::auto_band_rows`).
    pub band_rows: Option<u32>,
}

impl Default for Recipe {
    fn default() -> Self {
        Recipe {
            method: &PaintingsFit,
            model: ModelChoice::Auto,
            glossy: GlossyRegion::Detect,
            solver: Solver::preferred(),
            band_rows: None,
        }
    }
}

/// The varnished region that the uniform-specular correction (§5.3) is applied to.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum GlossyRegion {
    /// No correction.
    None,
    /// An 8-bit PNG the size of the frames, non-zero inside the region (the paper's Fig. 2(d)).
    Mask(PathBuf),
    /// Found from the first fit (see `correct::detect_glossy`).
    Detect,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct Timings {
    /// Reading frames from disk (zero when frames came from capture).
    pub read_s: f64,
    /// Normalising frames into responses as they arrived.
    pub normalise_s: f64,
    /// Fitting both models on a sample to choose one (`--model auto`).
    pub model_selection_s: f64,
    /// The per-pixel fit (or photometric stereo).
    pub fit_s: f64,
    /// Finding the glossy region (without a mask).
    pub detection_s: f64,
    /// The §5.3 correction: the region's F̄0 and σ̄, then its normals refitted.
    pub correction_s: f64,
    pub height_s: f64,
    pub evaluate_s: f64,
    pub write_s: f64,
}

/// A reconstruction method.
pub trait Method: Sync {
    /// The name sessions, the CLI (`--method NAME`) and reports use.
    fn name(&self) -> &'static str;

    /// What it recovers, in one line, for help texts.
    fn about(&self) -> &'static str;

    /// Refuse a stack of `lights` lights that the method cannot reconstruct: asked before
    /// a capture turns any light on, and again before the method runs.
    fn check(&self, lights: usize) -> Result<(), ReconstructError> {
        let _ = lights;
        Ok(())
    }

    /// Reconstruct the stack; the time of its stages goes into `timings`.
    fn reconstruct(
        &self,
        input: &Input<'_>,
        timings: &mut Timings,
    ) -> Result<Output, ReconstructError>;
}

impl std::fmt::Debug for dyn Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl PartialEq for dyn Method {
    fn eq(&self, other: &Self) -> bool {
        self.name() == other.name()
    }
}

impl Eq for dyn Method {}

/// What a method reconstructs from.
pub struct Input<'a> {
    /// The stack folder and its manifest (for files the recipe names relative to it).
    pub stack: &'a Stack,
    /// The stack's pixels, a band of rows at a time.
    pub bands: &'a dyn Bands,
    pub recipe: &'a Recipe,
    pub listener: &'a dyn Listener,
}

/// What a method made.
pub struct Output {
    pub maps: Maps,
    /// Per-pixel masks written as `<name>.png` (255 inside) for the operator to check.
    pub masks: Vec<(&'static str, Vec<bool>)>,
    /// Colour maps beyond the albedo (linear RGB), written as `<name>.exr` with an sRGB
    /// `<name>.png` preview.
    pub images: Vec<(&'static str, Vec<[f32; 3]>)>,
    pub report: MethodReport,
    /// How the method ran, in a sentence, for the report.
    pub detail: &'static str,
}

/// Each method's own section of `report.json`, tagged by the method's name (flattened
/// into the report, so `"method": "fit"` sits beside the fit's fields).
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "method", rename_all = "kebab-case")]
pub enum MethodReport {
    Ps,
    Fit(Box<FitReport>),
    /// Nested, not flattened: the characterisation's report has its own `files`, `format`
    /// and `timings` (as `sampling.json`), which would collide with the pipeline's.
    Sampling {
        sampling: Box<crate::sampling::characterise::SamplingReport>,
    },
    /// Nested as the sampling report is, under `"ward"`.
    #[serde(rename = "ward-bump")]
    Ward {
        ward: Box<WardReport>,
    },
}

impl MethodReport {
    /// Files the method wrote under `results/` beyond the maps, for the report's list.
    pub fn files(&self) -> &[String] {
        match self {
            MethodReport::Sampling { sampling } => &sampling.files,
            MethodReport::Ps | MethodReport::Fit(_) | MethodReport::Ward { .. } => &[],
        }
    }

    /// The name of the method that made it.
    pub fn name(&self) -> &'static str {
        match self {
            MethodReport::Ps => "ps",
            MethodReport::Fit(_) => "fit",
            MethodReport::Sampling { .. } => "sampling",
            MethodReport::Ward { .. } => "ward-bump",
        }
    }
}

/// Told where a reconstruction has got to, and asked whether to give up (an aborted
/// session); called from the reconstruction's threads.
pub trait Listener: Sync {
    fn stage(&self, stage: Stage);

    /// True once the reconstruction should stop: the method ends with
    /// [`ReconstructError::Cancelled`] at its next check.
    fn cancelled(&self) -> bool {
        false
    }
}

/// Nobody listening, and nothing to cancel.
pub struct Unwatched;

impl Listener for Unwatched {
    fn stage(&self, _: Stage) {}
}

/// Stop with [`ReconstructError::Cancelled`] where the listener asks.
pub fn check_cancelled(listener: &dyn Listener) -> Result<(), ReconstructError> {
    if listener.cancelled() {
        Err(ReconstructError::Cancelled)
    } else {
        Ok(())
    }
}
