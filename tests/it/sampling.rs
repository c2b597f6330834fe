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
    let MethodReport::Sampling { sampling: report } = outcome.report.method else {
        panic!("the sampling method's report");
    };
    (Stack::open(dir).unwrap(), *report)
}

/// A session on the simulated LED panel (no arm poses), reconstructed by photometric
/// stereo only.
async fn led_session(px: u32, dir: &Path) {
    let ps = Recipe {
        method: methods::find("ps").unwrap(),
        ..Default::default()
    };
    let profile = common::small_profile(px);
    reflectd::scan::scan_simulated(&profile, dir, &ps, &mut |_| {}, &CancellationToken::new())
        .await
        .unwrap();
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
        // Fig. 7: the head's reflectance on the paper's sphere; Fig. 11 of the two.
        "sphere/stack.json",
        "sphere/sheet.png",
        "eigenspace.csv",
        "singular_values.csv",
        "retained_variability.png",
        "eigenspace.svg",
    ] {
        assert!(folder.join(name).is_file(), "{name}");
        assert!(report.files.contains(&format!("sampling/{name}")), "{name}");
    }
    let sphere = report.sphere.as_ref().expect("the sphere's step");
    assert_eq!((sphere.width, sphere.height, sphere.frames), (150, 150, 96));
    assert_eq!(
        Stack::open(&folder.join("sphere"))
            .unwrap()
            .manifest
            .frames
            .len(),
        96
    );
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
    let dir = tempfile::tempdir().unwrap();
    led_session(64, dir.path()).await;
    let sampling = Recipe {
        method: methods::find("sampling").unwrap(),
        ..Default::default()
    };
    let e = reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &sampling).unwrap_err();
    let message = e.to_string();
    assert!(message.contains("azimuth_deg and zenith_deg"), "{message}");
    assert!(!dir.path().join("results/sampling").exists());
}

/// An ellipsoid (semi-axes 1, 0.7 and 0.6) as an OBJ of `rings` x `segments` quads,
/// counter-clockwise seen from outside: a target of another shape than the source's.
fn ellipsoid_obj(rings: usize, segments: usize) -> String {
    let mut obj = String::new();
    for r in 0..=rings {
        let theta = std::f64::consts::PI * r as f64 / rings as f64;
        for s in 0..segments {
            let phi = std::f64::consts::TAU * s as f64 / segments as f64;
            let (x, y, z) = (
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin() * 0.7,
                theta.cos() * 0.6,
            );
            obj.push_str(&format!("v {x} {y} {z}\n"));
        }
    }
    let at = |r: usize, s: usize| r * segments + s % segments + 1;
    for r in 0..rings {
        for s in 0..segments {
            let (a, b, c, d) = (at(r, s), at(r + 1, s), at(r + 1, s + 1), at(r, s + 1));
            obj.push_str(&format!("f {a} {b} {c}\nf {a} {c} {d}\n"));
        }
    }
    obj
}

/// The Pearson correlation of two equally long series.
fn correlation(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut ab, mut aa, mut bb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        ab += (x - ma) * (y - mb);
        aa += (x - ma).powi(2);
        bb += (y - mb).powi(2);
    }
    ab / (aa * bb).sqrt()
}

