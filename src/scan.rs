//! One session flow, for the CLI and the daemon alike. [`open_rig`] opens the rig a
//! profile describes (the simulator in process, the simulator behind pseudo-terminals
//! driven by the real drivers, or real devices); [`Plan::check`] refuses, before a folder
//! is made or a light goes on, a plan the recipe's method cannot reconstruct; [`capture`]
//! takes the white board's flat fields where the profile asks for them (the one
//! white-board step: laid by the simulator, or by the [`Operator`]), then every light on
//! the artwork while an intake normalises the frames as they land, and gives the rig
//! back; the reconstruction then runs in the [`ReconstructionPool`]. [`scan`] is both.

use std::path::{Path, PathBuf};

use serde_json::json;
use tokio_util::sync::CancellationToken;

use crate::capture::{
    self, Capture, CaptureError, CaptureEvent, CaptureSummary, FrameReady, Target,
};
use crate::pool::{self, OnStage, ReconstructionPool};
use crate::store::StoreError;
use crate::store::journal::JournalEvent;
use crate::store::manifest::GroundTruthFiles;
use crate::store::session::{Reopened, SessionWriter, now_rfc3339};
use crate::store::{exr_io, png_io};
use reflectd_core::image::Image;
use reflectd_core::profile::Profile;
use reflectd_core::store::metadata::Artwork;
use reflectd_devices::sim::SimRig;
use reflectd_devices::{LightSource, Positioner, RigDevices};
use reflectd_reconstruct::fit::Solver;
use reflectd_reconstruct::pipeline::{
    GlossyRegion, Intake, ModelChoice, PipelineError, Recipe, Report,
};
use reflectd_reconstruct::{ReconstructError, StackGeometry, methods};

#[derive(Debug, thiserror::Error)]
pub enum ScanError {
    #[error(transparent)]
    Capture(#[from] CaptureError),
    #[error(transparent)]
    Store(#[from] StoreError),
    // The cause follows in the error's chain.
    #[error("reconstruction failed")]
    Reconstruct(#[from] PipelineError),
    #[error(
        "reconstruction method {method:?} cannot take this plan: {error}; take fewer light positions (a subset, or fewer zenith circles or azimuth steps), or choose another method ({others})",
        others = methods::names().join(", ")
    )]
    Recipe {
        method: &'static str,
        error: ReconstructError,
    },
    #[error(
        "the per-pixel fit takes at most {max} lights and this rig has {count}: use `--method ps`, or fewer zenith circles or azimuth steps"
    )]
    TooManyLights { count: usize, max: usize },
    /// The daemon's scan plan does not fit the rig (found before anything is made).
    #[error("the scan plan: {0}")]
    Plan(String),
    #[error("the simulated device's pseudo-terminal: {0}")]
    Link(std::io::Error),
    #[error("opening the rig: {0}")]
    Devices(reflectd_devices::DeviceError),
    /// A step the operator was asked to do could not be asked or answered.
    #[error("asking the operator: {0}")]
    Operator(String),
    #[error("resuming {}: {message}", dir.display())]
    Resume { dir: PathBuf, message: String },
}

impl ScanError {
    /// Whether it ended the session because it was aborted (cancelled).
    pub fn is_cancelled(&self) -> bool {
        matches!(
            self,
            ScanError::Capture(CaptureError::Cancelled)
                | ScanError::Reconstruct(PipelineError::Reconstruct(ReconstructError::Cancelled))
        )
    }
}

#[derive(Debug)]
pub struct ScanOutcome {
    pub dir: PathBuf,
    pub capture: CaptureSummary,
    pub report: Report,
}

/// The default session folder: `<output.root>/<UTC time>-<profile name>`.
pub fn default_session_dir(profile: &Profile) -> PathBuf {
    let stamp: String = now_rfc3339()
        .chars()
        .take(19)
        .map(|c| if c == ':' { '-' } else { c })
        .collect();
    profile
        .output
        .root
        .join(format!("{stamp}-{}", profile.name))
}

