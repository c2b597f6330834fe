//! `reflectd reconstruct` on stacks that reflectd never captured: frames rendered here from
//! an analytic Lambertian normal map, with a hand-written stack.json. Point lights with and
//! without intensity, directional lights; and bad manifests fail with clear errors.

use std::path::Path;
use std::process::Command;

use glam::DVec3;
use reflectd_core::image::Image;
use reflectd_core::store::exr_io;
use serde_json::{Value, json};

const W: u32 = 48;
const H: u32 = 36;
const F: f64 = 200.0;
const CAMERA_Z: f64 = 0.5;

/// Per-pixel normal and albedo of the synthetic "normal-mapped" flat surface.
fn surface(i: u32, j: u32) -> (DVec3, [f64; 3]) {
    let (u, v) = (i as f64 / W as f64, j as f64 / H as f64);
    let n = DVec3::new(0.35 * (6.0 * u).sin(), 0.3 * (5.0 * v + 1.0).cos(), 1.0).normalize();
    (n, [0.2 + 0.6 * u, 0.5, 0.8 - 0.5 * v])
}

fn point_on_plane(i: u32, j: u32) -> DVec3 {
    let x = (i as f64 + 0.5 - W as f64 / 2.0) / F * CAMERA_Z;
    let y = -(j as f64 + 0.5 - H as f64 / 2.0) / F * CAMERA_Z;
    DVec3::new(x, y, 0.0)
}

#[derive(Clone, Copy)]
enum TestLight {
    Point(DVec3, f64),
    Directional(DVec3, f64),
}

fn lights_point() -> Vec<TestLight> {
    (0..8)
        .map(|k| {
            let az = k as f64 * std::f64::consts::TAU / 8.0;
            let el: f64 = if k % 2 == 0 { 35f64 } else { 60f64 }.to_radians();
            let p = 0.4 * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            TestLight::Point(p, 1.5 + 0.1 * k as f64)
        })
        .collect()
}

fn render(light: TestLight) -> Image {
    let mut img = Image::new(W, H, 3);
    for j in 0..H {
        for i in 0..W {
            let (n, albedo) = surface(i, j);
            let x = point_on_plane(i, j);
            let (l, e) = match light {
                TestLight::Point(p, intensity) => {
                    ((p - x).normalize(), intensity / (p - x).length_squared())
                }
                TestLight::Directional(d, e) => (d.normalize(), e),
            };
            let shade = n.dot(l).max(0.0) * e / std::f64::consts::PI;
            let k = ((j * W + i) * 3) as usize;
            for (out, a) in img.data[k..k + 3].iter_mut().zip(albedo) {
                *out = (a * shade) as f32;
            }
        }
    }
    img
}

fn manifest(frames: Vec<Value>) -> Value {
    json!({
        "format": "reflectd-stack/1",
        "camera": {
            "width": W, "height": H,
            "intrinsics": { "fx": F, "fy": F, "cx": W as f64 / 2.0, "cy": H as f64 / 2.0 },
            "pose": { "position": [0, 0, CAMERA_Z], "look_at": [0, 0, 0], "up": [0, 1, 0] }
        },
        "surface": { "point": [0, 0, 0], "normal": [0, 0, 1] },
        "frames": frames
    })
}

/// Write the frames and a manifest; `with_intensity` controls whether point lights say how bright they are.
fn write_stack(dir: &Path, lights: &[TestLight], with_intensity: bool) -> Value {
    let frames = lights
        .iter()
        .enumerate()
        .map(|(k, l)| {
            let name = format!("img_{k}.exr");
            exr_io::write(&dir.join(&name), &render(*l)).unwrap();
            let light = match *l {
                TestLight::Point(p, i) if with_intensity => {
                    json!({"kind": "point", "position": p.to_array(), "intensity": i})
                }
                TestLight::Point(p, _) => json!({"kind": "point", "position": p.to_array()}),
                TestLight::Directional(d, e) => {
                    json!({"kind": "directional", "direction": d.to_array(), "intensity": e})
                }
            };
            json!({ "image": name, "light": light })
        })
        .collect();
    let m = manifest(frames);
    std::fs::write(
        dir.join("stack.json"),
        serde_json::to_string_pretty(&m).unwrap(),
    )
    .unwrap();
    m
}

