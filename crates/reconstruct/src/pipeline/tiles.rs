//! A stack on disk reconstructed a band of rows at a time, for frames whose responses do
//! not fit in memory: every visit of [`Bands`] reads each frame's rows of the band (only
//! the EXR blocks that hold them) and normalises them into a band-sized accumulator. What
//! stays in memory for the whole frame is per-pixel state the size of the output maps (the
//! fits, each pixel's highlight, the glossy region), not the stack.

use std::ops::Range;
use std::sync::Mutex;
use std::time::Instant;

use super::{ReadFrame, add_read_frames, read_entry};
use crate::bands::{Bands, Tiling};
use crate::{Accumulator, Irradiance, ReconstructError, StackGeometry};
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{Stack, StackError};

/// Bytes of memory per pixel that a reconstruction keeps for the whole frame besides the
/// responses (the per-pixel fits, region masks, the output maps and the highlight
/// pixels' observations the fit keeps), measured from the types (checked below): used to
/// choose a band height.
pub const KEPT_BYTES_PER_PIXEL: usize = 200;

pub struct TiledStack {
    stack: Stack,
    geometry: StackGeometry,
    /// The rows visited: the whole frame, or a part's (`pipeline::parts`).
    rows: Range<u32>,
    irradiance: Irradiance,
    /// Visits so far and their time.
    tiling: Mutex<Tiling>,
}

impl TiledStack {
    /// Bands of `band_rows` rows (the last may be shorter).
    pub fn new(stack: Stack, band_rows: u32) -> TiledStack {
        let height = stack.manifest.camera.height;
        TiledStack::rows(stack, band_rows, 0..height)
    }

    /// Only the frame's `rows`, in bands of `band_rows` rows from its first: every visit
    /// sees those pixels alone (frame indices, as in the whole frame).
    pub fn rows(stack: Stack, band_rows: u32, rows: Range<u32>) -> TiledStack {
        let rows = rows.start.min(stack.manifest.camera.height)
            ..rows.end.min(stack.manifest.camera.height);
        let geometry = StackGeometry::from_manifest(&stack.manifest);
        // As `Accumulator::add_frame` decides it, but known before any frame is read.
        let relative = stack.manifest.frames.iter().any(|f| {
            Irradiance::of_frame(&f.light, f.flat_field.is_some()) == Irradiance::Relative
        });
        TiledStack {
            irradiance: if relative {
                Irradiance::Relative
            } else {
                Irradiance::Absolute
            },
            tiling: Mutex::new(Tiling {
                band_rows: band_rows.max(1),
                bands: rows.len().div_ceil(band_rows.max(1) as usize),
                ..Tiling::default()
            }),
            geometry,
            rows,
            stack,
        }
    }

    fn record(&self, update: impl FnOnce(&mut Tiling)) {
        // A poisoned lock only means a panic elsewhere mid-update of these counters.
        update(&mut self.tiling.lock().unwrap_or_else(|e| e.into_inner()));
    }
}

impl Bands for TiledStack {
    fn geometry(&self) -> &StackGeometry {
        &self.geometry
    }

    fn irradiance(&self) -> Irradiance {
        self.irradiance
    }

