//! The fit made in parts, for a cluster (`reflectd reconstruct DIR --part I/N`, then
//! `--merge`): part I of N fits its own band of rows, and the §5.3 correction, which is
//! global, splits the work into phases that each need every part's previous one.
//!
//! | phase | each part, on its own rows | needs of the whole frame |
//! |---|---|---|
//! | `fit` | the per-pixel fit and each pixel's highlight | the model choice (the same sample every part draws) |
//! | `detect` | the glossy-region verdicts (one pixel of each 2 x 2 block) | every part's fits: the seeds and their common lobe |
//! | `refit` | the region's pixels refitted with the pooled lobe | every part's verdicts: the region, its pooled lobe |
//!
//! A recipe without the correction has only `fit`; with a mask, `fit` and `refit`. Running
//! the same `--part I/N` again does that part's next phase once every part has finished
//! the one before (so one array job per phase is all a scheduler needs); `--merge`
//! assembles the maps once every part has finished every phase, and they are the maps a
//! single run makes, bit for bit: every step is the one [`super::reconstruct_dir`] runs,
//! on the same pixels, and a pixel's fit does not depend on which others share its band.
//! The steps of the whole frame are done by every part alike (they are small: a sample
//! of pixels, the seeds' lobe, the region's pooled lobe), each reading the pixels they
//! need from the stack; a part's own rows are read in bands as a single run reads them.
//!
//! Each phase of each part leaves one file, `DIR/parts/<phase>-<I>-of-<N>.part`, written
//! atomically: a line of JSON ([`Header`]: the part, its rows, the recipe, the phase's
//! findings and time), then the phase's per-pixel records, little-endian, in frame order
//! (see [`write_fit`], [`write_verdict`]). A part's files are checked against the recipe
//! and the stack before they are used, so parts of another recipe never mix.

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use glam::DVec3;
use serde::{Deserialize, Serialize};

use super::{PipelineError, Reconstruction, assemble, band_rows, write_results};
use super::{Report, TiledStack};
use crate::StackGeometry;
use crate::bands::Bands;
use crate::correct::{self, Correction, Detection, Highlight};
use crate::fit::{self, ModelSelection, PixelFit, StackFit};
use crate::methods::paintings_fit::{self, FitSummary, PaintingsFit};
use crate::methods::{GlossyRegion, Method, Recipe, Timings, Unwatched};
use crate::model::Model;
use reflectd_core::store::manifest::Stack;
use reflectd_core::store::{StoreError, write_atomic};

/// The folder of a stack that holds its parts' files.
pub const PARTS_DIR: &str = "parts";
const FORMAT: &str = "reflectd-part/2";

/// Part `index` (from 1) of `count`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Part {
    pub index: u32,
    pub count: u32,
}

impl FromStr for Part {
    type Err = String;

    fn from_str(s: &str) -> Result<Part, String> {
        let bad = || format!("{s:?} is not a part: give I/N, 1 <= I <= N (e.g. 3/8)");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse::<u32>().map_err(|_| bad())?,
            n.trim().parse::<u32>().map_err(|_| bad())?,
        );
        if index == 0 || index > count {
            return Err(bad());
        }
        Ok(Part { index, count })
    }
}

impl std::fmt::Display for Part {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Part {
    /// The frame rows of this part: the height split as evenly as rows allow.
    pub fn rows(&self, height: u32) -> Range<u32> {
        let at = |k: u32| (k as u64 * height as u64 / self.count as u64) as u32;
        at(self.index - 1)..at(self.index)
    }
}

/// Parts 1 to `count` of `count`.
fn all_parts(count: u32) -> impl Iterator<Item = Part> {
    (1..=count).map(move |index| Part { index, count })
}

/// A phase of a reconstruction in parts (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Phase {
    Fit,
    Detect,
    Refit,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Fit => "fit",
            Phase::Detect => "detect",
            Phase::Refit => "refit",
        }
    }

    /// The phases a recipe needs, in order.
    fn of(recipe: &Recipe) -> &'static [Phase] {
        match recipe.glossy {
            GlossyRegion::None => &[Phase::Fit],
            GlossyRegion::Mask(_) => &[Phase::Fit, Phase::Refit],
            GlossyRegion::Detect => &[Phase::Fit, Phase::Detect, Phase::Refit],
        }
    }
}