/// How the daemon reaches the simulated panel.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum PanelLink {
    /// Calls into the simulated rig directly.
    #[default]
    InProcess,
    /// Hardware in the loop: the rig serves its panel on a pseudo-terminal, and the
    /// daemon drives it with its real serial driver, bytes through the kernel's tty.
    #[cfg(unix)]
    Pty(reflectd_devices::sim_wire::Faults),
}

/// How the daemon reaches the simulated arm.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum ArmLink {
    /// Calls into the simulated rig directly.
    #[default]
    InProcess,
    /// Hardware in the loop: a GRBL-compatible controller for the rig's arm is served on
    /// a pseudo-terminal, and the daemon drives it with its real GRBL driver.
    #[cfg(unix)]
    Pty(reflectd_devices::sim_grbl::GrblFaults),
}

/// How the daemon reaches each simulated device.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Links {
    pub panel: PanelLink,
    pub arm: ArmLink,
}

impl Links {
    /// How the devices of a panel rig (`arm` false) or an arm rig are reached, in words.
    fn describe(&self, arm: bool) -> &'static str {
        match (arm, self) {
            (
                false,
                Links {
                    panel: PanelLink::InProcess,
                    ..
                },
            ) => "panel in-process",
            (
                true,
                Links {
                    arm: ArmLink::InProcess,
                    ..
                },
            ) => "arm in-process",
            #[cfg(unix)]
            (false, _) => "panel on a pseudo-terminal, real serial driver",
            #[cfg(unix)]
            (true, _) => "arm on a pseudo-terminal, real GRBL driver",
        }
    }
}

impl Links {
    /// The links a profile asks for (`lights.device.link`, `arm.device.link`).
    pub fn of_profile(profile: &Profile) -> Links {
        use reflectd_core::profile::{ArmDevice, LightDevice, SimLink};
        let mut links = Links::default();
        #[cfg(unix)]
        if let LightDevice::Sim {
            link: SimLink::Pty,
            corrupt_bytes,
            ..
        } = profile.lights.device
        {
            links.panel = PanelLink::Pty(reflectd_devices::sim_wire::Faults {
                corrupt: corrupt_bytes,
                drop: 0.0,
                seed: 1,
                ..Default::default()
            });
        }
        #[cfg(unix)]
        if let Some(ArmDevice::Sim {
            link: SimLink::Pty, ..
        }) = profile.arm.as_ref().map(|a| &a.device)
        {
            links.arm = ArmLink::Pty(Default::default());
        }
        links
    }
}

/// A rig's light source, and its positioner on an arm rig.
type Devices = (Box<dyn LightSource>, Option<Box<dyn Positioner>>);

/// The light source and (on an arm rig) positioner the daemon drives, reached as `links`
/// say; served devices live as long as their links.
fn devices(rig: &SimRig, profile: &Profile, links: Links) -> Result<Devices, ScanError> {
    if profile.arm.is_some() {
        return match links.arm {
            ArmLink::InProcess => Ok((Box::new(rig.lamp()), Some(Box::new(rig.positioner())))),
            #[cfg(unix)]
            ArmLink::Pty(faults) => {
                use reflectd_devices::{grbl_arm, sim_grbl};
                let config = sim_grbl::GrblSimConfig::from_profile(profile)
                    .expect("an arm rig served by the simulator has a simulated arm");
                let host: std::sync::Arc<dyn sim_grbl::ArmHost> = std::sync::Arc::new(rig.clone());
                let connector =
                    serve_on_pty(|served| sim_grbl::serve(served, host, config, faults))?;
                let driver =
                    grbl_arm::GrblConfig::from_profile(profile).expect("an arm rig has an arm");
                let (arm, lamp) = grbl_arm::Controller::open(connector, driver);
                Ok((Box::new(lamp), Some(Box::new(arm))))
            }
        };
    }
    match links.panel {
        PanelLink::InProcess => Ok((Box::new(rig.lights()), None)),
        #[cfg(unix)]
        PanelLink::Pty(faults) => {
            use reflectd_devices::{panel, sim_wire};
            let host: std::sync::Arc<dyn sim_wire::PanelHost> = std::sync::Arc::new(rig.clone());
            let connector = serve_on_pty(|served| sim_wire::serve(served, host, faults))?;
            Ok((
                Box::new(panel::WirePanel::spawn(
                    connector,
                    panel::LinkConfig::default(),
                )),
                None,
            ))
        }
    }
}

