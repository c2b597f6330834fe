//! Normal correspondence (§3.1 of the photometric-sampling paper): a 200 x 200 target
//! against the paper's 150 x 150 intermediate sphere, by the exhaustive search and by the
//! vantage-point index, and the whole transference (the indexed correspondence, then
//! Eqs. 7–8 for a 12 x 10 database of three components, then every one of its 120 frames
//! rendered). `cargo bench -p reflectd-reconstruct --bench transfer` prints target pixels
//! per second.

use divan::counter::ItemsCount;
use reflectd_reconstruct::sampling::NormalMap;
use reflectd_reconstruct::sampling::characterise::{PixelTriplets, Triplets};
use reflectd_reconstruct::sampling::correspond::{CorrespondOptions, correspond, correspond_plain};
use reflectd_reconstruct::sampling::transfer::{TransferOptions, transfer};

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

/// A database on the sphere: three components per pixel and channel, smooth in the
/// normal (the values do not change the work, only its size).
fn sphere_database(sphere: &NormalMap) -> Triplets {
    let (azimuths, zeniths): (Vec<f64>, Vec<f64>) = (
        (0..12).map(|a| a as f64 * 30.0).collect(),
        (0..10).map(|z| 10.0 + 7.0 * z as f64).collect(),
    );
    let unit = |n: usize, phase: f32| -> Vec<f32> {
        let v: Vec<f32> = (0..n).map(|i| (i as f32 * 0.4 + phase).cos()).collect();
        let len = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / len).collect()
    };
    let mut db = Triplets::zeroed(sphere.width, sphere.height, azimuths, zeniths, 3);
    for (p, n) in sphere.normals.iter().enumerate() {
        if sphere.valid[p] {
            for c in 0..3 {
                let t = PixelTriplets {
                    sigma: vec![n[2] * 3.0, n[0].abs(), n[1].abs()],
                    u: (0..3).map(|i| unit(12, n[0] + i as f32)).collect(),
                    v: (0..3).map(|i| unit(10, n[1] + i as f32)).collect(),
                };
                db.set_pixel(p, c, &t);
            }
        }
    }
    db
}

#[divan::bench(sample_count = 10, sample_size = 1)]
fn transfer_sphere_150_onto_200_and_render_120_frames(bencher: divan::Bencher) {
    let (sphere, target) = (NormalMap::sphere(150), smooth_target());
    let db = sphere_database(&sphere);
    let options = TransferOptions::default();
    bencher
        .counter(ItemsCount::new(target.pixel_count()))
        .bench(|| {
            let moved = transfer(&db, &sphere, &target, &options).unwrap();
            (0..12)
                .flat_map(|a| (0..10).map(move |z| (a, z)))
                .map(|(a, z)| moved.triplets.frame(a, z)[0][0])
                .sum::<f32>()
        });
}
