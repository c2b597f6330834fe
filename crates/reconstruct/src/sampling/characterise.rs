//! Reflectance characterisation (§2): every pixel's luminance matrix (per colour channel)
//! and its SVD (Eq. 2), visited a band of rows at a time; the leading triplets stored in
//! `triplets.bin`, the rank-k reconstruction error pooled over the frame in the report,
//! the maps of Fig. 4, and the correction of the paper's reference [13] (first-harmonic
//! sine functions fitted along azimuth to the left singular vectors) with the before,
//! after and difference images of Fig. 3.
//!
//! ## `triplets.bin` (format `reflectd-svd/1`, little-endian)
//! ```text
//! magic      8 bytes  "RFDSVD1\n"
//! header     6 x u32  width, height, azimuths a, zeniths z, components k, channels (3)
//! axes       a x f64  the azimuths (degrees, ascending), then z x f64 the zeniths
//! body       for each pixel (row-major from the top-left), each channel (R, G, B),
//!            each component i < k:  f32 σ_i, a x f16 u_i (over azimuth),
//!                                   z x f16 v_i (over zenith)
//! ```
//! u_i and v_i are unit vectors (entries in [-1, 1], where f16 keeps about 3 digits); σ_i
//! is in the frames' radiance units (W sr⁻¹ m⁻²). The signs follow [`super::svd`]'s rule,
//! so u_1 and v_1 of a lit pixel are non-negative. M ≈ Σ σ_i u_i v_iᵀ.

use std::path::{Path, PathBuf};
use std::time::Instant;

use half::f16;
use rayon::prelude::*;
use serde::Serialize;

use super::luminance::{GridError, SamplingGrid};
use super::svd::{Svd, SvdWorkspace};
use crate::methods::{Listener, Stage};
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{Stack, StackError};
use reflectd_core::store::{StoreError, png_io, write_atomic};

/// The characterisation's folder, under the stack's `results/`.
pub const SAMPLING_DIR: &str = "sampling";
pub const TRIPLETS_FILE: &str = "triplets.bin";
pub const REPORT_FILE: &str = "sampling.json";
const MAGIC: &[u8; 8] = b"RFDSVD1\n";