/// Open a pseudo-terminal, serve a simulated device on its master end for as long as the
/// server runs, and give the daemon's side: a serial port by the slave's path.
#[cfg(unix)]
fn serve_on_pty<F>(
    server: impl FnOnce(reflectd_devices::transport::ThreadedTransport) -> F,
) -> Result<std::sync::Arc<dyn reflectd_devices::transport::Connector>, ScanError>
where
    F: std::future::Future<Output = ()> + Send + 'static,
{
    use reflectd_devices::transport;
    let pty = transport::Pty::open().map_err(ScanError::Link)?;
    let served = server(pty.transport().map_err(ScanError::Link)?);
    let path = pty.path.clone();
    // The simulated device is a microcontroller of its own: nothing the capture does
    // may delay it either.
    transport::spawn_link("simulated device", async move {
        // The pseudo-terminal lives as long as its server.
        let _pty = pty;
        served.await;
    });
    Ok(std::sync::Arc::new(transport::SerialConnector {
        path,
        baud: 115_200,
    }))
}

/// Build the simulated rig a profile describes (about a second for the default scene).
pub async fn build_sim_rig(profile: &Profile) -> Result<SimRig, ScanError> {
    let profile = profile.clone();
    tokio::task::spawn_blocking(move || SimRig::from_profile(&profile))
        .await
        .map_err(|e| PipelineError::Panicked(format!("building the simulated rig: {e}")))?
        .map_err(ScanError::Devices)
}

/// Where a session's devices come from.
pub enum RigSource<'a> {
    /// The simulated rig (built once, kept for the daemon's life), reached over `links`.
    Simulated { rig: &'a SimRig, links: Links },
    /// The real devices the profile names: the panel on its serial port or USB
    /// interface, or the arm on its GRBL controller, and the UVC camera.
    Real,
}

/// A rig's devices, opened for one session and closed when it is dropped.
pub struct OpenRig {
    devices: RigDevices,
    /// The simulator behind the devices: its ground truth and its white board.
    sim: Option<SimRig>,
    /// What the rig is and how it was reached, for the session's metadata.
    description: serde_json::Value,
}

/// Open the devices of the rig `profile` describes (a real rig's lights are checked and
/// switched off first).
pub async fn open_rig(profile: &Profile, source: RigSource<'_>) -> Result<OpenRig, ScanError> {
    match source {
        RigSource::Simulated { rig, links } => {
            let (lights, positioner) = devices(rig, profile, links)?;
            Ok(OpenRig {
                devices: RigDevices {
                    lights,
                    positioner,
                    camera: Box::new(rig.camera()),
                },
                sim: Some(rig.clone()),
                description: json!({
                    "rig": "simulated",
                    "links": links.describe(profile.arm.is_some()),
                    // What the simulator showed, for analyses that group sessions by it
                    // (`reflectd eigenspace` labels each by its lighting).
                    "scene": match &profile.camera.device {
                        reflectd_core::profile::CameraDevice::Sim { scene, .. } => json!({
                            "object": scene.object,
                            "material": scene.material,
                            "lighting": scene.lighting,
                        }),
                        _ => serde_json::Value::Null,
                    },
                }),
            })
        }
        RigSource::Real => {
            let rig = reflectd_devices::real::open(profile)
                .await
                .map_err(ScanError::Devices)?;
            Ok(OpenRig {
                devices: rig.devices,
                sim: None,
                description: json!({ "rig": rig.description }),
            })
        }
    }
}

