//! Reflectance transference (§3.2–3.3): each target pixel takes the luminance matrices
//! of the source pixel its normal corresponds to ([`super::correspond`], Eq. 6), with the
//! three leading singular values altered by how far the two normals differ (Eq. 7) and
//! every further one dropped (Eq. 8):
//!
//! ```text
//! σ1' = σ1 (1 + w (|n_sz| − |n_tz|)²),  w = +1 where |n_sz| < |n_tz|, −1 where greater
//! σ2' likewise with the x components, σ3' with the y components
//! M'  = U Σ' Vᵀ,  Σ' = diag(σ1', σ2', σ3', 0, …)
//! ```
//!
//! Without the weighting a target copies its source's matrices as they are, and with them
//! the source's shape (Fig. 6). Transfer through the paper's sphere (§3.3, Fig. 8) is two
//! transfers: the source onto a synthetic sphere, then that sphere onto the target.
//!
//! [`transfer_session`] does it for a reconstructed stack and writes every transferred
//! database as a stack of its own (`stack.json`, one EXR frame per sampled (φ, θ), the
//! triplets and previews), so every other command (the eigenspace, `svd`, a viewer) opens
//! it like a capture.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::DVec3;
use rayon::prelude::*;
use serde::Serialize;

use super::NormalMap;
use super::characterise::{self, PixelTriplets, SAMPLING_DIR, TRIPLETS_FILE, Triplets};
use super::correspond::{CorrespondError, CorrespondOptions, Correspondence, correspond};
use super::target::{self, TargetError, View};
use crate::methods::{Listener, Stage};
use crate::results::RESULTS_DIR;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{
    FORMAT, FrameEntry, LightSpec, MANIFEST_FILE, Stack, StackError, StackManifest,
};
use reflectd_core::store::{StoreError, exr_io, png_io, write_atomic};

/// The paper's intermediate sphere: 150 x 150 pixels (§4).
pub const SPHERE_SIZE: u32 = 150;
/// The transfer's own report, beside the databases.
pub const TRANSFER_REPORT: &str = "transfer.json";
/// Where the databases go under the output folder.
pub const SPHERE_DIR: &str = "sphere";
pub const TARGET_DIR: &str = "target";
/// The contact sheet of a database: a few azimuths across, a few zeniths down.
pub const SHEET_FILE: &str = "sheet.png";

#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    #[error(transparent)]
    Correspond(#[from] CorrespondError),
    #[error(transparent)]
    Target(#[from] TargetError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(
        "{} has no characterisation ({}); run `reflectd reconstruct {} --method sampling` first",
        dir.display(), missing.display(), dir.display()
    )]
    NotCharacterised { dir: PathBuf, missing: PathBuf },
    #[error(
        "the source's triplets are {triplets_width}x{triplets_height} but its normal map is \
         {normals_width}x{normals_height}; reconstruct the source again so both come from the \
         same stack"
    )]
    SourceSize {
        triplets_width: u32,
        triplets_height: u32,
        normals_width: u32,
        normals_height: u32,
    },
    #[error("the correspondence has {matches} entries but the target has {pixels} pixels")]
    MatchCount { matches: usize, pixels: usize },
    #[error("the correspondence names source pixel {index}, outside the source's {pixels}")]
    MatchOutside { index: u32, pixels: usize },
    #[error(
        "no pixel of the source is lit above {fraction} of its brightest: the stack looks dark; \
         check its frames"
    )]
    DarkSource { fraction: f32 },
    #[error("the sphere must be between 8 and {max} pixels across, got {size}")]
    SphereSize { size: u32, max: u32 },
    #[error("the transfer was cancelled")]
    Cancelled,
}

/// How to transfer.
#[derive(Clone, Debug, PartialEq)]
pub struct TransferOptions {
    pub correspond: CorrespondOptions,
    /// Alter the singular values by the normals' difference (Eq. 7). Off, the target
    /// copies the source's matrices unchanged (Fig. 6's comparison).
    pub weighting: bool,
}

impl Default for TransferOptions {
    fn default() -> Self {
        TransferOptions {
            correspond: CorrespondOptions::default(),
            weighting: true,
        }
    }
}

/// Eq. 7's factor for one singular value: 1 ± (|source| − |target|)², up where the
/// target's component is the larger.
pub fn eq7_factor(source: f32, target: f32) -> f32 {
    let (s, t) = (source.abs(), target.abs());
    let d2 = (s - t) * (s - t);
    if s < t {
        1.0 + d2
    } else if s > t {
        1.0 - d2
    } else {
        1.0
    }
}

