//! The photometric-sampling paper on simulated arm sessions: the luminance matrices'
//! SVD stored and read back, the share of the appearance three components hold per
//! material, the light's colour carried by the singular values, and the sine-fit
//! correction of its reference [13].

use std::path::Path;

use crate::common;

use reflectd_core::image::Image;
use reflectd_core::store::exr_io;
use reflectd_core::store::manifest::Stack;
use reflectd_reconstruct::methods::{self, MethodReport};
use reflectd_reconstruct::pipeline::Recipe;
use reflectd_reconstruct::sampling::characterise::{SamplingReport, Triplets};
use reflectd_reconstruct::sampling::luminance::SamplingGrid;
use tokio_util::sync::CancellationToken;

/// `rig-profiles/sim-arm-mannequin.toml` at 64 x 64 px (same field of view), the lamp on
/// eight zenith circles of twelve azimuths, with the object, material and lighting given.
fn mannequin(object: &str, material: &str, lighting: &str) -> reflectd_core::profile::Profile {
    let mut t: toml::Table = include_str!("../../rig-profiles/sim-arm-mannequin.toml")
        .parse()
        .unwrap();
    let px = 64i64;
    common::set(&mut t, "camera.width", px.into());
    common::set(&mut t, "camera.height", px.into());
    for (key, value) in [("fx", 320.0), ("fy", 320.0), ("cx", 32.0), ("cy", 32.0)] {
        common::set(&mut t, &format!("camera.intrinsics.{key}"), value.into());
    }
    common::set(&mut t, "camera.device.scene.object", object.into());
    common::set(&mut t, "camera.device.scene.material", material.into());
    common::set(&mut t, "camera.device.scene.lighting", lighting.into());
    let zeniths = [10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 78.0];
    let zeniths = toml::Value::Array(zeniths.map(Into::into).to_vec());
    common::set(&mut t, "arm.zenith_deg", zeniths);
    common::set(&mut t, "arm.azimuth_steps", 12.into());
    common::parse(&t).unwrap()
}

async fn session(
    object: &str,
    material: &str,
    lighting: &str,
    dir: &Path,
) -> (Stack, SamplingReport) {
    let profile = mannequin(object, material, lighting);
    let recipe = Recipe {
        method: methods::find("sampling").unwrap(),
        ..Default::default()
    };
    let outcome = reflectd::scan::scan_simulated(
        &profile,
        dir,
        &recipe,
        &mut |_| {},
        &CancellationToken::new(),
    )
    .await
    .unwrap();
    assert_eq!(outcome.capture.frames, 96);
    let MethodReport::Sampling(report) = outcome.report.method else {
        panic!("the sampling method's report");
    };
    (Stack::open(dir).unwrap(), *report)
}