/// What a session takes: the rig's profile (with the plan's bracket or arm grid in it),
/// the light positions in order (None: all of them), and how to reconstruct.
#[derive(Clone, Copy)]
pub struct Plan<'a> {
    pub profile: &'a Profile,
    pub lights: Option<&'a [usize]>,
    pub recipe: &'a Recipe,
    /// The object imaged, where it is known: its manifest, and every result file, say so.
    pub artwork: Option<&'a Artwork>,
}

impl Plan<'_> {
    /// The one recipe check: whether the method can reconstruct the light positions this
    /// plan takes (the plan's, not the whole profile's).
    pub fn check(&self) -> Result<(), ScanError> {
        self.check_lights(self.lights().len())
    }

    /// [`Plan::check`] for a plan known to take `count` lights.
    fn check_lights(&self, count: usize) -> Result<(), ScanError> {
        let method = self.recipe.method;
        method.check(count).map_err(|error| match error {
            ReconstructError::TooManyLights { count, max } => {
                ScanError::TooManyLights { count, max }
            }
            error => ScanError::Recipe {
                method: method.name(),
                error,
            },
        })
    }

    /// Every light the capture takes of the artwork, in order.
    fn lights(&self) -> Vec<reflectd_core::store::manifest::LightSpec> {
        capture::planned_lights(self.profile, &self.steps())
    }

    fn steps(&self) -> Vec<capture::Step> {
        capture::plan(self.profile, self.lights)
    }
}

/// What the session asks of the operator at the rig.
#[derive(Clone, Debug, PartialEq)]
pub enum OperatorStep {
    /// Lay the white board of this reflectance over the artwork.
    LayBoard(f64),
    TakeBoardAway,
    /// Bring the lamp of an arm without homing switches to its park pose (the driver's
    /// words), so that pose becomes the arm's origin.
    BringLampToPark(String),
}

impl OperatorStep {
    /// What to do, in words for the operator.
    pub fn instruction(&self) -> String {
        match self {
            OperatorStep::LayBoard(r) => format!(
                "lay the white board (reflectance {r}) over the artwork, in its plane, filling the camera's view"
            ),
            OperatorStep::TakeBoardAway => "take the white board away from the artwork".into(),
            OperatorStep::BringLampToPark(instruction) => instruction.clone(),
        }
    }
}

/// Someone at the rig who does what the session asks and says when it is done: the
/// operator at a terminal (the CLI), or through the API (the daemon).
#[async_trait::async_trait]
pub trait Operator: Send {
    /// Return once `step` is done; an error stops the session.
    async fn ask(&mut self, step: OperatorStep) -> Result<(), ScanError>;
}

/// The white-board step, one way for every rig: the operator lays the board of this
/// reflectance (`Some`) or takes it away (`None`) where the profile says they do
/// (always on a real rig), the simulator otherwise; on a simulated rig, the simulator's
/// board then goes down or away.
async fn white_board(
    profile: &Profile,
    sim: Option<&SimRig>,
    operator: &mut Option<&mut dyn Operator>,
    board: Option<f64>,
) -> Result<(), ScanError> {
    if profile.calibration.operator_lays_board(sim.is_some()) {
        let operator = operator.as_deref_mut().ok_or_else(|| {
            ScanError::Operator(
                "the profile has the operator lay the white board, and there is no operator to ask"
                    .into(),
            )
        })?;
        let step = match board {
            Some(r) => OperatorStep::LayBoard(r),
            None => OperatorStep::TakeBoardAway,
        };
        operator.ask(step).await?;
    }
    if let Some(sim) = sim {
        sim.place_white_board(board);
    }
    Ok(())
}