/// Eqs. 7–8 for a given correspondence: `matches[t]` is the source pixel whose matrices
/// target pixel `t` takes (`None`: off the target, left black). The result keeps at most
/// three components, the ones Eq. 7 alters.
pub fn transfer_matched(
    source: &Triplets,
    source_normals: &NormalMap,
    target: &NormalMap,
    matches: &[Option<u32>],
    weighting: bool,
) -> Result<Triplets, TransferError> {
    if (source.width, source.height) != (source_normals.width, source_normals.height) {
        return Err(TransferError::SourceSize {
            triplets_width: source.width,
            triplets_height: source.height,
            normals_width: source_normals.width,
            normals_height: source_normals.height,
        });
    }
    if matches.len() != target.pixel_count() {
        return Err(TransferError::MatchCount {
            matches: matches.len(),
            pixels: target.pixel_count(),
        });
    }
    let source_pixels = source_normals.pixel_count();
    if let Some(index) = matches
        .iter()
        .flatten()
        .find(|s| **s as usize >= source_pixels)
    {
        return Err(TransferError::MatchOutside {
            index: *index,
            pixels: source_pixels,
        });
    }
    let components = source.components.min(3);
    let mut out = Triplets::zeroed(
        target.width,
        target.height,
        source.azimuths_deg.clone(),
        source.zeniths_deg.clone(),
        components,
    );
    // σ1 follows z, σ2 x and σ3 y (§3.2).
    const AXIS_OF_COMPONENT: [usize; 3] = [2, 0, 1];
    let pixels: Vec<(usize, [PixelTriplets; 3])> = matches
        .par_iter()
        .enumerate()
        .filter_map(|(t, m)| m.map(|s| (t, s as usize)))
        .map(|(t, s)| {
            let (ns, nt) = (source_normals.normals[s], target.normals[t]);
            let altered = std::array::from_fn(|c| {
                let mut triplets = source.pixel(s, c);
                triplets.sigma.truncate(components);
                triplets.u.truncate(components);
                triplets.v.truncate(components);
                if weighting {
                    for (i, sigma) in triplets.sigma.iter_mut().enumerate() {
                        let axis = AXIS_OF_COMPONENT[i];
                        *sigma *= eq7_factor(ns[axis], nt[axis]);
                    }
                }
                triplets
            });
            (t, altered)
        })
        .collect();
    for (t, channels) in &pixels {
        for (c, triplets) in channels.iter().enumerate() {
            out.set_pixel(*t, c, triplets);
        }
    }
    Ok(out)
}

/// A transferred database and how its pixels were matched.
pub struct Transferred {
    pub triplets: Triplets,
    pub correspondence: Correspondence,
}

/// Correspond the target's normals with the source's (Eq. 6) and transfer (Eqs. 7–8).
/// Source pixels whose normal is not `valid` are never matched.
pub fn transfer(
    source: &Triplets,
    source_normals: &NormalMap,
    target: &NormalMap,
    options: &TransferOptions,
) -> Result<Transferred, TransferError> {
    let correspondence = correspond(source_normals, target, &options.correspond)?;
    let triplets = transfer_matched(
        source,
        source_normals,
        target,
        &correspondence.source_index,
        options.weighting,
    )?;
    Ok(Transferred {
        triplets,
        correspondence,
    })
}

/// The source's object: pixels whose σ1, summed over the channels, is at least `fraction`
/// of the 99th percentile's. A dark backdrop (the paper's mannequins stand on one) falls
/// below it, so its flat normals are never matched.
pub fn lit_mask(triplets: &Triplets, fraction: f32) -> Vec<bool> {
    let pixels = triplets.width as usize * triplets.height as usize;
    let sigma1: Vec<f32> = (0..pixels)
        .into_par_iter()
        .map(|p| {
            (0..3)
                .map(|c| triplets.pixel(p, c).sigma.first().copied().unwrap_or(0.0))
                .sum()
        })
        .collect();
    let mut sorted: Vec<f32> = sigma1.iter().copied().filter(|s| s.is_finite()).collect();
    if sorted.is_empty() {
        return vec![false; pixels];
    }
    let k = ((sorted.len() - 1) as f64 * 0.99) as usize;
    let (_, bright, _) = sorted.select_nth_unstable_by(k, f32::total_cmp);
    let threshold = fraction * *bright;
    sigma1.iter().map(|s| *s > 0.0 && *s >= threshold).collect()
}