fn reconstruct(dir: &Path, args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .arg("reconstruct")
        .arg(dir)
        .args(args)
        .output()
        .unwrap()
}

/// Both methods recover the analytic surface: photometric stereo exactly (the data is
/// Lambertian); the default per-pixel fit to a tenth of a degree, its albedo within 3 %
/// (with 6 to 8 lights a broad, faint specular lobe trades against (1 - F0) t).
fn recovers_the_surface(dir: &Path, albedo_scale: f64) {
    for (args, max_deg, max_ratio) in [(&["--method", "ps"][..], 0.01, 1e-4), (&[][..], 0.1, 3e-2)]
    {
        let out = reconstruct(dir, args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let (deg, ratio) = errors(dir, albedo_scale);
        assert!(deg < max_deg, "{args:?}: worst normal error {deg} deg");
        assert!(ratio < max_ratio, "{args:?}: worst albedo error {ratio}");
    }
}

fn read_report(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("results/report.json")).unwrap())
        .unwrap()
}

fn read_rgb(path: &Path) -> Vec<[f32; 3]> {
    let img = exr_io::read_rgb(path).unwrap();
    img.data.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// Worst angular error (deg) and worst albedo ratio deviation against the analytic surface.
fn errors(dir: &Path, albedo_scale: f64) -> (f64, f64) {
    let normals = read_rgb(&dir.join("results/normal.exr"));
    let albedo = read_rgb(&dir.join("results/albedo.exr"));
    let (mut worst_deg, mut worst_ratio) = (0.0f64, 0.0f64);
    for j in 0..H {
        for i in 0..W {
            let k = (j * W + i) as usize;
            let (n, a) = surface(i, j);
            let est = glam::Vec3::from(normals[k]).as_dvec3();
            worst_deg = worst_deg.max(est.angle_between(n).to_degrees());
            for c in 0..3 {
                worst_ratio =
                    worst_ratio.max((albedo[k][c] as f64 / (a[c] * albedo_scale) - 1.0).abs());
            }
        }
    }
    (worst_deg, worst_ratio)
}

#[test]
fn point_lights_with_intensity_give_absolute_maps() {
    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), &lights_point(), true);
    recovers_the_surface(dir.path(), 1.0);
    for f in ["normal.png", "albedo.png", "residual.exr", "report.json"] {
        assert!(dir.path().join("results").join(f).is_file(), "{f}");
    }
    let report = read_report(dir.path());
    assert_eq!(report["method"], "fit");
    assert_eq!(report["irradiance"], "absolute");
    assert_eq!(report["lights"], 8);
    // A single-shot `reflectd reconstruct` has the machine to itself: every core.
    let cores = std::thread::available_parallelism().unwrap().get();
    assert_eq!(report["threads"], cores);
}

#[test]
fn point_lights_without_intensity_give_true_normals_and_relative_albedo() {
    let dir = tempfile::tempdir().unwrap();
    // Equal unknown intensities: albedo comes out scaled by that intensity.
    let lights: Vec<TestLight> = lights_point()
        .into_iter()
        .map(|l| match l {
            TestLight::Point(p, _) => TestLight::Point(p, 2.0),
            other => other,
        })
        .collect();
    write_stack(dir.path(), &lights, false);
    recovers_the_surface(dir.path(), 2.0);
    let report = read_report(dir.path());
    assert_eq!(report["irradiance"], "relative");
}

#[test]
fn directional_lights() {
    let dir = tempfile::tempdir().unwrap();
    let lights: Vec<TestLight> = (0..6)
        .map(|k| {
            let az = k as f64 * std::f64::consts::TAU / 6.0 + 0.3;
            let el: f64 = if k % 2 == 0 { 40f64 } else { 65f64 }.to_radians();
            TestLight::Directional(
                DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
                3.0,
            )
        })
        .collect();
    write_stack(dir.path(), &lights, true);
    recovers_the_surface(dir.path(), 1.0);
}

