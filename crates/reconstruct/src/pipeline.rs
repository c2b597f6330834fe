//! The synchronous reconstruction pipeline: a capture's frames normalised as they land
//! ([`Intake`]), or a stack folder read from disk ([`reconstruct_dir`]), reconstructed by
//! the recipe's method and written as maps, previews and `report.json`. It runs on the
//! caller's rayon pool; the daemon's reconstruction pool gives it one.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::atomic::{AtomicBool, AtomicUsize};
use std::time::Instant;

use serde::Serialize;

use crate::bands::{Bands, Tiling};
use crate::evaluate::{self, Truth, TruthComparison};
use crate::fit;
use crate::loo::{self, LeaveOneOut};
use crate::methods::{self, Input, Listener, MethodReport, Unwatched};
// What a reconstruction is asked and tells, defined beside the methods that use them.
pub use crate::methods::{GlossyRegion, ModelChoice, Recipe, Stage, Timings};
use crate::model::Model;
use crate::results::{RESULTS_DIR, write_maps, write_report};
use crate::{Accumulator, Irradiance, LightFrame, Maps, ReconstructError, StackGeometry};
use crate::{correct, height};
use reflectd_core::geometry::CameraModel;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{FrameEntry, Stack, StackError};
use reflectd_core::store::metadata::Metadata;
use reflectd_core::store::{StoreError, exr_io, png_io};

