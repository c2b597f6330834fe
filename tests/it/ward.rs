//! The roughness-to-displacements paper's method (`ward-bump`) on its kind of sample: the
//! simulator's glossy printed sheet (`rig-profiles/sim-led5-sheet.toml`: five lights, an
//! embossed seal, three dents and a fold), against the simulator's ground truth, and the
//! paintings fit on the same stack beside it.
//!
//! How the texture is measured: the ratio of a map's luminance to the true albedo's,
//! divided by its median over the flat pixels (the simulator's diffuse term carries the
//! coating's Fresnel transmission, a uniform factor of about 0.95 the method rightly
//! leaves in). Its spread over the flat pixels is the noise; an artefact is what the
//! deformed pixels, or the flat pixels under the strongest highlights, show beyond it.

use std::path::Path;
use std::sync::OnceLock;

use glam::{DVec3, Vec3};
use reflectd_core::profile::Profile;
use reflectd_core::store::exr_io;
use reflectd_reconstruct::methods::{PaintingsFit, WardBump, ward_bump};
use reflectd_reconstruct::pipeline::{Recipe, reconstruct_dir};
use reflectd_reconstruct::results::{RESULTS_DIR, read_maps};
use tokio_util::sync::CancellationToken;

fn profile() -> Profile {
    Profile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-profiles/sim-led5-sheet.toml"))
        .unwrap()
}

fn ward() -> Recipe {
    Recipe {
        method: &WardBump,
        ..Recipe::default()
    }
}

/// One capture of the sheet, reconstructed by `ward-bump`, shared by the tests.
fn session() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(reflectd::scan::scan_simulated(
                &profile(),
                &dir.path().join("s"),
                &ward(),
                &mut |_| {},
                &CancellationToken::new(),
            ))
            .unwrap();
        dir
    })
    .path()
}

/// The session's frames in a fresh folder, for a reconstruction of its own.
fn copy_of_session() -> tempfile::TempDir {
    crate::common::copy_of_stack(&session().join("s"))
}

fn rgb(path: &Path) -> Vec<[f32; 3]> {
    let image = exr_io::read_rgb(path).unwrap();
    image
        .data
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect()
}

fn luminance(c: [f32; 3]) -> f64 {
    0.2126 * c[0] as f64 + 0.7152 * c[1] as f64 + 0.0722 * c[2] as f64
}