/// An arm without homing switches learns its origin from the operator before it first
/// moves: they are asked to bring the lamp to the park pose and confirm, and the driver
/// declares that pose. On a simulated rig the simulator jogs the lamp there first, as
/// the operator's hands. Nothing to do on any other rig.
async fn arm_origin(
    positioner: Option<&mut (dyn Positioner + '_)>,
    sim: Option<&SimRig>,
    operator: &mut Option<&mut dyn Operator>,
) -> Result<(), ScanError> {
    let Some(arm) = positioner else {
        return Ok(());
    };
    let Some(instruction) = arm.origin_needed().await.map_err(ScanError::Devices)? else {
        return Ok(());
    };
    let operator = operator.as_deref_mut().ok_or_else(|| {
        ScanError::Operator(format!("{instruction}; there is no operator to ask"))
    })?;
    if let Some(sim) = sim {
        sim.jog_lamp_to_park();
    }
    operator
        .ask(OperatorStep::BringLampToPark(instruction))
        .await?;
    arm.declare_origin().await.map_err(ScanError::Devices)
}

/// Who hears of a session's progress and steers it: its events, the token that aborts
/// it, and an operator who may pause it or resume it after a fault (None: faults end it).
pub struct Steering<'a> {
    pub on_event: &'a mut (dyn FnMut(CaptureEvent) + Send),
    pub cancel: &'a CancellationToken,
    pub control: Option<&'a dyn crate::capture::Control>,
    /// The artwork's light dose, reckoned and guarded frame by frame (None: not
    /// reckoned).
    pub dose: Option<&'a mut crate::dose::Meter>,
}

/// A finished capture: the rig is given back, and its stack is ready to reconstruct.
pub struct Captured {
    pub dir: PathBuf,
    pub summary: CaptureSummary,
    pub intake: Intake,
}

/// Capture a session into `dir` on `rig`: flat fields where the profile asks for them
/// (board in, every light, board out), then every light on the artwork while the intake
/// normalises the frames. The rig's devices are closed when this returns.
pub async fn capture(
    plan: Plan<'_>,
    rig: OpenRig,
    dir: &Path,
    operator: Option<&mut dyn Operator>,
    steering: Steering<'_>,
) -> Result<Captured, ScanError> {
    let steps = plan.steps();
    plan.check_lights(capture::planned_lights(plan.profile, &steps).len())?;
    let mut session = new_session(&plan, dir, rig.description.clone())?;
    if let Some(sim) = &rig.sim {
        write_ground_truth(sim, &mut session)?;
    }
    take(plan, rig, session, operator, steering).await
}

/// Go on with a session a crash interrupted (`dir` holds its `session.json`, journal and
/// manifest): what is durable is kept, every light after it taken as the uninterrupted
/// session would have. Returns the plan it was made with and what was found.
pub fn reopen_session(dir: &Path) -> Result<(SessionRecord, SessionWriter, Reopened), ScanError> {
    let record = SessionRecord::read(dir)?;
    let (session, reopened) = SessionWriter::reopen(dir).map_err(|e| ScanError::Resume {
        dir: dir.to_owned(),
        message: e.to_string(),
    })?;
    Ok((record, session, reopened))
}

/// [`capture`] for a reopened session: the white board's pass from its first missing
/// flat field (where it was not finished), then the artwork from its first frame that is
/// not durable; the intake is given the durable frames from disk first.
pub async fn resume_capture(
    plan: Plan<'_>,
    rig: OpenRig,
    mut session: SessionWriter,
    operator: Option<&mut dyn Operator>,
    steering: Steering<'_>,
) -> Result<Captured, ScanError> {
    if let Some(sim) = &rig.sim {
        // The same bytes as the first time: the simulator's truth is fixed by its profile.
        write_ground_truth(sim, &mut session)?;
    }
    session.journal(JournalEvent::Resumed { light: None })?;
    take(plan, rig, session, operator, steering).await
}

/// The plan's lights in order, as light positions (what flat fields are filed by).
fn light_order(steps: &[capture::Step]) -> Vec<usize> {
    steps
        .iter()
        .filter_map(|s| match s {
            capture::Step::Merge { light } => Some(*light),
            _ => None,
        })
        .collect()
}