impl std::fmt::Display for Phase {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why a part could not run, or the parts could not be merged.
#[derive(Debug, thiserror::Error)]
pub enum PartsError {
    #[error(
        "reconstruction in parts runs the paintings fit (`--method fit`), not `{0}`: reconstruct this stack on one machine"
    )]
    Method(&'static str),
    #[error(
        "phase `{phase}` is not finished by part(s) {} of {count} (no {}): run their `--part I/{count}` first, then this again",
        list(missing), missing_file.display()
    )]
    Waiting {
        phase: Phase,
        count: u32,
        missing: Vec<u32>,
        missing_file: PathBuf,
    },
    #[error("{} has no parts' files (run `reconstruct DIR --part I/N` for every part first)", dir.display())]
    NoParts { dir: PathBuf },
    #[error(
        "{} holds parts of different counts ({}): remove those of the run you do not want",
        dir.display(), list(counts)
    )]
    MixedCounts { dir: PathBuf, counts: Vec<u32> },
    #[error(
        "{} was made by another reconstruction ({found}; this one is {expected}): remove {} to start the parts again",
        file.display(), file.parent().map_or(Path::new("parts"), |p| p).display()
    )]
    Mismatch {
        file: PathBuf,
        found: String,
        expected: String,
    },
    #[error("{} is not a part's file: {reason} (remove it and run its part's phase again)", file.display())]
    Corrupt { file: PathBuf, reason: String },
    #[error(
        "parts {first} and {other} found different {what} from the same data (different builds or CPUs?): rerun the phase on alike machines"
    )]
    Disagree {
        what: &'static str,
        first: u32,
        other: u32,
    },
}

fn list(parts: &[u32]) -> String {
    let names: Vec<String> = parts.iter().map(u32::to_string).collect();
    names.join(", ")
}

/// What a `--part I/N` run did.
#[derive(Clone, Debug, PartialEq)]
pub enum PartStep {
    /// It ran this phase for its rows; the next (if any) once every part has done it.
    Ran { phase: Phase, next: Option<Phase> },
    /// The part had finished every phase already: `--merge` is left.
    Finished,
}

/// A part's file's first line.
#[derive(Clone, Debug, Serialize, Deserialize)]
struct Header {
    format: String,
    phase: Phase,
    part: u32,
    parts: u32,
    rows: [u32; 2],
    /// What makes the maps (method, model, region, solver) and the stack's size: parts
    /// of another reconstruction are refused.
    recipe: String,
    /// The vector instruction set the part's fit ran on.
    instruction_set: String,
    /// The phase's wall time in this part, and of it the reading and normalising.
    seconds: f64,
    read_s: f64,
    normalise_s: f64,
    /// The model fitted (fit; later phases repeat it).
    model: Model,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    model_selection: Option<ModelSelection>,
    /// detect: the seeds' common lobe (None: no varnish found).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    lobe: Option<Correction>,
    /// refit: the pooled lobe applied (None: no correction, the fits are the fit phase's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    correction: Option<Correction>,
    /// Records after the header.
    records: usize,
}

/// The recipe and stack as the headers record them.
fn recipe_key(recipe: &Recipe, geometry: &StackGeometry) -> String {
    let cam = &geometry.camera;
    format!(
        "method {}, model {:?}, glossy region {:?}, solver {:?}; {} x {} pixels, {} lights",
        recipe.method.name(),
        recipe.model,
        recipe.glossy,
        recipe.solver,
        cam.width,
        cam.height,
        geometry.lights.len()
    )
}

fn part_file(dir: &Path, phase: Phase, part: Part) -> PathBuf {
    dir.join(PARTS_DIR)
        .join(format!("{}-{}-of-{}.part", phase, part.index, part.count))
}

