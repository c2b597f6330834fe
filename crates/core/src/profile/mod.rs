//! Rig profiles: one TOML file per rig (`rig-profiles/`). A profile is parsed (unknown keys
//! and wrong types are errors), then validated (ranges and physical geometry), and only
//! then are devices opened from it. Every message names the file, the key and what is
//! allowed.

mod validate;

use std::path::{Path, PathBuf};

use glam::DVec3;
use serde::{Deserialize, Serialize};

use crate::geometry::{ArmGeometry, ArmLimits, CameraModel, Intrinsics, LampPose, Plane, Pose};

pub use validate::{
    AZIMUTH_START_RANGE_DEG, AZIMUTH_STEPS, EXPOSURE_RANGE_S, MAX_CIRCLES, MAX_EXPOSURES, Violation,
};

/// The embedded default rig: the simulated 16-LED panel.
pub const DEFAULT_PROFILE_NAME: &str = "sim-led16.toml";
const DEFAULT_PROFILE_TOML: &str = include_str!("../../../../rig-profiles/sim-led16.toml");

/// A validated rig profile.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Profile {
    /// Short name, used in session folder names: lowercase letters, digits, `-` and `_`.
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// The plane the artwork lies in.
    pub surface: Plane,
    pub camera: CameraConfig,
    pub bracket: Bracket,
    pub lights: Lights,
    /// The arm or motorised light ring that carries the rig's one lamp; absent for an LED
    /// panel. With an arm, `lights.leds` is empty and `lights.device.backend` is `"arm-lamp"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arm: Option<ArmConfig>,
    /// Calibration captures taken with each session.
    #[serde(default)]
    pub calibration: Calibration,
    pub output: Output,
}

/// Flat-field calibration (paintings paper §5.1): before the painting, a white board of
/// known reflectance in the painting's plane is captured under every light, so the
/// reconstruction knows each light's true per-pixel irradiance (LED differences,
/// beam shape and vignetting included).
#[derive(Clone, Copy, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Reflectance of the white board; absent = no flat-field capture.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub white_board: Option<f64>,
    /// Who lays the white board over the artwork and takes it away: the simulator (a
    /// simulated rig's default), or the operator, asked and waited for (a real rig's
    /// only choice). On a simulated rig `operator` rehearses the daemon's operator step
    /// (its page and API ask; `reflectd scan` asks at the terminal).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub white_board_by: Option<BoardBy>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BoardBy {
    Simulator,
    Operator,
}

impl Calibration {
    /// Whether the operator lays the board on a rig that `simulated` or not.
    pub fn operator_lays_board(&self, simulated: bool) -> bool {
        match self.white_board_by {
            Some(by) => by == BoardBy::Operator,
            None => !simulated,
        }
    }
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    pub pose: Pose,
    pub sensor: SensorConfig,
    pub device: CameraDevice,
}

/// What the HDR merge must know about the sensor, real or simulated.
#[derive(Clone, Copy, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SensorConfig {
    /// ADC bit depth: raw codes are 0 ..= 2^bits - 1.
    pub bits: u8,
    /// Raw DN of a dark pixel.
    pub black_level: u16,
    /// Raw DN at and above which a sample counts as saturated.
    pub saturation: u16,
    /// Electrons per DN.
    pub gain: f64,
    /// Read noise, electrons RMS.
    pub read_noise: f64,
    /// DN per second per unit radiance (W sr^-1 m^-2): turns a merged frame into radiance.
    pub radiometric_scale: f64,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(tag = "backend", rename_all = "lowercase", deny_unknown_fields)]
