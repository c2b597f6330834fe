//! Rig profiles: every shipped profile loads; bad ones fail with messages that name the
//! key and what is allowed.

use crate::common;

use std::path::Path;

use common::{default_table, parse, set};
use reflectd_core::profile::{Profile, ProfileError};

#[test]
fn every_shipped_profile_is_valid() {
    let mut count = 0;
    for entry in
        std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-profiles")).unwrap()
    {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let p = Profile::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert!(p.light_count() >= 3);
            count += 1;
        }
    }
    assert!(count >= 1);
    let default = Profile::embedded_default();
    assert_eq!(default.lights.leds.len(), 16);
    assert_eq!(default.name, "sim-led16");
}

#[test]
fn the_default_rig_has_two_rings_outside_the_painting_at_03_to_05_m() {
    let p = Profile::embedded_default();
    let mut elevations: Vec<i64> = p
        .lights
        .leds
        .iter()
        .map(|l| {
            let d = l.position;
            let r = d.length();
            assert!((0.3..=0.5).contains(&r), "LED at {r} m");
            // Horizontally outside the 0.2 m x 0.15 m painting.
            assert!(d.x.abs() > 0.1 || d.y.abs() > 0.075);
            (d.z / r).asin().to_degrees().round() as i64
        })
        .collect();
    elevations.dedup();
    elevations.sort();
    elevations.dedup();
    assert_eq!(elevations, vec![25, 50]);
}

fn violations(table: &toml::Table) -> String {
    match parse(table) {
        Err(e @ ProfileError::Invalid { .. }) | Err(e @ ProfileError::Parse { .. }) => {
            e.to_string()
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("profile should have been rejected"),
    }
}

#[test]
fn unknown_keys_and_wrong_types_name_the_key() {
    let mut t = default_table();
    set(&mut t, "camera.sensor.gian", 4.0.into());
    let msg = violations(&t);
    assert!(msg.contains("test.toml"), "{msg}");
    assert!(
        msg.contains("gian") && msg.contains("camera.sensor"),
        "{msg}"
    );

    let mut t = default_table();
    set(&mut t, "camera.intrinsics.fx", "wide".into());
    let msg = violations(&t);
    assert!(
        msg.contains("camera.intrinsics.fx") && msg.contains("invalid type"),
        "{msg}"
    );

    let mut t = default_table();
    set(&mut t, "lights.device.backend", "bluetooth".into());
    let msg = violations(&t);
    assert!(
        msg.contains("bluetooth") && msg.contains("`sim`, `serial`, `usb`, `arm-lamp`"),
        "{msg}"
    );

    // A real panel's keys are its own: the simulator's are unknown there.
    let mut t = default_table();
    set(&mut t, "lights.device.backend", "serial".into());
    let msg = violations(&t);
    assert!(msg.contains("unknown field `intensity_spread`"), "{msg}");
}

#[test]
fn out_of_range_values_give_the_allowed_range() {
    let mut t = default_table();
    set(&mut t, "camera.sensor.gain", 0.0.into());
    set(
        &mut t,
        "bracket.exposures",
        toml::Value::Array(vec![0.01.into(), 0.004.into()]),
    );
    set(&mut t, "lights.drive_current_ma", 900.into());
    let msg = violations(&t);
    assert!(
        msg.contains("camera.sensor.gain: is 0 e-/DN; allowed range is 0.001 e-/DN to 1000 e-/DN"),
        "{msg}"
    );
    assert!(
        msg.contains("bracket.exposures") && msg.contains("increase strictly"),
        "{msg}"
    );
    assert!(msg.contains("lights.drive_current_ma: is 900 mA"), "{msg}");
    assert!(msg.contains("to 700 mA"), "{msg}");
}

#[test]
fn non_physical_geometry_is_rejected() {
    // An LED behind the painting.
    let mut t = default_table();
    let leds = t["lights"]["leds"].as_array().unwrap().clone();
    let mut leds = leds;
    leds[3].as_table_mut().unwrap().insert(
        "position".into(),
        toml::Value::Array(vec![0.2.into(), 0.1.into(), (-0.05).into()]),
    );
    set(&mut t, "lights.leds", toml::Value::Array(leds));
    let msg = violations(&t);
    assert!(
        msg.contains("lights.leds[3].position: is 0.050 m behind the surface plane"),
        "{msg}"
    );

    // A camera looking along the painting instead of at it.
    let mut t = default_table();
    set(
        &mut t,
        "camera.pose.look_at",
        toml::Value::Array(vec![1.0.into(), 0.0.into(), 0.8.into()]),
    );
    let msg = violations(&t);
    assert!(
        msg.contains("camera.pose.look_at") && msg.contains("not looking at the painting"),
        "{msg}"
    );

    // Three LEDs in a line.
    let mut t = default_table();
    let line: Vec<toml::Value> = (0..3)
        .map(|i| {
            let mut led = toml::Table::new();
            led.insert(
                "position".into(),
                toml::Value::Array(vec![(0.1 * i as f64 - 0.1).into(), 0.3.into(), 0.3.into()]),
            );
            toml::Value::Table(led)
        })
        .collect();
    set(&mut t, "lights.leds", toml::Value::Array(line));
    let msg = violations(&t);
    assert!(
        msg.contains("lights.leds: light directions from surface.point all lie in one plane"),
        "{msg}"
    );
}

#[test]
fn check_profile_command_reports_and_exits_non_zero() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    let mut t = default_table();
    set(&mut t, "camera.width", 4.into());
    std::fs::write(&bad, toml::to_string(&t).unwrap()).unwrap();
    let good = Path::new(env!("CARGO_MANIFEST_DIR")).join("rig-profiles/sim-led16.toml");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_reflectd"))
        .args(["check-profile"])
        .arg(&good)
        .arg(&bad)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(stdout.contains("sim-led16.toml: ok"), "{stdout}");
    assert!(
        stdout.contains("bad.toml")
            && stdout.contains("camera.width: is 4 px; allowed range is 16 px to 20000 px"),
        "{stdout}"
    );
}