/// The stack and what the parts of its reconstruction share.
struct Job {
    stack: Stack,
    geometry: StackGeometry,
    recipe: Recipe,
    key: String,
    /// Rows per band where a stack is read from disk.
    band_rows: u32,
}

impl Job {
    fn open(dir: &Path, recipe: &Recipe) -> Result<Job, PipelineError> {
        if recipe.method.name() != PaintingsFit.name() {
            return Err(PartsError::Method(recipe.method.name()).into());
        }
        let stack = Stack::open(dir)?;
        let geometry = StackGeometry::from_manifest(&stack.manifest);
        recipe.method.check(geometry.lights.len())?;
        let height = geometry.camera.height;
        Ok(Job {
            key: recipe_key(recipe, &geometry),
            band_rows: band_rows(&geometry, recipe).unwrap_or(height).max(1),
            stack,
            geometry,
            recipe: recipe.clone(),
        })
    }

    /// The whole frame, read in bands (the steps of the whole frame gather from it).
    fn whole(&self) -> TiledStack {
        TiledStack::new(self.stack.clone(), self.band_rows)
    }

    /// A part's rows alone.
    fn own(&self, part: Part) -> TiledStack {
        let rows = part.rows(self.geometry.camera.height);
        TiledStack::rows(self.stack.clone(), self.band_rows, rows)
    }

    fn pixels(&self, part: Part) -> Range<usize> {
        let rows = part.rows(self.geometry.camera.height);
        let w = self.geometry.camera.width as usize;
        rows.start as usize * w..rows.end as usize * w
    }

    fn header(&self, phase: Phase, part: Part, model: Model) -> Header {
        let rows = part.rows(self.geometry.camera.height);
        Header {
            format: FORMAT.into(),
            phase,
            part: part.index,
            parts: part.count,
            rows: [rows.start, rows.end],
            recipe: self.key.clone(),
            instruction_set: crate::kernel::simd::instruction_set().name.into(),
            seconds: 0.0,
            read_s: 0.0,
            normalise_s: 0.0,
            model,
            model_selection: None,
            lobe: None,
            correction: None,
            records: 0,
        }
    }

    /// Check a part's header against this job.
    fn check(
        &self,
        header: Header,
        phase: Phase,
        part: Part,
        file: &Path,
    ) -> Result<Header, PartsError> {
        let rows = part.rows(self.geometry.camera.height);
        if header.format != FORMAT
            || header.phase != phase
            || (header.part, header.parts) != (part.index, part.count)
            || header.rows != [rows.start, rows.end]
        {
            return Err(PartsError::Corrupt {
                file: file.to_owned(),
                reason: format!(
                    "its header is {} {} part {}/{} of rows {:?}, not {FORMAT} {phase} part {part} of rows {rows:?}",
                    header.format, header.phase, header.part, header.parts, header.rows
                ),
            });
        }
        if header.recipe != self.key {
            return Err(PartsError::Mismatch {
                file: file.to_owned(),
                found: header.recipe,
                expected: self.key.clone(),
            });
        }
        Ok(header)
    }

    /// A part's file of `phase` (None where it does not exist), its header checked
    /// against this job: the header and the records after it; with `header_only`, no
    /// records (only the first line is read).
    fn read(
        &self,
        phase: Phase,
        part: Part,
        header_only: bool,
    ) -> Result<Option<(Header, Vec<u8>)>, PipelineError> {
        use std::io::{BufRead, Read};
        let file = part_file(&self.stack.dir, phase, part);
        let read_error = |error| StoreError::Read {
            path: file.clone(),
            error,
        };
        let mut reader = match std::fs::File::open(&file) {
            Ok(f) => std::io::BufReader::new(f),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(error) => return Err(read_error(error).into()),
        };
        let mut line = Vec::new();
        reader.read_until(b'\n', &mut line).map_err(read_error)?;
        if line.pop() != Some(b'\n') {
            return Err(PartsError::Corrupt {
                file,
                reason: "no header line".into(),
            }
            .into());
        }
        let header: Header = serde_json::from_slice(&line).map_err(|e| PartsError::Corrupt {
            file: file.clone(),
            reason: format!("its header does not read: {e}"),
        })?;
        let header = self.check(header, phase, part, &file)?;
        let mut records = Vec::new();
        if !header_only {
            reader.read_to_end(&mut records).map_err(read_error)?;
        }
        Ok(Some((header, records)))
    }

