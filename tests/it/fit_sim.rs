//! The paintings paper's fit on a seeded simulated painting (1 % noise, flat fields):
//! normal, albedo, F0 and roughness against the simulator's ground truth.

use crate::common;

use std::sync::OnceLock;

use reflectd_reconstruct::fit::{self, FitOptions, Solver, Start};
use reflectd_reconstruct::model::Model;
use reflectd_reconstruct::pipeline::{GlossyRegion, ModelChoice, Recipe};
use tokio_util::sync::CancellationToken;

/// One simulated session at 200 x 150, shared by the tests (captured once).
fn session() -> &'static std::path::Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let profile = common::small_profile(200);
        let ps = Recipe {
            method: &reflectd_reconstruct::methods::PhotometricStereo,
            ..Default::default()
        };
        tokio::runtime::Runtime::new()
            .unwrap()
            .block_on(reflectd::scan::scan_simulated(
                &profile,
                &dir.path().join("s"),
                &ps,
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

#[test]
fn the_microfacet_fit_with_correction_meets_the_accuracy_goals() {
    let dir = copy_of_session();
    let recipe = Recipe {
        method: &reflectd_reconstruct::methods::PaintingsFit,
        model: ModelChoice::Auto,
        glossy: GlossyRegion::Mask("truth/glossy.png".into()),
        ..Recipe::default()
    };
    let report = reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &recipe).unwrap();
    assert_eq!(
        report.fit().unwrap().model,
        Model::Microfacet,
        "auto should pick the fuller model"
    );
    let gt = report.ground_truth.clone().unwrap();
    let all = &gt.all.normal;
    eprintln!(
        "microfacet: mean {:.3} deg, p95 {:.3}, above 5 deg {:.5}",
        all.mean_deg, all.p95_deg, all.fraction_above_5deg
    );
    assert!(
        all.mean_deg <= 0.3,
        "mean normal error {:.3} deg",
        all.mean_deg
    );
    assert!(all.fraction_above_5deg < 0.001);
    let glossy = gt.glossy.unwrap();
    assert!(glossy.normal.mean_deg <= 0.3);
    let spec = glossy.specular.unwrap();
    eprintln!(
        "glossy: F0 {:+.3} rel, roughness {:+.3} rel",
        spec.f0_relative_error, spec.roughness_relative_error
    );
    assert!(spec.f0_relative_error.abs() < 0.02, "{spec:?}");
    assert!(spec.roughness_relative_error.abs() < 0.02, "{spec:?}");
    for r in glossy.albedo.median_ratio {
        assert!((r - 1.0).abs() < 0.02, "glossy albedo ratio {r}");
    }
    let c = report.fit().unwrap().correction.clone().unwrap();
    assert_eq!(c.method, reflectd_reconstruct::correct::LobeEstimate::Joint);
    for f in [
        "normal.exr",
        "albedo.exr",
        "f0.exr",
        "roughness.exr",
        "residual.exr",
        "height.exr",
        "normal.png",
        "f0.png",
        "roughness.png",
        "height.png",
    ] {
        assert!(dir.path().join("results").join(f).is_file(), "{f}");
    }
}

/// The default fast path (Levenberg–Marquardt with the analytic Jacobian) against the
/// plain scalar reference (the paper's Nelder–Mead) on the same seeded stack: maps as
/// accurate, the same corrected F̄0 and σ̄, and per pixel no worse a minimum.
/// The default reconstruction, from disk a band of rows at a time (as for frames larger
/// than memory), makes the same maps as with the whole stack in memory: every per-pixel
/// step sees the same observations, and the steps over the whole frame (model choice,
/// glossy region, pooled lobe) the same pixels.
#[test]
fn a_stack_read_in_bands_makes_the_same_maps_as_in_memory() {
    let (whole, banded) = (copy_of_session(), copy_of_session());
    let in_memory =
        reflectd_reconstruct::pipeline::reconstruct_dir(whole.path(), &Recipe::default()).unwrap();
    assert!(in_memory.tiling.is_none());
    // 150 rows: four bands of 37 and one of 2.
    let recipe = Recipe {
        band_rows: Some(37),
        ..Default::default()
    };
    let in_bands = reflectd_reconstruct::pipeline::reconstruct_dir(banded.path(), &recipe).unwrap();
    let tiling = in_bands.tiling.unwrap();
    assert_eq!((tiling.band_rows, tiling.bands), (37, 5));
    // Model choice, fit (which finds the highlights and keeps their observations for the
    // seeds' pool and the region's), detection's verdicts, the refit: four reads of the
    // frames.
    assert_eq!(tiling.visits, 4);
    assert_eq!(
        in_bands.fit().unwrap().model,
        in_memory.fit().unwrap().model
    );
    assert_eq!(
        in_bands.fit().unwrap().correction,
        in_memory.fit().unwrap().correction
    );
    assert!(in_memory.fit().unwrap().correction.is_some());
    assert_eq!(
        in_bands
            .fit()
            .unwrap()
            .glossy_detection
            .as_ref()
            .map(|d| d.region_pixels),
        in_memory
            .fit()
            .unwrap()
            .glossy_detection
            .as_ref()
            .map(|d| d.region_pixels)
    );
    common::assert_same_maps(whole.path(), banded.path());
}

/// The observations the fit keeps for the §5.3 pools are every highlight pixel's, as a
/// gather from the bands would have them: the seeds' lobe and the region's come out
/// the same either way. Past its budget the fit keeps none (the pools then gather).
#[test]
fn the_fits_kept_highlights_make_the_pools_a_gather_makes() {
    use reflectd_reconstruct::correct;
    let (_, acc, _) = reflectd_reconstruct::pipeline::load_stack(&session().join("s")).unwrap();
    let options = FitOptions {
        model: Model::Microfacet,
        ..FitOptions::default()
    };
    let fit_keeping = |max_bytes| {
        let keep = fit::Keep {
            pixels: &correct::is_highlight,
            max_bytes,
        };
        fit::fit_stack_reporting(&acc, &options, &|_, _| {}, &|| false, &keep).unwrap()
    };
    let (stack_fit, kept) = fit_keeping(usize::MAX);
    let kept = kept.unwrap();
    let highlights: Vec<usize> = (stack_fit.fits.iter().enumerate())
        .filter(|(_, f)| f.as_ref().is_some_and(correct::is_highlight))
        .map(|(p, _)| p)
        .collect();
    assert!(
        highlights.len() > 100,
        "{} highlight pixels",
        highlights.len()
    );
    assert_eq!(kept.pixels(), highlights);
    let seeds = correct::glossy_seeds(&stack_fit);
    let (with_kept, gathered) = (
        correct::seed_lobe(&acc, Some(&kept), &stack_fit, &seeds, &options).unwrap(),
        correct::seed_lobe(&acc, None, &stack_fit, &seeds, &options).unwrap(),
    );
    assert!(with_kept.is_some());
    assert_eq!(with_kept, gathered);
    let (region, _) = correct::detect_glossy(&acc, Some(&kept), &stack_fit, &options)
        .unwrap()
        .unwrap();
    assert_eq!(
        correct::joint(&acc, Some(&kept), &stack_fit, &region, &options, None).unwrap(),
        correct::joint(&acc, None, &stack_fit, &region, &options, None).unwrap()
    );
    // One pixel's worth too few bytes.
    let bytes = highlights.len()
        * reflectd_reconstruct::bands::PixelSet::bytes_per_pixel(acc.geometry().lights.len());
    let (short, none) = fit_keeping(bytes - 1);
    assert!(none.is_none());
    assert_eq!(short.fits, stack_fit.fits);
}

/// The fit made in parts as a cluster runs it (`--part I/N` phase by phase, every part's
/// phase before any part's next, then `--merge`) makes the maps of a single run, bit for
/// bit; a part early for its phase, or a merge before every phase is done, names the
/// parts missing; another recipe's parts are refused.
#[test]
fn a_fit_made_in_parts_makes_the_maps_of_one_run() {
    use reflectd_reconstruct::pipeline::parts::{Part, PartStep, Phase, merge, run_part};
    let (whole, split) = (copy_of_session(), copy_of_session());
    let single =
        reflectd_reconstruct::pipeline::reconstruct_dir(whole.path(), &Recipe::default()).unwrap();
    // 150 rows in three parts of 50, each read in bands of 20.
    let recipe = Recipe {
        band_rows: Some(20),
        ..Default::default()
    };
    let part = |index| Part { index, count: 3 };
    let dir = split.path();
    assert_eq!(
        run_part(dir, &recipe, part(2)).unwrap(),
        PartStep::Ran {
            phase: Phase::Fit,
            next: Some(Phase::Detect)
        }
    );
    let early = run_part(dir, &recipe, part(2)).unwrap_err().to_string();
    assert!(
        early.contains("phase `fit` is not finished by part(s) 1, 3 of 3"),
        "{early}"
    );
    let early = merge(dir, &recipe).unwrap_err().to_string();
    assert!(early.contains("part(s) 1, 3 of 3"), "{early}");
    for (phase, next) in [
        (Phase::Fit, Some(Phase::Detect)),
        (Phase::Detect, Some(Phase::Refit)),
        (Phase::Refit, None),
    ] {
        for index in 1..=3 {
            if (phase, index) == (Phase::Fit, 2) {
                continue;
            }
            assert_eq!(
                run_part(dir, &recipe, part(index)).unwrap(),
                PartStep::Ran { phase, next },
                "part {index}, phase {phase}"
            );
        }
        if phase == Phase::Detect {
            let early = merge(dir, &recipe).unwrap_err().to_string();
            assert!(
                early.contains("phase `refit` is not finished by part(s) 1, 2, 3"),
                "{early}"
            );
        }
    }
    assert_eq!(run_part(dir, &recipe, part(1)).unwrap(), PartStep::Finished);
    let other = Recipe {
        model: ModelChoice::Paper,
        ..recipe.clone()
    };
    let refused = merge(dir, &other).unwrap_err().to_string();
    assert!(
        refused.contains("made by another reconstruction"),
        "{refused}"
    );

    let merged = merge(dir, &recipe).unwrap();
    assert_eq!(merged.parts, Some(3));
    let (one, parts) = (single.fit().unwrap(), merged.fit().unwrap());
    assert_eq!(parts.model, one.model);
    assert_eq!(parts.model_selection, one.model_selection);
    assert!(one.correction.is_some());
    assert_eq!(parts.correction, one.correction);
    assert_eq!(parts.glossy_detection, one.glossy_detection);
    assert_eq!(merged.valid_pixels, single.valid_pixels);
    common::assert_same_maps(whole.path(), split.path());
    assert!(
        merged.instruction_sets.is_empty(),
        "{:?}",
        merged.instruction_sets
    );

    // A part fitted on another kind of vector unit: the merge says so in its report.
    let here = reflectd_reconstruct::kernel::simd::instruction_set().name;
    let other = if here == "portable" {
        "avx2+fma"
    } else {
        "portable"
    };
    let file = dir.join("parts/fit-2-of-3.part");
    let bytes = std::fs::read(&file).unwrap();
    let end = bytes.iter().position(|b| *b == b'\n').unwrap();
    let header = String::from_utf8(bytes[..end].to_vec()).unwrap().replace(
        &format!("\"instruction_set\":\"{here}\""),
        &format!("\"instruction_set\":\"{other}\""),
    );
    assert!(header.contains(other), "{header}");
    std::fs::write(&file, [header.as_bytes(), &bytes[end..]].concat()).unwrap();
    let mut both = vec![here.to_string(), other.to_string()];
    both.sort();
    assert_eq!(merge(dir, &recipe).unwrap().instruction_sets, both);
}

#[test]
fn the_fast_path_matches_the_scalar_reference() {
    let run = |solver: Solver| {
        let dir = copy_of_session();
        let recipe = Recipe {
            model: ModelChoice::Microfacet,
            glossy: GlossyRegion::Mask("truth/glossy.png".into()),
            solver,
            ..Recipe::default()
        };
        reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &recipe).unwrap()
    };
    let (fast, reference) = (run(Solver::LevenbergMarquardt), run(Solver::NelderMead));
    let (f, r) = (
        fast.ground_truth.clone().unwrap().all.normal,
        reference.ground_truth.clone().unwrap().all.normal,
    );
    eprintln!(
        "normal error: fast mean {:.3} deg, above 5 deg {:.5}; reference mean {:.3} deg, above 5 deg {:.5}",
        f.mean_deg, f.fraction_above_5deg, r.mean_deg, r.fraction_above_5deg
    );
    assert!(f.mean_deg <= r.mean_deg + 0.01, "{f:?} vs {r:?}");
    assert!(f.fraction_above_5deg <= r.fraction_above_5deg + 2e-4);
    let (fc, rc) = (
        fast.fit().unwrap().correction.clone().unwrap(),
        reference.fit().unwrap().correction.clone().unwrap(),
    );
    eprintln!(
        "uniform lobe: fast F0 {:.5} sigma {:.5}; reference F0 {:.5} sigma {:.5}",
        fc.f0, fc.sigma, rc.f0, rc.sigma
    );
    assert!((fc.f0 / rc.f0 - 1.0).abs() < 0.01 && (fc.sigma / rc.sigma - 1.0).abs() < 0.01);

    // Pixel by pixel: the fast path's minimum is rarely above the simplex's.
    let (_, acc, _) = reflectd_reconstruct::pipeline::load_stack(&session().join("s")).unwrap();
    let frame = acc.surface_frame();
    let options = |solver| FitOptions {
        model: Model::Microfacet,
        solver,
        ..FitOptions::default()
    };
    let (lm, nm) = (
        options(Solver::LevenbergMarquardt),
        options(Solver::NelderMead),
    );
    let outcomes: Vec<(bool, bool)> = acc
        .map_pixels(|_, obs| {
            let f = fit::fit_pixel(obs, &frame, &lm)?;
            let r = fit::fit_pixel(obs, &frame, &nm)?;
            Some((f.cost > r.cost * 1.05 + 1e-7, r.cost > f.cost * 1.05 + 1e-7))
        })
        .into_iter()
        .flatten()
        .collect();
    let worse = outcomes.iter().filter(|o| o.0).count();
    let better = outcomes.iter().filter(|o| o.1).count();
    eprintln!(
        "fast path above the simplex's minimum at {worse} px, below it at {better} px (of {})",
        outcomes.len()
    );
    assert!(
        worse * 100 < outcomes.len(),
        "{worse} of {}",
        outcomes.len()
    );
}