pub mod parts;
mod relit;
mod tiles;
pub use relit::{
    ViewerHeader, ViewerMode, ViewerModel, relight_image, relight_mode, viewer_model, white_point,
};
pub use tiles::TiledStack;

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
    #[error(transparent)]
    Parts(#[from] parts::PartsError),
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
        let (options, _) = methods::paintings_fit::fit_options(&acc, recipe)?;
        let region = match &recipe.glossy {
            // The region `reconstruct` would correct: found from a fit with every light.
            GlossyRegion::Detect => {
                let stack_fit = fit::fit_stack(&acc, &options)?;
                correct::detect_glossy(&acc, None, &stack_fit, &options)?.map(|(region, _)| region)
            }
            given => methods::paintings_fit::glossy_region(&stack, acc.geometry(), given)?,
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

/// `report.json`.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub format: &'static str,
    /// The method's name and its own section (the fit's model, correction, ...).
    #[serde(flatten)]
    pub method: MethodReport,
    pub method_detail: &'static str,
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
    /// Where it was reconstructed in parts (`--part I/N`, then `--merge`): how many
    /// (the timings are then the parts' summed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub parts: Option<u32>,
    /// Where parts' fits ran on more than one vector instruction set, which ones (each
    /// part's file names its own). Lanes of one kind give one machine's bits; of several,
    /// the maps are not promised bit-identical to one machine's run.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub instruction_sets: Vec<String>,
    pub timings: Timings,
    pub files: Vec<String>,
    /// Present for simulated scenes (the manifest lists ground truth).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ground_truth: Option<TruthComparison>,
}

impl Report {
    /// The fit's section, where the fit made this report.
    pub fn fit(&self) -> Option<&methods::FitReport> {
        match &self.method {
            MethodReport::Fit(fit) => Some(fit),
            _ => None,
        }
    }
}

/// Reconstruct a stack folder that holds `stack.json` and its frames: in memory, or a
/// band of rows at a time where the recipe asks or the stack would not fit.
pub fn reconstruct_dir(dir: &Path, recipe: &Recipe) -> Result<Report, PipelineError> {
    let listener = &Unwatched;
    let stack = Stack::open(dir)?;
    let geometry = StackGeometry::from_manifest(&stack.manifest);
    match band_rows(&geometry, recipe) {
        Some(rows) => finish_in_bands(stack, rows, recipe, listener),
        None => {
            let (stack, acc, timings) = load_stack(dir)?;
            let done = reconstruct(&stack, &acc, recipe, timings, listener)?;
            // The responses are the bulk of the memory: gone before the maps are written.
            drop(acc);
            write_results(&stack, done, listener)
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
    listener: &dyn Listener,
) -> Result<Report, PipelineError> {
    let tiled = TiledStack::new(stack.clone(), rows);
    let done = reconstruct(&stack, &tiled, recipe, Timings::default(), listener)?;
    write_results(&stack, done, listener)
}

/// A band height that lets a stack's reconstruction fit in the memory available now, or
/// None where the whole stack fits (or the available memory is unknown). The budget is
/// three quarters of `MemAvailable`: three bands' responses (two bands, and the frames of
/// the next while it is normalised), plus what every pixel keeps for the whole frame.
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
    // In memory, the frames and their responses, while it loads (`load_stack`).
    if kept + 2 * row_bytes * cam.height as u64 <= budget {
        return None;
    }
    // Three bands' worth at once: a band's frames' rows and its responses while the visit
    // normalises it, and the next band's frames being read (`TiledStack::visit`). Too
    // little even for the kept state: the smallest bands, and let the system decide.
    let rows = budget.saturating_sub(kept) / (3 * row_bytes).max(1);
    Some((rows as u32).clamp(MIN_BAND_ROWS, cam.height))
}

/// Bands are at least this tall: each costs a read of every frame's header and blocks.
const MIN_BAND_ROWS: u32 = 16;

/// A frame read for normalising: its light's index, its radiance (rows of it, in bands)
/// and its white-board frame where it has one.
type ReadFrame = (usize, Image, Option<Image>);

/// Normalise frames read from disk into `acc`, in one pass ([`Accumulator::add_frames`]).
fn add_read_frames(acc: &mut Accumulator, read: &[ReadFrame]) -> Result<(), ReconstructError> {
    let frames: Vec<LightFrame<'_>> = read
        .iter()
        .map(|(index, frame, flat_field)| LightFrame {
            index: *index,
            frame,
            flat_field: flat_field.as_ref(),
        })
        .collect();
    acc.add_frames(&frames)
}

/// Frames [`load_stack`] reads at once, each on a thread of its own.
const READERS: usize = 2;

/// Open a stack folder and normalise every frame into an accumulator, ready to fit.
/// Frames are read [`READERS`] at a time on threads of their own, then normalised in one
/// pass over the responses: a pass for every few frames as they came read and wrote
/// every pixel's responses once a pass (measured at paper size, four frames a pass: the
/// load 0.44-0.49 s against 0.33-0.41 in one). So the stack is held twice over while it
/// loads ([`band_rows_within`] counts it so). `read_s` is the readers' time, summed. The
/// order frames arrive in changes nothing: each is normalised into its own light's place.
pub fn load_stack(dir: &Path) -> Result<(Stack, Accumulator, Timings), PipelineError> {
    let stack = Stack::open(dir)?;
    let mut acc = Accumulator::new(StackGeometry::from_manifest(&stack.manifest))?;
    let mut timings = Timings::default();
    let cam = acc.geometry().camera;
    let entries = &stack.manifest.frames;
    // The next frame to read, and whether a read failed (the readers then stop).
    let next = AtomicUsize::new(0);
    let failed = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let (frames, arrived) = std::sync::mpsc::sync_channel(READERS);
        let readers: Vec<_> = (0..READERS)
            .map(|_| {
                let (frames, next, failed, stack) = (frames.clone(), &next, &failed, &stack);
                scope.spawn(move || {
                    let mut read_s = 0.0;
                    loop {
                        let index = next.fetch_add(1, Relaxed);
                        if index >= entries.len() || failed.load(Relaxed) {
                            break;
                        }
                        let t = Instant::now();
                        let frame = read_entry(stack, &entries[index], &cam, 0..cam.height);
                        read_s += t.elapsed().as_secs_f64();
                        if frame.is_err() {
                            failed.store(true, Relaxed);
                        }
                        // Gone: the load stopped.
                        if frames.send((index, frame)).is_err() {
                            break;
                        }
                    }
                    read_s
                })
            })
            .collect();
        drop(frames);
        let mut waiting = Vec::with_capacity(entries.len());
        let mut first_error = None;
        for (index, frame) in arrived {
            match frame {
                // The first in the manifest's order of those that failed, as one reader
                // would have reported.
                Err(e) => {
                    if first_error.as_ref().is_none_or(|(i, _)| index < *i) {
                        first_error = Some((index, e));
                    }
                }
                Ok((frame, flat)) if first_error.is_none() => waiting.push((index, frame, flat)),
                Ok(_) => {}
            }
        }
        if let Some((_, e)) = first_error {
            return Err(e.into());
        }
        let t = Instant::now();
        add_read_frames(&mut acc, &waiting)?;
        timings.normalise_s = t.elapsed().as_secs_f64();
        timings.read_s = readers.into_iter().map(|r| r.join().unwrap_or(0.0)).sum();
        Ok::<(), PipelineError>(())
    })?;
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
    pub fn finish(self, listener: &dyn Listener) -> Result<Report, PipelineError> {
        let stack = Stack::open(&self.dir)?;
        match self.held {
            Held::OnDisk { band_rows } => finish_in_bands(stack, band_rows, &self.recipe, listener),
            Held::InMemory(acc, timings) => {
                let done = reconstruct(&stack, &*acc, &self.recipe, timings, listener)?;
                // The responses are the bulk of the memory: gone before the maps are written.
                drop(acc);
                write_results(&stack, done, listener)
            }
        }
    }
}

