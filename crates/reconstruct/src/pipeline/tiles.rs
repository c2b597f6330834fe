//! A stack on disk reconstructed a band of rows at a time, for frames whose responses do
//! not fit in memory: every visit of [`Bands`] reads each frame's rows of the band (only
//! the EXR blocks that hold them) and normalises them into a band-sized accumulator. What
//! stays in memory for the whole frame is per-pixel state the size of the output maps (the
//! fits, each pixel's highlight, the glossy region), not the stack.

use std::ops::Range;
use std::sync::Mutex;
use std::time::Instant;

use super::{add_read_frames, read_entry};
use crate::bands::{Bands, Tiling};
use crate::{Accumulator, Irradiance, ReconstructError, StackGeometry};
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

    /// Each band is read and normalised on a thread of its own while the band before it
    /// is worked on, so reading overlaps the fit: at most two bands are in memory, and the
    /// next band's frames while it is normalised.
    fn visit(
        &self,
        f: &mut dyn FnMut(&Accumulator, usize) -> Result<(), ReconstructError>,
    ) -> Result<(), ReconstructError> {
        self.record(|t| t.visits += 1);
        let cam = self.geometry.camera;
        let band_rows = self.tiling().map_or(cam.height, |t| t.band_rows);
        let tops: Vec<u32> = self.rows.clone().step_by(band_rows as usize).collect();
        std::thread::scope(|scope| {
            // A rendezvous: the reader holds its next band until the last is done with.
            let (bands, next) = std::sync::mpsc::sync_channel(0);
            scope.spawn(move || {
                for top in tops {
                    let band = self.read_band(top..(top + band_rows).min(self.rows.end));
                    let failed = band.is_err();
                    // Gone: the visit stopped at an error.
                    if bands.send((top, band)).is_err() || failed {
                        break;
                    }
                }
            });
            for (top, band) in next {
                f(&band?, top as usize * cam.width as usize)?;
            }
            Ok(())
        })
    }
}

impl TiledStack {
    /// Rows `rows` of every frame, normalised into a band's accumulator.
    fn read_band(&self, rows: Range<u32>) -> Result<Accumulator, ReconstructError> {
        let cam = self.geometry.camera;
        let mut band = Accumulator::new(StackGeometry {
            camera: cam.rows(rows.clone()),
            ..self.geometry.clone()
        })?;
        // Every frame's rows, then one pass over the band's responses: a pass for a few
        // frames at a time (as `load_stack` takes whole frames) read and wrote every
        // pixel's responses once per pass (measured at paper size in bands of 128 rows:
        // normalising took 4.6 s over the visits, against 3.2 s in one pass).
        let frames = &self.stack.manifest.frames;
        let t = Instant::now();
        let read = (0..frames.len())
            .map(|index| {
                let (frame, flat) = read_entry(&self.stack, &frames[index], &cam, rows.clone())?;
                Ok((index, frame, flat))
            })
            .collect::<Result<Vec<_>, StackError>>()?;
        let read_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        add_read_frames(&mut band, &read)?;
        let normalise_s = t.elapsed().as_secs_f64();
        self.record(|t| {
            t.read_s += read_s;
            t.normalise_s += normalise_s;
        });
        Ok(band)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::PixelFit;
    use std::mem::size_of;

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
