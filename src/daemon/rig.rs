//! The rig as the API shows it: its devices (how each is reached, what is lit, where an
//! arm holds its lamp, the camera), what its profile takes by default, and which
//! session holds it; and the rig-wide event stream's items.

use serde::Serialize;

use reflectd_core::profile::{ArmDevice, CameraDevice, LightDevice, Profile, SimLink};
use reflectd_devices::sim::SimRig;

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
    /// Where the lamp is, degrees, and its distance from the centre, metres; absent
    /// where the daemon does not know (a real arm between sessions).
    pub azimuth_deg: Option<f64>,
    pub zenith_deg: Option<f64>,
    pub distance_m: Option<f64>,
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
    /// The daemon's rig: `sim` where it is simulated. A real rig's devices are opened
    /// for each session (and closed after it, every light off), so they are connected
    /// while a session holds the rig; what is lit is then the capture's last report
    /// (`lit`), and an arm's pose is not known between sessions.
    pub fn of(
        profile: &Profile,
        sim: Option<&SimRig>,
        session: Option<String>,
        lit: Option<(usize, u16)>,
    ) -> RigView {
        let connected = sim.is_some() || session.is_some();
        let device = |kind: &str, link: String| Device {
            kind: kind.into(),
            link,
            connected,
        };
        let sim_link = |link: SimLink| link_name(link).to_string();
        let lights = match (&profile.lights.device, &profile.arm) {
            (_, Some(_)) if sim.is_some() => {
                device("simulated arm's lamp", sim_link(SimLink::InProcess))
            }
            (LightDevice::Sim { link, .. }, _) => device("simulated LED panel", sim_link(*link)),
            (LightDevice::Serial { port, .. }, _) => {
                device("LED panel", format!("serial {}", port.display()))
            }
            (
                LightDevice::Usb {
                    vendor_id,
                    product_id,
                    ..
                },
                _,
            ) => device("LED panel", format!("USB {vendor_id:04x}:{product_id:04x}")),
            (LightDevice::ArmLamp, _) => {
                device("the arm's lamp", "through the arm's controller".into())
            }
        };
        let arm = profile.arm.as_ref().map(|arm| {
            let pose = sim.and_then(SimRig::lamp_pose);
            let device = match &arm.device {
                ArmDevice::Sim { link, .. } => device("simulated arm (GRBL 1.1)", sim_link(*link)),
                ArmDevice::Grbl { port, .. } => {
                    device("arm on GRBL 1.1", format!("serial {}", port.display()))
                }
            };
            ArmStatus {
                device,
                azimuth_deg: pose.map(|(p, _)| p.azimuth_deg),
                zenith_deg: pose.map(|(p, _)| p.zenith_deg),
                distance_m: pose.map(|(p, _)| p.distance_m),
                homed: pose.is_some_and(|(_, homed)| homed),
            }
        });
        let camera = match profile.camera.device {
            CameraDevice::Sim { .. } => device("simulated camera", sim_link(SimLink::InProcess)),
            CameraDevice::Uvc { index } => device("UVC camera", format!("/dev/video{index}")),
        };
        RigView {
            profile: profile.name.clone(),
            description: profile.description.clone(),
            simulated: profile.is_simulated(),
            lights: profile.light_count(),
            arm: profile.arm.is_some(),
            lit: match sim {
                Some(sim) => sim.lit(),
                None => lit,
            }
            .map(|(light, current_ma)| Lit { light, current_ma }),
            session,
            devices: Devices {
                lights,
                arm,
                camera: CameraStatus {
                    device: camera,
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