#[derive(Debug, thiserror::Error)]
pub enum CharacteriseError {
    #[error(transparent)]
    Grid(#[from] GridError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("--components {0}: store between 1 and the luminance matrix's rank ({1})")]
    Components(usize, usize),
    #[error("transferring onto the sphere: {0}")]
    Transfer(Box<super::transfer::TransferError>),
    #[error("the eigenspace of the session and its sphere: {0}")]
    Eigenspace(Box<super::eigenspace::EigenspaceError>),
    #[error("the characterisation was cancelled")]
    Cancelled,
}

/// What to keep and show.
#[derive(Clone, Debug, PartialEq)]
pub struct SvdOptions {
    /// Leading triplets stored per pixel and channel.
    pub components: usize,
    /// Triplets the correction of [13] keeps (the paper's three).
    pub correction_components: usize,
    /// The fixed azimuth and zenith of Fig. 4's panels and Fig. 3's frame (the grid's
    /// nearest are used).
    pub azimuth_deg: f64,
    pub zenith_deg: f64,
    /// Rows of every frame read at a time.
    pub band_rows: u32,
}

impl Default for SvdOptions {
    fn default() -> Self {
        SvdOptions {
            components: 3,
            correction_components: 3,
            azimuth_deg: 10.0,
            zenith_deg: 30.0,
            band_rows: 32,
        }
    }
}

/// One value per colour channel.
#[derive(Clone, Debug, Default, PartialEq, Serialize, serde::Deserialize)]
pub struct PerChannel<T> {
    pub r: T,
    pub g: T,
    pub b: T,
}

impl<T> PerChannel<T> {
    fn from_fn(mut f: impl FnMut(usize) -> T) -> PerChannel<T> {
        PerChannel {
            r: f(0),
            g: f(1),
            b: f(2),
        }
    }
}

/// The characterisation's section of the reports (`sampling.json`, and `report.json`
/// where the method ran).
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct SamplingReport {
    pub format: String,
    pub azimuths_deg: Vec<f64>,
    pub zeniths_deg: Vec<f64>,
    pub width: u32,
    pub height: u32,
    /// Triplets stored per pixel and channel in `triplets.bin`.
    pub components_stored: usize,
    /// `relative_error.c[k]`: ‖M − M_k‖_F / ‖M‖_F pooled over every pixel (M_k the best
    /// rank-k approximation), k = 0 ..= rank.
    pub relative_error: PerChannel<Vec<f64>>,
    /// `energy.c[k-1]`: the share of Σ σ² the first k components hold, k = 1 ..= rank.
    pub energy: PerChannel<Vec<f64>>,
    /// The mean σ_i over the frame's pixels, i = 1 ..= rank: the light's character.
    pub mean_sigma: PerChannel<Vec<f64>>,
    /// Fig. 4's fixed azimuth and zenith, and Fig. 3's frame (grid values).
    pub fixed_azimuth_deg: f64,
    pub fixed_zenith_deg: f64,
    pub correction: CorrectionReport,
    /// The session's reflectance transferred onto the paper's sphere (Fig. 7), where the
    /// photometric-sampling method made it (`sampling/sphere/`, a stack).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sphere: Option<super::transfer::TransferStep>,
    /// Files under `results/`.
    pub files: Vec<String>,
    pub timings: SamplingTimings,
}

impl SamplingReport {
    /// Write it as `results/sampling/sampling.json` of the stack in `dir`.
    pub fn write(&self, dir: &Path) -> Result<(), StoreError> {
        let path = dir
            .join(crate::results::RESULTS_DIR)
            .join(SAMPLING_DIR)
            .join(REPORT_FILE);
        let json = serde_json::to_string_pretty(self).expect("serialises");
        write_atomic(&path, json.as_bytes())
    }

    /// The share of the appearance the first three components hold (energy), per channel.
    pub fn energy_in_three(&self) -> PerChannel<f64> {
        let at = |e: &Vec<f64>| e.get(2).or(e.last()).copied().unwrap_or(0.0);
        PerChannel {
            r: at(&self.energy.r),
            g: at(&self.energy.g),
            b: at(&self.energy.b),
        }
    }
}

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct CorrectionReport {
    /// Triplets kept, each left singular vector replaced by its first-harmonic fit
    /// c0 + c1 cos φ + c2 sin φ along azimuth.
    pub components: usize,
    /// ‖M̃ − M‖ / ‖M‖ pooled over every pixel and light: how much the correction moved.
    pub relative_change: PerChannel<f64>,
    /// Mean change (corrected − original) of the samples below 5 % of their pixel's
    /// brightest (shadows, which the paper sees recovered) and of those above 90 % of it
    /// (highlights, which it sees lowered), relative to that brightest sample.
    pub shadow_change: PerChannel<f64>,
    pub highlight_change: PerChannel<f64>,
}

#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct SamplingTimings {
    pub read_s: f64,
    pub svd_s: f64,
    pub write_s: f64,
}

/// What one pixel gives the whole-frame outputs.
struct PixelOut {
    triplets: Vec<u8>,
    /// σ_i² per channel, i < rank.
    sigma_sq: [Vec<f64>; 3],
    sigma: [Vec<f64>; 3],
    /// Fig. 4's values at the fixed azimuth / zenith, per channel: σ1, u1(φ0), v1(θ0).
    sigma1: [f32; 3],
    u1: [f32; 3],
    v1: [f32; 3],
    /// Fig. 3's frame before and after the correction.
    original: [f32; 3],
    corrected: [f32; 3],
    /// Σ (M̃ − M)² and Σ M² over the pixel's lights.
    change_sq: [f64; 3],
    total_sq: [f64; 3],
    /// Σ relative change and count over the pixel's shadowed and its brightest samples.
    shadow: [(f64, usize); 3],
    highlight: [(f64, usize); 3],
}

