//! The simulated rig, in-process: the LED panel runs the firmware's state machine, and the
//! camera renders what the panel is actually doing (which LED is lit, at what current),
//! so a wrong command shows up as a wrong image. Time on the rig is simulated: it advances
//! by each exposure, so the firmware's watchdog and on-time limits see a plausible clock
//! however slowly the renderer runs.

use std::sync::{Arc, Mutex, MutexGuard};

use async_trait::async_trait;
use reflectd_firmware::{Command, PanelLimits, Response};
use reflectd_sim::camera::{GroundTruth, PointLight, RadianceImage, SceneView};
use reflectd_sim::panel::SimLedPanel;
use reflectd_sim::scene::{Painting, PaintingSpec};
use reflectd_sim::sensor::Sensor;

use super::{Camera, DeviceError, LightInfo, LightSource, LightStatus, RawFrame};
use crate::profile::{CameraDevice, LightDevice, Profile};

/// Simulated time each command to the panel takes, ms.
const COMMAND_MS: u64 = 1;

struct World {
    panel: SimLedPanel,
    view: SceneView,
    sensor: Sensor,
    clock_ms: u64,
    exposures_taken: u64,
    /// The last render and the lights it was made under: a bracket renders once.
    cache: Option<(Vec<(glam::DVec3, f64)>, Arc<RadianceImage>)>,
}

impl World {
    fn advance(&mut self, ms: u64) {
        self.clock_ms += ms;
        let now = self.clock_ms;
        self.panel.tick(now);
    }

    fn command(&mut self, command: Command) -> Response {
        self.advance(COMMAND_MS);
        let now = self.clock_ms;
        self.panel.handle(command, now)
    }

    fn radiance(&mut self) -> Arc<RadianceImage> {
        let lights: Vec<PointLight> = self.panel.emitting();
        let key: Vec<(glam::DVec3, f64)> =
            lights.iter().map(|l| (l.position, l.intensity)).collect();
        if let Some((cached, image)) = &self.cache {
            if *cached == key {
                return image.clone();
            }
        }
        let image = Arc::new(self.view.render(&lights));
        self.cache = Some((key, image.clone()));
        image
    }

    fn expose(&mut self, exposure_s: f64) -> RawFrame {
        // The shutter is open for the exposure: the panel's clock runs meanwhile, so an LED
        // that the firmware turns off mid-exposure is dark for the frame.
        self.advance((exposure_s * 1000.0).ceil() as u64);
        let radiance = self.radiance();
        let cam = self.view.camera();
        let (cx, cy) = (cam.cx, cam.cy);
        let raw = self
            .sensor
            .expose(&radiance, exposure_s, self.exposures_taken, cx, cy);
        self.exposures_taken += 1;
        RawFrame {
            width: raw.width,
            height: raw.height,
            exposure_s: raw.exposure_s,
            data: raw.data,
        }
    }
}

/// The whole simulated rig; hand out its devices with [`SimRig::lights`] and [`SimRig::camera`].
#[derive(Clone)]
pub struct SimRig {
    world: Arc<Mutex<World>>,
    led_count: usize,
    max_current_ma: u16,
    resolution: (u32, u32),
}

impl SimRig {
    /// Build the painting, the camera's view of it and the panel. Takes about a second for
    /// the default scene (the painting's height field is rasterised once).
    pub fn from_profile(profile: &Profile) -> SimRig {
        let CameraDevice::Sim {
            full_well,
            vignetting,
            seed: noise_seed,
            scene,
        } = &profile.camera.device;
        let LightDevice::Sim {
            intensity_spread,
            seed: led_seed,
            max_current_ma,
            max_on_time_ms,
            watchdog_ms,
        } = &profile.lights.device;
        let cam = &profile.camera;
        let pinhole = reflectd_sim::camera::Pinhole {
            width: cam.width,
            height: cam.height,
            fx: cam.intrinsics.fx,
            fy: cam.intrinsics.fy,
            cx: cam.intrinsics.cx,
            cy: cam.intrinsics.cy,
            position: cam.pose.position,
            look_at: cam.pose.look_at,
            up: cam.pose.up,
        };
        let painting = Painting::generate(&PaintingSpec {
            seed: scene.seed,
            width_m: scene.width,
            height_m: scene.height,
        });
        let s = &cam.sensor;
        let sensor = Sensor {
            radiometric_scale: s.radiometric_scale,
            gain_e_per_dn: s.gain,
            read_noise_e: s.read_noise,
            full_well_e: *full_well,
            black_level_dn: s.black_level,
            adc_bits: s.bits,
            vignetting: *vignetting,
            seed: *noise_seed,
        };
        let limits = PanelLimits {
            led_count: profile.lights.leds.len() as u8,
            max_current_ma: *max_current_ma,
            max_on_time_ms: *max_on_time_ms,
            watchdog_ms: *watchdog_ms,
        };
        let panel = SimLedPanel::new(
            limits,
            profile.lights.leds.iter().map(|l| l.position).collect(),
            profile.lights.nominal_intensity,
            profile.lights.drive_current_ma,
            *intensity_spread,
            *led_seed,
        );
        SimRig {
            world: Arc::new(Mutex::new(World {
                panel,
                view: SceneView::new(pinhole, painting),
                sensor,
                clock_ms: 0,
                exposures_taken: 0,
                cache: None,
            })),
            led_count: profile.lights.leds.len(),
            max_current_ma: *max_current_ma,
            resolution: (cam.width, cam.height),
        }
    }