/// The white board under a light: a flat Lambertian plane of reflectance `white`.
fn render_white_board(light: TestLight, white: f64) -> Image {
    let mut img = Image::new(W, H, 3);
    for j in 0..H {
        for i in 0..W {
            let x = point_on_plane(i, j);
            let TestLight::Point(p, intensity) = light else {
                unreachable!()
            };
            let l = (p - x).normalize();
            let v = white / std::f64::consts::PI * intensity / (p - x).length_squared() * l.z;
            let k = ((j * W + i) * 3) as usize;
            img.data[k..k + 3].fill(v as f32);
        }
    }
    img
}

#[test]
fn flat_field_frames_give_absolute_albedo_without_intensities() {
    let dir = tempfile::tempdir().unwrap();
    let lights = lights_point();
    let mut m = write_stack(dir.path(), &lights, false);
    for (k, l) in lights.iter().enumerate() {
        let name = format!("white_{k}.exr");
        exr_io::write(&dir.path().join(&name), &render_white_board(*l, 0.9)).unwrap();
        m["frames"][k]["flat_field"] = json!(name);
    }
    m["white_reflectance"] = json!(0.9);
    std::fs::write(dir.path().join("stack.json"), m.to_string()).unwrap();
    recovers_the_surface(dir.path(), 1.0);
    let report = read_report(dir.path());
    assert_eq!(report["irradiance"], "absolute");

    // Flat fields without the board's reflectance cannot be used.
    m.as_object_mut().unwrap().remove("white_reflectance");
    std::fs::write(dir.path().join("stack.json"), m.to_string()).unwrap();
    std::fs::remove_dir_all(dir.path().join("results")).unwrap();
    fails_with(dir.path(), "white_reflectance: is missing");
}

/// Run reconstruct on a broken stack: non-zero exit (not a panic), and the message.
fn fails_with(dir: &Path, needle: &str) {
    let out = reconstruct(dir, &[]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(stderr.contains(needle), "expected {needle:?} in: {stderr}");
    assert!(
        !dir.join("results").exists(),
        "a failed reconstruction must not write results"
    );
}

#[test]
fn bad_stacks_are_clear_errors() {
    let lights = lights_point();

    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), &lights, true);
    std::fs::remove_file(dir.path().join("img_2.exr")).unwrap();
    fails_with(dir.path(), "frames[2] lists");

    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), &lights, true);
    exr_io::write(&dir.path().join("img_4.exr"), &Image::new(W + 2, H, 3)).unwrap();
    fails_with(dir.path(), "is 50x36 but the manifest's camera is 48x36");

    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), &lights, true);
    let mut nan = render(lights[1]);
    nan.data[(5 * W as usize + 7) * 3 + 1] = f32::NAN;
    exr_io::write(&dir.path().join("img_1.exr"), &nan).unwrap();
    fails_with(dir.path(), "pixel (7, 5) is NaN or infinite");

    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("stack.json"), manifest(vec![]).to_string()).unwrap();
    fails_with(
        dir.path(),
        "lists 0 frames; photometric stereo needs at least 3 lights",
    );

    let dir = tempfile::tempdir().unwrap();
    let line: Vec<TestLight> = (0..3)
        .map(|k| TestLight::Point(DVec3::new(-0.2 + 0.2 * k as f64, 0.3, 0.3), 1.0))
        .collect();
    write_stack(dir.path(), &line, true);
    fails_with(dir.path(), "lie in one plane");

    let dir = tempfile::tempdir().unwrap();
    fails_with(dir.path(), "no stack.json");

    // Three lights reconstruct, but cannot be evaluated leaving one out.
    let dir = tempfile::tempdir().unwrap();
    write_stack(dir.path(), &lights[..3], true);
    let out = Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .arg("evaluate")
        .arg(dir.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("3 lights; this needs at least 4"),
        "{stderr}"
    );

    let dir = tempfile::tempdir().unwrap();
    let mut m = write_stack(dir.path(), &lights, true);
    m["frames"][0]["light"]["intensty"] = json!(2.0);
    std::fs::write(dir.path().join("stack.json"), m.to_string()).unwrap();
    fails_with(dir.path(), "intensty");
}
