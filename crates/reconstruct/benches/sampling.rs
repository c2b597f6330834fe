//! The photometric-sampling kernels: the SVD of one pixel's 12 x 10 luminance matrix (the
//! sim-arm rigs' grid) by the fast path (Gram matrix + Householder/QL eigensolver), once
//! allocating (`Svd::of`) and once in a reused `SvdWorkspace` (`Svd::of_in`, what a
//! per-pixel loop should call), and by the one-sided Jacobi reference, in one run so their
//! ratios hold on any machine. `cargo bench -p reflectd-reconstruct --bench sampling`.
//!
//! Each case is one thread. A megapixel of three channels is 3 million SVDs, so on N cores
//! (pixels are independent and scale across them) it takes 3e6 / (items/s x N) seconds:
//! e.g. 170 Kitem/s on 2 cores is 3e6 / (1.7e5 x 2) = 8.8 s.

use divan::counter::ItemsCount;
use reflectd_reconstruct::sampling::svd::{Svd, SvdWorkspace};

fn main() {
    divan::main();
}

const MATRICES: usize = 4096;
const AZIMUTHS: usize = 12;
const ZENITHS: usize = 10;

/// Luminance-like matrices: a shaded point with a small lobe and a little noise.
fn matrices() -> Vec<Vec<f64>> {
    (0..MATRICES)
        .map(|k| {
            let n = [
                0.4 * (k as f64 * 0.37).sin(),
                0.4 * (k as f64 * 0.11).cos(),
                0.9,
            ];
            let mut m = Vec::with_capacity(AZIMUTHS * ZENITHS);
            for a in 0..AZIMUTHS {
                let phi = a as f64 / AZIMUTHS as f64 * std::f64::consts::TAU;
                for z in 0..ZENITHS {
                    let theta = (10.0 + 7.0 * z as f64).to_radians();
                    let l = [
                        theta.sin() * phi.cos(),
                        theta.sin() * phi.sin(),
                        theta.cos(),
                    ];
                    let shade = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
                    let noise = ((k * 131 + a * 17 + z * 7) % 101) as f64 * 1e-4;
                    m.push(0.5 * shade + 0.3 * shade.powi(40) + 0.02 + noise);
                }
            }
            m
        })
        .collect()
}

#[divan::bench(sample_count = 20)]
fn svd_gram_fast_path(bencher: divan::Bencher) {
    let ms = matrices();
    bencher.counter(ItemsCount::new(MATRICES)).bench(|| {
        ms.iter()
            .map(|m| Svd::of(m, AZIMUTHS, ZENITHS, 3).sigma[0])
            .sum::<f64>()
    });
}

#[divan::bench(sample_count = 20)]
fn svd_gram_workspace(bencher: divan::Bencher) {
    let ms = matrices();
    let mut workspace = SvdWorkspace::new();
    bencher.counter(ItemsCount::new(MATRICES)).bench_local(|| {
        ms.iter()
            .map(|m| Svd::of_in(&mut workspace, m, AZIMUTHS, ZENITHS, 3).sigma[0])
            .sum::<f64>()
    });
}

#[divan::bench(sample_count = 20)]
fn svd_one_sided_reference(bencher: divan::Bencher) {
    let ms = matrices();
    bencher.counter(ItemsCount::new(MATRICES)).bench(|| {
        ms.iter()
            .map(|m| Svd::reference(m, AZIMUTHS, ZENITHS, 3).sigma[0])
            .sum::<f64>()
    });
}
