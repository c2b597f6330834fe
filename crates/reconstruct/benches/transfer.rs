//! Normal correspondence (§3.1 of the photometric-sampling paper): a 200 x 200 target
//! against the paper's 150 x 150 intermediate sphere, by the exhaustive search and by the
//! vantage-point index. `cargo bench -p reflectd-reconstruct --bench transfer` prints target
//! pixels per second.

use divan::counter::ItemsCount;
use reflectd_reconstruct::sampling::NormalMap;
use reflectd_reconstruct::sampling::correspond::{CorrespondOptions, correspond, correspond_plain};

fn main() {
    divan::main();
}

/// A smooth, deterministic 200 x 200 surface: a few sinusoids, slopes up to about 45°.
fn smooth_target() -> NormalMap {
    let size = 200u32;
    let waves = [
        (2.5f32, 0.05f32, 0.02f32, 0.3f32),
        (1.5, -0.03, 0.06, 1.7),
        (2.0, 0.07, -0.04, 4.1),
        (1.0, 0.02, 0.03, 2.2),
    ];
    let mut normals = Vec::with_capacity((size * size) as usize);
    for j in 0..size {
        for i in 0..size {
            let (x, y) = (i as f32, -(j as f32));
            let (mut hx, mut hy) = (0.0f32, 0.0f32);
            for (a, fx, fy, phase) in waves {
                let c = a * (fx * x + fy * y + phase).cos();
                hx += c * fx;
                hy += c * fy;
            }
            let len = (hx * hx + hy * hy + 1.0).sqrt();
            normals.push([-hx / len, -hy / len, 1.0 / len]);
        }
    }
    NormalMap {
        width: size,
        height: size,
        valid: vec![true; normals.len()],
        normals,
    }
}

#[divan::bench(sample_count = 3, sample_size = 1)]
fn correspond_plain_200_vs_sphere_150(bencher: divan::Bencher) {
    let (source, target) = (NormalMap::sphere(150), smooth_target());
    let options = CorrespondOptions::default();
    bencher
        .counter(ItemsCount::new(target.pixel_count()))
        .bench(|| correspond_plain(&source, &target, &options).unwrap());
}

#[divan::bench(sample_count = 10, sample_size = 1)]
fn correspond_indexed_200_vs_sphere_150(bencher: divan::Bencher) {
    let (source, target) = (NormalMap::sphere(150), smooth_target());
    let options = CorrespondOptions::default();
    bencher
        .counter(ItemsCount::new(target.pixel_count()))
        .bench(|| correspond(&source, &target, &options).unwrap());
}
