//! A whole scan session on a simulated rig: build the rig from the profile, create the
//! session folder (with the scene's ground truth), capture the white board under every
//! light where the profile asks for flat fields, then capture every light on the painting
//! while the reconstruction worker accumulates, then fit and report. The CLI's `scan` and the tests
//! drive it the same way.

use std::path::{Path, PathBuf};

use serde_json::json;
use tokio_util::sync::CancellationToken;

use crate::capture::{self, Capture, CaptureError, CaptureEvent, CaptureSummary, Target};
use crate::store::StoreError;
use crate::store::manifest::GroundTruthFiles;
use crate::store::session::{SessionWriter, now_rfc3339};
use crate::store::{exr_io, png_io};
use crate::worker::{self, PipelineError, Recipe, Report};
use reflectd_core::image::Image;
use reflectd_core::profile::Profile;
use reflectd_devices::sim::SimRig;
use reflectd_devices::{LightSource, Positioner, RigDevices};
use reflectd_reconstruct::StackGeometry;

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
    #[error("the white board: {0}")]
    WhiteBoard(String),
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

/// Run a scan on the simulated rig described by `profile`, into `dir`, reaching its
/// devices as the profile's `link` keys say.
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
    tokio::spawn(async move {
        // The pseudo-terminal lives as long as its server.
        let _pty = pty;
        served.await;
    });
    Ok(std::sync::Arc::new(transport::SerialConnector {
        path,
        baud: 115_200,
    }))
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
    check_recipe(profile, recipe)?;
    let rig = build_sim_rig(profile).await?;
    let steering = Steering {
        on_event,
        cancel,
        control: None,
        on_stage: None,
    };
    scan_simulated_on(
        &rig,
        profile,
        dir,
        recipe,
        links,
        Taking::default(),
        steering,
    )
    .await
}

/// Build the simulated rig a profile describes (about a second for the default scene).
pub async fn build_sim_rig(profile: &Profile) -> Result<SimRig, ScanError> {
    let profile = profile.clone();
    tokio::task::spawn_blocking(move || SimRig::from_profile(&profile))
        .await
        .map_err(|e| PipelineError::Panicked(format!("building the simulated rig: {e}")))?
        .map_err(ScanError::Devices)
}

/// Who hears of a session's progress and steers it: its events, the token that aborts
/// it, and an operator who may pause it or resume it after a fault (None: faults end it).
pub struct Steering<'a> {
    pub on_event: &'a mut (dyn FnMut(CaptureEvent) + Send),
    pub cancel: &'a CancellationToken,
    pub control: Option<&'a dyn crate::capture::Control>,
    /// Told where the reconstruction has got to (None: nobody).
    pub on_stage: Option<worker::OnStage>,
}

/// What a session on a simulated rig takes beyond its profile: the light positions, in
/// order (None: all of them), and who lays the white board (None: the simulator, at
/// once).
#[derive(Default)]
pub struct Taking<'a> {
    pub lights: Option<&'a [usize]>,
    pub board: Option<&'a mut dyn WhiteBoard>,
}

/// A scan on an already built simulated rig (the daemon keeps one for its life).
pub async fn scan_simulated_on(
    rig: &SimRig,
    profile: &Profile,
    dir: &Path,
    recipe: &Recipe,
    links: Links,
    taking: Taking<'_>,
    steering: Steering<'_>,
) -> Result<ScanOutcome, ScanError> {
    check_recipe(profile, recipe)?;
    let mut session = new_session(
        profile,
        dir,
        json!({
            "rig": "simulated",
            "links": match (profile.arm.is_some(), links) {
                (false, Links { panel: PanelLink::InProcess, .. }) => "panel in-process",
                (true, Links { arm: ArmLink::InProcess, .. }) => "arm in-process",
                #[cfg(unix)]
                (false, _) => "panel on a pseudo-terminal, real serial driver",
                #[cfg(unix)]
                (true, _) => "arm on a pseudo-terminal, real GRBL driver",
            },
        }),
    )?;
    write_ground_truth(rig, &mut session)?;
    let (lights, positioner) = devices(rig, profile, links)?;
    let devices = RigDevices {
        lights,
        positioner,
        camera: Box::new(rig.camera()),
    };
    let mut simulator = rig.clone();
    let board = taking.board.unwrap_or(&mut simulator);
    run_session(
        profile,
        taking.lights,
        session,
        recipe,
        devices,
        board,
        steering,
    )
    .await
}

