//! The simulated rig, in-process: the LED panel runs the firmware's state machine, and the
//! camera renders what the panel is actually doing (which LED is lit, at what current),
//! so a wrong command shows up as a wrong image. Time on the rig is simulated: it advances
//! by each exposure, so the firmware's watchdog and on-time limits see a plausible clock
//! however slowly the renderer runs.

use std::sync::{Arc, Mutex, MutexGuard};

use async_trait::async_trait;
use reflectd_firmware::{Command, PanelLimits, Response};
use reflectd_sim::board::render_white_board;
use reflectd_sim::camera::{
    GroundTruth, Lighting, Pinhole, PointLight, RadianceImage, SceneView, Surface,
};
use reflectd_sim::objects::{Material, ObjectScene, ObjectSpec, Shape};
use reflectd_sim::panel::SimLedPanel;
use reflectd_sim::scene::{Painting, PaintingSpec};
use reflectd_sim::sensor::Sensor;
use reflectd_sim::sheet::{Sheet, SheetSpec};

use super::{
    Camera, DeviceError, LampPose, LightInfo, LightSource, LightStatus, Positioner, RawFrame,
};
use reflectd_core::geometry::ArmLimits;
use reflectd_core::profile::{
    ArmDevice, ArmOrigin, CameraDevice, LightDevice, Profile, SceneLighting, SceneMaterial,
    SceneObject, SimScene,
};

/// Simulated time each command to the panel takes, ms.
const COMMAND_MS: u64 = 1;

struct World {
    /// The LED panel; None on an arm rig.
    panel: Option<SimLedPanel>,
    /// Shared, so a render runs outside the world's lock.
    view: Arc<SceneView>,
    sensor: Sensor,
    clock_ms: u64,
    /// Reflectance of the white board when one lies over the painting (calibration).
    white_board: Option<f64>,
    /// A simulated arm or light ring carrying one lamp, where the rig has one.
    arm: Option<ArmState>,
    /// The last render and the lights it was made under: a bracket renders once.
    cache: Option<(RenderKey, Arc<RadianceImage>)>,
    /// Over a wire link: when real time started counting, and how much of it the clock
    /// has taken in (ms).
    real_clock: Option<(tokio::time::Instant, u64)>,
}

/// What a render depends on: the lights and whether the board hides the painting.
type RenderKey = (Vec<LightKey>, Option<f64>);

/// The sensor's noise stream for an exposure (with the sensor's seed): drawn from the
/// light that makes the frame (which lights, where, how bright, the white board) and the
/// exposure time, never from how many frames came before. A session resumed after a crash
/// so takes the same frames, bit for bit, as one never interrupted.
fn noise_index(key: &RenderKey, exposure_s: f64) -> u64 {
    let lights: Vec<PointLight> = key
        .0
        .iter()
        .map(|&(position, intensity)| PointLight {
            position,
            intensity,
        })
        .collect();
    exposure_noise_index(&lights, key.1, exposure_s)
}

/// The sensor's noise stream (with the sensor's seed) for an exposure of `exposure_s`
/// under `lights` (as the panel emits them: position and true intensity), with a white
/// board of that reflectance over the painting or none: what the simulated camera draws
/// its noise from, so a stack written outside a capture (`reflectd sim-stack`) takes the
/// same frames as a simulated scan.
pub fn exposure_noise_index(
    lights: &[PointLight],
    white_board: Option<f64>,
    exposure_s: f64,
) -> u64 {
    // FNV-1a over the values' bits: stable across runs and platforms.
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    let mut add = |bits: u64| {
        for byte in bits.to_le_bytes() {
            hash = (hash ^ byte as u64).wrapping_mul(0x0100_0000_01b3);
        }
    };
    for light in lights {
        let (position, intensity) = (light.position, light.intensity);
        for v in [position.x, position.y, position.z, intensity] {
            add(v.to_bits());
        }
    }
    add(white_board.map_or(u64::MAX, f64::to_bits));
    add(exposure_s.to_bits());
    hash
}

/// A light as the render cache compares it: position and intensity.
type LightKey = (glam::DVec3, f64);

impl World {
    fn advance(&mut self, ms: u64) {
        self.clock_ms += ms;
        let now = self.clock_ms;
        if let Some(panel) = &mut self.panel {
            panel.tick(now);
        }
    }