/// Decompose every pixel's luminance matrices and write the results into
/// `results/sampling/` of the stack: `triplets.bin`, the Fig. 4 and Fig. 3 images and
/// `sampling.json`.
pub fn characterise(
    stack: &Stack,
    options: &SvdOptions,
    listener: &dyn Listener,
) -> Result<SamplingReport, CharacteriseError> {
    let grid = SamplingGrid::from_manifest(&stack.manifest)?;
    let (na, nz) = (grid.azimuths(), grid.zeniths());
    let rank = na.min(nz);
    if options.components == 0 || options.components > rank {
        return Err(CharacteriseError::Components(options.components, rank));
    }
    let cam = stack.manifest.camera;
    let (w, h) = (cam.width, cam.height);
    let pixels = w as usize * h as usize;
    let (fa, fz) = (
        grid.nearest_azimuth(options.azimuth_deg),
        grid.nearest_zenith(options.zenith_deg),
    );
    let hat = first_harmonic_hat(&grid.azimuths_deg);
    let keep = options
        .components
        .max(options.correction_components.min(rank));
    let mut timings = SamplingTimings::default();

    let mut triplets = header(
        (w, h),
        &grid.azimuths_deg,
        &grid.zeniths_deg,
        options.components,
    );
    triplets.reserve(pixels * 3 * options.components * (4 + 2 * (na + nz)));

    let mut sigma_sq_sum = [vec![0.0f64; rank], vec![0.0; rank], vec![0.0; rank]];
    let mut sigma_sum = sigma_sq_sum.clone();
    let mut maps = FigureMaps::new(pixels);
    let (mut change_sq, mut total_sq) = ([0.0f64; 3], [0.0f64; 3]);
    let (mut shadow, mut highlight) = ([(0.0f64, 0usize); 3], [(0.0f64, 0usize); 3]);

    let band_rows = options.band_rows.max(1);
    let mut y0 = 0;
    while y0 < h {
        if listener.cancelled() {
            return Err(CharacteriseError::Cancelled);
        }
        listener.stage(Stage::Svd {
            done: y0 as usize * w as usize,
            total: pixels,
        });
        let y1 = (y0 + band_rows).min(h);
        let t = Instant::now();
        let frames: Vec<Image> = stack
            .manifest
            .frames
            .par_iter()
            .map(|f| crate::pipeline::read_frame(stack, &f.image, &cam, y0..y1))
            .collect::<Result<_, _>>()?;
        timings.read_s += t.elapsed().as_secs_f64();

        let t = Instant::now();
        let band_pixels = (y1 - y0) as usize * w as usize;
        let outs: Vec<PixelOut> = (0..band_pixels)
            .into_par_iter()
            .map_init(SvdWorkspace::new, |workspace, p| {
                decompose_pixel(workspace, &frames, p, &grid, options, keep, &hat, (fa, fz))
            })
            .collect();
        let first = y0 as usize * w as usize;
        for (p, out) in outs.into_iter().enumerate() {
            triplets.extend_from_slice(&out.triplets);
            for c in 0..3 {
                for i in 0..rank {
                    sigma_sq_sum[c][i] += out.sigma_sq[c][i];
                    sigma_sum[c][i] += out.sigma[c][i];
                }
                change_sq[c] += out.change_sq[c];
                total_sq[c] += out.total_sq[c];
            }
            for c in 0..3 {
                shadow[c].0 += out.shadow[c].0;
                shadow[c].1 += out.shadow[c].1;
                highlight[c].0 += out.highlight[c].0;
                highlight[c].1 += out.highlight[c].1;
            }
            maps.set(first + p, &out);
        }
        timings.svd_s += t.elapsed().as_secs_f64();
        y0 = y1;
    }
    listener.stage(Stage::Svd {
        done: pixels,
        total: pixels,
    });

    let relative_error = PerChannel::from_fn(|c| {
        let total: f64 = sigma_sq_sum[c].iter().sum();
        (0..=rank)
            .map(|k| {
                let rest: f64 = sigma_sq_sum[c][k..].iter().sum();
                if total > 0.0 {
                    (rest / total).sqrt()
                } else {
                    0.0
                }
            })
            .collect()
    });
    let energy = PerChannel::from_fn(|c| {
        let total: f64 = sigma_sq_sum[c].iter().sum();
        (1..=rank)
            .map(|k| {
                let held: f64 = sigma_sq_sum[c][..k].iter().sum();
                if total > 0.0 { held / total } else { 0.0 }
            })
            .collect()
    });
    let mean_sigma = PerChannel::from_fn(|c| {
        sigma_sum[c]
            .iter()
            .map(|s| s / pixels.max(1) as f64)
            .collect()
    });
    let mean_of =
        |sums: [(f64, usize); 3]| PerChannel::from_fn(|c| sums[c].0 / sums[c].1.max(1) as f64);
    let correction = CorrectionReport {
        components: options.correction_components.min(rank),
        relative_change: PerChannel::from_fn(|c| {
            if total_sq[c] > 0.0 {
                (change_sq[c] / total_sq[c]).sqrt()
            } else {
                0.0
            }
        }),
        shadow_change: mean_of(shadow),
        highlight_change: mean_of(highlight),
    };

    let t = Instant::now();
    let dir = stack
        .dir
        .join(crate::results::RESULTS_DIR)
        .join(SAMPLING_DIR);
    std::fs::create_dir_all(&dir).map_err(|error| StoreError::Write {
        path: dir.clone(),
        error,
    })?;
    write_atomic(&dir.join(TRIPLETS_FILE), &triplets)?;
    let mut files = vec![format!("{SAMPLING_DIR}/{TRIPLETS_FILE}")];
    let (az, zen) = (
        grid.azimuths_deg[fa].round() as i64,
        grid.zeniths_deg[fz].round() as i64,
    );
    for (name, image) in maps.images(az, zen) {
        png_io::write(&dir.join(&name), w, h, 3, &image)?;
        files.push(format!("{SAMPLING_DIR}/{name}"));
    }
    files.push(format!("{SAMPLING_DIR}/{REPORT_FILE}"));
    timings.write_s = t.elapsed().as_secs_f64();
    let report = SamplingReport {
        format: "reflectd-sampling/1".into(),
        azimuths_deg: grid.azimuths_deg.clone(),
        zeniths_deg: grid.zeniths_deg.clone(),
        width: w,
        height: h,
        components_stored: options.components,
        relative_error,
        energy,
        mean_sigma,
        fixed_azimuth_deg: grid.azimuths_deg[fa],
        fixed_zenith_deg: grid.zeniths_deg[fz],
        correction,
        sphere: None,
        files,
        timings,
    };
    report.write(&stack.dir)?;
    Ok(report)
}