    pub fn lights(&self) -> SimLights {
        SimLights { rig: self.clone() }
    }

    pub fn camera(&self) -> SimCamera {
        SimCamera { rig: self.clone() }
    }

    pub fn ground_truth(&self) -> GroundTruth {
        self.lock().view.ground_truth()
    }

    /// The LED the simulated firmware has lit now, for tests and the rig view.
    pub fn lit(&self) -> Option<(usize, u16)> {
        self.lock()
            .panel
            .panel()
            .lit()
            .map(|(i, ma)| (i as usize, ma))
    }

    /// Let simulated time pass with no command (the firmware's watchdog runs).
    pub fn advance_ms(&self, ms: u64) {
        self.lock().advance(ms)
    }

    fn lock(&self) -> MutexGuard<'_, World> {
        // A panic while holding the lock leaves the world usable: it holds no invariants
        // that a half-finished render could break.
        self.world.lock().unwrap_or_else(|e| e.into_inner())
    }
}

fn refused(message: String) -> DeviceError {
    DeviceError::Refused {
        device: "simulated LED panel".into(),
        message,
    }
}

fn expect_ack(response: Response) -> Result<(), DeviceError> {
    match response {
        Response::Ack => Ok(()),
        Response::Error(e) => Err(refused(e.to_string())),
        other => Err(refused(format!("unexpected reply {other:?}"))),
    }
}

pub struct SimLights {
    rig: SimRig,
}

#[async_trait]
impl LightSource for SimLights {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        match self.rig.lock().command(Command::Identify) {
            Response::Identity {
                firmware_version: (a, b, c),
                limits,
            } => Ok(LightInfo {
                model: "simulated LED panel".into(),
                firmware: format!("{a}.{b}.{c}"),
                count: limits.led_count as usize,
                max_current_ma: limits.max_current_ma,
            }),
            other => Err(refused(format!("unexpected reply {other:?}"))),
        }
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        let index = u8::try_from(index)
            .ok()
            .filter(|i| (*i as usize) < self.rig.led_count)
            .ok_or_else(|| {
                refused(format!(
                    "no LED {index}: the panel has {}",
                    self.rig.led_count
                ))
            })?;
        if current_ma > self.rig.max_current_ma {
            return Err(refused(format!(
                "{current_ma} mA is above the panel's limit of {} mA",
                self.rig.max_current_ma
            )));
        }
        expect_ack(
            self.rig
                .lock()
                .command(Command::SetLed { index, current_ma }),
        )
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        expect_ack(self.rig.lock().command(Command::AllOff))
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        let count = self.rig.led_count;
        match self.rig.lock().command(Command::Status) {
            Response::Status(s) => Ok(LightStatus {
                lit: s.lit.map(|(i, ma)| (i as usize, ma)),
                on_time_ms: s.on_time_ms[..count].to_vec(),
                last_fault: s.last_fault.map(|f| f.to_string()),
            }),
            other => Err(refused(format!("unexpected reply {other:?}"))),
        }
    }
}

pub struct SimCamera {
    rig: SimRig,
}

#[async_trait]
impl Camera for SimCamera {
    fn resolution(&self) -> (u32, u32) {
        self.rig.resolution
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        let rig = self.rig.clone();
        tokio::task::spawn_blocking(move || rig.lock().expose(exposure_s))
            .await
            .map_err(|e| DeviceError::Failed {
                device: "simulated camera".into(),
                message: format!("render task failed: {e}"),
            })
    }
}
