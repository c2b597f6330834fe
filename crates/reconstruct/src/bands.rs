//! Frames larger than memory: the reconstruction reaches a stack's pixels through
//! [`Bands`], a band of image rows at a time. A band is an ordinary [`Accumulator`] whose
//! camera is the frame's camera cropped to those rows ([`CameraModel::rows`]), so every
//! per-pixel step runs on it unchanged; only the steps that need the whole frame (model
//! choice, §5.3's pooled lobe, the glossy region's filters) look across bands, and those
//! work on small gathered [`PixelSet`]s or on per-pixel summaries.
//!
//! An accumulator in memory is one band. A stack on disk can be read band by band
//! (`worker::TiledStack`); each visit reads the frames' rows again, so the steps above are
//! written to visit as few times as they can.

use glam::DVec3;
use rayon::prelude::*;

use super::observation::{Observation, SurfaceFrame};
use super::{Accumulator, Irradiance, ReconstructError, StackGeometry};

/// A stack's pixels, visited a band of rows at a time.
pub trait Bands: Sync {
    /// The whole frame's geometry.
    fn geometry(&self) -> &StackGeometry;

    /// Whether the responses are absolute (see [`Irradiance`]).
    fn irradiance(&self) -> Irradiance;

    /// Call `f` with each band's accumulator and the frame index of its first pixel, top
    /// band first.
    fn visit(
        &self,
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError>;

    /// [`Bands::visit`], where only `rows` (frame rows, ascending) are wanted: a band
    /// may then be only some of its rows, and a band without them is not read (a step
    /// that gathers a few pixels asks for their rows). By default, every band whole.
    fn visit_rows(
        &self,
        rows: &[u32],
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        let _ = rows;
        self.visit(f)
    }

    /// How the stack was banded so far (None: in memory).
    fn tiling(&self) -> Option<Tiling> {
        None
    }

    fn pixel_count(&self) -> usize {
        self.geometry().camera.pixel_count()
    }

    fn surface_frame(&self) -> SurfaceFrame {
        SurfaceFrame::new(self.geometry().surface.normal)
    }
}

/// How a stack read band by band was visited, for the report.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct Tiling {
    pub band_rows: u32,
    pub bands: usize,
    /// Times the frames were read through.
    pub visits: usize,
    /// Reading and normalising, over every visit.
    pub read_s: f64,
    pub normalise_s: f64,
}

/// The whole stack in memory: one band.
impl Bands for Accumulator {
    fn geometry(&self) -> &StackGeometry {
        Accumulator::geometry(self)
    }

    fn irradiance(&self) -> Irradiance {
        Accumulator::irradiance(self)
    }

    fn visit(
        &self,
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        f(self, 0)
    }
}

