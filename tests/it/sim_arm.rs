//! The simulated arm carrying one lamp: it refuses unsafe or unhomed moves, and the camera
//! renders the lamp where the arm actually put it.

use crate::common;

use glam::DVec3;
use reflectd_core::geometry::{ArmGeometry, ArmLimits, Plane};
use reflectd_devices::sim::{SimArm, SimRig};
use reflectd_devices::{Camera, LampPose, LightSource, Positioner};

fn arm() -> SimArm {
    SimArm {
        limits: ArmLimits {
            geometry: ArmGeometry {
                centre: DVec3::ZERO,
                surface: Plane {
                    point: DVec3::ZERO,
                    normal: DVec3::Z,
                },
            },
            azimuth_travel_deg: [-360.0, 360.0],
            zenith_travel_deg: [0.0, 80.0],
            min_clearance_m: 0.15,
        },
        speed_deg_per_s: 30.0,
        lamp_intensity: 1.0,
        reference_current_ma: 350,
        max_current_ma: 700,
        park: LampPose {
            azimuth_deg: 0.0,
            zenith_deg: 0.0,
            distance_m: 0.6,
        },
        origin: reflectd_core::profile::ArmOrigin::Homing,
    }
}

fn pose(azimuth_deg: f64, zenith_deg: f64, distance_m: f64) -> LampPose {
    LampPose {
        azimuth_deg,
        zenith_deg,
        distance_m,
    }
}

/// Mean raw DN of the left and right halves of a frame.
fn halves(frame: &reflectd_core::image::RawFrame) -> (f64, f64) {
    let w = frame.width as usize;
    let (mut left, mut right, mut n) = (0.0, 0.0, 0.0);
    for (k, v) in frame.data.iter().enumerate() {
        let x = (k / 3) % w;
        if x < w / 2 {
            left += *v as f64;
        } else {
            right += *v as f64;
        }
        n += 0.5;
    }
    (left / n, right / n)
}

#[tokio::test]
async fn unsafe_or_unhomed_moves_are_refused() {
    let rig = SimRig::from_profile(&common::small_profile(64))
        .unwrap()
        .with_arm(arm());
    let mut positioner = rig.positioner();
    let e = positioner.move_to(pose(0.0, 30.0, 0.4)).await.unwrap_err();
    assert!(e.to_string().contains("not homed"), "{e}");
    positioner.home().await.unwrap();
    let e = positioner.move_to(pose(0.0, 85.0, 0.4)).await.unwrap_err();
    assert!(
        e.to_string()
            .contains("zenith 85.000 deg is outside the soft limits 0 to 80 deg"),
        "{e}"
    );
    // 0.4 m at 70 deg is 0.137 m above the painting: inside the 0.15 m keep-out.
    let e = positioner.move_to(pose(0.0, 70.0, 0.4)).await.unwrap_err();
    assert!(
        e.to_string().contains("keep-out") && e.to_string().contains("0.137 m"),
        "{e}"
    );
    assert_eq!(
        positioner.pose().await.unwrap(),
        arm().park,
        "a refused move must not move the arm"
    );
}

#[tokio::test]
async fn the_camera_sees_the_lamp_where_the_arm_put_it() {
    let profile = common::small_profile(64);
    let rig = SimRig::from_profile(&profile).unwrap().with_arm(arm());
    let (mut positioner, mut lamp, mut camera) = (rig.positioner(), rig.lamp(), rig.camera());
    positioner.home().await.unwrap();

    let black = profile.camera.sensor.black_level as f64;
    let dark = camera.capture(0.05).await.unwrap();
    let (l, r) = halves(&dark);
    assert!(
        (l - black).abs() < 2.0 && (r - black).abs() < 2.0,
        "lamp off: {l} {r}"
    );

    positioner.move_to(pose(0.0, 60.0, 0.4)).await.unwrap();
    lamp.set(0, 350).await.unwrap();
    assert_eq!(
        rig.lit(),
        Some((0, 350)),
        "the rig view shows the lamp as light 0"
    );
    let (l_east, r_east) = halves(&camera.capture(0.05).await.unwrap());
    positioner.move_to(pose(180.0, 60.0, 0.4)).await.unwrap();
    let (l_west, r_west) = halves(&camera.capture(0.05).await.unwrap());
    lamp.all_off().await.unwrap();

    // A near lamp on the +x side lights the right half more, and the other way round.
    assert!(
        r_east > l_east * 1.05,
        "lamp east: left {l_east}, right {r_east}"
    );
    assert!(
        l_west > r_west * 1.05,
        "lamp west: left {l_west}, right {r_west}"
    );
    assert!(
        l_east > black + 50.0,
        "the lamp should light the painting: {l_east}"
    );
    let status = lamp.status().await.unwrap();
    assert_eq!(status.lit, None);
    // On for two 50 ms exposures plus the 6 s move between them.
    assert!(status.on_time_ms[0] >= 100, "{:?}", status.on_time_ms);
}
