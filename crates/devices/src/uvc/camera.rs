//! The camera through `nokhwa` (V4L2 on Linux), on a thread of its own: nokhwa's camera
//! is not `Send`, so the [`Camera`] handle sends it requests.

use std::sync::mpsc as std_mpsc;

use async_trait::async_trait;
use nokhwa::pixel_format::RgbFormat;
use nokhwa::utils::{
    CameraFormat, CameraIndex, ControlValueSetter, FrameFormat, KnownCameraControl,
    RequestedFormat, RequestedFormatType, Resolution,
};
use tokio::sync::oneshot;

use super::settle::{ExposureSettler, Mode, PixelFormat, SettleConfig, Verdict, choose_mode};
use crate::{Camera, DeviceError, RawFrame};

/// V4L2's exposure mode control (`V4L2_CID_EXPOSURE_AUTO`); 1 is manual.
const V4L2_EXPOSURE_AUTO: u128 = 0x009a_0901;
const V4L2_EXPOSURE_MANUAL: i64 = 1;
/// V4L2's absolute exposure is in units of 100 us.
const EXPOSURE_UNIT_S: f64 = 1e-4;

type Reply = oneshot::Sender<Result<RawFrame, DeviceError>>;

pub struct UvcCamera {
    name: String,
    resolution: (u32, u32),
    requests: std_mpsc::Sender<(f64, Reply)>,
}

impl UvcCamera {
    /// Open camera `index` (0 is /dev/video0) for `width` x `height` frames.
    pub fn open(index: u32, width: u32, height: u32) -> Result<UvcCamera, DeviceError> {
        let name = format!("UVC camera {index}");
        let (requests, rx) = std_mpsc::channel::<(f64, Reply)>();
        let (ready_tx, ready_rx) = std_mpsc::channel();
        let thread_name = name.clone();
        std::thread::Builder::new()
            .name("uvc-camera".into())
            .spawn(move || {
                let mut camera = match open(index, width, height) {
                    Ok(camera) => {
                        let _ = ready_tx.send(Ok(()));
                        camera
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                while let Ok((exposure_s, reply)) = rx.recv() {
                    let _ = reply.send(take(&mut camera, &thread_name, exposure_s));
                }
            })
            .map_err(|e| failed(&name, e.to_string()))?;
        ready_rx
            .recv()
            .map_err(|_| failed(&name, "the camera thread stopped".into()))?
            .map_err(|e| failed(&name, e))?;
        Ok(UvcCamera {
            name,
            resolution: (width, height),
            requests,
        })
    }
}

fn failed(name: &str, message: String) -> DeviceError {
    DeviceError::Failed {
        device: name.to_string(),
        message,
    }
}

fn pixel_format(format: FrameFormat) -> PixelFormat {
    match format {
        FrameFormat::GRAY => PixelFormat::Gray,
        FrameFormat::RAWRGB | FrameFormat::RAWBGR => PixelFormat::RawRgb,
        FrameFormat::YUYV => PixelFormat::Yuyv,
        FrameFormat::NV12 => PixelFormat::Nv12,
        FrameFormat::MJPEG => PixelFormat::Mjpeg,
    }
}

/// Open the camera in the best mode for the size, exposure manual.
fn open(index: u32, width: u32, height: u32) -> Result<nokhwa::Camera, String> {
    let any = RequestedFormat::new::<RgbFormat>(RequestedFormatType::None);
    let mut camera =
        nokhwa::Camera::new(CameraIndex::Index(index), any).map_err(|e| e.to_string())?;
    let formats = camera
        .compatible_camera_formats()
        .map_err(|e| e.to_string())?;
    let modes: Vec<(Mode, CameraFormat)> = formats
        .iter()
        .map(|f| {
            let mode = Mode {
                format: pixel_format(f.format()),
                width: f.width(),
                height: f.height(),
                fps: f.frame_rate(),
            };
            (mode, *f)
        })
        .collect();
    let only: Vec<Mode> = modes.iter().map(|m| m.0).collect();
    let chosen = choose_mode(&only, width, height)
        .ok_or_else(|| format!("it offers no {width}x{height} mode; it offers {only:?}"))?;
    let format = modes
        .iter()
        .find(|m| m.0 == chosen)
        .map(|m| m.1)
        .unwrap_or_else(|| {
            CameraFormat::new(
                Resolution::new(width, height),
                FrameFormat::YUYV,
                chosen.fps,
            )
        });
    camera
        .set_camera_requset(RequestedFormat::new::<RgbFormat>(
            RequestedFormatType::Exact(format),
        ))
        .map_err(|e| e.to_string())?;
    camera
        .set_camera_control(
            KnownCameraControl::Other(V4L2_EXPOSURE_AUTO),
            ControlValueSetter::Integer(V4L2_EXPOSURE_MANUAL),
        )
        .map_err(|e| format!("cannot switch exposure to manual: {e}"))?;
    camera.open_stream().map_err(|e| e.to_string())?;
    Ok(camera)
}

/// The exposure the camera reports now, seconds.
fn readback(camera: &nokhwa::Camera) -> Option<f64> {
    match camera
        .camera_control(KnownCameraControl::Exposure)
        .ok()?
        .value()
    {
        ControlValueSetter::Integer(units) => Some(units as f64 * EXPOSURE_UNIT_S),
        _ => None,
    }
}

/// Set the exposure and return the first frame taken at it.
fn take(camera: &mut nokhwa::Camera, name: &str, exposure_s: f64) -> Result<RawFrame, DeviceError> {
    let units = (exposure_s / EXPOSURE_UNIT_S).round().max(1.0) as i64;
    camera
        .set_camera_control(
            KnownCameraControl::Exposure,
            ControlValueSetter::Integer(units),
        )
        .map_err(|e| failed(name, format!("cannot set exposure {exposure_s} s: {e}")))?;
    let mut settler = ExposureSettler::new(exposure_s, SettleConfig::default());
    loop {
        let buffer = camera.frame().map_err(|e| failed(name, e.to_string()))?;
        match settler.frame(readback(camera)) {
            Verdict::Discard => continue,
            Verdict::GaveUp { last_s } => {
                return Err(failed(
                    name,
                    format!("exposure {exposure_s} s never settled (last read back {last_s:?})"),
                ));
            }
            Verdict::Keep { exposure_s } => {
                let resolution = buffer.resolution();
                let data: Vec<u16> = if buffer.source_frame_format() == FrameFormat::GRAY {
                    buffer
                        .buffer()
                        .iter()
                        .flat_map(|v| [u16::from(*v); 3])
                        .collect()
                } else {
                    let rgb = buffer
                        .decode_image::<RgbFormat>()
                        .map_err(|e| failed(name, e.to_string()))?;
                    rgb.into_raw().into_iter().map(u16::from).collect()
                };
                return Ok(RawFrame {
                    width: resolution.width(),
                    height: resolution.height(),
                    exposure_s,
                    data,
                });
            }
        }
    }
}

#[async_trait]
impl Camera for UvcCamera {
    fn resolution(&self) -> (u32, u32) {
        self.resolution
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        let (reply, frame) = oneshot::channel();
        let gone = || DeviceError::Disconnected {
            device: self.name.clone(),
            message: "the camera thread has stopped".into(),
        };
        self.requests
            .send((exposure_s, reply))
            .map_err(|_| gone())?;
        frame.await.map_err(|_| gone())?
    }
}
