//! `reflectd sim-stack` (`reflectd::sim_stack`): a simulated stack written a band of rows
//! at a time holds the frames a simulated scan of the same rig takes, bit for bit, whatever
//! the band; without noise, the scene's whole-frame render; and `reflectd reconstruct`
//! reads it.

use std::path::Path;
use std::process::Command;

use reflectd::sim_stack::{self, Options};
use reflectd_core::store::exr_io;
use reflectd_core::store::manifest::{LightSpec, Stack};
use tokio_util::sync::CancellationToken;

use crate::common;

fn write(profile: &reflectd_core::profile::Profile, dir: &Path, band_rows: u32, noise: bool) {
    let options = Options { band_rows, noise };
    let written = sim_stack::write(profile, dir, &options).unwrap();
    assert_eq!(written.frames, 16);
    assert!(written.bytes > 16 * profile.camera.width as u64 * profile.camera.height as u64);
}

#[test]
fn a_stack_written_in_bands_holds_the_frames_a_simulated_scan_takes() {
    let profile = common::small_profile(64);
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("scan");
    tokio::runtime::Runtime::new()
        .unwrap()
        .block_on(reflectd::scan::scan_simulated(
            &profile,
            &scan,
            &reflectd_reconstruct::pipeline::Recipe {
                method: reflectd_reconstruct::methods::find("ps").unwrap(),
                ..Default::default()
            },
            &mut |_| {},
            &CancellationToken::new(),
        ))
        .unwrap();
    // Bands that cut the 64-row tiles and the frame, and the whole frame in one.
    for band_rows in [7, 48] {
        let stack = dir.path().join(format!("bands_{band_rows}"));
        write(&profile, &stack, band_rows, true);
        assert_eq!(common::assert_same_frames(&stack, &scan), 16);
        let opened = Stack::open(&stack).unwrap();
        let m = &opened.manifest;
        assert_eq!((m.camera.width, m.camera.height), (64, 48));
        assert!(m.white_reflectance.is_none() && m.ground_truth.is_none());
        for (k, frame) in m.frames.iter().enumerate() {
            assert!(frame.flat_field.is_none());
            assert_eq!(frame.image, format!("frames/light_{k:02}.exr"));
            let LightSpec::Point {
                position,
                intensity: Some(intensity),
            } = frame.light
            else {
                panic!("frame {k}: {:?}", frame.light);
            };
            assert_eq!(position, profile.lights.leds[k].position);
            // The LED's true intensity: within the simulated spread of nominal, not it.
            let nominal = profile.led_intensity(k);
            assert!((intensity / nominal - 1.0).abs() <= 0.1 && intensity != nominal);
        }
    }
}

#[test]
fn without_noise_the_frames_are_the_whole_frame_render() {
    let profile = common::small_profile(48);
    let dir = tempfile::tempdir().unwrap();
    write(&profile, dir.path(), 5, false);
    let (_, scene) = reflectd_devices::sim::sensor(&profile).unwrap();
    let view = reflectd_devices::sim::scene_view(reflectd_devices::sim::pinhole(&profile), scene);
    let stack = Stack::open(dir.path()).unwrap();
    for (k, frame) in stack.manifest.frames.iter().enumerate() {
        let LightSpec::Point {
            position,
            intensity: Some(intensity),
        } = frame.light
        else {
            panic!("frame {k}");
        };
        let whole = view.render(&[reflectd_sim::PointLight {
            position,
            intensity,
        }]);
        let read = exr_io::read_rgb(&stack.frame_path(k)).unwrap();
        assert!(read.data == whole.data, "frame {k} differs");
        assert!(frame.exposures_s.is_none());
    }
}

#[test]
fn the_cli_writes_a_stack_that_reconstructs() {
    let dir = tempfile::tempdir().unwrap();
    let stack = dir.path().join("stack");
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_reflectd"))
            .args(args)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    let said = run(&[
        "sim-stack",
        "--width",
        "60",
        "--height",
        "40",
        "--band-rows",
        "16",
        "--out",
        stack.to_str().unwrap(),
    ]);
    assert!(said.contains("16 frames of 60 x 40"), "{said}");
    let m = Stack::open(&stack).unwrap().manifest;
    // The default camera scaled to 60 px across (same field of view), 40 rows about its
    // centre at the same pitch.
    assert_eq!((m.camera.width, m.camera.height), (60, 40));
    assert_eq!(m.camera.intrinsics.fx, 3600.0 * 60.0 / 800.0);
    assert_eq!(m.camera.intrinsics.cy, 20.0);
    run(&[
        "reconstruct",
        stack.to_str().unwrap(),
        "--method",
        "ps",
        "--band-rows",
        "16",
    ]);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(stack.join("results/report.json")).unwrap())
            .unwrap();
    assert_eq!(report["irradiance"], "absolute");
    assert_eq!(report["tiling"]["bands"], 3);
    // A folder that is not empty is refused.
    let out = Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args([
            "sim-stack",
            "--width",
            "60",
            "--out",
            stack.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not empty"));
}