/// What a session transfer is given.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionTransfer {
    pub target: TargetShape,
    /// Transfer through a sphere of this many pixels across (§3.3), not directly.
    pub via_sphere: Option<u32>,
    pub options: TransferOptions,
    /// [`lit_mask`]'s fraction for the source's object.
    pub source_lit_fraction: f32,
    /// (azimuth, zenith) in degrees to render each database at as a PNG (the grid's
    /// nearest sampled position), beside its frames.
    pub renders: Vec<(f64, f64)>,
}

impl Default for SessionTransfer {
    fn default() -> Self {
        SessionTransfer {
            target: TargetShape::Sphere(SPHERE_SIZE),
            via_sphere: None,
            options: TransferOptions::default(),
            source_lit_fraction: 0.1,
            renders: Vec::new(),
        }
    }
}

/// The shape transferred onto.
#[derive(Clone, Debug, PartialEq)]
pub enum TargetShape {
    /// The paper's synthetic sphere, this many pixels across (Fig. 7).
    Sphere(u32),
    /// An EXR normal map, or an OBJ / PLY mesh rendered from the view.
    File { path: PathBuf, view: View },
}

/// What [`transfer_session`] did: `transfer.json`.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TransferReport {
    pub format: String,
    pub source: PathBuf,
    pub target: String,
    pub weighting: bool,
    pub window: usize,
    pub sigma: f32,
    /// Source pixels on the object (matched against), of all its pixels.
    pub source_object_pixels: usize,
    pub source_pixels: usize,
    /// One entry per transfer made: onto the sphere and then the target, or the target.
    pub steps: Vec<TransferStep>,
    pub timings: TransferTimings,
}

#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TransferStep {
    /// The database written, relative to the output folder (a stack).
    pub database: String,
    pub width: u32,
    pub height: u32,
    pub target_pixels: usize,
    /// Target pixels whose sector had no source normal (matched against all).
    pub fallback_pixels: usize,
    /// The angle between each target normal and its matched source normal, degrees.
    pub mean_normal_difference_deg: f64,
    pub p95_normal_difference_deg: f64,
    /// Eq. 4's distance to the matched window, the mean over target pixels.
    pub mean_window_distance: f64,
    pub frames: usize,
    pub files: Vec<String>,
}

#[derive(Clone, Debug, Default, Serialize, serde::Deserialize)]
pub struct TransferTimings {
    pub read_s: f64,
    pub correspond_s: f64,
    pub transfer_s: f64,
    pub write_s: f64,
}

/// Transfer a characterised stack (`reflectd reconstruct DIR --method sampling`: its
/// `results/sampling/triplets.bin` and `results/normal.exr`) onto a target, writing
/// `out/target/` (and `out/sphere/` through a sphere; only `out/sphere/` where the sphere
/// is the target), each a stack, and `out/transfer.json`.
pub fn transfer_session(
    source_dir: &Path,
    request: &SessionTransfer,
    out: &Path,
    listener: &dyn Listener,
) -> Result<TransferReport, TransferError> {
    let t = Instant::now();
    let stack = Stack::open(source_dir)?;
    let results = source_dir.join(RESULTS_DIR);
    let triplets_path = results.join(SAMPLING_DIR).join(TRIPLETS_FILE);
    let normals_path = results.join("normal.exr");
    for missing in [&triplets_path, &normals_path] {
        if !missing.is_file() {
            return Err(TransferError::NotCharacterised {
                dir: source_dir.to_owned(),
                missing: missing.clone(),
            });
        }
    }
    let source = Triplets::read(&triplets_path)?;
    let source_normals = target::read_normal_map(&normals_path)?;
    let read_s = t.elapsed().as_secs_f64();
    let mut report = transfer_stack(&stack, source, source_normals, request, out, listener)?;
    report.timings.read_s += read_s;
    write_atomic(
        &out.join(TRANSFER_REPORT),
        serde_json::to_string_pretty(&report)
            .expect("serialises")
            .as_bytes(),
    )?;
    Ok(report)
}

