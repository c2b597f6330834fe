//! The synchronous reconstruction pipeline: a capture's frames normalised as they land
//! ([`Intake`]), or a stack folder read from disk ([`reconstruct_dir`]), reconstructed by
//! the recipe's method and written as maps, previews and `report.json`. It runs on the
//! caller's rayon pool; the daemon's reconstruction pool gives it one.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;

use crate::bands::{Bands, Tiling};
use crate::evaluate::{self, Truth, TruthComparison};
use crate::fit::{self, FitOptions, Solver};
use crate::loo::{self, LeaveOneOut};
use crate::model::Model;
use crate::results::{RESULTS_DIR, write_maps, write_report};
use crate::{Accumulator, Irradiance, Maps, ReconstructError, StackGeometry, ps};
use crate::{correct, height};
use reflectd_core::geometry::CameraModel;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{Stack, StackError};
use reflectd_core::store::{StoreError, exr_io, png_io};

mod relit;
mod tiles;
pub use relit::{ViewerHeader, ViewerModel, relight_image, viewer_model, white_point};
pub use tiles::TiledStack;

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
    /// Writing the maps, previews and report.
    Writing,
}

/// Told of each [`Stage`] as the reconstruction reaches it (from its threads).
pub type OnStage = std::sync::Arc<dyn Fn(Stage) + Send + Sync>;

/// Nobody watching.
fn unwatched(_: Stage) {}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Reconstruct(#[from] ReconstructError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("the reconstruction worker panicked: {0}")]
    Panicked(String),
    #[error("--light: {0}")]
    BadLight(String),
}

/// Which reflectance model the fit uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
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

/// Pixels sampled to choose a model automatically.
const MODEL_SELECTION_PIXELS: usize = 4000;

/// How to reconstruct a stack.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// Near-light photometric stereo only (normal and albedo).
    Ps,
    /// The paintings paper's per-pixel fit: normal, albedo, F0 and roughness.
    Fit,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Recipe {
    pub method: Method,
    pub model: ModelChoice,
    /// Where the §5.3 correction applies.
    pub glossy: GlossyRegion,
    /// The optimiser of the per-pixel fit.
    pub solver: Solver,
    /// Reconstruct a stack on disk a band of this many rows at a time; None: only when
    /// the stack would not fit in memory (see [`auto_band_rows`]).
    pub band_rows: Option<u32>,
}

impl Default for Recipe {
    fn default() -> Self {
        Recipe {
            method: Method::Fit,
            model: ModelChoice::Auto,
            glossy: GlossyRegion::Detect,
            solver: Solver::LevenbergMarquardt,
            band_rows: None,
        }
    }
}

/// The varnished region that the uniform-specular correction (§5.3) is applied to.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum GlossyRegion {
    /// No correction.
    None,
    /// An 8-bit PNG the size of the frames, non-zero inside the region (the paper's Fig. 2(d)).
    Mask(PathBuf),
    /// Found from the first fit (see `correct::detect_glossy`).
    Detect,
}

/// Fit options for a stack, with the model chosen as asked (and how, for `auto`).
fn fit_options<B: Bands + ?Sized>(
    bands: &B,
    recipe: &Recipe,
) -> Result<(FitOptions, Option<fit::ModelSelection>), PipelineError>
where
    PipelineError: From<B::Error>,
{
    let choice = recipe.model;
    let mut options = FitOptions {
        // Albedo on a relative scale can exceed 1 without being wrong.
        albedo_penalty: bands.irradiance() == Irradiance::Absolute,
        solver: recipe.solver,
        ..FitOptions::default()
    };
    let mut selection = None;
    options.model = match choice {
        ModelChoice::Paper => Model::Paper,
        ModelChoice::Microfacet => Model::Microfacet,
        ModelChoice::Auto => {
            let s = fit::choose_model(
                bands,
                &options,
                &[Model::Paper, Model::Microfacet],
                MODEL_SELECTION_PIXELS,
            )?;
            let chosen = s.chosen;
            selection = Some(s);
            chosen
        }
    };
    Ok((options, selection))
}