#[test]
fn the_paper_model_is_reported_beside_it() {
    let dir = copy_of_session();
    let recipe = Recipe {
        method: &reflectd_reconstruct::methods::PaintingsFit,
        model: ModelChoice::Paper,
        glossy: GlossyRegion::Mask("truth/glossy.png".into()),
        ..Recipe::default()
    };
    let report = reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &recipe).unwrap();
    let all = report.ground_truth.unwrap().all.normal;
    eprintln!(
        "paper model: mean {:.3} deg, p95 {:.3}",
        all.mean_deg, all.p95_deg
    );
    // The simplified model meets the simulator's Fresnel and shadowing as model error.
    assert!(all.mean_deg < 1.2, "{all:?}");
    assert!(
        all.mean_deg > 0.3,
        "the paper's model should not match the fuller one: {all:?}"
    );
}

/// What fits from `start` found, against the same fits started at the truth.
#[derive(Debug, Default)]
struct FalseMinima {
    /// Fits that end above the cost of the truth-started fit (off and on the varnish).
    matte: usize,
    glossy: usize,
    /// Of those, fits that end with F0 above 0.5: the lobe swallowing a highlight.
    high_f0: usize,
}

fn false_minima(
    acc: &reflectd_reconstruct::Accumulator,
    model: Model,
    solver: Solver,
    start: Start,
) -> FalseMinima {
    let (_, _, glossy) =
        reflectd::store::png_io::read_gray(&session().join("s/truth/glossy.png")).unwrap();
    let truth = |name: &str| {
        reflectd_core::store::exr_io::read_rgb(&session().join("s/truth").join(name)).unwrap()
    };
    let (normal, f0, sigma) = (truth("normal.exr"), truth("f0.exr"), truth("roughness.exr"));
    let options = FitOptions {
        model,
        solver,
        start,
        ..FitOptions::default()
    };
    let frame = acc.surface_frame();
    acc.map_pixels(|pixel, obs| {
        let fitted = fit::fit_pixel(obs, &frame, &options)?;
        let n = normal.pixel(pixel);
        let n = glam::DVec3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        let best = fit::fit_from(
            obs,
            &frame,
            &options,
            n,
            f0.pixel(pixel)[0] as f64,
            sigma.pixel(pixel)[0] as f64,
        );
        let worse = fitted.cost > best.cost * 1.05 + 1e-7;
        Some((worse, glossy[pixel] > 127, fitted.f0 > 0.5))
    })
    .into_iter()
    .flatten()
    .fold(
        FalseMinima::default(),
        |mut m, (worse, on_varnish, high)| {
            m.matte += (worse && !on_varnish) as usize;
            m.glossy += (worse && on_varnish) as usize;
            m.high_f0 += (worse && high) as usize;
            m
        },
    )
}