/// [`transfer_session`]'s work on a stack's triplets and normals in memory (the
/// photometric-sampling method's, straight after its characterisation); writes the
/// databases but not `transfer.json`.
pub fn transfer_stack(
    stack: &Stack,
    source: Triplets,
    mut source_normals: NormalMap,
    request: &SessionTransfer,
    out: &Path,
    listener: &dyn Listener,
) -> Result<TransferReport, TransferError> {
    let t = Instant::now();
    let source_dir = &stack.dir;
    let lit = lit_mask(&source, request.source_lit_fraction);
    if source_normals.valid.len() == lit.len() {
        for (v, l) in source_normals.valid.iter_mut().zip(&lit) {
            *v &= *l;
        }
    }
    let source_object_pixels = source_normals.valid.iter().filter(|v| **v).count();
    if source_object_pixels == 0 {
        return Err(TransferError::DarkSource {
            fraction: request.source_lit_fraction,
        });
    }
    let (target, target_name) = match &request.target {
        TargetShape::Sphere(size) => (sphere(*size)?, format!("sphere {size} px")),
        TargetShape::File { path, view } => {
            (target::read_target(path, view)?, path.display().to_string())
        }
    };
    let mut timings = TransferTimings {
        read_s: t.elapsed().as_secs_f64(),
        ..Default::default()
    };

    let mut hops: Vec<(&str, NormalMap)> = Vec::new();
    if let Some(size) = request.via_sphere {
        hops.push((SPHERE_DIR, sphere(size)?));
    }
    // The sphere's database is `sphere/` whether it is the target or the intermediate.
    let sphere_only = matches!(request.target, TargetShape::Sphere(_)) && hops.is_empty();
    hops.push((if sphere_only { SPHERE_DIR } else { TARGET_DIR }, target));

    std::fs::create_dir_all(out).map_err(|error| StoreError::Write {
        path: out.to_owned(),
        error,
    })?;
    let mut steps = Vec::new();
    let source_normals_pixels = source_normals.pixel_count();
    let (mut from, mut from_normals) = (source, source_normals);
    for (name, onto) in hops {
        if listener.cancelled() {
            return Err(TransferError::Cancelled);
        }
        listener.stage(Stage::Correspondence);
        let t = Instant::now();
        let correspondence = correspond(&from_normals, &onto, &request.options.correspond)?;
        timings.correspond_s += t.elapsed().as_secs_f64();
        listener.stage(Stage::Transference);
        let t = Instant::now();
        let triplets = transfer_matched(
            &from,
            &from_normals,
            &onto,
            &correspondence.source_index,
            request.options.weighting,
        )?;
        timings.transfer_s += t.elapsed().as_secs_f64();
        if listener.cancelled() {
            return Err(TransferError::Cancelled);
        }
        listener.stage(Stage::Writing);
        let t = Instant::now();
        let provenance = serde_json::json!({
            "made_by": "reflectd transfer",
            "source": source_dir,
            "target": &target_name,
            "via_sphere": request.via_sphere,
            "weighting": request.options.weighting,
            "source_capture": &stack.manifest.capture,
        });
        let mut files = write_database(&out.join(name), &triplets, &onto, stack, provenance)?;
        files.extend(write_renders(&out.join(name), &triplets, &request.renders)?);
        timings.write_s += t.elapsed().as_secs_f64();
        steps.push(step_report(
            name,
            &from_normals,
            &onto,
            &correspondence,
            &triplets,
            files,
        ));
        (from, from_normals) = (triplets, onto);
    }

    let report = TransferReport {
        format: "reflectd-transfer/1".into(),
        source: source_dir.to_owned(),
        target: target_name,
        weighting: request.options.weighting,
        window: request.options.correspond.window,
        sigma: request.options.correspond.sigma,
        source_object_pixels,
        source_pixels: source_normals_pixels,
        steps,
        timings,
    };
    Ok(report)
}

fn sphere(size: u32) -> Result<NormalMap, TransferError> {
    const MAX: u32 = target::MAX_IMAGE_SIDE;
    if !(8..=MAX).contains(&size) {
        return Err(TransferError::SphereSize { size, max: MAX });
    }
    Ok(NormalMap::sphere(size))
}

fn step_report(
    name: &str,
    source: &NormalMap,
    target: &NormalMap,
    correspondence: &Correspondence,
    triplets: &Triplets,
    files: Vec<String>,
) -> TransferStep {
    let mut angles: Vec<f64> = Vec::new();
    let mut distance = 0.0f64;
    for (t, m) in correspondence.source_index.iter().enumerate() {
        if let Some(s) = m {
            let (a, b) = (source.normals[*s as usize], target.normals[t]);
            let dot: f32 = (0..3).map(|i| a[i] * b[i]).sum();
            angles.push((dot.clamp(-1.0, 1.0) as f64).acos().to_degrees());
            distance += correspondence.distance[t] as f64;
        }
    }
    let n = angles.len();
    let mean = angles.iter().sum::<f64>() / n.max(1) as f64;
    angles.sort_by(f64::total_cmp);
    let p95 = angles
        .get(((n.max(1) - 1) as f64 * 0.95) as usize)
        .copied()
        .unwrap_or(0.0);
    TransferStep {
        database: name.to_string(),
        width: target.width,
        height: target.height,
        target_pixels: n,
        fallback_pixels: correspondence.fallback_pixels,
        mean_normal_difference_deg: mean,
        p95_normal_difference_deg: p95,
        mean_window_distance: distance / n.max(1) as f64,
        frames: triplets.azimuths_deg.len() * triplets.zeniths_deg.len(),
        files,
    }
}

