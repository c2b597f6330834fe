//! Where a stack's frames lie on the paper's grid of light positions (§2.1, Fig. 2): one
//! frame per azimuth of every zenith circle, from the `azimuth_deg` and `zenith_deg` an
//! arm session records with each frame (a stack made elsewhere with those keys works too).
//! A pixel's luminance matrix M (a x z) holds its radiance under the frame at row
//! azimuth, column zenith.
//!
//! The luminance is the frame's radiance as captured, not the fit's flat-fielded
//! response: the paper's point is that the singular values carry the light's colour and
//! the room's ambient light, which a flat field would divide out.

use reflectd_core::store::manifest::StackManifest;

/// Two poses this close (degrees) are the same circle or the same azimuth.
const SAME_DEG: f64 = 0.5;

#[derive(Debug, thiserror::Error)]
pub enum GridError {
    #[error(
        "frame {frame} ({image}) has no arm pose (azimuth_deg and zenith_deg): the photometric-sampling method needs a stack taken on concentric circles of a moving lamp (an arm rig's session, or a stack.json whose frames carry those keys)"
    )]
    NoPose { frame: usize, image: String },
    #[error(
        "the stack's lamp took {azimuths} azimuths on {zeniths} zenith circles; a luminance matrix needs at least 3 azimuths and 2 circles (plan a grid with more)"
    )]
    TooFew { azimuths: usize, zeniths: usize },
    #[error(
        "no frame at azimuth {azimuth_deg}°, zenith {zenith_deg}°: every circle must have a frame at every azimuth the others have (recapture the missing positions, or leave the partial circle out of the stack)"
    )]
    Missing { azimuth_deg: f64, zenith_deg: f64 },
    #[error(
        "frames {first} and {second} were both taken at azimuth {azimuth_deg}°, zenith {zenith_deg}°"
    )]
    Duplicate {
        first: usize,
        second: usize,
        azimuth_deg: f64,
        zenith_deg: f64,
    },
}

/// The grid of light positions and the frame taken at each.
#[derive(Clone, Debug, PartialEq)]
pub struct SamplingGrid {
    /// Ascending, in [0, 360).
    pub azimuths_deg: Vec<f64>,
    /// Ascending.
    pub zeniths_deg: Vec<f64>,
    /// `frames[a * zeniths + z]`: the manifest's frame index at azimuth a, zenith z.
    frames: Vec<usize>,
}

impl SamplingGrid {
    pub fn from_manifest(manifest: &StackManifest) -> Result<SamplingGrid, GridError> {
        let mut poses = Vec::with_capacity(manifest.frames.len());
        for (frame, entry) in manifest.frames.iter().enumerate() {
            match (entry.azimuth_deg, entry.zenith_deg) {
                (Some(a), Some(z)) if a.is_finite() && z.is_finite() => {
                    poses.push((a.rem_euclid(360.0), z))
                }
                _ => {
                    return Err(GridError::NoPose {
                        frame,
                        image: entry.image.clone(),
                    });
                }
            }
        }
        let azimuths_deg = distinct(poses.iter().map(|p| p.0), true);
        let zeniths_deg = distinct(poses.iter().map(|p| p.1), false);
        let (na, nz) = (azimuths_deg.len(), zeniths_deg.len());
        if na < 3 || nz < 2 {
            return Err(GridError::TooFew {
                azimuths: na,
                zeniths: nz,
            });
        }
        let mut frames = vec![usize::MAX; na * nz];
        for (frame, (a, z)) in poses.iter().enumerate() {
            let ia = nearest(&azimuths_deg, *a, true);
            let iz = nearest(&zeniths_deg, *z, false);
            let slot = &mut frames[ia * nz + iz];
            if *slot != usize::MAX {
                return Err(GridError::Duplicate {
                    first: *slot,
                    second: frame,
                    azimuth_deg: azimuths_deg[ia],
                    zenith_deg: zeniths_deg[iz],
                });
            }
            *slot = frame;
        }
        if let Some(k) = frames.iter().position(|f| *f == usize::MAX) {
            return Err(GridError::Missing {
                azimuth_deg: azimuths_deg[k / nz],
                zenith_deg: zeniths_deg[k % nz],
            });
        }
        Ok(SamplingGrid {
            azimuths_deg,
            zeniths_deg,
            frames,
        })
    }

    pub fn azimuths(&self) -> usize {
        self.azimuths_deg.len()
    }

    pub fn zeniths(&self) -> usize {
        self.zeniths_deg.len()
    }

    /// The frame taken at azimuth index `a` on zenith circle `z`.
    pub fn frame(&self, a: usize, z: usize) -> usize {
        self.frames[a * self.zeniths() + z]
    }

    /// The grid azimuth nearest `deg` (around the circle).
    pub fn nearest_azimuth(&self, deg: f64) -> usize {
        nearest(&self.azimuths_deg, deg.rem_euclid(360.0), true)
    }

    pub fn nearest_zenith(&self, deg: f64) -> usize {
        nearest(&self.zeniths_deg, deg, false)
    }
}

fn gap(a: f64, b: f64, around: bool) -> f64 {
    let d = (a - b).abs();
    if around { d.min(360.0 - d) } else { d }
}

/// The distinct values (within `SAME_DEG`), ascending; each the first one seen.
fn distinct(values: impl Iterator<Item = f64>, around: bool) -> Vec<f64> {
    let mut out: Vec<f64> = Vec::new();
    for v in values {
        if !out.iter().any(|o| gap(*o, v, around) <= SAME_DEG) {
            out.push(v);
        }
    }
    out.sort_by(f64::total_cmp);
    out
}

pub(super) fn nearest(values: &[f64], v: f64, around: bool) -> usize {
    (0..values.len())
        .min_by(|&i, &j| gap(values[i], v, around).total_cmp(&gap(values[j], v, around)))
        .unwrap_or(0)
}