    fn tiling(&self) -> Option<Tiling> {
        Some(*self.tiling.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// Each band's frames are read on a thread of its own while the band before it is
    /// worked on, so reading overlaps the fit: at most a band's responses are in memory,
    /// its frames while it is normalised, and the next band's frames.
    fn visit(
        &self,
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        self.visit_some(None, f)
    }

    /// Only the bands that hold `rows`, each read from the first of them to the last,
    /// and only those rows normalised (each run of them an accumulator of its own): the
    /// model choice's sample and the pools' few pixels had every row of every band
    /// normalised for them.
    fn visit_rows(
        &self,
        rows: &[u32],
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        self.visit_some(Some(rows), f)
    }
}

impl TiledStack {
    /// A visit of every band whole, or of the runs of `rows` (ascending) in each.
    fn visit_some(
        &self,
        rows: Option<&[u32]>,
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        self.record(|t| t.visits += 1);
        let cam = self.geometry.camera;
        let band_rows = self.tiling().map_or(cam.height, |t| t.band_rows);
        // Each band's runs of rows to normalise.
        let bands: Vec<Vec<Range<u32>>> = (self.rows.clone().step_by(band_rows as usize))
            .map(|top| {
                let band = top..(top + band_rows).min(self.rows.end);
                match rows {
                    None => vec![band],
                    Some(rows) => runs_within(rows, band),
                }
            })
            .filter(|runs| !runs.is_empty())
            .collect();
        std::thread::scope(|scope| {
            // The frames' rows are read on a thread of their own; the visit normalises
            // each band itself, on its own pool (the reader's normalising went to rayon's
            // global pool, the capture's in the daemon, and there waited for the band
            // being worked on all the same). A rendezvous: the reader holds its next band
            // until the last is done with.
            let (ready, next) = std::sync::mpsc::sync_channel(0);
            scope.spawn(move || {
                for runs in bands {
                    let span = runs[0].start..runs[runs.len() - 1].end;
                    let read = self.read_frames(span.clone());
                    let failed = read.is_err();
                    // Gone: the visit stopped at an error.
                    if ready.send((span, runs, read)).is_err() || failed {
                        return;
                    }
                }
            });
            for (span, runs, read) in next {
                let read = read?;
                let normalised = (runs.iter())
                    .map(|run| Ok((run.start, self.normalise(&read, &span, run.clone())?)))
                    .collect::<Result<Vec<_>, ReconstructError>>()?;
                // The frames are gone before the band is worked on.
                drop(read);
                for (top, band) in normalised {
                    f(&band, top as usize * cam.width as usize)?;
                }
            }
            Ok(())
        })
    }

    /// Rows `rows` of every frame.
    fn read_frames(&self, rows: Range<u32>) -> Result<Vec<ReadFrame>, ReconstructError> {
        let cam = self.geometry.camera;
        let frames = &self.stack.manifest.frames;
        let t = Instant::now();
        let read = (0..frames.len())
            .map(|index| {
                let (frame, flat) = read_entry(&self.stack, &frames[index], &cam, rows.clone())?;
                Ok((index, frame, flat))
            })
            .collect::<Result<Vec<_>, StackError>>()?;
        let read_s = t.elapsed().as_secs_f64();
        self.record(|t| t.read_s += read_s);
        Ok(read)
    }

    /// Rows `run` (within `span`, the rows `read` holds) of every frame, normalised into
    /// an accumulator of their own: every frame's rows in one pass over the responses (a
    /// pass for a few frames at a time read and wrote every pixel's responses once per
    /// pass, as it did for whole frames in `load_stack`).
    fn normalise(
        &self,
        read: &[ReadFrame],
        span: &Range<u32>,
        run: Range<u32>,
    ) -> Result<Accumulator, ReconstructError> {
        let mut band = Accumulator::new(StackGeometry {
            camera: self.geometry.camera.rows(run.clone()),
            ..self.geometry.clone()
        })?;
        let t = Instant::now();
        if run == *span {
            add_read_frames(&mut band, read)?;
        } else {
            let within = run.start - span.start..run.end - span.start;
            let crop = |image: &Image| image.rows(within.clone());
            let cropped: Vec<ReadFrame> = (read.iter())
                .map(|(index, frame, flat)| (*index, crop(frame), flat.as_ref().map(crop)))
                .collect();
            add_read_frames(&mut band, &cropped)?;
        }
        let normalise_s = t.elapsed().as_secs_f64();
        self.record(|t| t.normalise_s += normalise_s);
        Ok(band)
    }
}

/// The runs of consecutive rows of `rows` (ascending) that fall in `band`.
fn runs_within(rows: &[u32], band: Range<u32>) -> Vec<Range<u32>> {
    let from = rows.partition_point(|r| *r < band.start);
    let to = rows.partition_point(|r| *r < band.end);
    let mut runs: Vec<Range<u32>> = Vec::new();
    for &row in &rows[from..to] {
        match runs.last_mut() {
            Some(run) if run.end == row => run.end += 1,
            _ => runs.push(row..row + 1),
        }
    }
    runs
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::PixelFit;
    use std::mem::size_of;

    #[test]
    fn a_bands_wanted_rows_come_in_runs() {
        let rows = [1, 2, 3, 7, 8, 20];
        assert_eq!(runs_within(&rows, 2..10), vec![2..4, 7..9]);
        assert_eq!(runs_within(&rows, 0..2), vec![1..2]);
        assert_eq!(runs_within(&rows, 9..20), vec![]);
        assert_eq!(runs_within(&rows, 20..21), vec![20..21]);
    }

    /// What stays for the whole frame fits in the bytes a band height is chosen by: the
    /// fits (each with its highlight), the maps (normal, albedo, residual, lights used,
    /// valid, F0, roughness, height), the glossy region and the highlight pixels' share.
    #[test]
    fn the_kept_state_fits_in_its_estimate() {
        let kept = size_of::<Option<PixelFit>>()
            + 2 * size_of::<[f32; 3]>()
            + 4 * size_of::<f32>()
            + size_of::<u8>()
            + 2 * size_of::<bool>()
            + crate::correct::KEPT_HIGHLIGHT_BYTES_PER_PIXEL;
        assert!(kept <= KEPT_BYTES_PER_PIXEL, "{kept} bytes a pixel");
    }
}