    /// An error naming the parts that have not finished `phase`, if any.
    fn require(&self, phase: Phase, count: u32) -> Result<(), PartsError> {
        let missing: Vec<Part> = all_parts(count)
            .filter(|p| !part_file(&self.stack.dir, phase, *p).exists())
            .collect();
        match missing.first() {
            Some(first) => Err(PartsError::Waiting {
                phase,
                count,
                missing: missing.iter().map(|p| p.index).collect(),
                missing_file: part_file(&self.stack.dir, phase, *first),
            }),
            None => Ok(()),
        }
    }

    /// Every part's file of `phase`, in part order (see [`Job::read`]); an error naming
    /// the parts missing.
    fn read_all(
        &self,
        phase: Phase,
        count: u32,
        header_only: bool,
    ) -> Result<Vec<(Header, Vec<u8>)>, PipelineError> {
        self.require(phase, count)?;
        let mut found = Vec::new();
        for part in all_parts(count) {
            // Gone since `require` looked: the same error.
            let Some(file) = self.read(phase, part, header_only)? else {
                self.require(phase, count)?;
                continue;
            };
            found.push(file);
        }
        Ok(found)
    }

    fn write(&self, header: &Header, records: &[u8]) -> Result<(), PipelineError> {
        let file = part_file(
            &self.stack.dir,
            header.phase,
            Part {
                index: header.part,
                count: header.parts,
            },
        );
        let parent = file.parent().expect("a part's file is in the parts folder");
        std::fs::create_dir_all(parent).map_err(|error| StoreError::Write {
            path: parent.to_owned(),
            error,
        })?;
        let mut bytes = serde_json::to_vec(header).expect("a header serialises");
        bytes.push(b'\n');
        bytes.extend_from_slice(records);
        write_atomic(&file, &bytes)?;
        Ok(())
    }

    /// The whole frame's fits from every part's `fit` file.
    fn load_fits(&self, count: u32) -> Result<FrameFits, PipelineError> {
        let files = self.read_all(Phase::Fit, count, false)?;
        let total = self.geometry.camera.pixel_count();
        let mut fits = Vec::with_capacity(total);
        let mut headers = Vec::new();
        for (k, (header, records)) in files.into_iter().enumerate() {
            let part = Part {
                index: k as u32 + 1,
                count,
            };
            let file = part_file(&self.stack.dir, Phase::Fit, part);
            let mut r = Reader::new(&records, &file);
            for _ in 0..self.pixels(part).len() {
                fits.push(r.fit()?);
            }
            r.end()?;
            headers.push(header);
        }
        agree(&headers, "models", |h| h.model)?;
        let fit = StackFit {
            fits,
            model: headers[0].model,
        };
        Ok(FrameFits { fit, headers })
    }