/// The leave-one-out evaluation of a stack on every `stride`-th pixel (both directions);
/// writes `results/evaluate.json`.
pub fn evaluate_dir(
    dir: &Path,
    recipe: &Recipe,
    stride: usize,
) -> Result<(Model, LeaveOneOut), PipelineError> {
    {
        let (stack, acc, _) = load_stack(dir)?;
        let (options, _) = fit_options(&acc, recipe)?;
        let region = match &recipe.glossy {
            // The region `reconstruct` would correct: found from a fit with every light.
            GlossyRegion::Detect => {
                let stack_fit = fit::fit_stack(&acc, &options)?;
                let highlights = correct::highlights(&acc, &stack_fit)?;
                correct::detect_glossy(&acc, &stack_fit, &highlights, &options)?
                    .map(|(region, _)| region)
            }
            given => glossy_region(&stack, acc.geometry(), given)?,
        };
        let cam = &acc.geometry().camera;
        let pixels = loo::sample(cam.width, cam.height, stride);
        let result = loo::leave_one_out(&acc, &options, region.as_deref(), &pixels)?;
        let results = dir.join(RESULTS_DIR);
        std::fs::create_dir_all(&results).map_err(|error| StoreError::Write {
            path: results.clone(),
            error,
        })?;
        let json = serde_json::json!({ "model": options.model, "stride": stride, "leave_one_out": result });
        reflectd_core::store::write_atomic(
            &results.join("evaluate.json"),
            serde_json::to_string_pretty(&json)
                .expect("serialises")
                .as_bytes(),
        )?;
        Ok((options.model, result))
    }
}

/// The region as a per-pixel mask, or None when there is to be no correction.
fn glossy_region(
    stack: &Stack,
    geometry: &StackGeometry,
    region: &GlossyRegion,
) -> Result<Option<Vec<bool>>, PipelineError> {
    match region {
        GlossyRegion::None | GlossyRegion::Detect => Ok(None),
        GlossyRegion::Mask(path) => {
            let path = if path.is_absolute() {
                path.clone()
            } else {
                stack.dir.join(path)
            };
            let (w, h, grey) = png_io::read_gray(&path)?;
            let cam = &geometry.camera;
            if (w, h) != (cam.width, cam.height) {
                return Err(StackError::FrameSize {
                    file: path,
                    expected: (cam.width, cam.height),
                    found: (w, h),
                }
                .into());
            }
            Ok(Some(grey.iter().map(|g| *g > 127).collect()))
        }
    }
}

const PS_DETAIL: &str = "near-light photometric stereo, inverse-square compensated, responses outside m±2s dropped (paintings paper §4.3)";
const FIT_DETAIL_LM: &str = "per-pixel fit over normal, F0 and sigma with closed-form albedo and the Eq. 16 penalty (paintings paper §4.2) by Levenberg–Marquardt with the analytic Jacobian (the simplex finishes where it stalls, hits a bound or fits poorly), photometric-stereo start with the 3 brightest responses dropped, cast shadows rejected and refitted";
const FIT_DETAIL_NM: &str = "per-pixel Nelder–Mead over normal, F0 and sigma with closed-form albedo and the Eq. 16 penalty (paintings paper §4.2), photometric-stereo start with the 3 brightest responses dropped, cast shadows rejected and refitted";

/// What the per-pixel fit did, for the report.
#[derive(Clone, Debug, Serialize)]
pub struct FitSummary {
    pub pixels: usize,
    pub mean_evaluations: f64,
    pub mean_cost: f64,
    /// Median F0 and roughness over the fitted pixels.
    pub median_f0: f64,
    pub median_roughness: f64,
}

impl FitSummary {
    fn of(stack_fit: &fit::StackFit) -> FitSummary {
        let fits: Vec<&fit::PixelFit> = stack_fit.fits.iter().flatten().collect();
        let n = fits.len().max(1) as f64;
        let mut f0: Vec<f64> = fits.iter().map(|f| f.f0).collect();
        let mut sigma: Vec<f64> = fits.iter().map(|f| f.sigma).collect();
        FitSummary {
            pixels: fits.len(),
            mean_evaluations: fits.iter().map(|f| f.evals as f64).sum::<f64>() / n,
            mean_cost: fits.iter().map(|f| f.cost).sum::<f64>() / n,
            median_f0: evaluate::quantile(&mut f0, 0.5),
            median_roughness: evaluate::quantile(&mut sigma, 0.5),
        }
    }
}