/// Who lays the white board over the artwork for the flat fields, and takes it away:
/// the simulator itself, or an operator asked at a prompt.
#[async_trait::async_trait]
pub trait WhiteBoard: Send {
    /// Lay the board of `reflectance` over the artwork (Some), or take it away (None);
    /// return once that is done. An error stops the scan.
    async fn place(&mut self, reflectance: Option<f64>) -> Result<(), ScanError>;
}

#[async_trait::async_trait]
impl WhiteBoard for SimRig {
    async fn place(&mut self, reflectance: Option<f64>) -> Result<(), ScanError> {
        self.place_white_board(reflectance);
        Ok(())
    }
}

/// Scan with the real devices the profile names: the panel on its serial port or USB
/// interface, or the arm on its GRBL controller, and the UVC camera; the light
/// positions in `taking`, in order (None: all). `board` is asked to lay the white
/// board and take it away where the profile takes flat fields.
pub async fn scan_rig(
    profile: &Profile,
    dir: &Path,
    recipe: &Recipe,
    taking: Option<&[usize]>,
    board: &mut dyn WhiteBoard,
    steering: Steering<'_>,
) -> Result<ScanOutcome, ScanError> {
    check_recipe(profile, recipe)?;
    let rig = reflectd_devices::real::open(profile)
        .await
        .map_err(ScanError::Devices)?;
    let session = new_session(profile, dir, json!({ "rig": rig.description }))?;
    run_session(
        profile,
        taking,
        session,
        recipe,
        rig.devices,
        board,
        steering,
    )
    .await
}

/// Whether the recipe can reconstruct what the rig captures: found before a session
/// folder is made or any light goes on, not after the capture.
fn check_recipe(profile: &Profile, recipe: &Recipe) -> Result<(), ScanError> {
    let (count, max) = (profile.light_count(), reflectd_reconstruct::fit::MAX_LIGHTS);
    if recipe.method == worker::Method::Fit && count > max {
        return Err(ScanError::TooManyLights { count, max });
    }
    Ok(())
}

/// A session folder for `profile`, its metadata saying what made it, when, and `rig`'s
/// fields (what the rig is and how it was reached).
fn new_session(
    profile: &Profile,
    dir: &Path,
    rig: serde_json::Value,
) -> Result<SessionWriter, StoreError> {
    let mut metadata = json!({
        "software": concat!("reflectd ", env!("CARGO_PKG_VERSION")),
        "profile": profile.name,
        "started": now_rfc3339(),
    });
    if let (Some(all), serde_json::Value::Object(rig)) = (metadata.as_object_mut(), rig) {
        all.extend(rig);
    }
    SessionWriter::create(dir, profile.camera_model(), profile.surface, metadata)
}

/// Flat fields where the profile asks for them (board in, every light, board out), then
/// every light on the artwork while the worker accumulates, then the fit. `lights`: the
/// light positions to take, in order (None: all).
async fn run_session(
    profile: &Profile,
    lights: Option<&[usize]>,
    mut session: SessionWriter,
    recipe: &Recipe,
    mut devices: RigDevices,
    board: &mut dyn WhiteBoard,
    steering: Steering<'_>,
) -> Result<ScanOutcome, ScanError> {
    let Steering {
        on_event,
        cancel,
        control,
        on_stage,
    } = steering;
    let dir = session.dir().to_owned();
    let steps = capture::plan(profile, lights);

    let white_board = profile.calibration.white_board;
    let geometry = StackGeometry {
        camera: profile.camera_model(),
        surface: profile.surface,
        lights: capture::planned_lights(profile, &steps),
        white_reflectance: white_board,
    };
    let RigDevices {
        lights,
        positioner,
        camera,
    } = &mut devices;
    if let Some(reflectance) = white_board {
        board.place(Some(reflectance)).await?;
        let calibrated = capture::run(Capture {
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
        })
        .await;
        calibrated?;
        board.place(None).await?;
    }
    let on_stage = on_stage.unwrap_or_else(|| std::sync::Arc::new(|_| {}));
    let (frames, worker) = worker::spawn(dir.clone(), geometry, recipe.clone(), on_stage);
    let captured = capture::run(Capture {
        profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut **lights,
        positioner: positioner.as_mut().map(|p| &mut **p as &mut dyn Positioner),
        camera: &mut **camera,
        session: &mut session,
        frames_out: Some(frames),
        on_event,
        cancel,
        control,
    })
    .await;
    // Capture dropped its sender: the worker finishes (or fails on missing frames).
    let report = tokio::task::spawn_blocking(move || worker::join(worker))
        .await
        .map_err(|e| PipelineError::Panicked(e.to_string()))?;
    let capture = captured?;
    Ok(ScanOutcome {
        dir,
        capture,
        report: report?,
    })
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