/// The frame file of a grid cell, relative to the database's folder.
fn frame_name(azimuth_deg: f64, zenith_deg: f64) -> String {
    format!("frames/azimuth-{azimuth_deg:.1}-zenith-{zenith_deg:.1}.exr")
}

/// Write a transferred database as a stack: one EXR frame per sampled (φ, θ) lit by a
/// distant light from that direction, `stack.json`, the triplets under
/// `results/sampling/`, the target's normals (`normals.exr`) and a contact sheet.
/// Returns the files written, relative to `dir`.
fn write_database(
    dir: &Path,
    triplets: &Triplets,
    normals: &NormalMap,
    source: &Stack,
    provenance: serde_json::Value,
) -> Result<Vec<String>, TransferError> {
    let mkdir = |d: &Path| {
        std::fs::create_dir_all(d).map_err(|error| StoreError::Write {
            path: d.to_owned(),
            error,
        })
    };
    let sampling = dir.join(RESULTS_DIR).join(SAMPLING_DIR);
    mkdir(&dir.join("frames"))?;
    mkdir(&sampling)?;
    let (w, h) = (triplets.width, triplets.height);
    let (azimuths, zeniths) = (&triplets.azimuths_deg, &triplets.zeniths_deg);

    let cells: Vec<(usize, usize)> = (0..zeniths.len())
        .flat_map(|z| (0..azimuths.len()).map(move |a| (a, z)))
        .collect();
    let frames: Vec<FrameEntry> = cells
        .iter()
        .map(|&(a, z)| {
            let (az, zen) = (azimuths[a], zeniths[z]);
            let image = frame_name(az, zen);
            exr_io::write(
                &dir.join(&image),
                &Image::from_rgb(w, h, &triplets.frame(a, z)),
            )?;
            let (phi, theta) = (az.to_radians(), zen.to_radians());
            let direction = DVec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            Ok(FrameEntry {
                azimuth_deg: Some(az),
                zenith_deg: Some(zen),
                ..FrameEntry::new(
                    image,
                    LightSpec::Directional {
                        direction,
                        intensity: None,
                    },
                )
            })
        })
        .collect::<Result<_, TransferError>>()?;

    // The source's camera, re-centred on the target's image: the database is a rendering,
    // so only the frame's size and the world frame's axes carry over.
    let mut camera = source.manifest.camera;
    camera.intrinsics.cx = w as f64 / 2.0;
    camera.intrinsics.cy = h as f64 / 2.0;
    (camera.width, camera.height) = (w, h);
    let manifest = StackManifest {
        format: FORMAT.into(),
        camera,
        surface: source.manifest.surface,
        white_reflectance: None,
        frames,
        ground_truth: None,
        capture: Some(provenance),
    };
    write_atomic(&dir.join(MANIFEST_FILE), manifest.to_json().as_bytes())?;
    triplets.write(&sampling.join(TRIPLETS_FILE))?;
    exr_io::write(&dir.join("normals.exr"), &normals.to_image())?;
    let (sheet_w, sheet_h, sheet) = contact_sheet(triplets);
    png_io::write(&dir.join(SHEET_FILE), sheet_w, sheet_h, 3, &sheet)?;

    let mut files: Vec<String> = vec![MANIFEST_FILE.into()];
    files.extend(
        cells
            .iter()
            .map(|&(a, z)| frame_name(azimuths[a], zeniths[z])),
    );
    files.extend([
        format!("{RESULTS_DIR}/{SAMPLING_DIR}/{TRIPLETS_FILE}"),
        "normals.exr".into(),
        SHEET_FILE.into(),
    ]);
    Ok(files)
}

/// Each requested (azimuth, zenith) rendered at the grid's nearest sampled position as
/// `render-azimuth-A-zenith-Z.png` (one scale, the 99.5th percentile of all of them
/// white, so they compare); returns the names.
fn write_renders(
    dir: &Path,
    triplets: &Triplets,
    renders: &[(f64, f64)],
) -> Result<Vec<String>, TransferError> {
    use super::luminance::nearest;
    let cells: Vec<(usize, usize)> = renders
        .iter()
        .map(|&(az, zen)| {
            (
                nearest(&triplets.azimuths_deg, az.rem_euclid(360.0), true),
                nearest(&triplets.zeniths_deg, zen, false),
            )
        })
        .collect();
    let frames: Vec<Vec<[f32; 3]>> = cells.iter().map(|&(a, z)| triplets.frame(a, z)).collect();
    let scale = characterise::percentile_scale(&frames.concat());
    let mut names = Vec::new();
    for (&(a, z), frame) in cells.iter().zip(&frames) {
        let name = format!(
            "render-azimuth-{}-zenith-{}.png",
            triplets.azimuths_deg[a].round(),
            triplets.zeniths_deg[z].round()
        );
        let bytes = characterise::encode(frame, scale);
        png_io::write(&dir.join(&name), triplets.width, triplets.height, 3, &bytes)?;
        names.push(name);
    }
    Ok(names)
}