#[test]
fn dropping_the_brightest_responses_keeps_the_start_out_of_false_minima() {
    let (_, acc, _) = reflectd_reconstruct::pipeline::load_stack(&session().join("s")).unwrap();
    for solver in [Solver::NelderMead, Solver::LevenbergMarquardt] {
        for model in [Model::Paper, Model::Microfacet] {
            let plain = false_minima(&acc, model, solver, Start::Paper);
            let robust = false_minima(&acc, model, solver, Start::DropBrightest(3));
            eprintln!(
                "{solver:?} {model:?}: from the plain start {plain:?}, from the robust start {robust:?} (of 30000 px)"
            );
            // Where the free fit is the answer (off the varnish), false minima are rare
            // from either start. On the varnish most fits settle on a broad lobe instead of
            // the narrow truth: that is what the §5.3 correction is for (see the accuracy
            // test).
            assert!(
                robust.matte * 1000 < 30000,
                "{solver:?} {model:?}: {robust:?}"
            );
            // The false minimum the issue names (F0 near 0.65, 0.5 % of pixels from a plain
            // start) stays below 0.05 % from the robust start on this scene (measured: one
            // pixel from the plain start with the simplex, none from the robust one).
            assert!(
                robust.high_f0 <= plain.high_f0 && robust.high_f0 * 2000 < 30000,
                "{solver:?} {model:?}: {robust:?} vs {plain:?}"
            );
            if model == Model::Paper && solver == Solver::NelderMead {
                // With the paper's model the simplex, dropping the brightest responses
                // first avoids some of the varnish's false minima.
                assert!(robust.glossy < plain.glossy, "{robust:?} vs {plain:?}");
            }
        }
    }
}