/// `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub format: &'static str,
    pub method: Method,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<Model>,
    /// How the model was chosen, where `--model auto` chose it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_selection: Option<fit::ModelSelection>,
    pub method_detail: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitSummary>,
    /// The §5.3 uniform-specular correction, where a glossy region was given or found.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub correction: Option<correct::Correction>,
    /// How the glossy region was found, where reflectd detected it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub glossy_detection: Option<correct::Detection>,
    pub width: u32,
    pub height: u32,
    pub lights: usize,
    pub irradiance: Irradiance,
    pub valid_pixels: usize,
    pub mean_lights_used: f64,
    pub threads: usize,
    /// Where the stack was reconstructed from disk a band of rows at a time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub tiling: Option<Tiling>,
    pub timings: Timings,
    pub files: Vec<String>,
    /// Present for simulated scenes (the manifest lists ground truth).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<TruthComparison>,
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

/// Reconstruct a stack folder that holds `stack.json` and its frames: in memory, or a
/// band of rows at a time where the recipe asks or the stack would not fit.
pub fn reconstruct_dir(dir: &Path, recipe: &Recipe) -> Result<Report, PipelineError> {
    let stack = Stack::open(dir)?;
    let geometry = StackGeometry::from_manifest(&stack.manifest);
    match band_rows(&geometry, recipe) {
        Some(rows) => finish_in_bands(stack, rows, recipe, &unwatched),
        None => {
            let (stack, acc, timings) = load_stack(dir)?;
            let done = reconstruct(&stack, &acc, recipe, timings, &unwatched)?;
            // The responses are the bulk of the memory: gone before the maps are written.
            drop(acc);
            write_results(&stack, done, &unwatched)
        }
    }
}

/// The band height a reconstruction uses, None for the whole frame in memory.
fn band_rows(geometry: &StackGeometry, recipe: &Recipe) -> Option<u32> {
    recipe
        .band_rows
        .or_else(|| auto_band_rows(geometry))
        .filter(|rows| *rows < geometry.camera.height)
}

fn finish_in_bands(
    stack: Stack,
    rows: u32,
    recipe: &Recipe,
    on_stage: &(dyn Fn(Stage) + Sync),
) -> Result<Report, PipelineError> {
    let tiled = TiledStack::new(stack.clone(), rows);
    finish(&stack, &tiled, recipe, Timings::default(), on_stage)
}

/// A band height that lets a stack's reconstruction fit in the memory available now, or
/// None where the whole stack fits (or the available memory is unknown). The budget is
/// three quarters of `MemAvailable`: the responses of a band, plus what every pixel keeps
/// for the whole frame.
pub fn auto_band_rows(geometry: &StackGeometry) -> Option<u32> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let available_kib: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    band_rows_within(geometry, available_kib * 1024 / 4 * 3)
}

/// The band height (None: the whole frame) whose reconstruction fits in `budget` bytes.
pub fn band_rows_within(geometry: &StackGeometry, budget: u64) -> Option<u32> {
    let cam = &geometry.camera;
    let pixels = cam.pixel_count() as u64;
    let row_bytes = cam.width as u64 * geometry.lights.len() as u64 * 3 * 4;
    let kept = pixels * tiles::KEPT_BYTES_PER_PIXEL as u64;
    if kept + row_bytes * cam.height as u64 <= budget {
        return None;
    }
    // Too little even for the kept state: the smallest bands, and let the system decide.
    let rows = budget.saturating_sub(kept) / row_bytes.max(1);
    Some((rows as u32).clamp(MIN_BAND_ROWS, cam.height))
}

/// Bands are at least this tall: each costs a read of every frame's header and blocks.
const MIN_BAND_ROWS: u32 = 16;

/// Open a stack folder and normalise every frame into an accumulator, ready to fit.
pub fn load_stack(dir: &Path) -> Result<(Stack, Accumulator, Timings), PipelineError> {
    let stack = Stack::open(dir)?;
    let mut acc = Accumulator::new(StackGeometry::from_manifest(&stack.manifest))?;
    let mut timings = Timings::default();
    for (index, entry) in stack.manifest.frames.iter().enumerate() {
        let t = Instant::now();
        let cam = acc.geometry().camera;
        let frame = read_frame(&stack, &entry.image, &cam, 0..cam.height)?;
        let flat = match &entry.flat_field {
            Some(name) => Some(read_frame(&stack, name, &cam, 0..cam.height)?),
            None => None,
        };
        timings.read_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        acc.add_frame(index, &frame, flat.as_ref())?;
        timings.normalise_s += t.elapsed().as_secs_f64();
    }
    Ok((stack, acc, timings))
}