    /// The varnished region and how it was found: read from the recipe's mask, or from
    /// every part's verdicts (None: the seeds found no varnish).
    fn region(
        &self,
        count: u32,
        fit: &StackFit,
    ) -> Result<(Option<Vec<bool>>, Option<Detection>), PipelineError> {
        if let GlossyRegion::Mask(_) = &self.recipe.glossy {
            let region =
                paintings_fit::glossy_region(&self.stack, &self.geometry, &self.recipe.glossy)?;
            return Ok((region, None));
        }
        let files = self.read_all(Phase::Detect, count, false)?;
        let headers: Vec<Header> = files.iter().map(|(h, _)| h.clone()).collect();
        agree(&headers, "varnish lobes", |h| h.lobe.clone())?;
        let Some(lobe) = headers[0].lobe.clone() else {
            return Ok((None, None));
        };
        let cam = &self.geometry.camera;
        let tested = correct::tested_pixels(
            cam.width as usize,
            cam.height as usize,
            0..cam.pixel_count(),
        );
        let mut verdicts = Vec::with_capacity(tested.len());
        for (k, (_, records)) in files.iter().enumerate() {
            let part = Part {
                index: k as u32 + 1,
                count,
            };
            let file = part_file(&self.stack.dir, Phase::Detect, part);
            let mut r = Reader::new(records, &file);
            let own =
                correct::tested_pixels(cam.width as usize, cam.height as usize, self.pixels(part));
            for _ in 0..own.len() {
                verdicts.push(r.verdict()?);
            }
            r.end()?;
        }
        let seeds = correct::glossy_seeds(fit);
        let (region, detection) =
            correct::region_from_verdicts(&seeds, &lobe, &tested, &verdicts, cam.width, cam.height);
        Ok((Some(region), Some(detection)))
    }

    /// Run `phase` for `part`: its file.
    fn run(&self, phase: Phase, part: Part) -> Result<(), PipelineError> {
        let t = Instant::now();
        let own = self.own(part);
        let pixels = self.pixels(part);
        let mut records = Vec::new();
        let mut header = match phase {
            Phase::Fit => {
                // A mask is checked before the fit, as a single run checks it.
                paintings_fit::glossy_region(&self.stack, &self.geometry, &self.recipe.glossy)?;
                let (options, selection) = paintings_fit::fit_options(&self.whole(), &self.recipe)?;
                let stack_fit = fit::fit_stack(&own, &options)?;
                for f in &stack_fit.fits {
                    write_fit(&mut records, f.as_ref());
                }
                let mut header = self.header(phase, part, options.model);
                header.model_selection = selection;
                header.records = stack_fit.fits.len();
                header
            }
            Phase::Detect => {
                let FrameFits { fit, .. } = self.load_fits(part.count)?;
                let options = paintings_fit::options_for(&own, &self.recipe, fit.model);
                let seeds = correct::glossy_seeds(&fit);
                let lobe = correct::seed_lobe(&self.whole(), None, &fit, &seeds, &options)?;
                let mut header = self.header(phase, part, fit.model);
                if let Some(lobe) = &lobe {
                    let cam = &self.geometry.camera;
                    let tested =
                        correct::tested_pixels(cam.width as usize, cam.height as usize, pixels);
                    let verdicts = correct::glossy_verdicts(&own, &fit, lobe, &tested, &options)?;
                    for v in &verdicts {
                        write_verdict(&mut records, *v);
                    }
                    header.records = verdicts.len();
                }
                header.lobe = lobe;
                header
            }
            Phase::Refit => {
                let FrameFits { mut fit, .. } = self.load_fits(part.count)?;
                let options = paintings_fit::options_for(&own, &self.recipe, fit.model);
                let (region, detection) = self.region(part.count, &fit)?;
                let mut header = self.header(phase, part, fit.model);
                if let Some(region) = &region {
                    let start = detection.as_ref().map(|d| [d.f0, d.sigma]);
                    let correction =
                        correct::joint(&self.whole(), None, &fit, region, &options, start)?;
                    if let Some(c) = &correction {
                        correct::apply(&own, &mut fit, region, c, &options)?;
                        for f in &fit.fits[pixels.clone()] {
                            write_fit(&mut records, f.as_ref());
                        }
                        header.records = pixels.len();
                    }
                    header.correction = correction;
                }
                header
            }
        };
        header.seconds = t.elapsed().as_secs_f64();
        if let Some(tiling) = own.tiling() {
            header.read_s = tiling.read_s;
            header.normalise_s = tiling.normalise_s;
        }
        self.write(&header, &records)
    }
}

/// The whole frame's free fits (the `fit` phase's), from every part.
struct FrameFits {
    fit: StackFit,
    /// The parts' `fit` headers, in part order.
    headers: Vec<Header>,
}

