//! Range and geometry checks on a parsed profile. Each check adds a [`Violation`] naming
//! the key and what is allowed; all of them are reported at once.

use std::fmt;

use glam::DVec3;

use super::{ArmDevice, CameraDevice, LightDevice, Profile};
use crate::geometry::CameraModel;

/// One problem with a profile: the key and what is wrong, including the allowed range.
#[derive(Clone, Debug, PartialEq)]
pub struct Violation {
    pub key: String,
    pub problem: String,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.key, self.problem)
    }
}

/// The largest drive current accepted for an arm's lamp, mA.
const ARM_LAMP_MAX_MA: u16 = 5000;
/// The arm's keep-out may not be set nearer the artwork than this, metres.
const MIN_ARM_CLEARANCE_M: f64 = 0.02;

/// The most illuminance a light may give at the artwork, lux (about full daylight): a
/// larger value is a typo, not a measurement.
const MAX_LUX: f64 = 200_000.0;
/// The least: a reading below it is not a light the camera could image by.
const MIN_LUX: f64 = 0.1;

/// LEDs must sit at least this far in front of the surface plane.
const MIN_LED_HEIGHT_M: f64 = 0.02;
/// The optical axis may be at most this far from the surface's inward normal.
const MAX_VIEW_TILT_DEG: f64 = 60.0;

#[derive(Default)]
struct Checks(Vec<Violation>);

impl Checks {
    fn fail(&mut self, key: impl Into<String>, problem: impl Into<String>) {
        self.0.push(Violation {
            key: key.into(),
            problem: problem.into(),
        });
    }

    /// `lo <= value <= hi`, and finite.
    fn range(&mut self, key: &str, value: f64, lo: f64, hi: f64, unit: &str) {
        if !(value.is_finite() && (lo..=hi).contains(&value)) {
            self.fail(
                key,
                format!("is {value}{unit}; allowed range is {lo}{unit} to {hi}{unit}"),
            );
        }
    }

    fn finite_vec(&mut self, key: &str, v: DVec3) -> bool {
        let ok = v.is_finite();
        if !ok {
            self.fail(
                key,
                format!("is {v}; every component must be a finite number"),
            );
        }
        ok
    }
}

pub(super) fn check(p: &Profile) -> Vec<Violation> {
    let mut c = Checks::default();

    if p.name.is_empty()
        || !p
            .name
            .chars()
            .all(|ch| ch.is_ascii_lowercase() || ch.is_ascii_digit() || ch == '-' || ch == '_')
    {
        c.fail(
            "name",
            format!(
                "is {:?}; use 1 or more lowercase letters, digits, '-' or '_' (it names session folders)",
                p.name
            ),
        );
    }

    let surface_ok = c.finite_vec("surface.point", p.surface.point)
        & c.finite_vec("surface.normal", p.surface.normal);
    if surface_ok && p.surface.normal.length() < 1e-9 {
        c.fail(
            "surface.normal",
            "is the zero vector; give the plane's normal, e.g. [0, 0, 1]",
        );
    }
    let surface_ok = surface_ok && p.surface.normal.length() >= 1e-9;

    check_camera(&mut c, p, surface_ok);
    check_bracket(&mut c, p);
    check_lights(&mut c, p, surface_ok);
    check_arm(&mut c, p, surface_ok);

    if let Some(r) = p.calibration.white_board {
        c.range("calibration.white_board", r, 0.05, 1.0, "");
    }
    if p.calibration.white_board_by == Some(super::BoardBy::Simulator) && !p.is_simulated() {
        c.fail(
            "calibration.white_board_by",
            "is \"simulator\" on a rig of real devices; the operator lays a real board (say \"operator\", or leave it out)",
        );
    }
    if p.output.root.as_os_str().is_empty() {
        c.fail(
            "output.root",
            "is empty; give a folder for session folders, e.g. \"sessions\"",
        );
    }
    c.0
}