#[test]
fn leave_one_out_predicts_each_light_and_the_specular_stays_put() {
    let dir = copy_of_session();
    let recipe = Recipe {
        method: &reflectd_reconstruct::methods::PaintingsFit,
        model: ModelChoice::Microfacet,
        glossy: GlossyRegion::Mask("truth/glossy.png".into()),
        ..Recipe::default()
    };
    let (model, loo) =
        reflectd_reconstruct::pipeline::evaluate_dir(dir.path(), &recipe, 2).unwrap();
    assert_eq!(model, Model::Microfacet);
    assert_eq!(loo.per_light.len(), 16);
    eprintln!(
        "leave-one-out: mean image error {:.4}",
        loo.mean_rms_relative_error
    );
    // 1 % sensor noise plus cast shadows the model cannot predict.
    assert!(loo.mean_rms_relative_error < 0.04, "{loo:?}");
    assert!(
        loo.per_light.iter().all(|l| l.rms_relative_error < 0.15),
        "{loo:?}"
    );
    let (f0, sigma) = (loo.f0.unwrap(), loo.sigma.unwrap());
    eprintln!("F0 spread {f0:?}; roughness spread {sigma:?}");
    assert!(f0.std < 0.005 && sigma.std < 0.002, "{f0:?} {sigma:?}");
    assert!(dir.path().join("results/evaluate.json").is_file());
}