/// One pixel's three luminance matrices, decomposed.
#[allow(clippy::too_many_arguments)]
fn decompose_pixel(
    workspace: &mut SvdWorkspace,
    frames: &[Image],
    p: usize,
    grid: &SamplingGrid,
    options: &SvdOptions,
    keep: usize,
    hat: &[f64],
    (fa, fz): (usize, usize),
) -> PixelOut {
    let (na, nz) = (grid.azimuths(), grid.zeniths());
    let k = options.components;
    let cc = options.correction_components.min(na.min(nz));
    let mut out = PixelOut {
        triplets: Vec::with_capacity(3 * k * (4 + 2 * (na + nz))),
        sigma_sq: Default::default(),
        sigma: Default::default(),
        sigma1: [0.0; 3],
        u1: [0.0; 3],
        v1: [0.0; 3],
        original: [0.0; 3],
        corrected: [0.0; 3],
        change_sq: [0.0; 3],
        total_sq: [0.0; 3],
        shadow: [(0.0, 0); 3],
        highlight: [(0.0, 0); 3],
    };
    // The three channels' matrices in one pass over the frames.
    let mut matrices = [(); 3].map(|_| vec![0.0f64; na * nz]);
    for a in 0..na {
        for z in 0..nz {
            let px = frames[grid.frame(a, z)].pixel(p);
            for (c, m) in matrices.iter_mut().enumerate() {
                m[a * nz + z] = px[c] as f64;
            }
        }
    }
    for (c, m) in matrices.iter().enumerate() {
        let svd = Svd::of_in(workspace, m, na, nz, keep);
        for i in 0..k {
            push_component(
                &mut out.triplets,
                svd.sigma[i] as f32,
                svd.u(i).iter().chain(svd.v(i)).map(|x| f16::from_f64(*x)),
            );
        }
        out.sigma[c] = svd.sigma.to_vec();
        out.sigma_sq[c] = svd.sigma.iter().map(|s| s * s).collect();
        out.sigma1[c] = svd.sigma[0] as f32;
        out.u1[c] = svd.u(0)[fa] as f32;
        out.v1[c] = svd.v(0)[fz] as f32;
        // [13]'s correction: each kept u_i replaced by its first-harmonic fit.
        let fitted: Vec<Vec<f64>> = (0..cc)
            .map(|i| svd.u(i))
            .map(|u| {
                (0..na)
                    .map(|r| (0..na).map(|s| hat[r * na + s] * u[s]).sum())
                    .collect()
            })
            .collect();
        let brightest = m.iter().copied().fold(0.0, f64::max);
        for a in 0..na {
            for z in 0..nz {
                let fixed: f64 = (0..cc)
                    .map(|i| svd.sigma[i] * fitted[i][a] * svd.v(i)[z])
                    .sum();
                let original = m[a * nz + z];
                out.change_sq[c] += (fixed - original).powi(2);
                out.total_sq[c] += original * original;
                if brightest > 0.0 {
                    let change = (fixed - original) / brightest;
                    if original < 0.05 * brightest {
                        out.shadow[c].0 += change;
                        out.shadow[c].1 += 1;
                    } else if original > 0.9 * brightest {
                        out.highlight[c].0 += change;
                        out.highlight[c].1 += 1;
                    }
                }
                if (a, z) == (fa, fz) {
                    out.original[c] = original as f32;
                    out.corrected[c] = fixed as f32;
                }
            }
        }
    }
    out
}