fn check_camera(c: &mut Checks, p: &Profile, surface_ok: bool) {
    let cam = &p.camera;
    c.range("camera.width", cam.width as f64, 16.0, 20000.0, " px");
    c.range("camera.height", cam.height as f64, 16.0, 20000.0, " px");
    let k = &cam.intrinsics;
    c.range("camera.intrinsics.fx", k.fx, 10.0, 1e6, " px");
    c.range("camera.intrinsics.fy", k.fy, 10.0, 1e6, " px");
    c.range("camera.intrinsics.cx", k.cx, 0.0, cam.width as f64, " px");
    c.range("camera.intrinsics.cy", k.cy, 0.0, cam.height as f64, " px");

    let pose_ok = c.finite_vec("camera.pose.position", cam.pose.position)
        & c.finite_vec("camera.pose.look_at", cam.pose.look_at)
        & c.finite_vec("camera.pose.up", cam.pose.up);
    let model: CameraModel = p.camera_model();
    match (pose_ok, model.basis()) {
        (false, _) => {}
        (true, None) => c.fail(
            "camera.pose",
            "is degenerate: look_at must differ from position, and up must not be parallel to the viewing direction",
        ),
        (true, Some(basis)) if surface_ok => {
            let height = p.surface.signed_distance(cam.pose.position);
            if height <= 0.05 {
                c.fail(
                    "camera.pose.position",
                    format!(
                        "is {height:.3} m from the surface plane on its front side; the camera must be at least 0.05 m in front of the surface"
                    ),
                );
            }
            let inward = -p.surface.normal.normalize();
            let tilt = basis.forward.dot(inward).clamp(-1.0, 1.0).acos().to_degrees();
            if tilt > MAX_VIEW_TILT_DEG {
                c.fail(
                    "camera.pose.look_at",
                    format!(
                        "points the camera {tilt:.1} deg away from the surface; the optical axis must be within {MAX_VIEW_TILT_DEG} deg of facing it (the camera is not looking at the painting)"
                    ),
                );
            }
        }
        _ => {}
    }

    let s = &cam.sensor;
    c.range("camera.sensor.bits", s.bits as f64, 8.0, 16.0, " bits");
    let max_code = if (8..=16).contains(&s.bits) {
        ((1u32 << s.bits) - 1) as f64
    } else {
        65535.0
    };
    c.range(
        "camera.sensor.black_level",
        s.black_level as f64,
        0.0,
        max_code / 2.0,
        " DN",
    );
    c.range(
        "camera.sensor.saturation",
        s.saturation as f64,
        s.black_level as f64 + 16.0,
        max_code,
        " DN",
    );
    c.range("camera.sensor.gain", s.gain, 1e-3, 1e3, " e-/DN");
    c.range("camera.sensor.read_noise", s.read_noise, 0.0, 1e3, " e-");
    c.range(
        "camera.sensor.radiometric_scale",
        s.radiometric_scale,
        1e-12,
        1e15,
        " DN/s per radiance unit",
    );

    match &cam.device {
        CameraDevice::Sim {
            full_well,
            vignetting,
            scene,
            ..
        } => {
            c.range("camera.device.full_well", *full_well, 100.0, 1e7, " e-");
            c.range("camera.device.vignetting", *vignetting, 0.0, 0.9, "");
            c.range("camera.device.scene.width", scene.width, 0.01, 2.0, " m");
            c.range("camera.device.scene.height", scene.height, 0.01, 2.0, " m");
        }
        CameraDevice::Uvc { .. } => {}
    }
    // A simulated camera sees only simulated lights, and a real one only real lights.
    let sim_camera = matches!(cam.device, CameraDevice::Sim { .. });
    let sim_lights = match &p.lights.device {
        LightDevice::Sim { .. } => Some(true),
        LightDevice::Serial { .. } | LightDevice::Usb { .. } => Some(false),
        LightDevice::ArmLamp => p
            .arm
            .as_ref()
            .map(|a| matches!(a.device, ArmDevice::Sim { .. })),
    };
    if sim_lights.is_some_and(|sim| sim != sim_camera) {
        c.fail(
            "camera.device.backend",
            format!(
                "is {} but the lights are {}: a rig is all simulated or all real",
                if sim_camera {
                    "\"sim\""
                } else {
                    "a real camera"
                },
                if sim_camera { "real" } else { "simulated" },
            ),
        );
    }
}