    /// Over a wire link the rig's clock follows real (tokio) time from the link's first
    /// use: take in what has passed since.
    fn follow_real_time(&mut self) {
        let now_real = tokio::time::Instant::now();
        let (since, applied) = *self.real_clock.get_or_insert((now_real, 0));
        let elapsed = now_real.duration_since(since).as_millis() as u64;
        self.real_clock = Some((since, elapsed));
        self.advance(elapsed.saturating_sub(applied));
    }

    fn command(&mut self, command: Command) -> Result<Response, DeviceError> {
        self.advance(COMMAND_MS);
        let now = self.clock_ms;
        match &mut self.panel {
            Some(panel) => Ok(panel.handle(command, now)),
            None => Err(no_panel()),
        }
    }

    /// The light the camera sees now (the lit LEDs and the lamp), its key, and its render
    /// where the last one was of the same light.
    fn light_now(&self) -> (Vec<PointLight>, RenderKey, Option<Arc<RadianceImage>>) {
        let mut lights: Vec<PointLight> = self
            .panel
            .as_ref()
            .map(SimLedPanel::emitting)
            .unwrap_or_default();
        lights.extend(self.arm.as_ref().and_then(ArmState::emitting));
        let key: RenderKey = (
            lights.iter().map(|l| (l.position, l.intensity)).collect(),
            self.white_board,
        );
        let cached = self
            .cache
            .as_ref()
            .filter(|(cached, _)| *cached == key)
            .map(|(_, image)| image.clone());
        (lights, key, cached)
    }
}

impl SimRig {
    /// One exposure. The shutter's time on the clock and the light it sees are taken
    /// under the world's lock; the render and the sensor's noise outside it, so the
    /// panel's firmware (which shares the world) answers its link meanwhile, as a real
    /// panel does while a camera works; a long render on a busy host never starves the
    /// watchdog's heartbeat.
    fn expose(&self, exposure_s: f64) -> RawFrame {
        let (view, sensor, lights, key, cached) = {
            let mut world = self.lock();
            // The shutter is open for the exposure: the panel's clock runs meanwhile, so
            // an LED that the firmware turns off mid-exposure is dark for the frame.
            world.advance((exposure_s * 1000.0).ceil() as u64);
            let (lights, key, cached) = world.light_now();
            (
                world.view.clone(),
                world.sensor.clone(),
                lights,
                key,
                cached,
            )
        };
        let radiance = match cached {
            Some(image) => image,
            None => {
                let image = Arc::new(match key.1 {
                    Some(reflectance) => {
                        render_white_board(view.camera(), &lights, view.lighting(), reflectance)
                    }
                    None => view.render(&lights),
                });
                self.lock().cache = Some((key.clone(), image.clone()));
                image
            }
        };
        let cam = view.camera();
        let raw = sensor.expose(
            &radiance,
            exposure_s,
            noise_index(&key, exposure_s),
            cam.cx,
            cam.cy,
        );
        RawFrame {
            width: raw.width,
            height: raw.height,
            exposure_s: raw.exposure_s,
            data: raw.data,
        }
    }
}

/// What the simulated camera sees through `pinhole`: the profile's painting or object
/// (one surface, shared between the views of it), under its lighting.
pub fn scene_view(pinhole: Pinhole, scene: &SimScene) -> SceneView {
    SceneView::with_shared(pinhole, scene_surface(scene)).with_lighting(scene_lighting(scene))
}

/// The profile's painting or object, generated from its seed (about a second for the
/// default painting, whose height field is rasterised once, whatever the camera).
pub fn scene_surface(scene: &SimScene) -> Arc<dyn Surface> {
    let surface: Arc<dyn Surface> = match scene.object {
        SceneObject::Painting => Arc::new(Painting::generate(&PaintingSpec {
            seed: scene.seed,
            width_m: scene.width,
            height_m: scene.height,
        })),
        SceneObject::Sheet => Arc::new(Sheet::generate(&SheetSpec {
            seed: scene.seed,
            width_m: scene.width,
            height_m: scene.height,
        })),
        object => Arc::new(ObjectScene::generate(&ObjectSpec {
            shape: match object {
                SceneObject::Sphere => Shape::Sphere,
                _ => Shape::Head,
            },
            material: match scene.material {
                SceneMaterial::Matte => Material::Matte,
                SceneMaterial::Sawdust => Material::Sawdust,
                SceneMaterial::Varnish => Material::Varnish,
                SceneMaterial::Crayon => Material::Crayon,
            },
            size_m: scene.width,
            seed: scene.seed,
        })),
    };
    surface
}