/// Every header's `what` the same (each part computes the whole frame's steps alike).
fn agree<T: PartialEq>(
    headers: &[Header],
    what: &'static str,
    value: impl Fn(&Header) -> T,
) -> Result<(), PartsError> {
    let first = value(&headers[0]);
    match headers.iter().find(|h| value(h) != first) {
        Some(other) => Err(PartsError::Disagree {
            what,
            first: headers[0].part,
            other: other.part,
        }),
        None => Ok(()),
    }
}

/// Run part `part`'s next phase of the reconstruction of the stack in `dir`.
pub fn run_part(dir: &Path, recipe: &Recipe, part: Part) -> Result<PartStep, PipelineError> {
    let job = Job::open(dir, recipe)?;
    let phases = Phase::of(recipe);
    for (k, &phase) in phases.iter().enumerate() {
        if job.read(phase, part, true)?.is_some() {
            continue;
        }
        if k > 0 {
            // Every part's previous phase first: this one needs them all.
            job.require(phases[k - 1], part.count)?;
        }
        job.run(phase, part)?;
        return Ok(PartStep::Ran {
            phase,
            next: phases.get(k + 1).copied(),
        });
    }
    Ok(PartStep::Finished)
}

/// The part count of the parts' files in `dir`.
fn part_count(dir: &Path) -> Result<u32, PipelineError> {
    let parts = dir.join(PARTS_DIR);
    let mut counts: Vec<u32> = match std::fs::read_dir(&parts) {
        Ok(entries) => entries
            .flatten()
            .filter_map(|e| {
                let name = e.file_name().into_string().ok()?;
                let stem = name.strip_suffix(".part")?;
                stem.rsplit_once("-of-")?.1.parse().ok()
            })
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(error) => return Err(StoreError::Read { path: parts, error }.into()),
    };
    counts.sort_unstable();
    counts.dedup();
    match counts[..] {
        [] => Err(PartsError::NoParts { dir: parts }.into()),
        [count] => Ok(count),
        _ => Err(PartsError::MixedCounts { dir: parts, counts }.into()),
    }
}

/// Assemble the maps of a reconstruction made in parts once every part has finished every
/// phase, and write them as a single run does (`results/`); an error naming the parts
/// missing otherwise.
pub fn merge(dir: &Path, recipe: &Recipe) -> Result<Report, PipelineError> {
    let job = Job::open(dir, recipe)?;
    let count = part_count(dir)?;
    let phases = Phase::of(recipe);
    // In phase order, so a missing part's error names the first phase left.
    let mut headers = Vec::new();
    for &phase in phases {
        let files = job.read_all(phase, count, true)?;
        headers.push(files.into_iter().map(|(h, _)| h).collect::<Vec<_>>());
    }
    let FrameFits {
        fit: mut stack_fit,
        headers: fit_headers,
    } = job.load_fits(count)?;
    let summary = FitSummary::of(&stack_fit);
    let options = paintings_fit::options_for(&job.whole(), recipe, stack_fit.model);
    let (region, detection, correction) = if phases.contains(&Phase::Refit) {
        let (region, detection) = job.region(count, &stack_fit)?;
        let files = job.read_all(Phase::Refit, count, false)?;
        let refit_headers: Vec<Header> = files.iter().map(|(h, _)| h.clone()).collect();
        agree(&refit_headers, "pooled lobes", |h| h.correction.clone())?;
        let correction = refit_headers[0].correction.clone();
        if correction.is_some() {
            let mut fits = Vec::with_capacity(stack_fit.fits.len());
            for (k, (_, records)) in files.iter().enumerate() {
                let part = Part {
                    index: k as u32 + 1,
                    count,
                };
                let file = part_file(dir, Phase::Refit, part);
                let mut r = Reader::new(records, &file);
                for _ in 0..job.pixels(part).len() {
                    fits.push(r.fit()?);
                }
                r.end()?;
            }
            stack_fit.fits = fits;
        }
        (region, detection, correction)
    } else {
        (None, None, None)
    };
    let out = paintings_fit::output(
        &job.geometry,
        &stack_fit,
        &options,
        fit_headers[0].model_selection.clone(),
        summary,
        region,
        correction,
        detection,
    );
    drop(stack_fit);
    // The parts' times, summed: the work the cluster did.
    let sum = |phase: Phase, value: fn(&Header) -> f64| -> f64 {
        phases
            .iter()
            .position(|p| *p == phase)
            .map_or(0.0, |k| headers[k].iter().map(value).sum())
    };
    let timings = Timings {
        read_s: phases.iter().map(|p| sum(*p, |h| h.read_s)).sum(),
        normalise_s: phases.iter().map(|p| sum(*p, |h| h.normalise_s)).sum(),
        fit_s: sum(Phase::Fit, |h| h.seconds),
        detection_s: sum(Phase::Detect, |h| h.seconds),
        correction_s: sum(Phase::Refit, |h| h.seconds),
        ..Timings::default()
    };
    let whole = job.whole();
    let mut done: Reconstruction = assemble(out, &whole, None, timings);
    done.report.parts = Some(count);
    // Said, not refused: a cluster's nodes are often of several kinds.
    let mut sets: Vec<String> = headers
        .iter()
        .flatten()
        .map(|h| h.instruction_set.clone())
        .collect();
    sets.sort();
    sets.dedup();
    if sets.len() > 1 {
        done.report.instruction_sets = sets;
    }
    write_results(&job.stack, done, &Unwatched)
}