/// The most exposures a bracket takes.
pub const MAX_EXPOSURES: usize = 16;
/// The shortest and longest exposure time of a bracket, seconds (inclusive).
pub const EXPOSURE_RANGE_S: (f64, f64) = (1e-6, 60.0);
/// The most zenith circles of an arm's grid, and its azimuth steps per circle.
pub const MAX_CIRCLES: usize = 30;
pub const AZIMUTH_STEPS: std::ops::RangeInclusive<u32> = 1..=360;
/// The range of an arm grid's first azimuth, degrees (inclusive).
pub const AZIMUTH_START_RANGE_DEG: (f64, f64) = (-360.0, 360.0);

fn check_bracket(c: &mut Checks, p: &Profile) {
    let e = &p.bracket.exposures;
    if e.is_empty() || e.len() > MAX_EXPOSURES {
        c.fail(
            "bracket.exposures",
            format!("has {} exposures; allowed is 1 to {MAX_EXPOSURES}", e.len()),
        );
    }
    let (lo, hi) = EXPOSURE_RANGE_S;
    for (i, t) in e.iter().enumerate() {
        c.range(&format!("bracket.exposures[{i}]"), *t, lo, hi, " s");
    }
    if e.windows(2).any(|w| w[1] <= w[0]) {
        c.fail(
            "bracket.exposures",
            format!("is {e:?}; exposure times must increase strictly, shortest first"),
        );
    }
}

fn check_lights(c: &mut Checks, p: &Profile, surface_ok: bool) {
    let l = &p.lights;
    c.range(
        "lights.nominal_intensity",
        l.nominal_intensity,
        1e-9,
        1e6,
        " W/sr",
    );
    let max_current = match &l.device {
        LightDevice::Sim {
            intensity_spread,
            max_current_ma,
            max_on_time_ms,
            watchdog_ms,
            corrupt_bytes,
            ..
        } => {
            c.range(
                "lights.device.intensity_spread",
                *intensity_spread,
                0.0,
                0.5,
                "",
            );
            c.range("lights.device.corrupt_bytes", *corrupt_bytes, 0.0, 0.05, "");
            c.range(
                "lights.device.max_current_ma",
                *max_current_ma as f64,
                1.0,
                5000.0,
                " mA",
            );
            c.range(
                "lights.device.max_on_time_ms",
                *max_on_time_ms as f64,
                100.0,
                600_000.0,
                " ms",
            );
            c.range(
                "lights.device.watchdog_ms",
                *watchdog_ms as f64,
                50.0,
                10_000.0,
                " ms",
            );
            *max_current_ma
        }
        LightDevice::Serial {
            baud,
            max_current_ma,
            ..
        } => {
            c.range(
                "lights.device.baud",
                *baud as f64,
                1200.0,
                4_000_000.0,
                " baud",
            );
            c.range(
                "lights.device.max_current_ma",
                *max_current_ma as f64,
                1.0,
                5000.0,
                " mA",
            );
            *max_current_ma
        }
        LightDevice::Usb { max_current_ma, .. } => {
            c.range(
                "lights.device.max_current_ma",
                *max_current_ma as f64,
                1.0,
                5000.0,
                " mA",
            );
            *max_current_ma
        }
        LightDevice::ArmLamp => {
            if p.arm.is_none() {
                c.fail(
                    "lights.device.backend",
                    "is \"arm-lamp\" but the profile has no [arm] to carry the lamp; add an [arm] section or use an LED panel backend",
                );
            }
            ARM_LAMP_MAX_MA
        }
    };
    check_lux(c, p);
    if p.arm.is_some() {
        if !matches!(l.device, LightDevice::ArmLamp) {
            c.fail(
                "lights.device.backend",
                "must be \"arm-lamp\" on a rig with an [arm]: its one lamp is switched by the arm's controller",
            );
        }
        if !l.leds.is_empty() {
            c.fail(
                "lights.leds",
                format!(
                    "lists {} LEDs on a rig with an [arm]; an arm rig's light positions come from arm.zenith_deg and arm.azimuth_steps",
                    l.leds.len()
                ),
            );
        }
        return;
    }
    c.range(
        "lights.drive_current_ma",
        l.drive_current_ma as f64,
        1.0,
        max_current as f64,
        " mA (the device's max_current_ma)",
    );

    let max_leds = reflectd_firmware::MAX_LEDS;
    if l.leds.len() < 3 || l.leds.len() > max_leds {
        c.fail(
            "lights.leds",
            format!(
                "lists {} LEDs; allowed is 3 to {max_leds} (photometric stereo needs at least 3)",
                l.leds.len()
            ),
        );
    }
    let mut directions = Vec::new();
    for (i, led) in l.leds.iter().enumerate() {
        let key = format!("lights.leds[{i}]");
        c.range(&format!("{key}.gain"), led.gain, 0.5, 2.0, "");
        if !c.finite_vec(&format!("{key}.position"), led.position) || !surface_ok {
            continue;
        }
        let height = p.surface.signed_distance(led.position);
        if height < MIN_LED_HEIGHT_M {
            let side = if height < 0.0 {
                "behind"
            } else {
                "in front of"
            };
            c.fail(
                format!("{key}.position"),
                format!(
                    "is {:.3} m {side} the surface plane; LEDs must be in front of the painting, at least {MIN_LED_HEIGHT_M} m from its plane",
                    height.abs()
                ),
            );
            continue;
        }
        let distance = (led.position - p.surface.point).length();
        c.range(
            &format!("{key}.position"),
            distance,
            0.05,
            5.0,
            " m from surface.point",
        );
        directions.push((led.position - p.surface.point).normalize());
    }
    if directions.len() >= 3
        && directions.len() == l.leds.len()
        && !crate::geometry::directions_span_3d(&directions)
    {
        c.fail(
            "lights.leds",
            "light directions from surface.point all lie in one plane (or line); photometric stereo needs at least three LEDs that are not coplanar with the surface point",
        );
    }
}

