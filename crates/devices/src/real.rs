//! Opening a real rig from its profile: the LED panel on a serial port or its USB
//! interface, or the arm's GRBL controller and its lamp, and the UVC camera. What the
//! devices say of themselves is checked against the profile before any light goes on.

use std::sync::Arc;

use super::transport::{Connector, SerialConnector};
use super::{Camera, DeviceError, LightSource, Positioner, RigDevices, grbl_arm, panel, usb};
use reflectd_core::profile::{ArmDevice, CameraDevice, LightDevice, Profile};

/// A real rig's devices, opened and checked, and a line saying what they are.
pub struct OpenedRig {
    pub devices: RigDevices,
    pub description: String,
}

fn refused(device: &str, message: String) -> DeviceError {
    DeviceError::Refused {
        device: device.into(),
        message,
    }
}

/// Open every device the profile names and check them against it: the lights first,
/// so that they are known to be off before anything else happens.
pub async fn open(profile: &Profile) -> Result<OpenedRig, DeviceError> {
    let (mut lights, positioner): (Box<dyn LightSource>, Option<Box<dyn Positioner>>) = match (
        &profile.lights.device,
        profile.arm.as_ref().map(|a| &a.device),
    ) {
        (LightDevice::Serial { port, baud, .. }, _) => {
            let connector = SerialConnector {
                path: port.clone(),
                baud: *baud,
            };
            (panel_on(Arc::new(connector)), None)
        }
        (
            LightDevice::Usb {
                vendor_id,
                product_id,
                serial,
                ..
            },
            _,
        ) => {
            let connector = usb::UsbConnector {
                id: usb::UsbId {
                    vendor_id: *vendor_id,
                    product_id: *product_id,
                    serial: serial.clone(),
                },
            };
            (panel_on(Arc::new(connector)), None)
        }
        (LightDevice::ArmLamp, Some(ArmDevice::Grbl { port, baud })) => {
            let connector = SerialConnector {
                path: port.clone(),
                baud: *baud,
            };
            let config = grbl_arm::GrblConfig::from_profile(profile)
                .expect("an arm-lamp rig has an arm (validated)");
            let (arm, lamp) = grbl_arm::Controller::open(Arc::new(connector), config);
            (Box::new(lamp), Some(Box::new(arm)))
        }
        _ => {
            return Err(refused(
                "rig",
                format!(
                    "rig profile {} is simulated: scan it with the simulated rig",
                    profile.name
                ),
            ));
        }
    };
    let info = lights.identify().await?;
    let wanted = profile.lights.leds.len().max(1);
    if info.count < wanted {
        return Err(refused(
            &info.model,
            format!(
                "it has {} lights but the profile lists {wanted}: is this the right device?",
                info.count
            ),
        ));
    }
    if info.max_current_ma < profile.lights.drive_current_ma {
        return Err(refused(
            &info.model,
            format!(
                "its firmware allows at most {} mA, below the profile's lights.drive_current_ma of {} mA",
                info.max_current_ma, profile.lights.drive_current_ma
            ),
        ));
    }
    // Nothing is lit when a session starts, whatever the last one left.
    lights.all_off().await?;
    let camera = open_camera(profile).await?;
    let (w, h) = camera.resolution();
    Ok(OpenedRig {
        description: format!(
            "{} (firmware {}), {} x {} camera",
            info.model, info.firmware, w, h
        ),
        devices: RigDevices {
            lights,
            positioner,
            camera,
        },
    })
}

fn panel_on(connector: Arc<dyn Connector>) -> Box<dyn LightSource> {
    Box::new(panel::WirePanel::spawn(
        connector,
        panel::LinkConfig::default(),
    ))
}

async fn open_camera(profile: &Profile) -> Result<Box<dyn Camera>, DeviceError> {
    match profile.camera.device {
        CameraDevice::Uvc { index } => {
            open_uvc(index, profile.camera.width, profile.camera.height).await
        }
        CameraDevice::Sim { .. } => Err(refused(
            "camera",
            format!(
                "rig profile {} has a simulated camera: scan it with the simulated rig",
                profile.name
            ),
        )),
    }
}

#[cfg(feature = "uvc")]
async fn open_uvc(index: u32, width: u32, height: u32) -> Result<Box<dyn Camera>, DeviceError> {
    let camera =
        tokio::task::spawn_blocking(move || super::uvc::UvcCamera::open(index, width, height))
            .await
            .map_err(|e| DeviceError::Failed {
                device: format!("UVC camera {index}"),
                message: e.to_string(),
            })??;
    Ok(Box::new(camera))
}

#[cfg(not(feature = "uvc"))]
async fn open_uvc(index: u32, _width: u32, _height: u32) -> Result<Box<dyn Camera>, DeviceError> {
    Err(refused(
        &format!("UVC camera {index}"),
        "this reflectd was built without the `uvc` feature: install libclang1-14 and build with `cargo build --release --features uvc`".into(),
    ))
}