/// An arm rig's profile is checked pose by pose: a circle that would bring the lamp
/// inside the keep-out, or past the soft limits, is named with the numbers.
#[test]
fn an_arm_profile_with_a_pose_inside_the_keep_out_is_rejected() {
    let arm: toml::Table = include_str!("../../rig-profiles/hil-arm.toml")
        .parse()
        .unwrap();
    let mut t = arm.clone();
    // 0.6 m at 82 deg is 0.084 m above the painting; the keep-out is 0.10 m.
    set(
        &mut t,
        "arm.zenith_deg",
        toml::Value::Array(vec![20.0.into(), 82.0.into()]),
    );
    set(
        &mut t,
        "arm.zenith_travel_deg",
        toml::Value::Array(vec![0.0.into(), 85.0.into()]),
    );
    let msg = violations(&t);
    assert!(
        msg.contains("arm.zenith_deg (circle 82 deg, azimuth 0 deg): keep-out: the lamp would be 0.084 m from the artwork's plane; the profile allows no closer than 0.100 m"),
        "{msg}"
    );
    let mut t = arm.clone();
    set(
        &mut t,
        "arm.zenith_travel_deg",
        toml::Value::Array(vec![0.0.into(), 50.0.into()]),
    );
    let msg = violations(&t);
    assert!(
        msg.contains("arm.zenith_deg (circle 60 deg, azimuth 0 deg): zenith 60.000 deg is outside the soft limits 0 to 50 deg"),
        "{msg}"
    );
    let mut t = arm.clone();
    t["lights"]
        .as_table_mut()
        .unwrap()
        .insert("leds".into(), default_table()["lights"]["leds"].clone());
    let msg = violations(&t);
    assert!(
        msg.contains("lists 16 LEDs on a rig with an [arm]"),
        "{msg}"
    );
    let mut t = arm;
    set(&mut t, "arm.axes.zenith", "X".into());
    let msg = violations(&t);
    assert!(
        msg.contains("azimuth and zenith are on the same axis"),
        "{msg}"
    );
}

/// A real board is laid by a person: a rig of real devices cannot say the simulator
/// lays it; a simulated rig may say either.
#[test]
fn only_a_simulated_rig_lets_the_simulator_lay_the_white_board() {
    let mut real: toml::Table = include_str!("../../rig-profiles/museum-led16.toml")
        .parse()
        .unwrap();
    common::set(&mut real, "calibration.white_board_by", "simulator".into());
    let v = violations(&real);
    assert!(
        v.contains("calibration.white_board_by: is \"simulator\" on a rig of real devices"),
        "{v}"
    );
    let mut sim = common::default_table();
    for by in ["simulator", "operator"] {
        common::set(&mut sim, "calibration.white_board_by", by.into());
        assert!(common::parse(&sim).is_ok(), "{by}");
    }
    common::set(&mut sim, "calibration.white_board_by", "robot".into());
    assert!(common::parse(&sim).is_err());
}