/// The a x a matrix that maps samples along azimuth to their least-squares fit by
/// c0 + c1 cos φ + c2 sin φ: H = A (AᵀA)⁻¹ Aᵀ for A's rows (1, cos φ, sin φ).
fn first_harmonic_hat(azimuths_deg: &[f64]) -> Vec<f64> {
    let rows: Vec<[f64; 3]> = azimuths_deg
        .iter()
        .map(|d| {
            let p = d.to_radians();
            [1.0, p.cos(), p.sin()]
        })
        .collect();
    let mut ata = [[0.0f64; 3]; 3];
    for r in &rows {
        for i in 0..3 {
            for j in 0..3 {
                ata[i][j] += r[i] * r[j];
            }
        }
    }
    let inv = invert3(ata);
    let n = rows.len();
    let mut hat = vec![0.0; n * n];
    for (i, ri) in rows.iter().enumerate() {
        for (j, rj) in rows.iter().enumerate() {
            let mut s = 0.0;
            for p in 0..3 {
                for q in 0..3 {
                    s += ri[p] * inv[p][q] * rj[q];
                }
            }
            hat[i * n + j] = s;
        }
    }
    hat
}

/// The inverse of a 3 x 3 matrix; the identity's for a singular one (azimuths that do
/// not go round: the grid needs three distinct ones, which leaves the fit defined).
fn invert3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let cof = |r: usize, c: usize| {
        let (r1, r2) = ((r + 1) % 3, (r + 2) % 3);
        let (c1, c2) = ((c + 1) % 3, (c + 2) % 3);
        m[r1][c1] * m[r2][c2] - m[r1][c2] * m[r2][c1]
    };
    let det: f64 = (0..3).map(|c| m[0][c] * cof(0, c)).sum();
    if det.abs() < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    std::array::from_fn(|r| std::array::from_fn(|c| cof(c, r) / det))
}

