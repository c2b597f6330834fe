//! Writing what the RTI viewers open (issue 15): a stack's lights as relight/RTIBuilder
//! `.lp` and relight `.dome` files ([`lights`]), and its frames fitted per pixel as a
//! PTM 1.2 LRGB ([`ptm`]) or an HSH `.rti` of order 2 or 3 ([`hsh`]). Each format's
//! layout is documented, with where it is defined, in its module.
//!
//! What is fitted: the stack's normalised responses (pi * radiance / irradiance facing
//! the light, the values every reconstruction here fits), so a near lamp's fall-off across
//! the frame is divided out and the file relights the surface under a directional light;
//! each pixel's own light directions (from its point on the surface plane) are used, in
//! the camera's image axes. Both formats store 8-bit values, so responses are divided by
//! a white (the 99.5th percentile of the stack's luminance responses) that shows as 255;
//! [`ExportReport::white`] gives it. The fits are plain scalar least squares per pixel.

pub mod hsh;
pub mod lights;
pub mod ptm;

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::DVec3;

use crate::Accumulator;
use crate::pipeline::{PipelineError, load_stack};
use reflectd_core::store::manifest::{MANIFEST_FILE, Stack, StackError};
use reflectd_core::store::{StoreError, write_atomic};

/// Why an export could not be written. Each says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(
        "{MANIFEST_FILE} lists no frames, so there are no lights to export; list each frame's image and its light (point or directional) in `frames` (DESIGN.md, \"The stack manifest\")"
    )]
    NoLights,
    #[error(
        "the camera in {MANIFEST_FILE} is degenerate or its optical axis misses the surface plane; check camera.pose and surface"
    )]
    BadCamera,
    #[error(
        "{format} fits {needed} coefficients a pixel, so it needs at least {needed} lights; the stack has {count}"
    )]
    TooFewLights {
        format: &'static str,
        count: usize,
        needed: usize,
    },
    #[error("nothing to export: give at least one of --ptm, --rti, --lp or --dome")]
    NothingAsked,
}

/// What to write, and where.
#[derive(Clone, Debug, Default)]
pub struct Request {
    pub ptm: Option<PathBuf>,
    pub rti: Option<PathBuf>,
    /// HSH order for `rti`: 2 (4 terms) or 3 (9 terms).
    pub hsh_order: HshOrder,
    pub lp: Option<PathBuf>,
    pub dome: Option<PathBuf>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum HshOrder {
    Two,
    #[default]
    Three,
}

impl HshOrder {
    pub fn terms(self) -> usize {
        match self {
            HshOrder::Two => 4,
            HshOrder::Three => 9,
        }
    }
}

/// One file written.
#[derive(Clone, Debug)]
pub struct Written {
    pub path: PathBuf,
    pub bytes: u64,
    /// Fitting, encoding and writing it (not reading the stack).
    pub seconds: f64,
}

#[derive(Clone, Debug, Default)]
pub struct ExportReport {
    pub written: Vec<Written>,
    /// The response shown as 255 in the PTM and as 1.0 in the HSH, where either was fitted.
    pub white: Option<f64>,
    /// Reading and normalising the stack's frames.
    pub load_s: f64,
}

/// Export the stack in `dir` as `request` asks.
pub fn export_dir(dir: &Path, request: &Request) -> Result<ExportReport, ExportError> {
    if request.ptm.is_none()
        && request.rti.is_none()
        && request.lp.is_none()
        && request.dome.is_none()
    {
        return Err(ExportError::NothingAsked);
    }
    let mut report = ExportReport::default();
    if request.lp.is_some() || request.dome.is_some() {
        let t = Instant::now();
        // The lights need only the manifest, not a stack that reconstructs.
        let manifest = Stack::read_manifest(dir)?;
        let (entries, image_width_mm) = lights::lights(&manifest)?;
        let label = dir.file_name().and_then(|n| n.to_str()).unwrap_or("stack");
        let files = [
            (&request.lp, lights::lp_text(&entries)),
            (
                &request.dome,
                lights::dome_json(&entries, image_width_mm, label),
            ),
        ];
        let per_file = t.elapsed().as_secs_f64();
        for (path, text) in files {
            if let Some(path) = path {
                report
                    .written
                    .push(write(path, text.as_bytes(), Instant::now(), per_file)?);
            }
        }
    }
    if request.ptm.is_none() && request.rti.is_none() {
        return Ok(report);
    }
    let manifest = Stack::read_manifest(dir)?;
    let count = manifest.frames.len();
    if count == 0 {
        return Err(ExportError::NoLights);
    }
    for (asked, format, needed) in [
        (request.ptm.is_some(), "PTM", ptm::TERMS),
        (request.rti.is_some(), "HSH", request.hsh_order.terms()),
    ] {
        if asked && count < needed {
            return Err(ExportError::TooFewLights {
                format,
                count,
                needed,
            });
        }
    }
    let t = Instant::now();
    let (stack, acc, _) = load_stack(dir)?;
    report.load_s = t.elapsed().as_secs_f64();
    let axes = lights::CameraAxes::of(&stack.manifest.camera).ok_or(ExportError::BadCamera)?;
    let white = white(&acc);
    report.white = Some(white);
    let (w, h) = (stack.manifest.camera.width, stack.manifest.camera.height);
    if let Some(path) = &request.ptm {
        let t = Instant::now();
        let texels = fit(&acc, axes, white, |dirs, values| {
            ptm::fit_texel(dirs, values)
        });
        let (bytes, _) = ptm::encode(w, h, &texels);
        report.written.push(write(path, &bytes, t, 0.0)?);
    }
    if let Some(path) = &request.rti {
        let t = Instant::now();
        let terms = request.hsh_order.terms();
        let pixels = fit(&acc, axes, white, |dirs, values| {
            hsh::fit_pixel(terms, dirs, values)
        });
        let bytes = hsh::encode(w, h, terms, &pixels);
        report.written.push(write(path, &bytes, t, 0.0)?);
    }
    Ok(report)
}

fn write(path: &Path, bytes: &[u8], since: Instant, extra_s: f64) -> Result<Written, StoreError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|error| StoreError::Write {
            path: parent.to_owned(),
            error,
        })?;
    }
    write_atomic(path, bytes)?;
    Ok(Written {
        path: path.to_owned(),
        bytes: bytes.len() as u64,
        seconds: since.elapsed().as_secs_f64() + extra_s,
    })
}