/// Up to six azimuths (evenly spread) across and three zeniths (lowest, middle, highest)
/// down, one shared scale (the 99.5th percentile white), sRGB.
fn contact_sheet(triplets: &Triplets) -> (u32, u32, Vec<u8>) {
    let (na, nz) = (triplets.azimuths_deg.len(), triplets.zeniths_deg.len());
    let across: Vec<usize> = spread(na, 6);
    let down: Vec<usize> = spread(nz, 3);
    let (w, h) = (triplets.width as usize, triplets.height as usize);
    let (sheet_w, sheet_h) = (w * across.len(), h * down.len());
    let mut values = vec![[0.0f32; 3]; sheet_w * sheet_h];
    for (row, &z) in down.iter().enumerate() {
        for (col, &a) in across.iter().enumerate() {
            let frame = triplets.frame(a, z);
            for y in 0..h {
                let at = (row * h + y) * sheet_w + col * w;
                values[at..at + w].copy_from_slice(&frame[y * w..(y + 1) * w]);
            }
        }
    }
    let scale = characterise::percentile_scale(&values);
    (
        sheet_w as u32,
        sheet_h as u32,
        characterise::encode(&values, scale),
    )
}

/// `count` indices spread evenly over 0..n (all of them where n ≤ count).
fn spread(n: usize, count: usize) -> Vec<usize> {
    if n <= count {
        return (0..n).collect();
    }
    (0..count).map(|i| i * (n - 1) / (count - 1)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::svd::Svd;

    const AZIMUTHS: usize = 12;
    const ZENITHS: [f64; 8] = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 78.0];

    fn light(a: usize, z: usize) -> [f32; 3] {
        let (phi, theta) = (
            (a as f64 * 360.0 / AZIMUTHS as f64).to_radians(),
            ZENITHS[z].to_radians(),
        );
        [
            (theta.sin() * phi.cos()) as f32,
            (theta.sin() * phi.sin()) as f32,
            theta.cos() as f32,
        ]
    }

    /// A Lambertian surface of albedo (0.8, 0.6, 0.4) on the normal map, shaded by each
    /// grid light: max(0, n·l).
    fn lambertian_shading(normals: &NormalMap, a: usize, z: usize) -> Vec<f32> {
        let l = light(a, z);
        normals
            .normals
            .iter()
            .zip(&normals.valid)
            .map(|(n, v)| {
                let d: f32 = (0..3).map(|i| n[i] * l[i]).sum();
                if *v { d.max(0.0) } else { 0.0 }
            })
            .collect()
    }

    const ALBEDO: [f32; 3] = [0.8, 0.6, 0.4];

    /// The triplets of a Lambertian object, decomposed by the characterisation's SVD.
    fn lambertian_triplets(normals: &NormalMap, components: usize) -> Triplets {
        let azimuths: Vec<f64> = (0..AZIMUTHS).map(|a| a as f64 * 30.0).collect();
        let mut out = Triplets::zeroed(
            normals.width,
            normals.height,
            azimuths,
            ZENITHS.to_vec(),
            components,
        );
        let shading: Vec<Vec<f32>> = (0..ZENITHS.len())
            .flat_map(|z| (0..AZIMUTHS).map(move |a| (a, z)))
            .map(|(a, z)| lambertian_shading(normals, a, z))
            .collect();
        for (p, _) in normals.valid.iter().enumerate().filter(|(_, v)| **v) {
            for (c, albedo) in ALBEDO.iter().enumerate() {
                let mut m = vec![0.0f64; AZIMUTHS * ZENITHS.len()];
                for a in 0..AZIMUTHS {
                    for z in 0..ZENITHS.len() {
                        m[a * ZENITHS.len() + z] = (albedo * shading[z * AZIMUTHS + a][p]) as f64;
                    }
                }
                let svd = Svd::of(&m, AZIMUTHS, ZENITHS.len(), components);
                let triplets = PixelTriplets {
                    sigma: svd.sigma[..components].iter().map(|s| *s as f32).collect(),
                    u: svd
                        .u
                        .iter()
                        .map(|u| u.iter().map(|x| *x as f32).collect())
                        .collect(),
                    v: svd
                        .v
                        .iter()
                        .map(|v| v.iter().map(|x| *x as f32).collect())
                        .collect(),
                };
                out.set_pixel(p, c, &triplets);
            }
        }
        out
    }

    /// A seeded generator (SplitMix64) for the perturbations.
    struct Rng(u64);
    impl Rng {
        fn unit(&mut self) -> f64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Fig. 6(b), (d): every normal rotated by an angle uniform in ±`max_deg` about a
    /// random axis perpendicular to it; rotations that would face away from the camera
    /// are halved until they do not.
    fn perturbed(normals: &NormalMap, max_deg: f64, seed: u64) -> NormalMap {
        let mut rng = Rng(seed);
        let mut out = normals.clone();
        for (n, v) in out.normals.iter_mut().zip(&normals.valid) {
            let (angle, turn) = (
                (2.0 * rng.unit() - 1.0) * max_deg.to_radians(),
                rng.unit() * std::f64::consts::TAU,
            );
            if !*v {
                continue;
            }
            let n0 = DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            let helper = if n0.z.abs() < 0.9 { DVec3::Z } else { DVec3::X };
            let e1 = n0.cross(helper).normalize();
            let e2 = n0.cross(e1);
            let axis = e1 * turn.cos() + e2 * turn.sin();
            let mut a = angle;
            let mut m = n0;
            for _ in 0..8 {
                m = n0 * a.cos() + axis.cross(n0) * a.sin();
                if m.z > 0.05 {
                    break;
                }
                a /= 2.0;
            }
            *n = [m.x as f32, m.y as f32, m.z as f32];
        }
        out
    }

    fn correlation(a: &[f64], b: &[f64]) -> f64 {
        let n = a.len() as f64;
        let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
        let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
        for (x, y) in a.iter().zip(b) {
            ab += (x - ma) * (y - mb);
            aa += (x - ma) * (x - ma);
            bb += (y - mb) * (y - mb);
        }
        if aa == 0.0 || bb == 0.0 {
            0.0
        } else {
            ab / (aa * bb).sqrt()
        }
    }

    /// Over every grid light and the green channel: the correlation of the transferred
    /// images with the target's own Lambertian shading and with the source's, and of the
    /// change the transfer made (transferred − source) with the change the shape asks for
    /// (target − source).
    struct Fig6 {
        with_target: f64,
        with_source: f64,
        of_change: f64,
    }

    fn fig6(source: &NormalMap, target: &NormalMap, transferred: &Triplets) -> Fig6 {
        let (mut tr, mut tg, mut sr) = (Vec::new(), Vec::new(), Vec::new());
        for z in 0..ZENITHS.len() {
            for a in 0..AZIMUTHS {
                let frame = transferred.frame(a, z);
                let (own, src) = (
                    lambertian_shading(target, a, z),
                    lambertian_shading(source, a, z),
                );
                for p in (0..frame.len()).filter(|p| target.valid[*p]) {
                    tr.push(frame[p][1] as f64);
                    tg.push((ALBEDO[1] * own[p]) as f64);
                    sr.push((ALBEDO[1] * src[p]) as f64);
                }
            }
        }
        let change: Vec<f64> = tr.iter().zip(&sr).map(|(t, s)| t - s).collect();
        let wanted: Vec<f64> = tg.iter().zip(&sr).map(|(t, s)| t - s).collect();
        Fig6 {
            with_target: correlation(&tr, &tg),
            with_source: correlation(&tr, &sr),
            of_change: correlation(&change, &wanted),
        }
    }

    #[test]
    fn eq7_raises_a_value_where_the_target_component_is_larger_and_lowers_it_where_smaller() {
        assert_eq!(eq7_factor(0.5, 0.5), 1.0);
        assert!((eq7_factor(0.6, 0.9) - 1.09).abs() < 1e-6);
        assert!((eq7_factor(0.9, 0.6) - 0.91).abs() < 1e-6);
        // Magnitudes: the sign of a component does not count.
        assert!((eq7_factor(-0.2, 0.5) - 1.09).abs() < 1e-6);
    }

    #[test]
    fn fig6_with_the_weighting_the_target_shape_shows_and_without_it_the_source_is_copied() {
        let source = NormalMap::sphere(48);
        let triplets = lambertian_triplets(&source, 3);
        let identity: Vec<Option<u32>> = (0..source.pixel_count() as u32)
            .map(|p| source.valid[p as usize].then_some(p))
            .collect();
        for (max_deg, seed) in [(20.0, 6), (45.0, 7)] {
            let target = perturbed(&source, max_deg, seed);
            let copied = transfer_matched(&triplets, &source, &target, &identity, false).unwrap();
            let weighted = transfer_matched(&triplets, &source, &target, &identity, true).unwrap();
            let plain = fig6(&source, &target, &copied);
            let eq7 = fig6(&source, &target, &weighted);
            eprintln!(
                "±{max_deg}°: without Eq. 7 corr(target) {:.4} corr(source) {:.4}; with Eq. 7 \
                 corr(target) {:.4} corr(source) {:.4} corr(change) {:.4}",
                plain.with_target,
                plain.with_source,
                eq7.with_target,
                eq7.with_source,
                eq7.of_change
            );
            // Without the weighting, the images are the source's (to its three components in f16).
            assert!(plain.with_source > 0.999, "{}", plain.with_source);
            // With it, they move toward the target's own shading and away from the source's.
            assert!(eq7.with_target > plain.with_target);
            assert!(eq7.with_source < plain.with_source);
            assert!(eq7.of_change > 0.2, "{}", eq7.of_change);
        }
    }

    #[test]
    fn a_sphere_transferred_onto_itself_gets_its_own_matrices_back() {
        let sphere = NormalMap::sphere(32);
        let triplets = lambertian_triplets(&sphere, 3);
        let moved = transfer(&triplets, &sphere, &sphere, &TransferOptions::default()).unwrap();
        // Every window matches itself (distance 0), so no value is altered.
        for (t, m) in moved.correspondence.source_index.iter().enumerate() {
            if let Some(s) = m {
                let (a, b) = (sphere.normals[*s as usize], sphere.normals[t]);
                let dot: f32 = (0..3).map(|i| a[i] * b[i]).sum();
                assert!(dot > 0.999, "pixel {t} matched {s}");
            }
        }
        let (a, z) = (3, 4);
        let (before, after) = (triplets.frame(a, z), moved.triplets.frame(a, z));
        let err: f32 = before
            .iter()
            .zip(&after)
            .map(|(x, y)| (x[1] - y[1]).abs())
            .fold(0.0, f32::max);
        assert!(err < 0.02, "largest change {err}");
    }

    #[test]
    fn a_built_database_renders_its_matrices_and_reads_back_from_its_bytes() {
        let sphere = NormalMap::sphere(20);
        let triplets = lambertian_triplets(&sphere, 3);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.bin");
        triplets.write(&path).unwrap();
        let back = Triplets::read(&path).unwrap();
        assert_eq!(back.to_bytes(), triplets.to_bytes());
        // The fast frame against each pixel's matrix, Σ σ u vᵀ (the plain reference).
        for (a, z) in [(0, 0), (5, 3), (11, 7)] {
            let frame = back.frame(a, z);
            for (p, got) in frame.iter().enumerate() {
                for (c, got) in got.iter().enumerate() {
                    let m = back.pixel(p, c).luminance();
                    let want = m[a * ZENITHS.len() + z];
                    assert!((got - want).abs() <= 1e-6 * want.abs().max(1.0));
                }
            }
        }
    }

    #[test]
    fn bad_matches_are_refused_not_indexed() {
        let sphere = NormalMap::sphere(16);
        let triplets = lambertian_triplets(&sphere, 2);
        let short = vec![None; 10];
        assert!(matches!(
            transfer_matched(&triplets, &sphere, &sphere, &short, true),
            Err(TransferError::MatchCount { .. })
        ));
        let outside = vec![Some(10_000); sphere.pixel_count()];
        assert!(matches!(
            transfer_matched(&triplets, &sphere, &sphere, &outside, true),
            Err(TransferError::MatchOutside { .. })
        ));
        let other = NormalMap::sphere(20);
        assert!(matches!(
            transfer_matched(&triplets, &other, &sphere, &short, true),
            Err(TransferError::SourceSize { .. })
        ));
    }

    #[test]
    fn the_lit_mask_leaves_out_a_dark_backdrop() {
        let sphere = NormalMap::sphere(24);
        let triplets = lambertian_triplets(&sphere, 1);
        let mask = lit_mask(&triplets, 0.1);
        // The sphere's pixels are lit except at the very rim; the corners are not.
        assert!(!mask[0]);
        let inside = sphere.valid.iter().filter(|v| **v).count();
        let lit = mask.iter().filter(|m| **m).count();
        assert!(lit as f64 > 0.9 * inside as f64 && lit <= inside);
    }
}