/// The lights' measured illuminance: in range, for every LED or none, and on the rig
/// that has that kind of light.
fn check_lux(c: &mut Checks, p: &Profile) {
    let l = &p.lights;
    let unit = " lx";
    if let Some(lux) = l.lamp_lux {
        if p.arm.is_none() {
            c.fail(
                "lights.lamp_lux",
                "is for an arm rig's lamp; on an LED panel give each LED's illuminance as lights.leds[i].lux",
            );
        } else {
            c.range("lights.lamp_lux", lux, MIN_LUX, MAX_LUX, unit);
        }
    }
    let given: Vec<usize> = (0..l.leds.len())
        .filter(|&i| l.leds[i].lux.is_some())
        .collect();
    for &i in &given {
        if let Some(lux) = l.leds[i].lux {
            c.range(
                &format!("lights.leds[{i}].lux"),
                lux,
                MIN_LUX,
                MAX_LUX,
                unit,
            );
        }
    }
    if !given.is_empty() && given.len() < l.leds.len() {
        let missing: Vec<String> = (0..l.leds.len())
            .filter(|i| !given.contains(i))
            .map(|i| i.to_string())
            .collect();
        c.fail(
            "lights.leds",
            format!(
                "{} of {} LEDs give their illuminance (lux); give it for every LED or for none (missing: LEDs {})",
                given.len(),
                l.leds.len(),
                missing.join(", ")
            ),
        );
    }
}