/// The per-pixel values of Figs. 3 and 4, RGB.
struct FigureMaps {
    sigma1: Vec<[f32; 3]>,
    u1: Vec<[f32; 3]>,
    v1: Vec<[f32; 3]>,
    original: Vec<[f32; 3]>,
    corrected: Vec<[f32; 3]>,
}

impl FigureMaps {
    fn new(pixels: usize) -> FigureMaps {
        let z = vec![[0.0f32; 3]; pixels];
        FigureMaps {
            sigma1: z.clone(),
            u1: z.clone(),
            v1: z.clone(),
            original: z.clone(),
            corrected: z,
        }
    }

    fn set(&mut self, p: usize, out: &PixelOut) {
        self.sigma1[p] = out.sigma1;
        self.u1[p] = out.u1;
        self.v1[p] = out.v1;
        self.original[p] = out.original;
        self.corrected[p] = out.corrected;
    }

    /// The PNGs, by name: each scaled so its 99.5th percentile is white (the frames and
    /// their rank-1 and corrected versions share one scale, so they compare), sRGB.
    fn images(&self, az: i64, zen: i64) -> Vec<(String, Vec<u8>)> {
        let product = |a: &[[f32; 3]], b: &[[f32; 3]]| -> Vec<[f32; 3]> {
            a.iter()
                .zip(b)
                .map(|(x, y)| std::array::from_fn(|c| x[c] * y[c]))
                .collect()
        };
        let sigma_u = product(&self.sigma1, &self.u1);
        let sigma_v = product(&self.sigma1, &self.v1);
        let rank1 = product(&sigma_u, &self.v1);
        let difference: Vec<[f32; 3]> = self
            .original
            .iter()
            .zip(&self.corrected)
            .map(|(o, c)| std::array::from_fn(|k| (c[k] - o[k]).abs()))
            .collect();
        let frame_scale = percentile_scale(&self.original);
        let here = format!("azimuth-{az}-zenith-{zen}");
        vec![
            (
                "sigma1.png".into(),
                encode(&self.sigma1, percentile_scale(&self.sigma1)),
            ),
            (
                format!("u1-azimuth-{az}.png"),
                encode(&self.u1, percentile_scale(&self.u1)),
            ),
            (
                format!("sigma1-u1-azimuth-{az}.png"),
                encode(&sigma_u, percentile_scale(&sigma_u)),
            ),
            (
                format!("v1-zenith-{zen}.png"),
                encode(&self.v1, percentile_scale(&self.v1)),
            ),
            (
                format!("sigma1-v1-zenith-{zen}.png"),
                encode(&sigma_v, percentile_scale(&sigma_v)),
            ),
            (format!("rank1-{here}.png"), encode(&rank1, frame_scale)),
            (
                format!("frame-{here}.png"),
                encode(&self.original, frame_scale),
            ),
            (
                format!("corrected-{here}.png"),
                encode(&self.corrected, frame_scale),
            ),
            (
                format!("difference-{here}.png"),
                encode(&difference, percentile_scale(&difference)),
            ),
        ]
    }
}

/// 1 / the 99.5th percentile of the values (all channels), 1 where that is zero.
pub(super) fn percentile_scale(values: &[[f32; 3]]) -> f32 {
    let mut all: Vec<f32> = values
        .iter()
        .flatten()
        .copied()
        .filter(|v| v.is_finite())
        .collect();
    if all.is_empty() {
        return 1.0;
    }
    let k = ((all.len() - 1) as f64 * 0.995) as usize;
    let (_, p, _) = all.select_nth_unstable_by(k, f32::total_cmp);
    if *p > 0.0 { 1.0 / *p } else { 1.0 }
}

pub(super) fn encode(values: &[[f32; 3]], scale: f32) -> Vec<u8> {
    values
        .iter()
        .flat_map(|v| v.map(|x| png_io::srgb8((x * scale).clamp(0.0, 1.0))))
        .collect()
}

/// `triplets.bin` read back.
#[derive(Clone, Debug)]
pub struct Triplets {
    pub width: u32,
    pub height: u32,
    pub azimuths_deg: Vec<f64>,
    pub zeniths_deg: Vec<f64>,
    pub components: usize,
    body: Vec<u8>,
}

