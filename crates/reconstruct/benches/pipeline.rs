//! Throughput of the capture and reconstruction kernels on the default rig's frame size
//! (800 x 600, 16 lights, 4-exposure bracket). `cargo bench -p reflectd-reconstruct`
//! prints pixels per second.

use divan::counter::ItemsCount;
use reflectd_core::image::Image;
use reflectd_core::image::RawFrame;
use reflectd_core::profile::Profile;
use reflectd_core::store::manifest::LightSpec;
use reflectd_reconstruct::hdr;
use reflectd_reconstruct::{Accumulator, StackGeometry, ps};

fn main() {
    divan::main();
}

fn geometry(p: &Profile) -> StackGeometry {
    StackGeometry {
        camera: p.camera_model(),
        surface: p.surface,
        // Every LED, in order, as a capture of the whole panel lists them.
        lights: (0..p.lights.leds.len())
            .map(|led| LightSpec::Point {
                position: p.lights.leds[led].position,
                intensity: Some(p.led_intensity(led)),
            })
            .collect(),
        white_reflectance: None,
    }
}

/// A stack of smoothly varying frames (content does not change the work done).
fn accumulator(p: &Profile) -> Accumulator {
    let mut acc = Accumulator::new(geometry(p)).unwrap();
    let (w, h) = (p.camera.width, p.camera.height);
    for light in 0..p.lights.leds.len() {
        let mut frame = Image::new(w, h, 3);
        for (k, v) in frame.data.iter_mut().enumerate() {
            *v = 0.3 + 0.1 * ((k as f32 * 0.001 + light as f32).sin());
        }
        acc.add_frame(light, &frame, None).unwrap();
    }
    acc
}

#[divan::bench]
fn photometric_stereo(bencher: divan::Bencher) {
    let p = Profile::embedded_default();
    let acc = accumulator(&p);
    bencher
        .counter(ItemsCount::new(
            p.camera.width as usize * p.camera.height as usize,
        ))
        .bench(|| ps::photometric_stereo(&acc).unwrap());
}

#[divan::bench]
fn normalise_one_frame(bencher: divan::Bencher) {
    let p = Profile::embedded_default();
    let (w, h) = (p.camera.width, p.camera.height);
    let frame = Image::new(w, h, 3);
    bencher
        .counter(ItemsCount::new(w as usize * h as usize))
        .with_inputs(|| Accumulator::new(geometry(&p)).unwrap())
        .bench_local_values(|mut acc| {
            acc.add_frame(0, &frame, None).unwrap();
            acc
        });
}

#[divan::bench]
fn hdr_merge_bracket(bencher: divan::Bencher) {
    let p = Profile::embedded_default();
    let (w, h) = (p.camera.width, p.camera.height);
    let n = w as usize * h as usize * 3;
    let bracket: Vec<RawFrame> = p
        .bracket
        .exposures
        .iter()
        .map(|&t| RawFrame {
            width: w,
            height: h,
            exposure_s: t,
            data: (0..n)
                .map(|k| (256.0 + (k % 997) as f64 * t * 2000.0).min(4095.0) as u16)
                .collect(),
        })
        .collect();
    bencher
        .counter(ItemsCount::new(w as usize * h as usize))
        .bench(|| hdr::merge(&bracket, &p.camera.sensor).unwrap());
}

/// The export fits' per-pixel kernels, on the default panel's 16 directions and
/// smoothly varying values (the work does not depend on them): texels per second.
fn export_inputs() -> (Vec<glam::DVec3>, Vec<Vec<f32>>) {
    let p = Profile::embedded_default();
    let dirs: Vec<glam::DVec3> = p
        .lights
        .leds
        .iter()
        .map(|l| l.position.normalize())
        .collect();
    let pixels = (0..10_000)
        .map(|k| {
            (0..dirs.len() * 3)
                .map(|i| 0.3 + 0.1 * ((k * 7 + i) as f32 * 0.01).sin())
                .collect()
        })
        .collect();
    (dirs, pixels)
}

#[divan::bench]
fn ptm_texel_fit(bencher: divan::Bencher) {
    let (dirs, pixels) = export_inputs();
    bencher.counter(ItemsCount::new(pixels.len())).bench(|| {
        pixels
            .iter()
            .map(|v| reflectd_reconstruct::export::ptm::fit_texel(&dirs, v).rgb[0] as u64)
            .sum::<u64>()
    });
}

#[divan::bench(args = [4, 9])]
fn hsh_pixel_fit(bencher: divan::Bencher, terms: usize) {
    let (dirs, pixels) = export_inputs();
    bencher.counter(ItemsCount::new(pixels.len())).bench(|| {
        pixels
            .iter()
            .map(|v| reflectd_reconstruct::export::hsh::fit_pixel(terms, &dirs, v)[0])
            .sum::<f32>()
    });
}

/// ward-bump's annealing of one displacement candidate (the grid, the chain), five
/// lights as the sheet's rig: candidates per second, on one thread.
#[divan::bench]
fn ward_annealing(bencher: divan::Bencher) {
    use glam::DVec3;
    use reflectd_reconstruct::observation::{Observation, SurfaceFrame};
    use reflectd_reconstruct::ward::{Annealing, Estimates, WardLobe};
    let lobe = WardLobe {
        rho_s: 0.05,
        alpha: 0.15,
    };
    let mut lights: Vec<DVec3> = (0..4)
        .map(|k| {
            let a = k as f64 * std::f64::consts::FRAC_PI_2;
            DVec3::new(0.5 * a.cos(), 0.5 * a.sin(), 0.866)
        })
        .collect();
    lights.push(DVec3::new(0.06, 0.06, 1.0).normalize());
    let n = DVec3::new(0.15, -0.1, 1.0).normalize();
    let v = DVec3::Z;
    let responses: Vec<f32> = lights
        .iter()
        .flat_map(|l| {
            let s = std::f64::consts::PI * lobe.specular(n, *l, v);
            [0.2, 0.4, 0.6].map(|r| (n.dot(*l) * (r + s)) as f32)
        })
        .collect();
    let obs = Observation {
        responses: &responses,
        lights: &lights,
        view: v,
    };
    let frame = SurfaceFrame::new(DVec3::Z);
    let sa = Annealing::default();
    bencher.counter(ItemsCount::new(100usize)).bench(|| {
        let mut e = Estimates::default();
        (0..100)
            .map(|p| sa.run(p, &obs, &frame, &lobe, 1e-5, &mut e).unwrap().end)
            .sum::<f64>()
    });
}