/// Rows `rows` of a manifest entry's frame, and of its white-board frame where it has one.
pub(crate) fn read_entry(
    stack: &Stack,
    entry: &FrameEntry,
    cam: &CameraModel,
    rows: Range<u32>,
) -> Result<(Image, Option<Image>), StackError> {
    let frame = read_frame(stack, &entry.image, cam, rows.clone())?;
    let flat = match &entry.flat_field {
        Some(name) => Some(read_frame(stack, name, cam, rows)?),
        None => None,
    };
    Ok((frame, flat))
}

/// Read rows `rows` of a frame (all of them: the whole frame), checked against the
/// camera and for non-finite values.
pub(crate) fn read_frame(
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

/// What a reconstruction made, before it is written: the maps, the region the correction
/// used, and the report so far (no height, files or ground truth yet). The stack's
/// responses are no longer needed: a caller holding them can drop them first.
struct Reconstruction {
    maps: Maps,
    masks: Vec<(&'static str, Vec<bool>)>,
    images: Vec<(&'static str, Vec<[f32; 3]>)>,
    pixel_pitch: (f64, f64),
    report: Report,
}

/// Run the recipe's method on the stack.
fn reconstruct(
    stack: &Stack,
    bands: &dyn Bands,
    recipe: &Recipe,
    mut timings: Timings,
    listener: &dyn Listener,
) -> Result<Reconstruction, PipelineError> {
    let method = recipe.method;
    method.check(bands.geometry().lights.len())?;
    let input = Input {
        stack,
        bands,
        recipe,
        listener,
    };
    let out = method.reconstruct(&input, &mut timings)?;
    let tiling = bands.tiling();
    if let Some(t) = &tiling {
        timings.read_s += t.read_s;
        timings.normalise_s += t.normalise_s;
    }
    Ok(assemble(out, bands, tiling, timings))
}

/// A method's output as a reconstruction with its report.
fn assemble(
    out: methods::Output,
    bands: &dyn Bands,
    tiling: Option<Tiling>,
    timings: Timings,
) -> Reconstruction {
    let maps = out.maps;
    let valid = maps.valid.iter().filter(|v| **v).count();
    let used: usize = maps.lights_used.iter().map(|n| *n as usize).sum();
    let report = Report {
        format: "reflectd-report/1",
        method: out.report,
        method_detail: out.detail,
        width: maps.width,
        height: maps.height,
        lights: bands.geometry().lights.len(),
        irradiance: bands.irradiance(),
        valid_pixels: valid,
        mean_lights_used: used as f64 / valid.max(1) as f64,
        threads: rayon::current_num_threads(),
        tiling,
        parts: None,
        instruction_sets: Vec::new(),
        timings,
        files: Vec::new(),
        ground_truth: None,
    };
    Reconstruction {
        maps,
        masks: out.masks,
        images: out.images,
        pixel_pitch: bands.geometry().pixel_pitch(),
        report,
    }
}

/// Integrate the height map, compare with ground truth where the stack has it, and write
/// every map, preview and `report.json`.
fn write_results(
    stack: &Stack,
    done: Reconstruction,
    listener: &dyn Listener,
) -> Result<Report, PipelineError> {
    let Reconstruction {
        mut maps,
        masks,
        images,
        pixel_pitch,
        mut report,
    } = done;
    listener.stage(Stage::Height);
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

    listener.stage(Stage::Writing);
    let t = Instant::now();
    let results = stack.dir.join(RESULTS_DIR);
    let parameters = serde_json::json!({
        "detail": report.method_detail,
        "report": &report.method,
    });
    let metadata = Metadata::of_stack(&stack.manifest, report.method.name(), &parameters);
    let mut files = write_maps(&results, &maps, pixel_pitch, &metadata)?;
    for (name, mask) in &masks {
        let pixels: Vec<u8> = mask.iter().map(|m| if *m { 255 } else { 0 }).collect();
        let file = format!("{name}.png");
        png_io::write_described(
            &results.join(&file),
            maps.width,
            maps.height,
            1,
            &pixels,
            Some(&metadata),
        )?;
        files.push(file);
    }
    for (name, image) in &images {
        files.extend(crate::results::write_colour_map(
            &results,
            name,
            maps.width,
            maps.height,
            image,
            &metadata,
        )?);
    }
    files.extend(write_light_files(stack, &results)?);
    files.extend(report.method.files().iter().cloned());
    files.push(crate::results::REPORT_FILE.to_string());
    report.files = files;
    report.timings.write_s = t.elapsed().as_secs_f64();
    write_report(&results, &report)?;
    Ok(report)
}

/// Every reconstruction's light positions as RTIBuilder's `.lp` and relight's `.dome`
/// (`results/lights.lp`, `lights.dome`), so the session opens in the tools labs already
/// use; the image names are the frames', from `results/`. (The lights need a camera
/// with image axes and frames, which every stack that reconstructs has; one without
/// gets no files, and the report's list says so.)
fn write_light_files(stack: &Stack, results: &Path) -> Result<Vec<String>, PipelineError> {
    use crate::export::lights;
    let Ok((mut entries, image_width_mm)) = lights::lights(&stack.manifest) else {
        return Ok(Vec::new());
    };
    for entry in &mut entries {
        entry.image = format!("../{}", entry.image);
    }
    let label = stack
        .dir
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("stack");
    let files = [
        ("lights.lp", lights::lp_text(&entries)),
        (
            "lights.dome",
            lights::dome_json(&entries, image_width_mm, label),
        ),
    ];
    for (name, text) in &files {
        reflectd_core::store::write_atomic(&results.join(name), text.as_bytes())?;
    }
    Ok(files.iter().map(|(name, _)| name.to_string()).collect())
}

/// Render a reconstructed stack under a new light (a position, or with the flag a
/// direction; none for the raking mode, which places its own) in an enhancement mode:
/// `out` (PNG, exposure scaled so the 99.5th percentile is near white, sRGB) and the
/// linear EXR beside it.
pub fn relight(
    dir: &Path,
    light: Option<(glam::DVec3, bool)>,
    intensity: Option<f64>,
    mode: &crate::enhance::Mode,
    out: &Path,
) -> Result<Vec<PathBuf>, PipelineError> {
    let image = relight_mode(dir, light, intensity, mode)?;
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
        Some(name) => Some(crate::results::read_mask(&stack.resolve(name), size)?),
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