/// Take what `session` lacks of `plan`: its flat fields, then its frames.
async fn take(
    plan: Plan<'_>,
    rig: OpenRig,
    mut session: SessionWriter,
    mut operator: Option<&mut dyn Operator>,
    steering: Steering<'_>,
) -> Result<Captured, ScanError> {
    let steps = plan.steps();
    let planned = capture::planned_lights(plan.profile, &steps);
    let order = light_order(&steps);
    let Plan {
        profile, recipe, ..
    } = plan;
    let OpenRig {
        mut devices, sim, ..
    } = rig;
    let Steering {
        on_event,
        cancel,
        control,
        mut dose,
    } = steering;
    let white_reflectance = profile.calibration.white_board;
    let geometry = StackGeometry {
        camera: profile.camera_model(),
        surface: profile.surface,
        lights: planned,
        white_reflectance,
    };
    let RigDevices {
        lights,
        positioner,
        camera,
    } = &mut devices;
    let flats_done = order
        .iter()
        .take_while(|l| session.flat_field(**l).is_some())
        .count();
    arm_origin(positioner.as_deref_mut(), sim.as_ref(), &mut operator).await?;
    if let Some(reflectance) = white_reflectance.filter(|_| flats_done < order.len()) {
        white_board(profile, sim.as_ref(), &mut operator, Some(reflectance)).await?;
        capture::run(Capture {
            profile,
            target: Target::WhiteBoard(reflectance),
            steps: &steps,
            lights: &mut **lights,
            positioner: positioner.as_mut().map(|p| &mut **p as &mut dyn Positioner),
            camera: &mut **camera,
            session: &mut session,
            frames_out: None,
            on_event: &mut *on_event,
            cancel,
            control,
            from_light: flats_done,
            dose: dose.as_deref_mut(),
        })
        .await?;
        white_board(profile, sim.as_ref(), &mut operator, None).await?;
    }
    let intake = pool::intake(session.dir().to_owned(), geometry, recipe.clone())?;
    let frames_done = session.manifest().frames.len();
    for index in 0..frames_done {
        let ready = durable_frame(&session, index)?;
        intake
            .sender()
            .send(ready)
            .await
            .map_err(|_| CaptureError::WorkerGone)?;
    }
    let captured = capture::run(Capture {
        profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut **lights,
        positioner: positioner.as_mut().map(|p| &mut **p as &mut dyn Positioner),
        camera: &mut **camera,
        session: &mut session,
        frames_out: Some(intake.sender()),
        on_event,
        cancel,
        control,
        from_light: frames_done,
        dose,
    })
    .await;
    // The rig goes back before anything waits on the intake.
    drop(devices);
    let intake = intake.end().await;
    let mut summary = captured?;
    summary.frames += frames_done;
    Ok(Captured {
        dir: session.dir().to_owned(),
        summary,
        intake: intake?,
    })
}

/// A durable frame read back for the intake, as capture handed it over the first time.
fn durable_frame(session: &SessionWriter, index: usize) -> Result<FrameReady, ScanError> {
    let entry = &session.manifest().frames[index];
    let path = session.dir().join(&entry.image);
    let radiance = exr_io::read_rgb(&path)?;
    Ok(FrameReady {
        index,
        path,
        radiance: std::sync::Arc::new(radiance),
        flat_field: entry.flat_field.as_ref().map(|f| session.dir().join(f)),
    })
}

/// A whole session: [`capture`], then the reconstruction in `pool` (stopped by the
/// steering's token too).
pub async fn scan(
    plan: Plan<'_>,
    rig: OpenRig,
    dir: &Path,
    operator: Option<&mut dyn Operator>,
    steering: Steering<'_>,
    pool: &ReconstructionPool,
    on_stage: OnStage,
) -> Result<ScanOutcome, ScanError> {
    let cancel = steering.cancel.clone();
    let captured = capture(plan, rig, dir, operator, steering).await?;
    let report = pool.reconstruct(captured.intake, on_stage, cancel).await?;
    Ok(ScanOutcome {
        dir: captured.dir,
        capture: captured.summary,
        report,
    })
}