/// One channel's stored triplets at one pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct PixelTriplets {
    pub sigma: Vec<f32>,
    pub u: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
}

impl PixelTriplets {
    /// Σ σ_i u_i v_iᵀ over the stored components (a x z, row-major).
    pub fn luminance(&self) -> Vec<f32> {
        let (na, nz) = (
            self.u.first().map_or(0, Vec::len),
            self.v.first().map_or(0, Vec::len),
        );
        let mut m = vec![0.0f32; na * nz];
        for i in 0..self.sigma.len() {
            for a in 0..na {
                for z in 0..nz {
                    m[a * nz + z] += self.sigma[i] * self.u[i][a] * self.v[i][z];
                }
            }
        }
        m
    }
}

/// The magic, header and axes of a `triplets.bin`: everything before the body.
fn header(size: (u32, u32), azimuths_deg: &[f64], zeniths_deg: &[f64], k: usize) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(32 + 8 * (azimuths_deg.len() + zeniths_deg.len()));
    bytes.extend_from_slice(MAGIC);
    for v in [
        size.0,
        size.1,
        azimuths_deg.len() as u32,
        zeniths_deg.len() as u32,
        k as u32,
        3,
    ] {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    for deg in azimuths_deg.iter().chain(zeniths_deg) {
        bytes.extend_from_slice(&deg.to_le_bytes());
    }
    bytes
}