/// Every pixel's fit from its responses over the white and its light directions in RTI
/// axes; None where the pixel's ray misses the surface.
fn fit<T: Send>(
    acc: &Accumulator,
    axes: lights::CameraAxes,
    white: f64,
    f: impl Fn(&[DVec3], &[f32]) -> T + Sync + Send,
) -> Vec<Option<T>> {
    let inv = (1.0 / white) as f32;
    acc.map_pixels(|_, obs| {
        let dirs: Vec<DVec3> = obs.lights.iter().map(|l| axes.rti(*l)).collect();
        let values: Vec<f32> = obs.responses.iter().map(|v| v * inv).collect();
        Some(f(&dirs, &values))
    })
}

/// The 99.5th percentile of the luminance responses (mean of the channels) over every
/// pixel and light: a white that leaves highlights, not the whole image, clipped.
fn white(acc: &Accumulator) -> f64 {
    let mut lum: Vec<f32> = acc
        .responses
        .chunks_exact(3)
        .map(|c| (c[0] + c[1] + c[2]) / 3.0)
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    if lum.is_empty() {
        return 1.0;
    }
    let k = ((lum.len() - 1) as f64 * 0.995) as usize;
    let (_, v, _) = lum.select_nth_unstable_by(k, f32::total_cmp);
    (*v as f64).max(1e-12)
}

/// Solve the n x n system `a x = b` in place (x in `b`) by Gaussian elimination with
/// partial pivoting; false where it is singular.
pub(crate) fn solve(a: &mut [f64], b: &mut [f64]) -> bool {
    let n = b.len();
    debug_assert_eq!(a.len(), n * n);
    let scale = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&i, &j| a[i * n + col].abs().total_cmp(&a[j * n + col].abs()))
            .expect("a column below the diagonal");
        if a[pivot * n + col].abs() <= scale * 1e-12 {
            return false;
        }
        if pivot != col {
            for k in 0..n {
                a.swap(col * n + k, pivot * n + k);
            }
            b.swap(col, pivot);
        }
        for row in col + 1..n {
            let f = a[row * n + col] / a[col * n + col];
            for k in col..n {
                a[row * n + k] -= f * a[col * n + k];
            }
            b[row] -= f * b[col];
        }
    }
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|k| a[row * n + k] * b[k]).sum();
        b[row] = (b[row] - s) / a[row * n + row];
    }
    true
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // indices of the coefficients being compared
mod tests {
    use super::*;

    #[test]
    fn solve_recovers_a_known_solution_and_refuses_a_singular_system() {
        let mut a = [4.0, 1.0, 2.0, 1.0, 3.0, 0.5, 2.0, 0.5, 5.0];
        let x = [1.5, -2.0, 0.25];
        let mut b = [0.0; 3];
        for i in 0..3 {
            b[i] = (0..3).map(|j| a[i * 3 + j] * x[j]).sum();
        }
        assert!(solve(&mut a, &mut b));
        for i in 0..3 {
            assert!((b[i] - x[i]).abs() < 1e-12, "{b:?}");
        }
        let mut singular = [1.0, 2.0, 2.0, 4.0];
        assert!(!solve(&mut singular, &mut [1.0, 2.0]));
    }

    #[test]
    fn a_ptm_texel_fitted_from_its_own_polynomial_is_that_polynomial() {
        // Nine directions on the hemisphere, and a luminance that is exactly biquadratic.
        let a = [-40.0, -30.0, 5.0, 20.0, -10.0, 180.0];
        let dirs: Vec<DVec3> = (0..9)
            .map(|k| {
                let (az, zen) = (k as f64 * 0.7, 0.2 + 0.08 * k as f64);
                DVec3::new(zen.sin() * az.cos(), zen.sin() * az.sin(), zen.cos())
            })
            .collect();
        let values: Vec<f32> = dirs
            .iter()
            .flat_map(|d| {
                let b = ptm::basis(d.x, d.y);
                let l: f64 = (0..6).map(|i| a[i] * b[i]).sum();
                // A grey pixel: RGB is 255 in every channel, so value = L / 255.
                [(l / 255.0) as f32; 3]
            })
            .collect();
        let t = ptm::fit_texel(&dirs, &values);
        assert_eq!(t.rgb, [255; 3]);
        // Within a twentieth of a unit (the 8-bit file's steps are coarser): the ridge
        // moves these nine near-zenith lights' ill-conditioned fit by about a hundredth.
        for i in 0..6 {
            assert!((t.coefficients[i] as f64 - a[i]).abs() < 0.05, "{t:?}");
        }
    }
}