fn quantile(mut v: Vec<f64>, q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// What a reconstruction of the sheet got right, against the truth.
#[derive(Debug)]
struct Accuracy {
    /// Normal error (degrees) where the truth tilts more than 2°: mean and p95.
    deformed_mean_deg: f64,
    deformed_p95_deg: f64,
    /// Where the sheet is flat (tilt under 0.05°): p95.
    flat_p95_deg: f64,
    /// The texture's relative error: its RMS over the flat pixels (the noise), over the
    /// deformed ones, and its 95th percentile magnitude there.
    texture_flat_rms: f64,
    texture_deformed_rms: f64,
    texture_deformed_p95: f64,
    /// The median relative error of flat pixels under the strongest highlights (the top
    /// quarter of the brightest frame's Ward lobe) less that under the weakest.
    highlight_offset: f64,
}

/// The truth's tilt (degrees) per pixel.
fn tilts(stack: &Path) -> Vec<f64> {
    rgb(&stack.join("truth/normal.exr"))
        .iter()
        .map(|n| (n[2] as f64).clamp(-1.0, 1.0).acos().to_degrees())
        .collect()
}

fn accuracy(stack: &Path, normal: &[[f32; 3]], texture: &[[f32; 3]]) -> Accuracy {
    let truth_normal = rgb(&stack.join("truth/normal.exr"));
    let truth_albedo = rgb(&stack.join("truth/albedo.exr"));
    let tilt = tilts(stack);
    let err: Vec<f64> = normal
        .iter()
        .zip(&truth_normal)
        .map(|(n, t)| {
            let (n, t) = (Vec3::from(*n).as_dvec3(), Vec3::from(*t).as_dvec3());
            if n.length() < 0.5 {
                return 90.0;
            }
            n.angle_between(t).to_degrees()
        })
        .collect();
    let deformed: Vec<usize> = (0..tilt.len()).filter(|i| tilt[*i] > 2.0).collect();
    let flat: Vec<usize> = (0..tilt.len()).filter(|i| tilt[*i] < 0.05).collect();
    let ratio: Vec<f64> = texture
        .iter()
        .zip(&truth_albedo)
        .map(|(a, t)| luminance(*a) / luminance(*t))
        .collect();
    let base = quantile(flat.iter().map(|i| ratio[*i]).collect(), 0.5);
    let rel = |i: &usize| ratio[*i] / base - 1.0;
    let flat_rel: Vec<f64> = flat.iter().map(rel).collect();
    let deformed_rel: Vec<f64> = deformed.iter().map(rel).collect();
    let highlight = highlight_strength(stack);
    let strength: Vec<f64> = flat.iter().map(|i| highlight[*i]).collect();
    let (q1, q3) = (quantile(strength.clone(), 0.25), quantile(strength, 0.75));
    let zone = |keep: &dyn Fn(f64) -> bool| {
        quantile(
            flat.iter()
                .filter(|i| keep(highlight[**i]))
                .map(rel)
                .collect(),
            0.5,
        )
    };
    Accuracy {
        deformed_mean_deg: deformed.iter().map(|i| err[*i]).sum::<f64>() / deformed.len() as f64,
        deformed_p95_deg: quantile(deformed.iter().map(|i| err[*i]).collect(), 0.95),
        flat_p95_deg: quantile(flat.iter().map(|i| err[*i]).collect(), 0.95),
        texture_flat_rms: rms(&flat_rel),
        texture_deformed_rms: rms(&deformed_rel),
        texture_deformed_p95: quantile(deformed_rel.iter().map(|r| r.abs()).collect(), 0.95),
        highlight_offset: zone(&|h| h > q3) - zone(&|h| h < q1),
    }
}

/// Per pixel, the strongest highlight a flat sheet shows in any frame (the simulator's
/// own lobe, m = 0.15, at normal incidence), from the stack's geometry.
fn highlight_strength(stack: &Path) -> Vec<f64> {
    let manifest = reflectd_core::store::manifest::Stack::open(stack)
        .unwrap()
        .manifest;
    let camera = manifest.camera;
    let points = reflectd_core::geometry::surface_points(&camera, &manifest.surface).unwrap();
    let eye = camera.pose.position;
    let m2 = 0.15f64 * 0.15;
    points
        .iter()
        .map(|x| {
            let Some(x) = x else { return 0.0 };
            manifest
                .frames
                .iter()
                .map(|f| {
                    let l = f.light.direction_from(*x);
                    let h = (l + (eye - *x).normalize()).normalize();
                    let c = h.dot(DVec3::Z);
                    (-(1.0 - c * c) / (c * c) / m2).exp()
                })
                .fold(0.0, f64::max)
        })
        .collect()
}

#[test]
fn ward_bump_finds_the_deformations_and_a_texture_without_their_artefacts() {
    let stack = session().join("s");
    let report: serde_json::Value = serde_json::from_slice(
        &std::fs::read(stack.join(RESULTS_DIR).join("report.json")).unwrap(),
    )
    .unwrap();
    let w = &report["ward"];
    let (rho_s, alpha) = (
        w["lobe"]["rho_s"].as_f64().unwrap(),
        w["lobe"]["alpha"].as_f64().unwrap(),
    );
    eprintln!(
        "lobe: rho_s {rho_s:.4} alpha {alpha:.4}; {} candidates ({:.1} %), {} unexplained",
        w["candidates"],
        100.0 * w["candidate_fraction"].as_f64().unwrap(),
        w["unexplained"]
    );
    // The coating is the simulator's Beckmann lobe, F0 0.05 and m 0.15: Ward's ρs and α
    // for it come out close to those, not equal (the models differ in their tails).
    assert!((0.045..0.065).contains(&rho_s), "{rho_s}");
    assert!((0.13..0.18).contains(&alpha), "{alpha}");

    let results = stack.join(RESULTS_DIR);
    let maps = read_maps(&results).unwrap();
    let corrected = accuracy(&stack, &maps.normal, &maps.albedo);
    let flat_normal = vec![[0.0, 0.0, 1.0]; maps.normal.len()];
    let uncorrected = accuracy(
        &stack,
        &flat_normal,
        &rgb(&results.join(format!("{}.exr", ward_bump::TEXTURE_UNCORRECTED))),
    );
    eprintln!("ward-bump: {corrected:#?}\nuncorrected (§3.2 only): {uncorrected:#?}");

    // Every deformed pixel is a candidate, and the flat sheet mostly is not.
    let candidates = reflectd_reconstruct::results::read_mask(
        &results.join("displacement_candidates.png"),
        (400, 300),
    )
    .unwrap();
    let tilt = tilts(&stack);
    let missed = (0..tilt.len())
        .filter(|i| tilt[*i] > 2.0 && !candidates[*i])
        .count();
    assert_eq!(missed, 0, "deformed pixels not found");
    let false_alarms = (0..tilt.len())
        .filter(|i| tilt[*i] < 0.05 && candidates[*i])
        .count();
    assert!(
        false_alarms < 2000,
        "{false_alarms} flat pixels taken for displaced"
    );

    // The bump map: within a degree on the deformations, flat where the sheet is.
    assert!(corrected.deformed_mean_deg < 0.5, "{corrected:?}");
    assert!(corrected.deformed_p95_deg < 1.2, "{corrected:?}");
    assert!(corrected.flat_p95_deg < 0.1, "{corrected:?}");
    // The texture: no deformation artefact beyond noise (RMS within 1.3x the flat
    // sheet's, 95 % of pixels within 3 %), where §3.2's texture alone has 20 % and more.
    assert!(corrected.texture_flat_rms < 0.02, "{corrected:?}");
    assert!(
        corrected.texture_deformed_rms < 1.3 * corrected.texture_flat_rms,
        "{corrected:?}"
    );
    assert!(corrected.texture_deformed_p95 < 0.03, "{corrected:?}");
    assert!(uncorrected.texture_deformed_p95 > 0.2, "{uncorrected:?}");
    // No highlight artefact: the flat pixels under the strongest highlights are within a
    // third of the noise of those under the weakest.
    assert!(
        corrected.highlight_offset.abs() < corrected.texture_flat_rms / 3.0,
        "{corrected:?}"
    );
}

/// The paintings fit on the same five frames, for the side-by-side in the notes: with
/// five lights its per-pixel fit of five parameters is starved where ward-bump's
/// global lobe is not.
#[test]
fn the_paintings_fit_on_the_same_sheet_side_by_side() {
    let dir = copy_of_session();
    reconstruct_dir(
        dir.path(),
        &Recipe {
            method: &PaintingsFit,
            ..Recipe::default()
        },
    )
    .unwrap();
    let fit = read_maps(&dir.path().join(RESULTS_DIR)).unwrap();
    let fit = accuracy(dir.path(), &fit.normal, &fit.albedo);
    let ward = read_maps(&session().join("s").join(RESULTS_DIR)).unwrap();
    let ward = accuracy(&session().join("s"), &ward.normal, &ward.albedo);
    eprintln!("paintings fit: {fit:#?}\nward-bump: {ward:#?}");
    assert!(ward.flat_p95_deg < fit.flat_p95_deg, "{ward:?} vs {fit:?}");
    assert!(
        ward.deformed_mean_deg < fit.deformed_mean_deg,
        "{ward:?} vs {fit:?}"
    );
    assert!(
        ward.texture_flat_rms < fit.texture_flat_rms,
        "{ward:?} vs {fit:?}"
    );
}

/// Seeded: the same stack on one thread gives the same maps, bit for bit, as the
/// capture's reconstruction on every core.
#[test]
fn ward_bump_repeats_exactly_whatever_the_threads() {
    let dir = copy_of_session();
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(|| reconstruct_dir(dir.path(), &ward()))
        .unwrap();
    let one = read_maps(&dir.path().join(RESULTS_DIR)).unwrap();
    let all = read_maps(&session().join("s").join(RESULTS_DIR)).unwrap();
    assert_eq!(one.normal, all.normal);
    assert_eq!(one.albedo, all.albedo);
    assert_eq!(one.height_map, all.height_map);
}

/// A ward-bump result relights with its Ward lobe: under a frame's own light the render
/// matches the captured frame, highlight and all, where the same maps without the lobe
/// (a Lambertian surface) miss the highlight.
#[test]
fn a_ward_bump_result_relights_with_its_lobe_like_the_captured_frame() {
    let stack_dir = session().join("s");
    let stack = reflectd_core::store::manifest::Stack::open(&stack_dir).unwrap();
    let geometry = reflectd_reconstruct::StackGeometry::from_manifest(&stack.manifest);
    let maps = read_maps(&stack_dir.join(RESULTS_DIR)).unwrap();
    // The light beside the camera: its highlight fills the middle of the view.
    let frame = &stack.manifest.frames[4];
    let reflectd_core::store::manifest::LightSpec::Point { position, .. } = frame.light else {
        panic!("the sheet's rig has point lights");
    };
    let captured = exr_io::read_rgb(&stack_dir.join(&frame.image)).unwrap();
    let ward =
        reflectd_reconstruct::pipeline::relight_image(&stack_dir, position, None, false).unwrap();
    let lambert = reflectd_reconstruct::relight::render(
        &geometry,
        &maps,
        reflectd_reconstruct::model::Model::Paper,
        &frame.light,
    );
    // The LEDs' true intensities differ from nominal by up to 10 % (the white board
    // calibrated that away in the reconstruction): compare after the one best scale.
    let misfit = |render: &[f32]| {
        let (mut num, mut den) = (0.0, 0.0);
        for (r, c) in render.iter().zip(&captured.data) {
            num += *r as f64 * *c as f64;
            den += *r as f64 * *r as f64;
        }
        let k = num / den;
        let err: f64 = render
            .iter()
            .zip(&captured.data)
            .map(|(r, c)| (k * *r as f64 - *c as f64).powi(2))
            .sum();
        let total: f64 = captured.data.iter().map(|c| (*c as f64).powi(2)).sum();
        (err / total).sqrt()
    };
    let (with_lobe, without) = (misfit(&ward.data), misfit(&lambert.data));
    eprintln!(
        "relit under light 4: relative RMS {with_lobe:.4} with the Ward lobe, {without:.4} without"
    );
    assert!(with_lobe < 0.03, "{with_lobe}");
    assert!(without > 3.0 * with_lobe, "{without} vs {with_lobe}");
}
