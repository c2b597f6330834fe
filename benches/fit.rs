//! The paintings paper's frame size: a seeded simulated 1121 x 1130, 16-light stack
//! (captured once through the simulated rig, 1 % noise, flat fields). Reports pixels per
//! second for the photometric-stereo start over the whole frame, and for the full
//! per-pixel fit (paper and microfacet models; the default fast path and the scalar
//! Nelder–Mead reference) on an evenly spread sample of pixels.
//! Run with `cargo bench --bench fit`; threads = the machine's cores.

use std::sync::OnceLock;

use divan::counter::ItemsCount;
use reflectd_reconstruct::fit::{FitOptions, Solver, fit_pixel};
use reflectd_reconstruct::model::Model;
use reflectd_reconstruct::pipeline::Recipe;
use reflectd_reconstruct::{Accumulator, loo, ps};

const WIDTH: u32 = 1121;
const HEIGHT: u32 = 1130;
/// Every 6th pixel each way: about 35,000 pixels per fit sample.
const FIT_STRIDE: usize = 6;

fn main() {
    eprintln!("threads: {}", rayon::current_num_threads());
    divan::main();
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

/// The default fit: Levenberg–Marquardt with the analytic Jacobian (simplex fallback).
#[divan::bench(args = [Model::Paper, Model::Microfacet], sample_count = 3, sample_size = 1)]
fn full_fit(bencher: divan::Bencher, model: Model) {
    fit_with(bencher, model, Solver::LevenbergMarquardt, None);
}

/// The default fit in the worker's own pool, where `reflectd reconstruct` runs it (it
/// should match the global pool above: a gap means the pool's tasks are unbalanced).
#[divan::bench(sample_count = 3, sample_size = 1)]
fn full_fit_in_the_worker_pool(bencher: divan::Bencher) {
    let pool = rayon::ThreadPoolBuilder::new().build().unwrap();
    fit_with(
        bencher,
        Model::Microfacet,
        Solver::LevenbergMarquardt,
        Some(&pool),
    );
}

/// The plain scalar reference: the paper's Nelder–Mead on the same pixels.
#[divan::bench(args = [Model::Paper, Model::Microfacet], sample_count = 3, sample_size = 1)]
fn full_fit_reference_simplex(bencher: divan::Bencher, model: Model) {
    fit_with(bencher, model, Solver::NelderMead, None);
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
    let options = FitOptions {
        model,
        solver,
        ..FitOptions::default()
    };
    let frame = acc.surface_frame();
    let fit = || acc.map_some_pixels(&pixels, |_, obs| fit_pixel(obs, &frame, &options));
    bencher
        .counter(ItemsCount::new(pixels.len()))
        .bench(|| match pool {
            Some(pool) => pool.install(fit),
            None => fit(),
        });
}
