//! The paintings paper's frame size: a seeded simulated 1121 x 1130, 16-light stack
//! (captured once through the simulated rig, 1 % noise, flat fields). Reports pixels per
//! second for the photometric-stereo start over the whole frame, and for the full
//! per-pixel fit (paper and microfacet models: the f32 SIMD lanes, the f64 fast path and
//! the scalar Nelder–Mead reference) on an evenly spread sample of pixels.
//! Run with `cargo bench --bench fit`; threads = the machine's cores. Before divan's
//! samples, a pre-pass fits the sample once with each solver and prints their pixels per
//! second and ratios, measured in the same run (this machine's speed drifts between runs).

use std::sync::OnceLock;
use std::time::Instant;

use divan::counter::ItemsCount;
use reflectd_reconstruct::fit::{FitOptions, PixelFit, Solver};
use reflectd_reconstruct::kernel::simd;
use reflectd_reconstruct::model::Model;
use reflectd_reconstruct::pipeline::Recipe;
use reflectd_reconstruct::{Accumulator, loo, ps};

const WIDTH: u32 = 1121;
const HEIGHT: u32 = 1130;
/// Every 6th pixel each way: about 35,000 pixels per fit sample.
const FIT_STRIDE: usize = 6;

fn main() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let set = simd::instruction_set();
    eprintln!(
        "threads: {}, cores: {cores}, SIMD: {} ({} f32 lanes)",
        rayon::current_num_threads(),
        set.name,
        set.lanes
    );
    compare_solvers();
    divan::main();
}

/// Fit the sample once with each solver and print the speeds and their ratios.
fn compare_solvers() {
    let acc = stack();
    let pixels = loo::sample(WIDTH, HEIGHT, FIT_STRIDE);
    for model in [Model::Paper, Model::Microfacet] {
        let timed = |solver| {
            let start = Instant::now();
            let fits = fit(acc, &pixels, model, solver);
            (pixels.len() as f64 / start.elapsed().as_secs_f64(), fits)
        };
        let (reference, _) = timed(Solver::NelderMead);
        let (fast, f64_fits) = timed(Solver::LevenbergMarquardt);
        let (lanes, lane_fits) = timed(Solver::SimdLevenbergMarquardt);
        // How far the lanes' normals are from the f64 path's on these pixels.
        let apart: Vec<f64> = lane_fits
            .iter()
            .zip(&f64_fits)
            .filter_map(|(l, f)| {
                Some(
                    l.as_ref()?
                        .normal
                        .angle_between(f.as_ref()?.normal)
                        .to_degrees(),
                )
            })
            .collect();
        let mean_apart = apart.iter().sum::<f64>() / apart.len().max(1) as f64;
        eprintln!(
            "{model:?} fit, {} px: Nelder–Mead reference {reference:.0} px/s, f64 fast path {fast:.0} px/s, \
             SIMD lanes {lanes:.0} px/s; SIMD / f64 fast path {:.2}x, SIMD / reference {:.1}x, \
             f64 fast path / reference {:.1}x; SIMD normals {mean_apart:.5} deg from the f64 path's on average",
            pixels.len(),
            lanes / fast,
            lanes / reference,
            fast / reference,
        );
    }
}
fn stack() -> &'static Accumulator {
    static ACC: OnceLock<(tempfile::TempDir, Accumulator)> = OnceLock::new();
    &ACC.get_or_init(|| {
        let text = include_str!("../rig-profiles/sim-led16-paper-size.toml");
        let profile =
            reflectd_core::profile::Profile::from_toml(text, "sim-led16-paper-size.toml".as_ref())
                .unwrap();
        let dir = tempfile::tempdir().unwrap();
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
                &tokio_util::sync::CancellationToken::new(),
            ))
            .unwrap();
        let (_, acc, _) =
            reflectd_reconstruct::pipeline::load_stack(&dir.path().join("s")).unwrap();
        (dir, acc)
    })
    .1
}

#[divan::bench(sample_count = 5, sample_size = 1)]
fn photometric_stereo_start(bencher: divan::Bencher) {
    let acc = stack();
    bencher
        .counter(ItemsCount::new((WIDTH * HEIGHT) as usize))
        .bench(|| ps::photometric_stereo(acc).unwrap());
}

/// The default fit where the CPU has vectors: Levenberg–Marquardt in f32 SIMD lanes
/// (simplex fallback in f64).
#[divan::bench(args = [Model::Paper, Model::Microfacet], sample_count = 3, sample_size = 1)]
fn full_fit_simd(bencher: divan::Bencher, model: Model) {
    fit_with(bencher, model, Solver::SimdLevenbergMarquardt, None);
}

/// The f64 fast path: Levenberg–Marquardt with the analytic Jacobian (simplex fallback).
#[divan::bench(args = [Model::Paper, Model::Microfacet], sample_count = 3, sample_size = 1)]
fn full_fit(bencher: divan::Bencher, model: Model) {
    fit_with(bencher, model, Solver::LevenbergMarquardt, None);
}

/// The default fit in the worker's own pool, where `reflectd reconstruct` runs it (it
/// should match the global pool above: a gap means the pool's tasks are unbalanced).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn full_fit_in_the_worker_pool(bencher: divan::Bencher) {
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    fit_with(bencher, Model::Microfacet, Solver::preferred(), Some(&pool));
}

/// The plain scalar reference: the paper's Nelder–Mead on the same pixels.
#[divan::bench(args = [Model::Paper, Model::Microfacet], sample_count = 3, sample_size = 1)]
fn full_fit_reference_simplex(bencher: divan::Bencher, model: Model) {
    fit_with(bencher, model, Solver::NelderMead, None);
}

/// The sample's fits with `solver`, through the batched entry point the pipeline uses.
fn fit(acc: &Accumulator, pixels: &[usize], model: Model, solver: Solver) -> Vec<Option<PixelFit>> {
    let options = FitOptions {
        model,
        solver,
        ..FitOptions::default()
    };
    acc.fit_some_pixels(pixels, &acc.surface_frame(), &options)
}

/// Fit the sample in `pool`, or in rayon's global pool.
fn fit_with(
    bencher: divan::Bencher,
    model: Model,
    solver: Solver,
    pool: Option<&rayon::ThreadPool>,
) {
    let acc = stack();
    let pixels = loo::sample(WIDTH, HEIGHT, FIT_STRIDE);
    let run = || fit(acc, &pixels, model, solver);
    bencher
        .counter(ItemsCount::new(pixels.len()))
        .bench(|| match pool {
            Some(pool) => pool.install(run),
            None => run(),
        });
}