fn frames(stack: &Stack) -> Vec<Image> {
    stack
        .manifest
        .frames
        .iter()
        .map(|f| exr_io::read_rgb(&stack.resolve(&f.image)).unwrap())
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stored_triplets_rebuild_the_frames_to_the_reported_error() {
    let dir = tempfile::tempdir().unwrap();
    let (stack, report) = session("head", "varnish", "halogen", dir.path()).await;
    assert_eq!(report.azimuths_deg.len(), 12);
    assert_eq!(report.zeniths_deg.len(), 8);
    let folder = dir.path().join("results/sampling");
    for name in [
        "sigma1.png",
        "u1-azimuth-0.png",
        "sigma1-u1-azimuth-0.png",
        "v1-zenith-30.png",
        "sigma1-v1-zenith-30.png",
        "rank1-azimuth-0-zenith-30.png",
        "frame-azimuth-0-zenith-30.png",
        "corrected-azimuth-0-zenith-30.png",
        "difference-azimuth-0-zenith-30.png",
        "sampling.json",
    ] {
        assert!(folder.join(name).is_file(), "{name}");
    }
    // The report on disk is the one returned.
    let on_disk: SamplingReport =
        serde_json::from_slice(&std::fs::read(folder.join("sampling.json")).unwrap()).unwrap();
    for (a, b) in on_disk.energy.g.iter().zip(&report.energy.g) {
        assert!((a - b).abs() < 1e-12);
    }

    let triplets = Triplets::read(&folder.join("triplets.bin")).unwrap();
    assert_eq!(
        (triplets.width, triplets.height, triplets.components),
        (64, 64, 3)
    );
    let grid = SamplingGrid::from_manifest(&stack.manifest).unwrap();
    let frames = frames(&stack);
    // Rebuild every pixel's green matrix from the file: the pooled error is the one
    // reported for k = 3 (f16 vectors add a little).
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for p in 0..64 * 64 {
        let m = triplets.pixel(p, 1).luminance();
        for a in 0..grid.azimuths() {
            for z in 0..grid.zeniths() {
                let truth = frames[grid.frame(a, z)].pixel(p)[1] as f64;
                err += (m[a * grid.zeniths() + z] as f64 - truth).powi(2);
                norm += truth * truth;
            }
        }
    }
    let measured = (err / norm).sqrt();
    let reported = report.relative_error.g[3];
    assert!(
        (measured - reported).abs() < 0.002,
        "rank-3 error from the file {measured:.5}, reported {reported:.5}"
    );
    // Three components hold most of a varnished head's appearance, not all of it.
    assert!(report.relative_error.g[0] == 1.0);
    assert!(reported > 0.01 && reported < 0.3, "{reported}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_components_hold_a_matte_sphere_and_the_halogen_s_warmth_is_in_sigma() {
    let dirs = [(); 3].map(|_| tempfile::tempdir().unwrap());
    let (_, matte_halogen) = session("sphere", "matte", "halogen", dirs[0].path()).await;
    let (_, matte_diffuse) = session("sphere", "matte", "diffuse", dirs[1].path()).await;
    let (_, varnish_halogen) = session("sphere", "varnish", "halogen", dirs[2].path()).await;
    let three = |r: &SamplingReport| r.energy_in_three().g;
    let error = |r: &SamplingReport| r.relative_error.g[3];
    for (name, r) in [
        ("matte/halogen", &matte_halogen),
        ("matte/diffuse", &matte_diffuse),
        ("varnish/halogen", &varnish_halogen),
    ] {
        eprintln!(
            "{name}: energy in three (G) {:.5}, rank-3 error {:.4}",
            three(r),
            error(r)
        );
    }
    // The paper: three components characterise at least 90 % of the appearance; of a
    // matte sphere, nearly all of it.
    for r in [&matte_halogen, &matte_diffuse, &varnish_halogen] {
        assert!(three(r) > 0.9);
    }
    assert!(error(&matte_halogen) < 0.05 && error(&matte_diffuse) < 0.05);

    // The same paint under the two lamps: σ1's red-to-blue ratio changes by the lamps'
    // spectra (halogen 1.318 / 0.567, the softbox 0.96 / 1.06).
    let warmth = |r: &SamplingReport| r.mean_sigma.r[0] / r.mean_sigma.b[0];
    let ratio = warmth(&matte_halogen) / warmth(&matte_diffuse);
    let spectra = (1.318 / 0.567) / (0.96 / 1.06);
    eprintln!(
        "σ1 R/B: halogen {:.3}, diffuse {:.3}, ratio {ratio:.3} (spectra {spectra:.3})",
        warmth(&matte_halogen),
        warmth(&matte_diffuse)
    );
    assert!((ratio / spectra - 1.0).abs() < 0.1, "{ratio} vs {spectra}");

    // [13]'s correction lifts shadows and lowers highlights.
    let c = &varnish_halogen.correction;
    eprintln!("correction on varnish: {c:?}");
    assert!(c.highlight_change.g < 0.0, "{c:?}");
    assert!(
        matte_diffuse.correction.shadow_change.g > 0.0,
        "{:?}",
        matte_diffuse.correction
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stack_without_arm_poses_is_refused_with_what_to_do() {
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let ps = Recipe {
        method: methods::find("ps").unwrap(),
        ..Default::default()
    };
    reflectd::scan::scan_simulated(
        &profile,
        dir.path(),
        &ps,
        &mut |_| {},
        &CancellationToken::new(),
    )
    .await
    .unwrap();
    let sampling = Recipe {
        method: methods::find("sampling").unwrap(),
        ..Default::default()
    };
    let e = reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &sampling).unwrap_err();
    let message = e.to_string();
    assert!(message.contains("azimuth_deg and zenith_deg"), "{message}");
    assert!(!dir.path().join("results/sampling").exists());
}
