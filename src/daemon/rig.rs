//! The rig as the API shows it: its devices (how each is reached, what is lit, where an
//! arm holds its lamp, the camera), what its profile takes by default, and which
//! session holds it; and the rig-wide event stream's items.

use serde::Serialize;

use crate::device::sim::SimRig;
use crate::profile::{ArmDevice, LightDevice, Profile, SimLink};

/// The rig now.
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct RigView {
    pub profile: String,
    pub description: String,
    pub simulated: bool,
    /// Light positions the profile takes: LEDs, or an arm's lamp poses.
    pub lights: usize,
    pub arm: bool,
    /// The light on now (an LED, or the arm's lamp as light 0), if any.
    pub lit: Option<Lit>,
    /// The session holding the rig, if any.
    pub session: Option<String>,
    pub devices: Devices,
    /// What a scan plan gets when it does not say: the profile's bracket, seconds, and
    /// on an arm rig its circles.
    pub bracket_s: Vec<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grid: Option<Grid>,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Lit {
    pub light: usize,
    pub current_ma: u16,
}

#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Devices {
    pub lights: Device,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub arm: Option<ArmStatus>,
    pub camera: CameraStatus,
}

/// A device and how the daemon reaches it.
#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Device {
    /// What it is: `simulated LED panel`, `simulated arm lamp`, ...
    pub kind: String,
    /// How it is reached: `in-process`, or `pseudo-terminal` (the real driver over a
    /// simulated device's serial line, opened for each session).
    pub link: String,
    /// Whether the daemon can reach it now. A simulated rig is always there; a link
    /// opened per session is made when the session starts.
    pub connected: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct ArmStatus {
    #[serde(flatten)]
    pub device: Device,
    /// Where the lamp is, degrees, and its distance from the centre, metres.
    pub azimuth_deg: f64,
    pub zenith_deg: f64,
    pub distance_m: f64,
    /// Whether it has been homed since the daemon started.
    pub homed: bool,
}

#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct CameraStatus {
    #[serde(flatten)]
    pub device: Device,
    pub width: u32,
    pub height: u32,
}

#[derive(Clone, Debug, PartialEq, Serialize, utoipa::ToSchema)]
pub struct Grid {
    pub zenith_deg: Vec<f64>,
    pub azimuth_steps: u32,
    pub azimuth_start_deg: f64,
}

fn link_name(link: SimLink) -> &'static str {
    match link {
        SimLink::InProcess => "in-process",
        SimLink::Pty => "pseudo-terminal",
    }
}

impl RigView {
    /// The daemon's rig (simulated: the daemon refuses real rigs so far).
    pub fn of(profile: &Profile, rig: &SimRig, session: Option<String>) -> RigView {
        let simulated = |kind: &str, link: SimLink| Device {
            kind: kind.into(),
            link: link_name(link).into(),
            connected: true,
        };
        let panel_link = match profile.lights.device {
            LightDevice::Sim { link, .. } => link,
            _ => SimLink::InProcess,
        };
        let lights = match profile.arm {
            Some(_) => simulated("simulated arm's lamp", SimLink::InProcess),
            None => simulated("simulated LED panel", panel_link),
        };
        let arm = profile
            .arm
            .as_ref()
            .zip(rig.lamp_pose())
            .map(|(arm, (pose, homed))| {
                let link = match arm.device {
                    ArmDevice::Sim { link, .. } => link,
                    ArmDevice::Grbl { .. } => SimLink::InProcess,
                };
                ArmStatus {
                    device: simulated("simulated arm (GRBL 1.1)", link),
                    azimuth_deg: pose.azimuth_deg,
                    zenith_deg: pose.zenith_deg,
                    distance_m: pose.distance_m,
                    homed,
                }
            });
        RigView {
            profile: profile.name.clone(),
            description: profile.description.clone(),
            simulated: profile.is_simulated(),
            lights: profile.light_count(),
            arm: profile.arm.is_some(),
            lit: rig
                .lit()
                .map(|(light, current_ma)| Lit { light, current_ma }),
            session,
            devices: Devices {
                lights,
                arm,
                camera: CameraStatus {
                    device: simulated("simulated camera", SimLink::InProcess),
                    width: profile.camera.width,
                    height: profile.camera.height,
                },
            },
            bracket_s: profile.bracket.exposures.clone(),
            grid: profile.arm.as_ref().map(|arm| Grid {
                zenith_deg: arm.zenith_deg.clone(),
                azimuth_steps: arm.azimuth_steps,
                azimuth_start_deg: arm.azimuth_start_deg,
            }),
        }
    }
}