/// Run `f` on every pixel of every band (in parallel within a band); one value per pixel
/// of the frame, None where the ray misses the surface or `f` gives none.
pub fn map_pixels<B: Bands + ?Sized, T: Send>(
    bands: &B,
    f: impl Fn(usize, &Observation<'_>) -> Option<T> + Sync + Send,
) -> Result<Vec<Option<T>>, ReconstructError> {
    let mut out = Vec::new();
    bands.visit(&mut |band, first| {
        append(
            &mut out,
            band.map_pixels(|pixel, obs| f(first + pixel, obs)),
        );
        Ok(())
    })?;
    Ok(out)
}

/// `out` followed by `part`; moved, not copied, when `out` is empty (the only band of a
/// stack in memory: a copy would hold a second frame of results at the peak).
pub fn append<T>(out: &mut Vec<T>, mut part: Vec<T>) {
    if out.is_empty() {
        *out = part;
    } else {
        out.append(&mut part);
    }
}

/// Run `f` on the listed pixels (frame indices, ascending) of every band; results in the
/// list's order.
pub fn map_some_pixels<B: Bands + ?Sized, T: Send>(
    bands: &B,
    pixels: &[usize],
    f: impl Fn(usize, &Observation<'_>) -> Option<T> + Sync + Send,
) -> Result<Vec<Option<T>>, ReconstructError> {
    map_listed(bands, pixels, |band, first, local| {
        band.map_some_pixels(local, |pixel, obs| f(first + pixel, obs))
    })
}

/// Run `f` on the listed pixels (frame indices, ascending) of every band in runs (see
/// [`Accumulator::map_runs`]: `f` gets a run's frame indices and observations, and gives
/// one value per pixel); results in the list's order.
pub fn map_some_runs<B: Bands + ?Sized, T: Send>(
    bands: &B,
    pixels: &[usize],
    f: impl Fn(&[usize], &[Option<Observation<'_>>]) -> Vec<Option<T>> + Sync + Send,
) -> Result<Vec<Option<T>>, ReconstructError> {
    map_listed(bands, pixels, |band, first, local| {
        band_runs(band, first, local, &f)
    })
}

/// Each band's values for the listed frame pixels (ascending) that fall in it, as
/// `per_band` makes them from the band, its first frame pixel and the band's own indices
/// of those pixels; all in the list's order.
fn map_listed<B: Bands + ?Sized, T>(
    bands: &B,
    pixels: &[usize],
    mut per_band: impl FnMut(&Accumulator, usize, &[usize]) -> Vec<Option<T>>,
) -> Result<Vec<Option<T>>, ReconstructError> {
    debug_assert!(pixels.is_sorted());
    let mut out = Vec::new();
    bands.visit(&mut |band, first| {
        let local = in_band(pixels, first, band);
        append(&mut out, per_band(band, first, &local));
        Ok(())
    })?;
    Ok(out)
}

/// [`Accumulator::map_runs`] over a band's `local` pixels, `f` told each run's frame
/// indices (the band starts at frame pixel `first`).
fn band_runs<T: Send>(
    band: &Accumulator,
    first: usize,
    local: &[usize],
    f: &(impl Fn(&[usize], &[Option<Observation<'_>>]) -> Vec<Option<T>> + Sync + Send),
) -> Vec<Option<T>> {
    band.map_runs(local, |run, observations| {
        let frame: Vec<usize> = run.iter().map(|p| first + p).collect();
        f(&frame, observations)
    })
}

/// Replace the listed pixels' slots of `values` (one per pixel of the frame) by what `f`
/// makes of each run of them (as [`map_some_runs`]; None leaves a slot as it is), a few
/// runs at a time, so that no second frame of values is held.
pub fn update_some_runs<B: Bands + ?Sized, T: Send + Sync>(
    bands: &B,
    values: &mut [T],
    pixels: &[usize],
    f: impl Fn(&[usize], &[Option<Observation<'_>>], &[T]) -> Vec<Option<T>> + Sync + Send,
) -> Result<(), ReconstructError> {
    debug_assert!(pixels.is_sorted());
    bands.visit(&mut |band, first| {
        let local = in_band(pixels, first, band);
        for chunk in local.chunks(UPDATE_CHUNK) {
            let values_now = &*values;
            let made = band_runs(band, first, chunk, &|run: &[usize], observations: &[_]| {
                f(run, observations, values_now)
            });
            for (p, value) in chunk.iter().zip(made) {
                if let Some(value) = value {
                    values[first + p] = value;
                }
            }
        }
        Ok(())
    })
}

/// Pixels [`update_some_runs`] makes new values for before it writes them back.
const UPDATE_CHUNK: usize = 1 << 16;

/// The listed frame pixels that fall in `band` (starting at frame pixel `first`), as the
/// band's own indices.
fn in_band(pixels: &[usize], first: usize, band: &Accumulator) -> Vec<usize> {
    let end = first + band.geometry().camera.pixel_count();
    let from = pixels.partition_point(|p| *p < first);
    let to = pixels.partition_point(|p| *p < end);
    pixels[from..to].iter().map(|p| p - first).collect()
}

/// The observations of a few pixels, copied out of their bands so that a step can visit
/// them many times (§5.3's pooled search, the model choice) without reading the frames
/// again.
pub struct PixelSet {
    lights: usize,
    /// Frame indices, ascending; each has its view, its light directions and its
    /// responses (computed once: a pooled search visits them a dozen times).
    pixels: Vec<usize>,
    views: Vec<DVec3>,
    directions: Vec<DVec3>,
    responses: Vec<f32>,
}

impl PixelSet {
    /// No pixels yet, of a stack with `lights` lights.
    pub fn new(lights: usize) -> PixelSet {
        PixelSet {
            lights,
            pixels: Vec::new(),
            views: Vec::new(),
            directions: Vec::new(),
            responses: Vec::new(),
        }
    }

    /// Gather the listed pixels (frame indices); those whose ray misses the surface are
    /// left out.
    pub fn gather<B: Bands + ?Sized>(
        bands: &B,
        pixels: &[usize],
    ) -> Result<PixelSet, ReconstructError> {
        let mut sorted = pixels.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        let mut set = PixelSet::new(bands.geometry().lights.len());
        let width = bands.geometry().camera.width as usize;
        let mut rows: Vec<u32> = sorted.iter().map(|p| (p / width) as u32).collect();
        rows.dedup();
        bands.visit_rows(&rows, &mut |band, first| {
            band.check_complete()?;
            set.extend_from_band(band, first, &in_band(&sorted, first, band));
            Ok(())
        })?;
        Ok(set)
    }

    /// Add a band's `local` pixels (its own indices, ascending; the band starts at frame
    /// pixel `first`, after every pixel already in the set), those whose ray meets the
    /// surface: what [`PixelSet::gather`] takes of each band.
    pub fn extend_from_band(&mut self, band: &Accumulator, first: usize, local: &[usize]) {
        debug_assert!(self.pixels.last().is_none_or(|p| *p < first));
        let geometry = band.geometry();
        let camera = geometry.camera.pose.position;
        let n = self.lights;
        for &local in local {
            let Some(point) = band.points.get(local) else {
                continue;
            };
            self.pixels.push(first + local);
            self.views.push((camera - point).normalize());
            self.directions
                .extend(geometry.lights.iter().map(|l| l.direction_from(point)));
            self.responses
                .extend_from_slice(&band.responses[local * n * 3..(local + 1) * n * 3]);
        }
    }

    /// The listed pixels (frame indices, ascending) of this set, as [`PixelSet::gather`]
    /// would gather them from the bands; those it does not hold are left out.
    pub fn subset(&self, pixels: &[usize]) -> PixelSet {
        debug_assert!(pixels.is_sorted());
        let n = self.lights;
        let mut set = PixelSet::new(n);
        for p in pixels {
            let Ok(k) = self.pixels.binary_search(p) else {
                continue;
            };
            set.pixels.push(*p);
            set.views.push(self.views[k]);
            set.directions
                .extend_from_slice(&self.directions[k * n..(k + 1) * n]);
            set.responses
                .extend_from_slice(&self.responses[k * n * 3..(k + 1) * n * 3]);
        }
        set
    }

    /// The memory a pixel of a set takes, for a stack with `lights` lights.
    pub fn bytes_per_pixel(lights: usize) -> usize {
        size_of::<usize>() + size_of::<DVec3>() * (1 + lights) + size_of::<f32>() * 3 * lights
    }

    /// The gathered pixels (frame indices, ascending).
    pub fn pixels(&self) -> &[usize] {
        &self.pixels
    }

    /// Run `f` on the gathered pixels in parallel runs, each run's observations held
    /// together (for the lanes): `f` gets a run's positions in [`PixelSet::pixels`] and
    /// their observations, and gives one value per pixel; results in that order.
    pub fn map_runs<T: Send>(
        &self,
        f: impl Fn(std::ops::Range<usize>, &[Option<Observation<'_>>]) -> Vec<Option<T>> + Sync + Send,
    ) -> Vec<Option<T>> {
        let runs: Vec<std::ops::Range<usize>> = (0..self.pixels.len())
            .step_by(crate::fit::PIXELS_PER_TASK)
            .map(|k| k..(k + crate::fit::PIXELS_PER_TASK).min(self.pixels.len()))
            .collect();
        runs.into_par_iter()
            .map(|run| {
                let observations: Vec<Option<Observation<'_>>> =
                    run.clone().map(|k| Some(self.observation(k))).collect();
                f(run, &observations)
            })
            .flatten_iter()
            .collect()
    }

    /// Run `f` on every gathered pixel, in parallel; results in [`PixelSet::pixels`]'s
    /// order.
    pub fn map<T: Send>(
        &self,
        f: impl Fn(usize, &Observation<'_>) -> Option<T> + Sync + Send,
    ) -> Vec<Option<T>> {
        (0..self.pixels.len())
            .into_par_iter()
            .map(|k| f(self.pixels[k], &self.observation(k)))
            .collect()
    }

    /// The `k`th gathered pixel's observation.
    fn observation(&self, k: usize) -> Observation<'_> {
        let n = self.lights;
        Observation {
            responses: &self.responses[k * n * 3..(k + 1) * n * 3],
            lights: &self.directions[k * n..(k + 1) * n],
            view: self.views[k],
        }
    }
}
