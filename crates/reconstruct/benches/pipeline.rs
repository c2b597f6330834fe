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
