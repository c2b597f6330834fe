//! Timings and scene statistics of the simulator (run with `--release`):
//! `cargo run -p reflectd-sim --release --example sim_timing [seed]`.

use glam::DVec3;
use reflectd_sim::{Painting, PaintingSpec, Pinhole, PointLight, SceneView, Sensor};
use std::time::Instant;

fn main() {
    let seed: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(42);
    let spec = PaintingSpec::new(seed, 0.20, 0.15);
    let t = Instant::now();
    let painting = Painting::generate(&spec);
    let gen_s = t.elapsed().as_secs_f64();

    // Tilt and finish statistics on a 400 x 300 probe grid.
    let (n, m) = (400, 300);
    let mut tilts = Vec::with_capacity(n * m);
    let mut glossy = 0;
    for b in 0..m {
        for a in 0..n {
            let x = (-0.5 + (a as f64 + 0.29) / n as f64) * spec.width_m;
            let y = (-0.5 + (b as f64 + 0.618) / m as f64) * spec.height_m;
            let s = painting.sample(x, y);
            tilts.push(s.normal.z.acos().to_degrees());
            glossy += s.glossy as usize;
        }
    }
    tilts.sort_by(f64::total_cmp);
    let mean = tilts.iter().sum::<f64>() / tilts.len() as f64;
    let pct = |p: f64| tilts[((tilts.len() as f64 * p) as usize).min(tilts.len() - 1)];
    println!(
        "painting seed {seed}: {} strokes, max height {:.0} µm, generate {:.3} s",
        painting.stroke_count(),
        painting.max_height() * 1e6,
        gen_s
    );
    println!(
        "tilt: mean {mean:.2}°, p50 {:.2}°, p90 {:.2}°, p99 {:.2}°, max {:.2}°; glossy {:.1} %",
        pct(0.5),
        pct(0.9),
        pct(0.99),
        pct(1.0),
        100.0 * glossy as f64 / (n * m) as f64
    );

    // 800 x 600 over the painting from 0.8 m.
    let cam = Pinhole::nadir(800, 600, 800.0 * 0.8 / 0.2, 0.8);
    let t = Instant::now();
    let view = SceneView::new(cam.clone(), painting);
    let view_s = t.elapsed().as_secs_f64();
    for (name, pos) in [
        ("rig light 27°", DVec3::new(0.42, 0.05, 0.22)),
        ("overhead", DVec3::new(0.0, 0.05, 0.5)),
        ("grazing 8°", DVec3::new(0.5, 0.0, 0.07)),
    ] {
        let light = PointLight {
            position: pos,
            intensity: 2.5,
        };
        let t = Instant::now();
        let img = view.render(&[light]);
        let render_s = t.elapsed().as_secs_f64();
        let max = img.data.iter().cloned().fold(0f32, f32::max);
        let dark = img.data.chunks(3).filter(|p| p[1] == 0.0).count();
        println!(
            "render 800x600 {name}: {render_s:.3} s (max radiance {max:.2}, {:.1} % dark)",
            100.0 * dark as f64 / (800.0 * 600.0)
        );
        if name == "rig light 27°" {
            let sensor = Sensor::machine_vision(1);
            let t = Instant::now();
            let raw = sensor.expose(&img, 1.0 / 30.0, 0, cam.cx, cam.cy);
            let expose_s = t.elapsed().as_secs_f64();
            let mean = raw.data.iter().map(|&d| d as f64).sum::<f64>() / raw.data.len() as f64;
            let sat = raw
                .data
                .iter()
                .filter(|&&d| d == sensor.white_level_dn())
                .count();
            println!(
                "expose 800x600: {expose_s:.3} s (mean {mean:.0} DN, {:.2} % clipped)",
                100.0 * sat as f64 / raw.data.len() as f64
            );
        }
    }
    println!("scene view 800x600 (ray casts): {view_s:.3} s");
}
