//! Devices behind small async traits. Only this crate opens ports, USB devices or
//! cameras; capture and everything above it talk to [`LightSource`], [`Positioner`] and
//! [`Camera`]. Every device has a simulated twin (feature `sim`, on by default): [`sim`]
//! in process, [`sim_wire`] and [`sim_grbl`] behind a byte link.

pub mod grbl;
pub mod grbl_arm;
pub mod panel;
pub mod real;
#[cfg(feature = "sim")]
pub mod sim;
#[cfg(feature = "sim")]
pub mod sim_grbl;
#[cfg(feature = "sim")]
pub mod sim_wire;
pub mod transport;
pub mod usb;
pub mod uvc;

use async_trait::async_trait;

/// Why a device command failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    #[error("{device}: {message}")]
    Refused { device: String, message: String },
    #[error("{device} did not answer within {timeout_ms} ms")]
    Timeout { device: String, timeout_ms: u64 },
    #[error("{device} is not connected: {message}")]
    Disconnected { device: String, message: String },
    #[error("{device}: {message}")]
    Failed { device: String, message: String },
}

/// What a light source says about itself.
#[derive(Clone, Debug, PartialEq)]
pub struct LightInfo {
    pub model: String,
    pub firmware: String,
    pub count: usize,
    pub max_current_ma: u16,
}

impl LightInfo {
    /// What an LED panel running `firmware/` says of itself.
    pub(crate) fn of_panel(
        model: &str,
        (major, minor, patch): (u8, u8, u8),
        limits: &reflectd_firmware::PanelLimits,
    ) -> LightInfo {
        LightInfo {
            model: model.into(),
            firmware: format!("{major}.{minor}.{patch}"),
            count: usize::from(limits.led_count),
            max_current_ma: limits.max_current_ma,
        }
    }
}

impl LightStatus {
    /// An LED panel's status, for its `led_count` LEDs.
    pub(crate) fn of_panel(
        status: &reflectd_firmware::PanelStatus,
        led_count: usize,
    ) -> LightStatus {
        LightStatus {
            lit: status.lit.map(|(i, ma)| (usize::from(i), ma)),
            on_time_ms: status.on_time_ms[..led_count.min(status.on_time_ms.len())].to_vec(),
            last_fault: status.last_fault.map(|f| f.to_string()),
        }
    }
}

/// The lights' state now.
#[derive(Clone, Debug, PartialEq)]
pub struct LightStatus {
    /// The light that is on, with its drive current; None when all are off.
    pub lit: Option<(usize, u16)>,
    /// Accumulated on-time per light, milliseconds.
    pub on_time_ms: Vec<u32>,
    /// The last safety action the controller took on its own, if any.
    pub last_fault: Option<String>,
}

/// An addressable set of lights, one on at a time (an LED panel, or the lamp on an arm).
#[async_trait]
pub trait LightSource: Send {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError>;
    /// Turn light `index` on at `current_ma`, and every other light off.
    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError>;
    async fn all_off(&mut self) -> Result<(), DeviceError>;
    async fn status(&mut self) -> Result<LightStatus, DeviceError>;
}

pub use reflectd_core::geometry::LampPose;

/// A motorised arm or light ring that carries a lamp.
#[async_trait]
pub trait Positioner: Send {
    async fn home(&mut self) -> Result<(), DeviceError>;
    async fn move_to(&mut self, pose: LampPose) -> Result<(), DeviceError>;
    async fn pose(&mut self) -> Result<LampPose, DeviceError>;
    /// Move to the safe resting pose (homing again first where the position was lost).
    async fn park(&mut self) -> Result<(), DeviceError>;
    /// Stop any motion at once (an abort): the position may be lost, and `park` then
    /// homes.
    async fn halt(&mut self) -> Result<(), DeviceError>;
    /// What an operator must do before the arm can home or move, in words: Some on an
    /// arm without homing switches whose origin is not known (then `home` refuses).
    async fn origin_needed(&mut self) -> Result<Option<String>, DeviceError> {
        Ok(None)
    }
    /// The operator did what `origin_needed` asked (the lamp is at the park pose): that
    /// pose is the origin from now on. Call it only on the operator's word.
    async fn declare_origin(&mut self) -> Result<(), DeviceError> {
        Err(DeviceError::Refused {
            device: "arm".into(),
            message: "this arm finds its origin by homing: there is nothing to confirm".into(),
        })
    }
}

pub use reflectd_core::image::RawFrame;

#[async_trait]
pub trait Camera: Send {
    fn resolution(&self) -> (u32, u32);
    /// Take one exposure of `exposure_s` seconds.
    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError>;
}

/// A rig's devices, simulated or real, as a session drives them.
pub struct RigDevices {
    pub lights: Box<dyn LightSource>,
    /// The arm carrying the lamp, on an arm rig.
    pub positioner: Option<Box<dyn Positioner>>,
    pub camera: Box<dyn Camera>,
}