// Records: little-endian, in frame order.

/// A pixel's fit: a byte (0 none, 1 fitted), then its normal, albedo, F0, σ and cost as
/// f64, the lights used as a u128 mask, the evaluations as a u64, and its highlight's
/// peak and share as f32.
fn write_fit(out: &mut Vec<u8>, fit: Option<&PixelFit>) {
    let Some(f) = fit else {
        out.push(0);
        return;
    };
    out.push(1);
    for v in [f.normal.x, f.normal.y, f.normal.z]
        .into_iter()
        .chain(f.albedo)
        .chain([f.f0, f.sigma, f.cost])
    {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&f.mask.to_le_bytes());
    out.extend_from_slice(&(f.evals as u64).to_le_bytes());
    out.extend_from_slice(&f.highlight.peak.to_le_bytes());
    out.extend_from_slice(&f.highlight.share.to_le_bytes());
}

/// A tested pixel's verdict: 0 not fitted, 1 not varnish, 2 varnish.
fn write_verdict(out: &mut Vec<u8>, verdict: Option<bool>) {
    out.push(match verdict {
        None => 0,
        Some(false) => 1,
        Some(true) => 2,
    });
}

/// Records read back, every short or odd byte an error naming the file.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
    file: &'a Path,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], file: &'a Path) -> Reader<'a> {
        Reader { bytes, at: 0, file }
    }

    fn corrupt(&self, reason: String) -> PartsError {
        PartsError::Corrupt {
            file: self.file.to_owned(),
            reason,
        }
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N], PartsError> {
        let bytes = self
            .bytes
            .get(self.at..self.at + N)
            .ok_or_else(|| self.corrupt(format!("its records end early, at byte {}", self.at)))?;
        self.at += N;
        Ok(bytes.try_into().expect("N bytes"))
    }

    fn tag(&mut self, most: u8) -> Result<u8, PartsError> {
        let [tag] = self.take::<1>()?;
        if tag > most {
            return Err(self.corrupt(format!("byte {} is {tag}, not a record's tag", self.at - 1)));
        }
        Ok(tag)
    }

    fn f64(&mut self) -> Result<f64, PartsError> {
        Ok(f64::from_le_bytes(self.take()?))
    }

    fn f32(&mut self) -> Result<f32, PartsError> {
        Ok(f32::from_le_bytes(self.take()?))
    }

    fn fit(&mut self) -> Result<Option<PixelFit>, PartsError> {
        if self.tag(1)? == 0 {
            return Ok(None);
        }
        let normal = DVec3::new(self.f64()?, self.f64()?, self.f64()?);
        let albedo = [self.f64()?, self.f64()?, self.f64()?];
        let (f0, sigma, cost) = (self.f64()?, self.f64()?, self.f64()?);
        let mask = u128::from_le_bytes(self.take()?);
        let evals = u64::from_le_bytes(self.take()?) as usize;
        let highlight = Highlight {
            peak: self.f32()?,
            share: self.f32()?,
        };
        Ok(Some(PixelFit {
            normal,
            albedo,
            f0,
            sigma,
            cost,
            mask,
            evals,
            highlight,
        }))
    }

    fn verdict(&mut self) -> Result<Option<bool>, PartsError> {
        Ok(match self.tag(2)? {
            0 => None,
            tag => Some(tag == 2),
        })
    }

    fn end(&self) -> Result<(), PartsError> {
        if self.at != self.bytes.len() {
            return Err(self.corrupt(format!(
                "{} bytes after its last record",
                self.bytes.len() - self.at
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_split_the_rows_evenly_and_cover_them_once() {
        for (height, count) in [(7u32, 3u32), (4000, 7), (5, 5), (3, 8)] {
            let mut next = 0;
            for index in 1..=count {
                let rows = Part { index, count }.rows(height);
                assert_eq!(rows.start, next);
                assert!(rows.len() as u32 <= height.div_ceil(count));
                next = rows.end;
            }
            assert_eq!(next, height);
        }
    }

    #[test]
    fn a_part_is_read_as_i_of_n() {
        assert_eq!("3/8".parse(), Ok(Part { index: 3, count: 8 }));
        for bad in ["0/4", "5/4", "3", "a/b", "1/0", "-1/4"] {
            let e = bad.parse::<Part>().unwrap_err();
            assert!(e.contains("I/N"), "{bad}: {e}");
        }
    }

    /// Headers carry the lobes and starts every part must agree on: their f64s read back
    /// to the bit (serde_json's default parser can miss by an ulp; seen on a σ̄).
    #[test]
    fn a_header_s_numbers_read_back_to_the_bit() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let mut values: Vec<f64> = (0..20_000).map(|_| rng.random_range(0.0..1.0)).collect();
        values.push(0.044770767628271764);
        for x in values {
            let back: f64 = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
            assert_eq!(back.to_bits(), x.to_bits(), "{x:?} read back as {back:?}");
        }
    }

    #[test]
    fn records_read_back_as_written_and_short_ones_are_refused() {
        let fit = PixelFit {
            normal: DVec3::new(0.1, -0.2, 0.97),
            albedo: [0.3, 0.4, 0.5],
            f0: 0.04,
            sigma: 0.12,
            cost: 1e-5,
            mask: (1 << 100) | 7,
            evals: 42,
            highlight: Highlight {
                peak: 0.7,
                share: 0.9,
            },
        };
        let mut bytes = Vec::new();
        write_fit(&mut bytes, Some(&fit));
        write_fit(&mut bytes, None);
        for v in [None, Some(false), Some(true)] {
            write_verdict(&mut bytes, v);
        }
        let file = Path::new("fit-1-of-1.part");
        let mut r = Reader::new(&bytes, file);
        assert_eq!(r.fit().unwrap(), Some(fit));
        assert_eq!(r.fit().unwrap(), None);
        for v in [None, Some(false), Some(true)] {
            assert_eq!(r.verdict().unwrap(), v);
        }
        r.end().unwrap();
        let short = &bytes[..50];
        let e = Reader::new(short, file).fit().unwrap_err().to_string();
        assert!(
            e.contains("end early") && e.contains("fit-1-of-1.part"),
            "{e}"
        );
        let e = Reader::new(&[7], file).fit().unwrap_err().to_string();
        assert!(e.contains("not a record's tag"), "{e}");
    }
}