/// The character of the scene's lamps and room.
pub fn scene_lighting(scene: &SimScene) -> Lighting {
    match scene.lighting {
        SceneLighting::Neutral => Lighting::NEUTRAL,
        SceneLighting::Halogen => Lighting::HALOGEN,
        SceneLighting::Diffuse => Lighting::DIFFUSE,
    }
}

/// The simulator's camera for the profile's camera (its size, intrinsics and pose).
pub fn pinhole(profile: &Profile) -> Pinhole {
    let cam = &profile.camera;
    Pinhole {
        width: cam.width,
        height: cam.height,
        fx: cam.intrinsics.fx,
        fy: cam.intrinsics.fy,
        cx: cam.intrinsics.cx,
        cy: cam.intrinsics.cy,
        position: cam.pose.position,
        look_at: cam.pose.look_at,
        up: cam.pose.up,
    }
}

/// The simulated sensor of a profile whose camera is simulated, and the scene it sees.
pub fn sensor(profile: &Profile) -> Option<(Sensor, &SimScene)> {
    let CameraDevice::Sim {
        full_well,
        vignetting,
        seed,
        scene,
    } = &profile.camera.device
    else {
        return None;
    };
    let s = &profile.camera.sensor;
    Some((
        Sensor {
            radiometric_scale: s.radiometric_scale,
            gain_e_per_dn: s.gain,
            read_noise_e: s.read_noise,
            full_well_e: *full_well,
            black_level_dn: s.black_level,
            adc_bits: s.bits,
            vignetting: *vignetting,
            seed: *seed,
        },
        scene,
    ))
}