/// How well a transferred database shows its target's shape: over its frames, the
/// correlation of the green channel with n·l of the target's own normals (`normals.exr`),
/// the mean and the worst.
fn target_shape_shown(dir: &Path) -> (f64, f64) {
    let db = Stack::open(dir).unwrap();
    let normals =
        reflectd_reconstruct::sampling::target::read_normal_map(&dir.join("normals.exr")).unwrap();
    let (mut worst, mut sum): (f64, f64) = (1.0, 0.0);
    for (f, image) in db.manifest.frames.iter().zip(frames(&db)) {
        let (phi, theta) = (
            f.azimuth_deg.unwrap().to_radians(),
            f.zenith_deg.unwrap().to_radians(),
        );
        let l = [
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        ];
        let (mut shown, mut shape) = (Vec::new(), Vec::new());
        for (p, n) in normals.normals.iter().enumerate() {
            if normals.valid[p] {
                shown.push(image.pixel(p)[1] as f64);
                shape.push((0..3).map(|i| n[i] as f64 * l[i]).sum::<f64>().max(0.0));
            }
        }
        let r = correlation(&shown, &shape);
        worst = worst.min(r);
        sum += r;
    }
    (sum / db.manifest.frames.len() as f64, worst)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_head_s_reflectance_goes_onto_the_sphere_and_through_it_onto_an_ellipsoid() {
    use reflectd_reconstruct::sampling::target::View;
    use reflectd_reconstruct::sampling::transfer::{
        SessionTransfer, TargetShape, TransferReport, transfer_session,
    };
    let dirs = [(); 2].map(|_| tempfile::tempdir().unwrap());
    let (matte, _) = session("head", "matte", "halogen", dirs[0].path()).await;
    let (varnish, _) = session("head", "varnish", "halogen", dirs[1].path()).await;
    let out = tempfile::tempdir().unwrap();
    let mesh = out.path().join("ellipsoid.obj");
    std::fs::write(&mesh, ellipsoid_obj(24, 48)).unwrap();
    let unwatched = &reflectd_reconstruct::methods::Unwatched;

    // Onto the paper's sphere (Fig. 7), for each material.
    let onto_sphere = SessionTransfer {
        target: TargetShape::Sphere(48),
        renders: vec![(32.0, 41.0)],
        ..Default::default()
    };
    let mut spheres = Vec::new();
    for (stack, name) in [(&matte, "matte"), (&varnish, "varnish")] {
        let dest = out.path().join(name);
        let report = transfer_session(&stack.dir, &onto_sphere, &dest, unwatched).unwrap();
        assert_eq!(report.steps.len(), 1);
        let on_disk: TransferReport =
            serde_json::from_slice(&std::fs::read(dest.join("transfer.json")).unwrap()).unwrap();
        assert_eq!(
            on_disk.steps[0].target_pixels,
            report.steps[0].target_pixels
        );
        let db = Stack::open(&dest.join("sphere")).unwrap();
        assert_eq!(db.manifest.frames.len(), 96);
        assert_eq!(
            (db.manifest.camera.width, db.manifest.camera.height),
            (48, 48)
        );
        assert!(SamplingGrid::from_manifest(&db.manifest).is_ok());
        for f in [
            "sheet.png",
            "normals.exr",
            "results/sampling/triplets.bin",
            // The nearest sampled position to the one asked.
            "render-azimuth-30-zenith-40.png",
        ] {
            assert!(dest.join("sphere").join(f).is_file(), "{f}");
        }
        let step = &report.steps[0];
        eprintln!(
            "{name} onto the sphere: {} px, normals differ by {:.2} deg (p95 {:.2})",
            step.target_pixels, step.mean_normal_difference_deg, step.p95_normal_difference_deg
        );
        // A head's normals cover the sphere's nearly everywhere.
        assert!(report.steps[0].mean_normal_difference_deg < 15.0);
        spheres.push(frames(&db));
    }
    // The lamp's warmth and the paint's colour travel with the singular values: the
    // transferred sphere's mean R/B is the source head's (over the lit pixels of both).
    let red_over_blue = |images: &[Image], on: &dyn Fn(usize) -> bool| {
        let (mut r, mut b) = (0.0f64, 0.0f64);
        for image in images {
            for (p, px) in image.data.chunks_exact(3).enumerate() {
                if on(p) {
                    r += px[0] as f64;
                    b += px[2] as f64;
                }
            }
        }
        r / b
    };
    let head = reflectd_reconstruct::sampling::transfer::lit_mask(
        &Triplets::read(&varnish.dir.join("results/sampling/triplets.bin")).unwrap(),
        0.1,
    );
    let (head_rb, sphere_rb) = (
        red_over_blue(&frames(&varnish), &|p| head[p]),
        red_over_blue(&spheres[1], &|_| true),
    );
    eprintln!("varnish R/B: head {head_rb:.3}, sphere {sphere_rb:.3}");
    assert!((sphere_rb / head_rb - 1.0).abs() < 0.15);
    // The varnish's highlights go with it: its brightest samples stand further above its
    // median than the matte paint's do.
    let peak = |images: &[Image]| {
        let mut g: Vec<f32> = images
            .iter()
            .flat_map(|i| i.data.chunks_exact(3).map(|p| p[1]))
            .filter(|v| *v > 0.0)
            .collect();
        g.sort_by(f32::total_cmp);
        g[(g.len() - 1) * 999 / 1000] / g[g.len() / 2]
    };
    let (matte_peak, varnish_peak) = (peak(&spheres[0]), peak(&spheres[1]));
    eprintln!("p99.9 / median: matte {matte_peak:.2}, varnish {varnish_peak:.2}");
    assert!(varnish_peak > 1.5 * matte_peak);

    // Through the sphere onto a mesh (Fig. 8): the ellipsoid's own shape shows. Every
    // transferred frame of the matte head correlates with n·l of the ellipsoid's normals.
    let through = SessionTransfer {
        target: TargetShape::File {
            path: mesh.clone(),
            view: View::front(80, 60),
        },
        via_sphere: Some(48),
        ..Default::default()
    };
    let dest = out.path().join("ellipsoid");
    let report = transfer_session(&matte.dir, &through, &dest, unwatched).unwrap();
    assert_eq!(
        report
            .steps
            .iter()
            .map(|s| s.database.as_str())
            .collect::<Vec<_>>(),
        ["sphere", "target"]
    );
    let (mean, worst) = target_shape_shown(&dest.join("target"));
    eprintln!(
        "through the sphere: correlation of the transferred frames with the ellipsoid's n·l: mean {mean:.3}, worst {worst:.3}"
    );
    // Measured 0.81 and 0.72 (the lowest at the 10° circle, where n·l varies least and the
    // head's photometric-stereo normals and room light weigh most).
    assert!(mean > 0.75 && worst > 0.65, "mean {mean}, worst {worst}");
    // Directly (Fig. 8's top row), for comparison.
    let direct = SessionTransfer {
        via_sphere: None,
        ..through
    };
    let dest = out.path().join("ellipsoid-direct");
    transfer_session(&matte.dir, &direct, &dest, unwatched).unwrap();
    let (mean, worst) = target_shape_shown(&dest.join("target"));
    eprintln!("directly: mean {mean:.3}, worst {worst:.3}");
    assert!(mean > 0.7, "mean {mean}, worst {worst}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_transfer_from_an_uncharacterised_stack_says_what_to_run() {
    use reflectd_reconstruct::sampling::transfer::{SessionTransfer, transfer_session};
    let dir = tempfile::tempdir().unwrap();
    led_session(32, dir.path()).await;
    let out = tempfile::tempdir().unwrap();
    let e = transfer_session(
        dir.path(),
        &SessionTransfer::default(),
        out.path(),
        &reflectd_reconstruct::methods::Unwatched,
    )
    .err()
    .unwrap();
    let message = e.to_string();
    assert!(message.contains("--method sampling"), "{message}");
    assert!(std::fs::read_dir(out.path()).unwrap().next().is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn databases_cluster_by_light_whatever_the_shape_and_whether_transferred() {
    use reflectd_reconstruct::sampling::eigenspace::{
        chromatic_features, cumulative_features, eigenspace_of_stack, nearest_centroid_accuracy,
    };
    use reflectd_reconstruct::sampling::target::View;
    use reflectd_reconstruct::sampling::transfer::{
        SessionTransfer, TargetShape, lit_mask, transfer_session,
    };
    let work = tempfile::tempdir().unwrap();
    let mesh = work.path().join("ellipsoid.obj");
    std::fs::write(&mesh, ellipsoid_obj(24, 48)).unwrap();
    let targets = [
        ("sphere", TargetShape::Sphere(48)),
        (
            "ellipsoid",
            TargetShape::File {
                path: mesh,
                view: View::front(80, 60),
            },
        ),
    ];
    // Fig. 11(a), one material at a time: the mannequin's database and those transferred
    // onto other shapes, under each light; each database classified by the others.
    for material in ["matte", "varnish"] {
        let mut spaces = Vec::new();
        for lighting in ["halogen", "diffuse"] {
            let dir = work.path().join(format!("{material}-{lighting}"));
            session("head", material, lighting, &dir).await;
            let head = lit_mask(
                &Triplets::read(&dir.join("results/sampling/triplets.bin")).unwrap(),
                0.1,
            );
            spaces.push(eigenspace_of_stack(&dir, "head", lighting, Some(&head)).unwrap());
            for (shape, target) in &targets {
                let out = work.path().join(format!("{material}-{lighting}-{shape}"));
                let request = SessionTransfer {
                    target: target.clone(),
                    ..Default::default()
                };
                let report = transfer_session(
                    &dir,
                    &request,
                    &out,
                    &reflectd_reconstruct::methods::Unwatched,
                )
                .unwrap();
                let db = out.join(&report.steps[0].database);
                let on = reflectd_reconstruct::sampling::target::read_normal_map(
                    &db.join("normals.exr"),
                )
                .unwrap()
                .valid;
                spaces.push(eigenspace_of_stack(&db, shape, lighting, Some(&on)).unwrap());
            }
        }
        for s in &mut spaces {
            s.name = format!("{}/{}", s.name, s.light);
        }
        let shape_curves = nearest_centroid_accuracy(&cumulative_features(&spaces, 3)).unwrap();
        let colour = nearest_centroid_accuracy(&chromatic_features(&spaces, 3)).unwrap();
        for f in chromatic_features(&spaces, 3) {
            eprintln!(
                "{material} {}: σ shares (R, G, B) at k = 1: {:.3?}",
                f.group,
                &f.features[..3]
            );
        }
        eprintln!(
            "{material}: the light told from a held-out database: by the σ shares {colour:.3}, \
             by each channel's normalised curve {shape_curves:.3}"
        );
        let accuracy = colour;
        assert_eq!(accuracy, 1.0, "{material}");
    }
}