#[test]
fn relight_renders_the_fitted_maps_under_a_new_light() {
    let dir = copy_of_session();
    reflectd_reconstruct::pipeline::reconstruct_dir(dir.path(), &Recipe::default()).unwrap();
    let out = dir.path().join("relit.png");
    let status = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .arg("relight")
        .arg(dir.path())
        .args(["--light=-0.3,0.1,0.3", "--out"])
        .arg(&out)
        .status()
        .unwrap();
    assert!(status.success());
    let exr = reflectd_core::store::exr_io::read_rgb(&out.with_extension("exr")).unwrap();
    assert_eq!((exr.width, exr.height), (200, 150));
    // Lit from the left: the left half is brighter than the right.
    let mean = |from: u32, to: u32| {
        let mut sum = 0.0;
        for j in 0..exr.height {
            for i in from..to {
                sum += exr.pixel((j * exr.width + i) as usize)[1] as f64;
            }
        }
        sum
    };
    assert!(mean(0, 100) > 1.1 * mean(100, 200));
    // A light behind the painting is refused.
    let refused = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .arg("relight")
        .arg(dir.path())
        .args(["--light", "0,0,-0.5"])
        .output()
        .unwrap();
    assert_eq!(refused.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&refused.stderr).contains("behind the surface"));

    // The enhancement modes from the command line: the same image the library renders
    // for the mode and its parameters.
    let relit = |args: &[&str], out: &std::path::Path| {
        std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .arg("relight")
            .arg(dir.path())
            .args(args)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap()
    };
    use reflectd_reconstruct::enhance::Mode;
    for (args, light, mode) in [
        (
            vec![
                "--light=-0.3,0.1,0.3",
                "--mode=specular",
                "--param=exponent=40",
            ],
            Some((glam::DVec3::new(-0.3, 0.1, 0.3), false)),
            Mode::from_params("specular", &[("exponent", 40.0)]).unwrap(),
        ),
        (
            vec![
                "--mode=raking",
                "--param=elevation=8",
                "--param=azimuth=200",
            ],
            None,
            Mode::from_params("raking", &[("elevation", 8.0), ("azimuth", 200.0)]).unwrap(),
        ),
    ] {
        let out = dir.path().join("mode.png");
        let run = relit(&args, &out);
        assert!(
            run.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&run.stderr)
        );
        let cli = reflectd_core::store::exr_io::read_rgb(&out.with_extension("exr")).unwrap();
        let lib =
            reflectd_reconstruct::pipeline::relight_mode(dir.path(), light, None, &mode).unwrap();
        assert_eq!(cli.data, lib.data, "{args:?}");
    }
    // A parameter of another mode is refused, naming those the mode takes.
    let refused = relit(
        &["--light=0,0,1", "--mode=specular", "--param=gain=2"],
        &dir.path().join("x.png"),
    );
    assert_eq!(refused.status.code(), Some(1));
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(message.contains("it takes kd, ks, exponent"), "{message}");
}