/// The simulated LED panel of a profile whose lights are one (None for other lights):
/// the firmware with the profile's limits, and each LED's true intensity.
pub fn led_panel(profile: &Profile) -> Option<SimLedPanel> {
    match &profile.lights.device {
        LightDevice::Sim {
            intensity_spread,
            seed: led_seed,
            max_current_ma,
            max_on_time_ms,
            watchdog_ms,
            ..
        } => Some(SimLedPanel::new(
            PanelLimits {
                led_count: profile.lights.leds.len() as u8,
                max_current_ma: *max_current_ma,
                max_on_time_ms: *max_on_time_ms,
                watchdog_ms: *watchdog_ms,
            },
            profile.lights.leds.iter().map(|l| l.position).collect(),
            profile.lights.nominal_intensity,
            profile.lights.drive_current_ma,
            *intensity_spread,
            *led_seed,
        )),
        _ => None,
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
    /// the default scene (the painting's height field is rasterised once). Fails where
    /// the profile's devices are not all simulated.
    pub fn from_profile(profile: &Profile) -> Result<SimRig, DeviceError> {
        let (Some((sensor, scene)), true) = (sensor(profile), profile.is_simulated()) else {
            return Err(DeviceError::Refused {
                device: "simulated rig".into(),
                message: format!(
                    "rig profile {} names real devices; only a profile whose camera, lights and arm are all `backend = \"sim\"` (or \"arm-lamp\") is simulated",
                    profile.name
                ),
            });
        };
        let panel = led_panel(profile);
        let max_current_ma = match &profile.lights.device {
            LightDevice::Sim { max_current_ma, .. } => *max_current_ma,
            _ => 0,
        };
        let cam = &profile.camera;
        let view = Arc::new(scene_view(pinhole(profile), scene));
        let arm = SimArm::from_profile(profile).map(ArmState::parked);
        Ok(SimRig {
            world: Arc::new(Mutex::new(World {
                panel,
                view,
                sensor,
                clock_ms: 0,
                arm,
                white_board: None,
                cache: None,
                real_clock: None,
            })),
            led_count: profile.lights.leds.len(),
            max_current_ma,
            resolution: (cam.width, cam.height),
        })
    }

    pub fn lights(&self) -> SimLights {
        SimLights { rig: self.clone() }
    }

    pub fn camera(&self) -> SimCamera {
        SimCamera { rig: self.clone() }
    }

    /// Mount a simulated arm carrying one lamp (see [`SimArm`]); its devices are
    /// [`SimRig::positioner`] and [`SimRig::lamp`].
    pub fn with_arm(self, arm: SimArm) -> SimRig {
        self.lock().arm = Some(ArmState::parked(arm));
        self
    }

    /// Lay a white board of `reflectance` over the painting (Some), or take it away (None):
    /// what an operator does for the flat-field captures.
    pub fn place_white_board(&self, reflectance: Option<f64>) {
        self.lock().white_board = reflectance;
    }

    pub fn positioner(&self) -> SimPositioner {
        SimPositioner { rig: self.clone() }
    }

    pub fn lamp(&self) -> SimLamp {
        SimLamp { rig: self.clone() }
    }

    pub fn ground_truth(&self) -> GroundTruth {
        self.lock().view.ground_truth()
    }

    /// The LED the simulated firmware has lit now (or, on an arm rig, the lamp as light
    /// 0), for tests and the rig view. Over a
    /// wire link the firmware's timer has run meanwhile, link or no link (its watchdog
    /// acts while the port is gone).
    pub fn lit(&self) -> Option<(usize, u16)> {
        let mut world = self.lock();
        if world.real_clock.is_some() {
            world.follow_real_time();
        }
        let lamp = world.arm.as_ref().and_then(|a| a.lamp_ma).map(|ma| (0, ma));
        world
            .panel
            .as_ref()
            .and_then(|p| p.panel().lit())
            .map(|(i, ma)| (i as usize, ma))
            .or(lamp)
    }

    /// What an operator does for an arm without homing switches: jog the lamp to its
    /// park pose (the in-process arm goes there; a simulated GRBL controller's axes
    /// follow on its next tick).
    pub fn jog_lamp_to_park(&self) {
        let mut world = self.lock();
        if let Some(arm) = world.arm.as_mut() {
            arm.pose = arm.config.park;
            arm.jogged = Some(arm.config.park);
        }
    }

    /// Where the simulated arm holds the lamp now, and whether it has been homed (None
    /// on a panel rig).
    pub fn lamp_pose(&self) -> Option<(LampPose, bool)> {
        self.lock().arm.as_ref().map(|a| (a.pose, a.homed))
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

fn no_panel() -> DeviceError {
    DeviceError::Disconnected {
        device: "simulated LED panel".into(),
        message: "this simulated rig has no LED panel (its light is the arm's lamp)".into(),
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
        match self.rig.lock().command(Command::Identify)? {
            Response::Identity {
                firmware_version,
                limits,
            } => Ok(LightInfo::of_panel(
                "simulated LED panel",
                firmware_version,
                &limits,
            )),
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
                .command(Command::SetLed { index, current_ma })?,
        )
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        expect_ack(self.rig.lock().command(Command::AllOff)?)
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        let count = self.rig.led_count;
        match self.rig.lock().command(Command::Status)? {
            Response::Status(s) => Ok(LightStatus::of_panel(&s, count)),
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
        tokio::task::spawn_blocking(move || rig.expose(exposure_s))
            .await
            .map_err(|e| DeviceError::Failed {
                device: "simulated camera".into(),
                message: format!("render task failed: {e}"),
            })
    }
}

/// A simulated arm or motorised ring that carries one lamp over azimuth x zenith circles
/// (see [`reflectd_core::geometry::ArmGeometry`]), moving at `speed_deg_per_s` on each axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SimArm {
    /// Where it may go: soft limits and keep-out. The in-process arm refuses what a
    /// daemon-side check would; the GRBL simulator enforces only its travel, as GRBL does.
    pub limits: ArmLimits,
    pub speed_deg_per_s: f64,
    /// Radiant intensity of the lamp at `reference_current_ma`, W/sr.
    pub lamp_intensity: f64,
    pub reference_current_ma: u16,
    pub max_current_ma: u16,
    /// Where homing and parking leave the lamp.
    pub park: LampPose,
    /// Homing switches, or an operator who brings the lamp to `park` and confirms (the
    /// lamp then powers up off it, where [`GrblSimConfig`] puts it).
    ///
    /// [`GrblSimConfig`]: super::sim_grbl::GrblSimConfig
    pub origin: ArmOrigin,
}

impl SimArm {
    /// The simulated arm a profile describes, if it has one with a simulated backend.
    pub fn from_profile(profile: &Profile) -> Option<SimArm> {
        let arm = profile.arm.as_ref()?;
        let ArmDevice::Sim {
            speed_deg_per_s, ..
        } = arm.device
        else {
            return None;
        };
        Some(SimArm {
            limits: arm.limits(profile.surface),
            speed_deg_per_s,
            lamp_intensity: profile.lights.nominal_intensity,
            reference_current_ma: profile.lights.drive_current_ma,
            max_current_ma: profile.lights.drive_current_ma.saturating_mul(2),
            park: arm.park_pose(),
            origin: arm.origin,
        })
    }
}

/// The simulated arm's physical state: where the lamp is, and whether it is lit.
pub(crate) struct ArmState {
    pub(crate) config: SimArm,
    pub(crate) pose: LampPose,
    homed: bool,
    /// Where the operator last jogged the lamp, not yet seen by a GRBL simulator.
    jogged: Option<LampPose>,
    lamp_ma: Option<u16>,
    /// Accumulated lamp on-time, and when the lamp last went on (simulated clock).
    lamp_on_ms: u64,
    lamp_since_ms: u64,
}

impl ArmState {
    fn parked(config: SimArm) -> ArmState {
        let pose = match config.origin {
            ArmOrigin::Homing => config.park,
            // As the simulated GRBL controller powers up without switches.
            ArmOrigin::Operator => LampPose {
                azimuth_deg: config.park.azimuth_deg + 25.0,
                zenith_deg: config.park.zenith_deg + 20.0,
                ..config.park
            },
        };
        ArmState {
            config,
            pose,
            homed: false,
            jogged: None,
            lamp_ma: None,
            lamp_on_ms: 0,
            lamp_since_ms: 0,
        }
    }

    fn emitting(&self) -> Option<PointLight> {
        let ma = self.lamp_ma?;
        Some(PointLight {
            position: self.config.limits.geometry.lamp_position(&self.pose),
            intensity: self.config.lamp_intensity * ma as f64
                / self.config.reference_current_ma.max(1) as f64,
        })
    }

    pub(crate) fn switch_lamp(&mut self, current_ma: Option<u16>, now_ms: u64) {
        match (self.lamp_ma, current_ma) {
            (None, Some(_)) => self.lamp_since_ms = now_ms,
            (Some(_), None) => self.lamp_on_ms += now_ms.saturating_sub(self.lamp_since_ms),
            _ => {}
        }
        self.lamp_ma = current_ma;
    }

    fn on_time_ms(&self, now_ms: u64) -> u64 {
        let running = match self.lamp_ma {
            Some(_) => now_ms.saturating_sub(self.lamp_since_ms),
            None => 0,
        };
        self.lamp_on_ms + running
    }

    /// Simulated time a move takes: both axes together, at the arm's speed.
    fn travel_ms(&self, to: LampPose) -> u64 {
        let degrees = (to.azimuth_deg - self.pose.azimuth_deg)
            .abs()
            .max((to.zenith_deg - self.pose.zenith_deg).abs());
        (degrees / self.config.speed_deg_per_s * 1000.0).ceil() as u64
    }
}

fn arm_error(message: String) -> DeviceError {
    DeviceError::Refused {
        device: "simulated arm".into(),
        message,
    }
}

impl SimRig {
    /// Run `f` on the arm's physical state with the rig's clock (ms), for the simulated
    /// devices that move it: the in-process positioner and the GRBL simulator.
    pub(crate) fn with_arm_state<T>(
        &self,
        f: impl FnOnce(&mut ArmState, &mut u64) -> Result<T, DeviceError>,
    ) -> Result<T, DeviceError> {
        let mut world = self.lock();
        let world = &mut *world;
        let arm = world
            .arm
            .as_mut()
            .ok_or_else(|| DeviceError::Disconnected {
                device: "simulated arm".into(),
                message: "this simulated rig has no arm".into(),
            })?;
        let before = world.clock_ms;
        let result = f(arm, &mut world.clock_ms);
        // Moves take simulated time: the panel's firmware sees it pass.
        let after = world.clock_ms;
        world.clock_ms = before;
        world.advance(after - before);
        result
    }
}

pub struct SimPositioner {
    rig: SimRig,
}

#[async_trait]
impl Positioner for SimPositioner {
    async fn home(&mut self) -> Result<(), DeviceError> {
        self.rig.with_arm_state(|arm, clock| {
            if arm.config.origin == ArmOrigin::Operator && !arm.homed {
                return Err(arm_error(NO_SWITCHES.into()));
            }
            *clock += arm.travel_ms(arm.config.park);
            arm.pose = arm.config.park;
            arm.homed = true;
            Ok(())
        })
    }

    async fn move_to(&mut self, pose: LampPose) -> Result<(), DeviceError> {
        self.rig.with_arm_state(|arm, clock| {
            if !arm.homed {
                return Err(arm_error("not homed: home the arm before moving it".into()));
            }
            if let Some(problem) = arm.config.limits.violation(&pose) {
                return Err(arm_error(problem));
            }
            *clock += arm.travel_ms(pose);
            arm.pose = pose;
            Ok(())
        })
    }

    async fn pose(&mut self) -> Result<LampPose, DeviceError> {
        self.rig.with_arm_state(|arm, _| Ok(arm.pose))
    }

    async fn park(&mut self) -> Result<(), DeviceError> {
        self.home().await
    }

    async fn halt(&mut self) -> Result<(), DeviceError> {
        // In-process moves complete within their call: nothing is ever in motion here.
        Ok(())
    }

    async fn origin_needed(&mut self) -> Result<Option<String>, DeviceError> {
        self.rig.with_arm_state(|arm, _| {
            Ok((arm.config.origin == ArmOrigin::Operator && !arm.homed)
                .then(|| NO_SWITCHES.to_string()))
        })
    }

    async fn declare_origin(&mut self) -> Result<(), DeviceError> {
        self.rig.with_arm_state(|arm, _| {
            if arm.config.origin != ArmOrigin::Operator {
                return Err(arm_error("this arm homes itself".into()));
            }
            // The operator's word (the in-process arm's pose is the lamp's, so it has no
            // coordinates to get wrong).
            arm.homed = true;
            Ok(())
        })
    }
}

/// What the in-process arm without homing switches asks of the operator.
const NO_SWITCHES: &str =
    "the arm has no homing switches (origin = \"operator\"): bring the lamp to its park pose";

/// The arm's lamp as a light source with one light (index 0).
pub struct SimLamp {
    rig: SimRig,
}

#[async_trait]
impl LightSource for SimLamp {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        self.rig.with_arm_state(|arm, _| {
            Ok(LightInfo {
                model: "simulated arm lamp".into(),
                firmware: "sim".into(),
                count: 1,
                max_current_ma: arm.config.max_current_ma,
            })
        })
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        self.rig.with_arm_state(|arm, clock| {
            if index != 0 {
                return Err(arm_error(format!(
                    "no light {index}: the arm carries one lamp"
                )));
            }
            if current_ma > arm.config.max_current_ma {
                return Err(arm_error(format!(
                    "{current_ma} mA is above the lamp's limit of {} mA",
                    arm.config.max_current_ma
                )));
            }
            arm.switch_lamp((current_ma > 0).then_some(current_ma), *clock);
            Ok(())
        })
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.rig.with_arm_state(|arm, clock| {
            arm.switch_lamp(None, *clock);
            Ok(())
        })
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        self.rig.with_arm_state(|arm, clock| {
            Ok(LightStatus {
                lit: arm.lamp_ma.map(|ma| (0, ma)),
                on_time_ms: vec![arm.on_time_ms(*clock).min(u32::MAX as u64) as u32],
                last_fault: None,
            })
        })
    }
}

/// The rig's own panel, driven over a wire link (the simulator's serial port), on the
/// rig's simulated clock: the camera renders whatever the link's commands left lit.
///
/// Over a link the rig's clock also follows real (tokio) time, so that a silent host, a
/// link that is down, trips the firmware's watchdog as it would on the bench.
impl super::sim_wire::PanelHost for SimRig {
    fn with_panel(&self, f: &mut dyn FnMut(&mut reflectd_firmware::Panel, u64)) {
        let mut world = self.lock();
        world.follow_real_time();
        let now = world.clock_ms;
        if let Some(panel) = &mut world.panel {
            f(panel.panel_mut(), now);
        }
    }
}

/// The rig's arm, moved by the GRBL simulator: the camera renders the lamp where the
/// controller's axes put it.
impl super::sim_grbl::ArmHost for SimRig {
    fn set_pose(&self, pose: LampPose, homed: bool) {
        let _ = self.with_arm_state(|arm, _| {
            arm.pose = pose;
            arm.homed = homed;
            Ok(())
        });
    }

    fn set_lamp(&self, current_ma: Option<u16>) {
        let _ = self.with_arm_state(|arm, clock| {
            arm.switch_lamp(current_ma, *clock);
            Ok(())
        });
    }

    fn operator_jog(&self) -> Option<LampPose> {
        self.with_arm_state(|arm, _| Ok(arm.jogged.take()))
            .ok()
            .flatten()
    }
}