/// A capture's frames as they land: normalised at once into an accumulator, or (where
/// the stack would not fit in memory) left on disk, where every frame is durable before
/// it is handed over, to be read back a band at a time. [`Intake::finish`] reconstructs.
pub struct Intake {
    dir: PathBuf,
    recipe: Recipe,
    held: Held,
}

enum Held {
    InMemory(Box<Accumulator>, Timings),
    OnDisk { band_rows: u32 },
}

impl Intake {
    /// For a capture into `dir` whose `geometry` lists every light it will take, in order.
    pub fn new(
        dir: PathBuf,
        geometry: StackGeometry,
        recipe: Recipe,
    ) -> Result<Intake, PipelineError> {
        let held = match band_rows(&geometry, &recipe) {
            Some(band_rows) => Held::OnDisk { band_rows },
            None => Held::InMemory(Box::new(Accumulator::new(geometry)?), Timings::default()),
        };
        Ok(Intake { dir, recipe, held })
    }

    /// Frame `index` of the stack (its radiance, and its white-board frame's file where
    /// it has one).
    pub fn add_frame(
        &mut self,
        index: usize,
        radiance: &Image,
        flat_field: Option<&Path>,
    ) -> Result<(), PipelineError> {
        let Held::InMemory(acc, timings) = &mut self.held else {
            return Ok(());
        };
        let t = Instant::now();
        // The white-board frame is durable on disk; read it only when needed.
        let flat = flat_field.map(exr_io::read_rgb).transpose()?;
        timings.read_s += t.elapsed().as_secs_f64();
        let t = Instant::now();
        acc.add_frame(index, radiance, flat.as_ref())?;
        timings.normalise_s += t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Reconstruct the stack once every frame is in (the manifest on disk is complete:
    /// it is written before frames are handed over), and write the results.
    pub fn finish(self, on_stage: &(dyn Fn(Stage) + Sync)) -> Result<Report, PipelineError> {
        let stack = Stack::open(&self.dir)?;
        match self.held {
            Held::OnDisk { band_rows } => finish_in_bands(stack, band_rows, &self.recipe, on_stage),
            Held::InMemory(acc, timings) => {
                let done = reconstruct(&stack, &*acc, &self.recipe, timings, on_stage)?;
                // The responses are the bulk of the memory: gone before the maps are written.
                drop(acc);
                write_results(&stack, done, on_stage)
            }
        }
    }
}

/// Read rows `rows` of a frame (all of them: the whole frame), checked against the
/// camera and for non-finite values.
fn read_frame(
    stack: &Stack,
    name: &str,
    cam: &CameraModel,
    rows: Range<u32>,
) -> Result<Image, StackError> {
    let path = stack.resolve(name);
    let (image, size) = if rows == (0..cam.height) {
        let image = exr_io::read_rgb(&path)?;
        let size = (image.width, image.height);
        (image, size)
    } else {
        // Only a band's blocks; the file's own size comes back to be checked. A file
        // too short for the band fails to read: its header says by how much.
        match exr_io::read_rows(&path, rows.clone()) {
            Ok(read) => read,
            Err(e) => match exr_io::size(&path) {
                Ok(size) if size != (cam.width, cam.height) => (Image::new(0, 0, 3), size),
                _ => return Err(e.into()),
            },
        }
    };
    if size != (cam.width, cam.height) {
        return Err(StackError::FrameSize {
            file: path,
            expected: (cam.width, cam.height),
            found: size,
        });
    }
    if let Some(pixel) = image.first_non_finite() {
        return Err(StackError::NonFinite {
            file: path,
            x: pixel as u32 % image.width,
            y: rows.start + pixel as u32 / image.width,
        });
    }
    Ok(image)
}

/// Reconstruct and write the results.
fn finish<B: Bands + ?Sized>(
    stack: &Stack,
    bands: &B,
    recipe: &Recipe,
    timings: Timings,
    on_stage: &(dyn Fn(Stage) + Sync),
) -> Result<Report, PipelineError>
where
    PipelineError: From<B::Error>,
{
    let done = reconstruct(stack, bands, recipe, timings, on_stage)?;
    write_results(stack, done, on_stage)
}

/// What a reconstruction made, before it is written: the maps, the region the correction
/// used, and the report so far (no height, files or ground truth yet). The stack's
/// responses are no longer needed: a caller holding them can drop them first.
struct Reconstruction {
    maps: Maps,
    glossy: Option<Vec<bool>>,
    pixel_pitch: (f64, f64),
    report: Report,
}

fn reconstruct<B: Bands + ?Sized>(
    stack: &Stack,
    bands: &B,
    recipe: &Recipe,
    mut timings: Timings,
    on_stage: &(dyn Fn(Stage) + Sync),
) -> Result<Reconstruction, PipelineError>
where
    PipelineError: From<B::Error>,
{
    let t = Instant::now();
    let mut correction = None;
    let mut model = None;
    let mut model_selection = None;
    let mut detection = None;
    let mut glossy = None;
    let total = bands.geometry().camera.pixel_count();
    let (maps, method_detail, fit) = match recipe.method {
        Method::Ps => {
            on_stage(Stage::Fit { done: 0, total });
            let maps = ps::photometric_stereo(bands)?;
            on_stage(Stage::Fit { done: total, total });
            (maps, PS_DETAIL, None)
        }
        Method::Fit => {
            // A mask is checked before the fit: a bad one should not cost a fit's time.
            let mask = glossy_region(stack, bands.geometry(), &recipe.glossy)?;
            if recipe.model == ModelChoice::Auto {
                on_stage(Stage::ModelSelection);
            }
            let (options, selection) = fit_options(bands, recipe)?;
            timings.model_selection_s = t.elapsed().as_secs_f64();
            model_selection = selection;
            model = Some(options.model);
            let t = Instant::now();
            on_stage(Stage::Fit { done: 0, total });
            let mut stack_fit = fit::fit_stack_reporting(bands, &options, &|done, total| {
                on_stage(Stage::Fit { done, total })
            })?;
            timings.fit_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let summary = FitSummary::of(&stack_fit);
            let region = if recipe.glossy == GlossyRegion::None {
                None
            } else {
                on_stage(Stage::GlossyDetection);
                let highlights = correct::highlights(bands, &stack_fit)?;
                let region = match mask {
                    Some(mask) => Some(mask),
                    None => correct::detect_glossy(bands, &stack_fit, &highlights, &options)?.map(
                        |(region, found)| {
                            detection = Some(found);
                            region
                        },
                    ),
                };
                region.map(|region| (region, highlights))
            };
            timings.detection_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            if let Some((region, highlights)) = &region {
                on_stage(Stage::Correction);
                // Detection's provisional lobe is a close start.
                let start = detection.as_ref().map(|d| [d.f0, d.sigma]);
                correction =
                    correct::joint(bands, &stack_fit, highlights, region, &options, start)?;
                if let Some(c) = &correction {
                    correct::apply(bands, &mut stack_fit, region, c, &options)?;
                }
            }
            glossy = region.map(|(region, _)| region);
            timings.correction_s = t.elapsed().as_secs_f64();
            let detail = match options.solver {
                Solver::LevenbergMarquardt => FIT_DETAIL_LM,
                Solver::NelderMead => FIT_DETAIL_NM,
            };
            (stack_fit.maps(bands.geometry()), detail, Some(summary))
        }
    };
    if recipe.method == Method::Ps {
        timings.fit_s = t.elapsed().as_secs_f64();
    }
    let tiling = bands.tiling();
    if let Some(t) = &tiling {
        timings.read_s += t.read_s;
        timings.normalise_s += t.normalise_s;
    }
    let valid = maps.valid.iter().filter(|v| **v).count();
    let used: usize = maps.lights_used.iter().map(|n| *n as usize).sum();
    let report = Report {
        format: "reflectd-report/1",
        method: recipe.method,
        model,
        model_selection,
        method_detail,
        fit,
        correction,
        glossy_detection: detection,
        width: maps.width,
        height: maps.height,
        lights: bands.geometry().lights.len(),
        irradiance: bands.irradiance(),
        valid_pixels: valid,
        mean_lights_used: used as f64 / valid.max(1) as f64,
        threads: rayon::current_num_threads(),
        tiling,
        timings,
        files: Vec::new(),
        ground_truth: None,
    };
    Ok(Reconstruction {
        maps,
        glossy,
        pixel_pitch: bands.geometry().pixel_pitch(),
        report,
    })
}

/// Integrate the height map, compare with ground truth where the stack has it, and write
/// every map, preview and `report.json`.
fn write_results(
    stack: &Stack,
    done: Reconstruction,
    on_stage: &(dyn Fn(Stage) + Sync),
) -> Result<Report, PipelineError> {
    let Reconstruction {
        mut maps,
        glossy,
        pixel_pitch,
        mut report,
    } = done;
    on_stage(Stage::Height);
    let t = Instant::now();
    maps.height_map = Some(height::integrate_normals(
        &maps.normal,
        &maps.valid,
        maps.width as usize,
        maps.height as usize,
        pixel_pitch,
    ));
    report.timings.height_s = t.elapsed().as_secs_f64();

    let t = Instant::now();
    report.ground_truth = load_truth(stack, &maps)?.map(|truth| evaluate::compare(&maps, &truth));
    report.timings.evaluate_s = t.elapsed().as_secs_f64();

    on_stage(Stage::Writing);
    let t = Instant::now();
    let results = stack.dir.join(RESULTS_DIR);
    let mut files = write_maps(&results, &maps, pixel_pitch)?;
    if let Some(region) = &glossy {
        // The region the correction used, for the operator to check.
        let mask: Vec<u8> = region.iter().map(|r| if *r { 255 } else { 0 }).collect();
        png_io::write(
            &results.join("glossy_region.png"),
            maps.width,
            maps.height,
            1,
            &mask,
        )?;
        files.push("glossy_region.png".to_string());
    }
    files.push(crate::results::REPORT_FILE.to_string());
    report.files = files;
    report.timings.write_s = t.elapsed().as_secs_f64();
    write_report(&results, &report)?;
    Ok(report)
}

/// Render a reconstructed stack under a new light: `out` (PNG, exposure scaled so the
/// 99.5th percentile is near white, sRGB) and the linear EXR beside it.
pub fn relight(
    dir: &Path,
    light: glam::DVec3,
    intensity: Option<f64>,
    directional: bool,
    out: &Path,
) -> Result<Vec<PathBuf>, PipelineError> {
    let image = relight_image(dir, light, intensity, directional)?;
    if let Some(parent) = out.parent() {
        std::fs::create_dir_all(parent).map_err(|error| StoreError::Write {
            path: parent.to_owned(),
            error,
        })?;
    }
    let exr = out.with_extension("exr");
    exr_io::write(&exr, &image)?;
    write_atomic_png(out, &image)?;
    Ok(vec![out.to_owned(), exr])
}

/// A linear RGB radiance image as an 8-bit sRGB PNG, white at its 99.5th percentile.
pub fn preview_png(image: &Image) -> Vec<u8> {
    preview_png_at(image, white_point(image))
}

/// A linear RGB radiance image as an 8-bit sRGB PNG, `white` mapped to white.
pub fn preview_png_at(image: &Image, white: f32) -> Vec<u8> {
    let pixels: Vec<u8> = image
        .data
        .iter()
        .map(|v| png_io::srgb8(v / white))
        .collect();
    png_io::encode(image.width, image.height, 3, &pixels)
        .expect("an RGB image of its own size encodes")
}

fn write_atomic_png(path: &Path, image: &Image) -> Result<(), StoreError> {
    reflectd_core::store::write_atomic(path, &preview_png(image))
}

/// Ground truth listed in the manifest, if any, checked against the maps' size.
fn load_truth(stack: &Stack, maps: &Maps) -> Result<Option<Truth>, PipelineError> {
    let Some(files) = &stack.manifest.ground_truth else {
        return Ok(None);
    };
    let size = (maps.width, maps.height);
    let rgb = |name: &str| -> Result<Vec<[f32; 3]>, PipelineError> {
        let path = stack.resolve(name);
        let image = exr_io::read_rgb(&path)?;
        if (image.width, image.height) != size {
            return Err(StackError::FrameSize {
                file: path,
                expected: size,
                found: (image.width, image.height),
            }
            .into());
        }
        Ok(image
            .data
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect())
    };
    let glossy = match &files.glossy_mask {
        Some(name) => {
            let path = stack.resolve(name);
            let (w, h, mask) = png_io::read_gray(&path)?;
            if (w, h) != size {
                return Err(StackError::FrameSize {
                    file: path,
                    expected: size,
                    found: (w, h),
                }
                .into());
            }
            Some(mask.iter().map(|m| *m > 127).collect())
        }
        None => None,
    };
    let scalar = |name: &Option<String>| -> Result<Option<Vec<f32>>, PipelineError> {
        name.as_ref()
            .map(|n| Ok(rgb(n)?.into_iter().map(|p| p[0]).collect()))
            .transpose()
    };
    Ok(Some(Truth {
        normal: rgb(&files.normal)?,
        albedo: rgb(&files.albedo)?,
        glossy,
        f0: scalar(&files.f0)?,
        roughness: scalar(&files.roughness)?,
    }))
}
