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

/// The whole characterisation of a 256 x 256 stack of 12 x 10 frames on disk: reading
/// the frames band by band, every pixel's three SVDs, [13]'s correction, and the files.
/// Items are pixels (of three channels each); on both cores, as a session runs it.
#[divan::bench(sample_count = 3, sample_size = 1)]
fn characterise_stack_256(bencher: divan::Bencher) {
    use reflectd_core::geometry::{CameraModel, Intrinsics, Plane, Pose};
    use reflectd_core::image::Image;
    use reflectd_core::store::manifest::{FORMAT, FrameEntry, LightSpec, Stack, StackManifest};
    use reflectd_reconstruct::sampling::characterise::{SvdOptions, characterise};
    let size = 256u32;
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("frames")).unwrap();
    let mut frames = Vec::new();
    for a in 0..AZIMUTHS {
        for z in 0..ZENITHS {
            let (phi, theta) = (
                (a as f64 * 30.0).to_radians(),
                (10.0 + 7.0 * z as f64).to_radians(),
            );
            let l = glam::DVec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            let rgb: Vec<[f32; 3]> = (0..size * size)
                .map(|p| {
                    let (x, y) = (
                        (p % size) as f64 / size as f64,
                        (p / size) as f64 / size as f64,
                    );
                    let n = glam::DVec3::new(0.4 * (6.0 * x).sin(), 0.4 * (5.0 * y).cos(), 1.0)
                        .normalize();
                    let shade = n.dot(l).max(0.0);
                    let v = (0.5 * shade + 0.3 * shade.powi(40) + 0.02) as f32;
                    [v, 0.8 * v, 0.5 * v]
                })
                .collect();
            let image = format!("frames/{a}-{z}.exr");
            reflectd_core::store::exr_io::write(
                &dir.path().join(&image),
                &Image::from_rgb(size, size, &rgb),
            )
            .unwrap();
            frames.push(FrameEntry {
                azimuth_deg: Some(a as f64 * 30.0),
                zenith_deg: Some(10.0 + 7.0 * z as f64),
                ..FrameEntry::new(
                    image,
                    LightSpec::Directional {
                        direction: l,
                        intensity: None,
                    },
                )
            });
        }
    }
    let manifest = StackManifest {
        format: FORMAT.into(),
        camera: CameraModel {
            width: size,
            height: size,
            intrinsics: Intrinsics {
                fx: 1000.0,
                fy: 1000.0,
                cx: 128.0,
                cy: 128.0,
            },
            pose: Pose {
                position: glam::DVec3::new(0.0, 0.0, 1.0),
                look_at: glam::DVec3::ZERO,
                up: glam::DVec3::Y,
            },
        },
        surface: Plane {
            point: glam::DVec3::ZERO,
            normal: glam::DVec3::Z,
        },
        white_reflectance: None,
        frames,
        ground_truth: None,
        capture: None,
    };
    std::fs::write(dir.path().join("stack.json"), manifest.to_json()).unwrap();
    let stack = Stack::open(dir.path()).unwrap();
    let listener = reflectd_reconstruct::methods::Unwatched;
    // Where one run's time goes, for the note beside the bench's total.
    let t = characterise(&stack, &SvdOptions::default(), &listener)
        .unwrap()
        .timings;
    eprintln!(
        "characterise {size} x {size}: read {:.3} s, svd and correction {:.3} s, write {:.3} s",
        t.read_s, t.svd_s, t.write_s
    );
    bencher
        .counter(ItemsCount::new((size * size) as usize))
        .bench(|| characterise(&stack, &SvdOptions::default(), &listener).unwrap());
}