/// [`scan`] on the simulated rig `profile` describes, built for this one session and
/// reached as the profile's `link` keys say, reconstructed in a pool of its own (the
/// tests' and benchmarks' way in).
pub async fn scan_simulated(
    profile: &Profile,
    dir: &Path,
    recipe: &Recipe,
    on_event: &mut (dyn FnMut(CaptureEvent) + Send),
    cancel: &CancellationToken,
) -> Result<ScanOutcome, ScanError> {
    let links = Links::of_profile(profile);
    scan_simulated_over(profile, dir, recipe, links, on_event, cancel).await
}

/// [`scan_simulated`], reaching the devices over `links`.
pub async fn scan_simulated_over(
    profile: &Profile,
    dir: &Path,
    recipe: &Recipe,
    links: Links,
    on_event: &mut (dyn FnMut(CaptureEvent) + Send),
    cancel: &CancellationToken,
) -> Result<ScanOutcome, ScanError> {
    let plan = Plan {
        profile,
        lights: None,
        recipe,
        artwork: None,
    };
    plan.check()?;
    let sim = build_sim_rig(profile).await?;
    let rig = open_rig(profile, RigSource::Simulated { rig: &sim, links }).await?;
    // One scan, its fit after its capture: every core.
    let pool = ReconstructionPool::start(crate::pool::Threads::EveryCore)?;
    let steering = Steering {
        on_event,
        cancel,
        control: None,
        dose: None,
    };
    scan(
        plan,
        rig,
        dir,
        None,
        steering,
        &pool,
        std::sync::Arc::new(|_| {}),
    )
    .await
}

/// A session folder for `profile`, its metadata saying what made it, when, and `rig`'s
/// fields (what the rig is and how it was reached).
fn new_session(
    plan: &Plan<'_>,
    dir: &Path,
    rig: serde_json::Value,
) -> Result<SessionWriter, ScanError> {
    let profile = plan.profile;
    let mut metadata = json!({
        "software": concat!("reflectd ", env!("CARGO_PKG_VERSION")),
        "profile": profile.name,
        "started": now_rfc3339(),
    });
    if let (Some(all), Some(artwork)) = (metadata.as_object_mut(), plan.artwork) {
        all.insert("artwork".into(), json!(artwork));
    }
    if let (Some(all), serde_json::Value::Object(rig)) = (metadata.as_object_mut(), rig) {
        all.extend(rig);
    }
    // The plan goes in the manifest's first write: no crash leaves frames without it.
    let record = serde_json::to_value(SessionRecord::of(plan)?).expect("serialises");
    if let Some(all) = metadata.as_object_mut() {
        all.insert(PLAN_KEY.into(), record);
    }
    Ok(SessionWriter::create(
        dir,
        profile.camera_model(),
        profile.surface,
        metadata,
    )?)
}

/// What the session was asked to take (the whole rig profile as it was, the light
/// positions) and how to reconstruct it: `capture.plan` in `stack.json`, in the manifest's
/// first write, so that a session a crash interrupted goes on with the same plan
/// (`reflectd scan --resume DIR`, or the daemon after a restart).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionRecord {
    pub format: String,
    /// The rig profile, TOML, with the plan's bracket or arm grid in it.
    pub profile: String,
    /// The light positions in order; None: all of the profile's.
    pub lights: Option<Vec<usize>>,
    /// The reconstruction: the method by name, the model and solver, where the §5.3
    /// correction applies, and the band rows asked for.
    pub method: String,
    pub model: ModelChoice,
    pub solver: Solver,
    pub glossy: GlossyRegion,
    pub band_rows: Option<u32>,
}

/// The record's key in the manifest's `capture`.
pub const PLAN_KEY: &str = "plan";
const SESSION_FORMAT: &str = "reflectd-session/1";