/// One stored component: σ as f32, then u and v as f16.
fn push_component(out: &mut Vec<u8>, sigma: f32, uv: impl Iterator<Item = f16>) {
    out.extend_from_slice(&sigma.to_le_bytes());
    for x in uv {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

impl Triplets {
    /// A database of `components` triplets per pixel and channel, all zero (a black
    /// object) until [`Triplets::set_pixel`] fills it.
    pub fn zeroed(
        width: u32,
        height: u32,
        azimuths_deg: Vec<f64>,
        zeniths_deg: Vec<f64>,
        components: usize,
    ) -> Triplets {
        let per_pixel = 3 * components * (4 + 2 * (azimuths_deg.len() + zeniths_deg.len()));
        Triplets {
            width,
            height,
            body: vec![0; width as usize * height as usize * per_pixel],
            azimuths_deg,
            zeniths_deg,
            components,
        }
    }

    /// Store `triplets` (at most [`Triplets::components`] of them; the rest stay zero) as
    /// `channel`'s at `pixel`, rounded as the file stores them.
    pub fn set_pixel(&mut self, pixel: usize, channel: usize, triplets: &PixelTriplets) {
        let (na, nz) = (self.azimuths_deg.len(), self.zeniths_deg.len());
        let per_component = 4 + 2 * (na + nz);
        let at = (pixel * 3 + channel) * self.components * per_component;
        let mut bytes = Vec::with_capacity(self.components * per_component);
        for i in 0..self.components.min(triplets.sigma.len()) {
            let uv = triplets.u[i].iter().chain(&triplets.v[i]);
            push_component(&mut bytes, triplets.sigma[i], uv.map(|x| f16::from_f32(*x)));
        }
        self.body[at..at + bytes.len()].copy_from_slice(&bytes);
    }

    /// The file's bytes, as [`Triplets::read`] reads them.
    pub fn to_bytes(&self) -> Vec<u8> {
        let size = (self.width, self.height);
        let mut bytes = header(size, &self.azimuths_deg, &self.zeniths_deg, self.components);
        bytes.extend_from_slice(&self.body);
        bytes
    }

    pub fn write(&self, path: &Path) -> Result<(), StoreError> {
        write_atomic(path, &self.to_bytes())
    }

    /// The image the stored triplets give at grid azimuth `a` and zenith `z` (indices
    /// into the axes): Σ σ_i u_i(a) v_i(z) per pixel and channel.
    pub fn frame(&self, a: usize, z: usize) -> Vec<[f32; 3]> {
        let (na, nz) = (self.azimuths_deg.len(), self.zeniths_deg.len());
        let per_component = 4 + 2 * (na + nz);
        let per_channel = self.components * per_component;
        // Read only the three numbers each component contributes, straight from the body.
        let f32_at = |at: usize| f32::from_le_bytes(self.body[at..at + 4].try_into().unwrap());
        let f16_at = |at: usize| f16::from_le_bytes([self.body[at], self.body[at + 1]]).to_f32();
        (0..self.width as usize * self.height as usize)
            .into_par_iter()
            .map(|p| {
                std::array::from_fn(|c| {
                    let channel = (p * 3 + c) * per_channel;
                    (0..self.components)
                        .map(|i| {
                            let at = channel + i * per_component;
                            f32_at(at) * f16_at(at + 4 + 2 * a) * f16_at(at + 4 + 2 * (na + z))
                        })
                        .sum()
                })
            })
            .collect()
    }

    pub fn read(path: &Path) -> Result<Triplets, StoreError> {
        let bytes = std::fs::read(path).map_err(|error| StoreError::Read {
            path: path.to_owned(),
            error,
        })?;
        Self::parse(&bytes).map_err(|message| StoreError::Decode {
            path: PathBuf::from(path),
            message,
        })
    }

    fn parse(bytes: &[u8]) -> Result<Triplets, String> {
        if bytes.len() < 32 || &bytes[..8] != MAGIC {
            return Err("it is not a reflectd-svd/1 file (no RFDSVD1 magic)".into());
        }
        let u32_at =
            |k: usize| u32::from_le_bytes(bytes[8 + 4 * k..12 + 4 * k].try_into().unwrap());
        let [w, h, na, nz, k, channels] = std::array::from_fn(|i| u32_at(i) as usize);
        if channels != 3 || na == 0 || nz == 0 || k == 0 {
            return Err(format!(
                "its header is {w}x{h}, {na} azimuths, {nz} zeniths, {k} components, {channels} channels"
            ));
        }
        let axes_end = 32 + 8 * (na + nz);
        let per_pixel = 3 * k * (4 + 2 * (na + nz));
        let want = (w * h)
            .checked_mul(per_pixel)
            .and_then(|b| b.checked_add(axes_end));
        if want != Some(bytes.len()) {
            return Err(format!(
                "it is {} bytes but its header ({w}x{h}, {na} x {nz}, {k} components) needs {}",
                bytes.len(),
                want.map_or("more than memory".into(), |b| b.to_string())
            ));
        }
        let f64_at =
            |i: usize| f64::from_le_bytes(bytes[32 + 8 * i..40 + 8 * i].try_into().unwrap());
        Ok(Triplets {
            width: w as u32,
            height: h as u32,
            azimuths_deg: (0..na).map(f64_at).collect(),
            zeniths_deg: (na..na + nz).map(f64_at).collect(),
            components: k,
            body: bytes[axes_end..].to_vec(),
        })
    }

    /// The stored triplets of `channel` (0 = R) at `pixel` (row-major).
    pub fn pixel(&self, pixel: usize, channel: usize) -> PixelTriplets {
        let (na, nz, k) = (
            self.azimuths_deg.len(),
            self.zeniths_deg.len(),
            self.components,
        );
        let per_component = 4 + 2 * (na + nz);
        let mut at = (pixel * 3 + channel) * k * per_component;
        let mut out = PixelTriplets {
            sigma: Vec::with_capacity(k),
            u: Vec::with_capacity(k),
            v: Vec::with_capacity(k),
        };
        let half_at = |at: usize| f16::from_le_bytes([self.body[at], self.body[at + 1]]).to_f32();
        for _ in 0..k {
            out.sigma.push(f32::from_le_bytes(
                self.body[at..at + 4].try_into().unwrap(),
            ));
            at += 4;
            out.u.push((0..na).map(|i| half_at(at + 2 * i)).collect());
            at += 2 * na;
            out.v.push((0..nz).map(|i| half_at(at + 2 * i)).collect());
            at += 2 * nz;
        }
        out
    }
}