pub enum CameraDevice {
    /// The simulated camera looking at a synthetic painting.
    Sim {
        full_well: f64,
        #[serde(default)]
        vignetting: f64,
        seed: u64,
        scene: SimScene,
    },
    /// A USB video class camera (V4L2 `/dev/video<index>`), through the `uvc` cargo
    /// feature. The `camera.sensor` numbers must come from its radiometric calibration.
    Uvc { index: u32 },
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SimScene {
    pub seed: u64,
    /// Painting size in metres, centred on the world origin in the plane z = 0; for an
    /// object, `width` is the side of the square it stands in (the sphere's diameter).
    pub width: f64,
    pub height: f64,
    /// What stands in front of the camera: the painting, or one of the
    /// photometric-sampling paper's objects on a dark backdrop.
    #[serde(default)]
    pub object: SceneObject,
    /// What an object is covered with (objects only).
    #[serde(default)]
    pub material: SceneMaterial,
    /// The character of the lamps and the room (the paper's two settings).
    #[serde(default)]
    pub lighting: SceneLighting,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneObject {
    #[default]
    Painting,
    Sphere,
    /// A mannequin-like head: a dome with a nose, brow, cheeks, eye sockets and a mouth.
    Head,
    /// The roughness-to-displacements paper's sample: a flat sheet of glossy printed
    /// paper (text, an illustration, a halftone) with an embossed seal, dents and a fold.
    Sheet,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneMaterial {
    #[default]
    Matte,
    Sawdust,
    Varnish,
    Crayon,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum SceneLighting {
    /// White point lamps in a dark room.
    #[default]
    Neutral,
    /// A small warm lamp with daylight in the room.
    Halogen,
    /// An extended softbox in a dark room.
    Diffuse,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Bracket {
    /// Exposure times in seconds, shortest first.
    pub exposures: Vec<f64>,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Lights {
    /// Radiant intensity (W/sr) of an LED (or the arm's lamp) at `drive_current_ma`,
    /// before its gain.
    pub nominal_intensity: f64,
    pub drive_current_ma: u16,
    /// The panel's LEDs; empty on an arm rig.
    #[serde(default)]
    pub leds: Vec<Led>,
    /// An arm rig's lamp: its measured illuminance at the artwork's centre, lux, at
    /// `drive_current_ma`, with the lux meter's cell facing the lamp at `arm.distance_m`
    /// (the README's "Light dose" says how to measure it). A panel gives each LED's `lux`
    /// instead.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lamp_lux: Option<f64>,
    pub device: LightDevice,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Led {
    /// Position in the world frame, metres.
    pub position: DVec3,
    /// Calibrated relative intensity of this LED (1.0 = nominal).
    #[serde(default = "unit_gain")]
    pub gain: f64,
    /// Measured illuminance at the artwork's centre (where the camera's optical axis
    /// meets the surface), lux, with this LED alone lit at `lights.drive_current_ma`
    /// and the lux meter's cell lying in the artwork's plane. The light dose of every
    /// frame is reckoned from it (see the README's "Light dose"); every LED gives it, or
    /// none does.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lux: Option<f64>,
}

fn unit_gain() -> f64 {
    1.0
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(tag = "backend", rename_all = "lowercase", deny_unknown_fields)]
pub enum LightDevice {
    /// The simulated LED panel, running the firmware's state machine in-process.
    Sim {
        /// The simulated LEDs' true intensities differ from nominal by up to this fraction.
        #[serde(default)]
        intensity_spread: f64,
        seed: u64,
        max_current_ma: u16,
        max_on_time_ms: u32,
        watchdog_ms: u32,
        /// How the daemon reaches the simulated panel.
        #[serde(default)]
        link: SimLink,
        /// With `link = "pty"`: the share of bytes the line corrupts, each way.
        #[serde(default)]
        corrupt_bytes: f64,
    },
    /// An LED panel running `firmware/`, on a serial port: a USB-serial adapter or the
    /// board's own CDC port (use a stable `/dev/serial/by-id/` path).
    Serial {
        port: PathBuf,
        #[serde(default = "default_baud")]
        baud: u32,
        /// The panel's current limit as its firmware is built: checked against what it
        /// reports when it is opened.
        max_current_ma: u16,
    },
    /// The same panel on its USB vendor-class interface (bulk endpoints).
    Usb {
        vendor_id: u16,
        product_id: u16,
        /// The board's serial-number string, where several may be plugged in.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        serial: Option<String>,
        max_current_ma: u16,
    },
    /// The lamp the arm carries, switched by the arm's controller (`arm.lamp_output`).
    #[serde(rename = "arm-lamp")]
    ArmLamp,
}

/// An arm or light ring carrying one lamp over circles of constant zenith (the
/// photometric-sampling paper's rig): one light position per zenith circle and azimuth
/// step.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// The centre of the lamp's circles, world frame, metres (usually on the artwork).
    pub centre: DVec3,
    /// Lamp to centre, metres: the arc's radius.
    pub distance_m: f64,
    /// The zenith angle of each circle, degrees from the artwork's normal.
    pub zenith_deg: Vec<f64>,
    /// Light positions on each circle, equally spaced over 360 degrees.
    pub azimuth_steps: u32,
    /// Azimuth of each circle's first position, degrees.
    #[serde(default)]
    pub azimuth_start_deg: f64,
    /// Keep-out: no pose may bring the lamp closer than this to the artwork's plane.
    pub min_clearance_m: f64,
    /// Soft limits: the machine's travel on each axis, degrees [low, high].
    pub azimuth_travel_deg: [f64; 2],
    pub zenith_travel_deg: [f64; 2],
    /// Where homing leaves the lamp, and where it rests between sessions.
    pub park: ArmPark,
    pub axes: ArmAxes,
    /// The controller output that switches the lamp.
    pub lamp_output: LampOutput,
    /// How the arm finds its origin: its homing switches, or an operator.
    #[serde(default)]
    pub origin: ArmOrigin,
    pub device: ArmDevice,
}

/// How an arm learns where it is.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ArmOrigin {
    /// Homing switches: the controller's homing cycle (`$H`, with `$22=1`) ends at the
    /// park pose.
    #[default]
    Homing,
    /// No homing switches (many light rings and turntables; GRBL's `$22=0`): the
    /// operator brings the lamp to the park pose and confirms, and the driver declares
    /// that pose the origin. The profile's soft limits and keep-out hold from there.
    Operator,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArmPark {
    pub azimuth_deg: f64,
    pub zenith_deg: f64,
}

/// Which controller axes carry azimuth and zenith (degrees on both), and how fast to move
/// (the GRBL driver's `grbl::AxisMap`).
#[derive(Clone, Copy, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ArmAxes {
    pub azimuth: char,
    pub zenith: char,
    pub feed_deg_per_min: f64,
}

/// The GRBL output wired to the lamp.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LampOutput {
    /// A relay on the flood-coolant pin: `M8` on, `M9` off.
    Flood,
    /// A relay on the mist-coolant pin: `M7` on, `M9` off.
    Mist,
    /// A dimmable driver on the spindle PWM: `M3 S<mA>` on, `M5` off (`$30` set to the
    /// driver's full-scale current, so S is in mA).
    Spindle,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(tag = "backend", rename_all = "lowercase", deny_unknown_fields)]
pub enum ArmDevice {
    /// The simulated arm: in-process, or a GRBL-compatible controller on a
    /// pseudo-terminal driven through the real GRBL driver (`link = "pty"`).
    Sim {
        /// Axis speed, degrees per second.
        speed_deg_per_s: f64,
        /// The simulated controller's acceleration (its `$120`/`$121`), degrees per
        /// second squared; GRBL's own default is 10.
        #[serde(default = "default_sim_acceleration")]
        accel_deg_per_s2: f64,
        #[serde(default)]
        link: SimLink,
    },
    /// A GRBL 1.1 controller on a serial port (use a stable `/dev/serial/by-id/` path).
    Grbl {
        port: PathBuf,
        #[serde(default = "default_baud")]
        baud: u32,
    },
}

fn default_sim_acceleration() -> f64 {
    1000.0
}

fn default_baud() -> u32 {
    115_200
}

impl ArmConfig {
    pub fn geometry(&self, surface: Plane) -> ArmGeometry {
        ArmGeometry {
            centre: self.centre,
            surface,
        }
    }

    /// Every light position, in capture order: circle by circle, azimuths going one way
    /// round on one circle and back on the next, so the arm never swings a full turn
    /// between frames.
    pub fn poses(&self) -> Vec<LampPose> {
        let step = 360.0 / self.azimuth_steps.max(1) as f64;
        let mut poses = Vec::new();
        for (circle, &zenith_deg) in self.zenith_deg.iter().enumerate() {
            let mut ring: Vec<LampPose> = (0..self.azimuth_steps)
                .map(|k| LampPose {
                    azimuth_deg: self.azimuth_start_deg + k as f64 * step,
                    zenith_deg,
                    distance_m: self.distance_m,
                })
                .collect();
            if circle % 2 == 1 {
                ring.reverse();
            }
            poses.extend(ring);
        }
        poses
    }

    pub fn limits(&self, surface: Plane) -> ArmLimits {
        ArmLimits {
            geometry: self.geometry(surface),
            azimuth_travel_deg: self.azimuth_travel_deg,
            zenith_travel_deg: self.zenith_travel_deg,
            min_clearance_m: self.min_clearance_m,
        }
    }

    pub fn park_pose(&self) -> LampPose {
        LampPose {
            azimuth_deg: self.park.azimuth_deg,
            zenith_deg: self.park.zenith_deg,
            distance_m: self.distance_m,
        }
    }
}

/// How the daemon reaches a simulated device.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum SimLink {
    /// Direct calls into the simulated rig.
    #[default]
    InProcess,
    /// Hardware in the loop: the simulated device is served on a pseudo-terminal and
    /// driven through the daemon's real serial driver.
    Pty,
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Output {
    /// Folder that session folders are created in (relative to the working directory).
    pub root: PathBuf,
}

/// Why a profile could not be used.
#[derive(Debug, thiserror::Error)]
pub enum ProfileError {
    #[error("cannot read rig profile {}: {error}", file.display())]
    Read {
        file: PathBuf,
        error: std::io::Error,
    },
    #[error("rig profile {}: {message}", file.display())]
    Parse { file: PathBuf, message: String },
    #[error("rig profile {} is invalid:\n{}", file.display(), list(violations))]
    Invalid {
        file: PathBuf,
        violations: Vec<Violation>,
    },
}

fn list(violations: &[Violation]) -> String {
    violations
        .iter()
        .map(|v| format!("  - {v}"))
        .collect::<Vec<_>>()
        .join("\n")
}

impl Profile {
    /// The embedded default profile (`rig-profiles/sim-led16.toml`).
    pub fn embedded_default() -> Profile {
        Profile::from_toml(DEFAULT_PROFILE_TOML, Path::new(DEFAULT_PROFILE_NAME))
            .expect("the embedded default profile is valid (tested)")
    }

    pub fn load(file: &Path) -> Result<Profile, ProfileError> {
        let text = std::fs::read_to_string(file).map_err(|error| ProfileError::Read {
            file: file.to_owned(),
            error,
        })?;
        Profile::from_toml(&text, file)
    }

    /// Parse and validate; `file` is only used in messages.
    pub fn from_toml(text: &str, file: &Path) -> Result<Profile, ProfileError> {
        let deserializer = toml::Deserializer::new(text);
        let profile: Profile =
            serde_path_to_error::deserialize(deserializer).map_err(|e| ProfileError::Parse {
                file: file.to_owned(),
                message: parse_message(&e),
            })?;
        let violations = validate::check(&profile);
        if violations.is_empty() {
            Ok(profile)
        } else {
            Err(ProfileError::Invalid {
                file: file.to_owned(),
                violations,
            })
        }
    }

    /// What is wrong with this profile (empty: nothing); for a profile changed after
    /// it was loaded, such as a scan plan's own light grid or bracket.
    pub fn violations(&self) -> Vec<Violation> {
        validate::check(self)
    }

    /// The camera as a stack manifest describes it.
    pub fn camera_model(&self) -> CameraModel {
        CameraModel {
            width: self.camera.width,
            height: self.camera.height,
            intrinsics: self.camera.intrinsics,
            pose: self.camera.pose,
        }
    }

    /// Radiant intensity of LED `index` as the reconstruction is told it (nominal x gain).
    pub fn led_intensity(&self, index: usize) -> f64 {
        self.lights.nominal_intensity * self.lights.leds[index].gain
    }

    /// Whether every device is simulated (a simulated rig), rather than real hardware.
    pub fn is_simulated(&self) -> bool {
        let camera = matches!(self.camera.device, CameraDevice::Sim { .. });
        let lights = match self.lights.device {
            LightDevice::Sim { .. } => true,
            LightDevice::ArmLamp => self
                .arm
                .as_ref()
                .is_some_and(|a| matches!(a.device, ArmDevice::Sim { .. })),
            LightDevice::Serial { .. } | LightDevice::Usb { .. } => false,
        };
        camera && lights
    }

    /// The measured illuminance at the artwork's centre of light position `light` (an
    /// LED, or any pose of an arm's lamp) at `lights.drive_current_ma`, lux; None where
    /// the profile does not give it.
    pub fn centre_lux(&self, light: usize) -> Option<f64> {
        match &self.arm {
            Some(_) => self.lights.lamp_lux,
            None => self.lights.leds.get(light).and_then(|l| l.lux),
        }
    }

    /// Whether the profile gives the illuminance of every light position (the light
    /// dose can be predicted and reckoned).
    pub fn has_lux(&self) -> bool {
        match &self.arm {
            Some(_) => self.lights.lamp_lux.is_some(),
            None => {
                !self.lights.leds.is_empty() && self.lights.leds.iter().all(|l| l.lux.is_some())
            }
        }
    }

    /// How many light positions a full capture takes: the LEDs, or the arm's poses.
    pub fn light_count(&self) -> usize {
        match &self.arm {
            Some(arm) => arm.zenith_deg.len() * arm.azimuth_steps as usize,
            None => self.lights.leds.len(),
        }
    }
}

/// A toml error with the dotted key path in front, e.g. `camera.sensor.gain: invalid type ...`.
fn parse_message(e: &serde_path_to_error::Error<toml::de::Error>) -> String {
    let path = e.path().to_string();
    let inner = e.inner().to_string();
    let inner = inner.trim_end();
    if path.is_empty() || path == "." {
        inner.to_string()
    } else {
        format!("key `{path}`: {inner}")
    }
}