fn check_arm(c: &mut Checks, p: &Profile, surface_ok: bool) {
    let Some(arm) = &p.arm else { return };
    c.finite_vec("arm.centre", arm.centre);
    c.range("arm.distance_m", arm.distance_m, 0.05, 5.0, " m");
    c.range(
        "arm.min_clearance_m",
        arm.min_clearance_m,
        MIN_ARM_CLEARANCE_M,
        5.0,
        " m",
    );
    if arm.zenith_deg.is_empty() || arm.zenith_deg.len() > MAX_CIRCLES {
        c.fail(
            "arm.zenith_deg",
            format!(
                "lists {} circles; allowed is 1 to {MAX_CIRCLES}",
                arm.zenith_deg.len()
            ),
        );
    }
    if !AZIMUTH_STEPS.contains(&arm.azimuth_steps) {
        c.fail(
            "arm.azimuth_steps",
            format!(
                "is {}; allowed is {} to {}",
                arm.azimuth_steps,
                AZIMUTH_STEPS.start(),
                AZIMUTH_STEPS.end()
            ),
        );
    }
    c.range(
        "arm.azimuth_start_deg",
        arm.azimuth_start_deg,
        AZIMUTH_START_RANGE_DEG.0,
        AZIMUTH_START_RANGE_DEG.1,
        " deg",
    );
    for (key, [lo, hi]) in [
        ("arm.azimuth_travel_deg", arm.azimuth_travel_deg),
        ("arm.zenith_travel_deg", arm.zenith_travel_deg),
    ] {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            c.fail(
                key,
                format!("is [{lo}, {hi}]; it must be [low, high] with low < high"),
            );
        }
    }
    let [zlo, zhi] = arm.zenith_travel_deg;
    if zlo < 0.0 || zhi > 90.0 {
        c.fail(
            "arm.zenith_travel_deg",
            format!("is [{zlo}, {zhi}]; zenith travel must lie within 0 to 90 deg"),
        );
    }
    let axes = [arm.axes.azimuth, arm.axes.zenith];
    for (key, axis) in [("arm.axes.azimuth", axes[0]), ("arm.axes.zenith", axes[1])] {
        if !matches!(axis, 'X' | 'Y' | 'Z') {
            c.fail(key, format!("is '{axis}'; allowed are 'X', 'Y' and 'Z'"));
        }
    }
    if axes[0] == axes[1] {
        c.fail(
            "arm.axes",
            "azimuth and zenith are on the same axis; they need two different axes",
        );
    }
    c.range(
        "arm.axes.feed_deg_per_min",
        arm.axes.feed_deg_per_min,
        1.0,
        100_000.0,
        " deg/min",
    );
    match &arm.device {
        ArmDevice::Sim {
            speed_deg_per_s,
            accel_deg_per_s2,
            ..
        } => {
            c.range(
                "arm.device.speed_deg_per_s",
                *speed_deg_per_s,
                1.0,
                3600.0,
                " deg/s",
            );
            c.range(
                "arm.device.accel_deg_per_s2",
                *accel_deg_per_s2,
                0.1,
                100_000.0,
                " deg/s²",
            );
        }
        ArmDevice::Grbl { baud, .. } => c.range(
            "arm.device.baud",
            *baud as f64,
            1200.0,
            4_000_000.0,
            " baud",
        ),
    }
    if !surface_ok || !arm.centre.is_finite() {
        return;
    }
    // Every pose the plan will command, and the park pose, inside the soft limits and
    // clear of the artwork.
    let geometry = arm.geometry(p.surface);
    let mut poses: Vec<(String, crate::geometry::LampPose)> = arm
        .poses()
        .into_iter()
        .map(|pose| {
            (
                format!(
                    "arm.zenith_deg (circle {} deg, azimuth {} deg)",
                    pose.zenith_deg, pose.azimuth_deg
                ),
                pose,
            )
        })
        .collect();
    poses.push(("arm.park".into(), arm.park_pose()));
    let limits = arm.limits(p.surface);
    for (key, pose) in poses {
        if let Some(problem) = limits.violation(&pose) {
            c.fail(key, problem);
        }
    }
    let directions: Vec<DVec3> = arm
        .poses()
        .iter()
        .filter_map(|pose| (geometry.lamp_position(pose) - p.surface.point).try_normalize())
        .collect();
    if directions.len() < 3 || !crate::geometry::directions_span_3d(&directions) {
        c.fail(
            "arm.zenith_deg",
            "the light positions do not span 3-D (photometric stereo needs at least three directions not in one plane): use three or more azimuth steps on a circle with zenith above 0",
        );
    }
}