impl SessionRecord {
    fn of(plan: &Plan<'_>) -> Result<SessionRecord, ScanError> {
        let recipe = plan.recipe;
        let profile = toml::to_string(plan.profile).map_err(|e| ScanError::Resume {
            dir: PathBuf::new(),
            message: format!("the profile cannot be recorded as TOML: {e}"),
        })?;
        Ok(SessionRecord {
            format: SESSION_FORMAT.into(),
            profile,
            lights: plan.lights.map(<[usize]>::to_vec),
            method: recipe.method.name().into(),
            model: recipe.model,
            solver: recipe.solver,
            glossy: recipe.glossy.clone(),
            band_rows: recipe.band_rows,
        })
    }

    /// The record in the manifest of the session in `dir`.
    pub fn read(dir: &Path) -> Result<SessionRecord, ScanError> {
        let bad = |message: String| ScanError::Resume {
            dir: dir.to_owned(),
            message,
        };
        let manifest = reflectd_core::store::manifest::Stack::read_manifest(dir)
            .map_err(|e| bad(e.to_string()))?;
        let record = manifest
            .capture
            .as_ref()
            .and_then(|c| c.get(PLAN_KEY))
            .ok_or_else(|| {
                bad("its stack.json has no capture.plan: only a session reflectd captured can be resumed".into())
            })?;
        let record: SessionRecord = serde_json::from_value(record.clone())
            .map_err(|e| bad(format!("its capture.plan is not a session record: {e}")))?;
        if record.format != SESSION_FORMAT {
            return Err(bad(format!(
                "its capture.plan is format {:?}; this reflectd resumes {SESSION_FORMAT}",
                record.format
            )));
        }
        Ok(record)
    }

    /// The profile and the recipe, as the session was started with them.
    pub fn plan(&self) -> Result<(Profile, Recipe), ScanError> {
        let bad = |message: String| ScanError::Resume {
            dir: PathBuf::new(),
            message,
        };
        let profile =
            Profile::from_toml(&self.profile, Path::new("stack.json capture.plan.profile"))
                .map_err(|e| bad(format!("its recorded profile: {e}")))?;
        let recipe = Recipe {
            method: methods::find(&self.method).map_err(|e| bad(e.to_string()))?,
            model: self.model,
            solver: self.solver,
            glossy: self.glossy.clone(),
            band_rows: self.band_rows,
        };
        Ok((profile, recipe))
    }
}

/// The simulator's maps go beside the frames, so any later `reconstruct` can score itself.
fn write_ground_truth(rig: &SimRig, session: &mut SessionWriter) -> Result<(), StoreError> {
    let truth = rig.ground_truth();
    let dir = session.dir().join("truth");
    std::fs::create_dir_all(&dir).map_err(|error| StoreError::Write {
        path: dir.clone(),
        error,
    })?;
    let (w, h) = (truth.width, truth.height);
    let scalar = |data: &[f32]| Image {
        width: w,
        height: h,
        channels: 1,
        data: data.to_vec(),
    };
    exr_io::write(
        &dir.join("normal.exr"),
        &Image::from_rgb(w, h, &truth.normal),
    )?;
    exr_io::write(
        &dir.join("albedo.exr"),
        &Image::from_rgb(w, h, &truth.albedo),
    )?;
    exr_io::write(&dir.join("f0.exr"), &scalar(&truth.f0))?;
    exr_io::write(&dir.join("roughness.exr"), &scalar(&truth.roughness))?;
    let mask: Vec<u8> = truth
        .glossy
        .iter()
        .map(|g| if *g { 255 } else { 0 })
        .collect();
    png_io::write(&dir.join("glossy.png"), w, h, 1, &mask)?;
    session.set_ground_truth(GroundTruthFiles {
        normal: "truth/normal.exr".into(),
        albedo: "truth/albedo.exr".into(),
        f0: Some("truth/f0.exr".into()),
        roughness: Some("truth/roughness.exr".into()),
        glossy_mask: Some("truth/glossy.png".into()),
    })
}
