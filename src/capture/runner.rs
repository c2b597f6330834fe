//! The capture runner walks a plan on real or simulated devices. For each light: on ->
//! bracket -> off -> HDR merge -> frame durable on disk and in the manifest -> handed to
//! the reconstruction worker over a bounded channel. Lights are off when it returns,
//! whatever ended it: success, error, cancellation or a panic inside a device.

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Arc;

use futures::FutureExt;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::plan::{Place, Step};
use crate::store::StoreError;
use crate::store::manifest::FrameEntry;
use crate::store::session::{SessionWriter, now_rfc3339};
use reflectd_core::image::Image;
use reflectd_core::profile::Profile;
use reflectd_devices::{Camera, DeviceError, LightSource, Positioner, RawFrame};
use reflectd_reconstruct::hdr::{self, HdrError};

/// A frame that is on disk and listed in the manifest.
#[derive(Clone, Debug)]
pub struct FrameReady {
    /// Position in the manifest's `frames`.
    pub index: usize,
    pub path: PathBuf,
    pub radiance: Arc<Image>,
    /// The white-board frame under the same light, on disk, if one was captured.
    pub flat_field: Option<PathBuf>,
}

/// What happened, for progress bars and logs.
#[derive(Clone, Debug, PartialEq)]
pub enum CaptureEvent {
    LightStarted {
        frame: usize,
        of: usize,
        /// The light position (an LED, or a pose of the arm's lamp; see `plan::places`).
        light: usize,
    },
    FrameWritten {
        /// Frames this capture (one pass: the white board's, or the artwork's) has
        /// written, less one, and the frames it takes.
        frame: usize,
        of: usize,
        /// Where it is in `stack.json`; None for a white-board frame (a flat field).
        stack_index: Option<usize>,
        saturated_fraction: f64,
    },
    /// A light went on at `current_ma` for light position `light` (Some), or every
    /// light went off after its bracket (None).
    Light {
        light: usize,
        current_ma: Option<u16>,
    },
    /// The light was not as set when its bracket ended (the controller switched it off:
    /// its watchdog while the link was down, or a limit): the bracket is taken again.
    BracketRetaken { light: usize, reason: String },
    /// A device failed during this light (None: while homing): every light is off, and
    /// the capture waits for the operator (see [`Control`]).
    Suspended {
        light: Option<usize>,
        reason: String,
    },
}

/// Times one light's bracket is taken again before the capture fails.
pub const MAX_RETAKES: usize = 3;

#[derive(Clone, Debug, PartialEq)]
pub struct CaptureSummary {
    pub frames: usize,
    pub exposures: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{step}: {error}")]
    Device { step: String, error: DeviceError },
    #[error("merging the bracket of light {light}: {error}")]
    Hdr { light: usize, error: HdrError },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("capture was cancelled")]
    Cancelled,
    #[error(
        "light {light} would not stay lit through its bracket ({MAX_RETAKES} retakes): {reason}"
    )]
    LightUnstable { light: usize, reason: String },
    #[error("the reconstruction worker stopped taking frames")]
    WorkerGone,
    #[error("the plan is malformed at step {index}: {problem}")]
    BadPlan { index: usize, problem: String },
    #[error("a device panicked during capture: {0}")]
    Panicked(String),
    #[error("lights could not be confirmed off after capture: {0}")]
    LightsNotOff(String),
    #[error("the arm could not be parked after capture: {0}")]
    NotParked(DeviceError),
}

/// What the camera is looking at during a capture.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// The artwork: frames go into the manifest and to the worker.
    Object,
    /// A white board of this reflectance over the artwork: flat-field frames.
    WhiteBoard(f64),
}

/// One capture: what to do, on which devices, where frames go.
pub struct Capture<'a> {
    pub profile: &'a Profile,
    pub target: Target,
    pub steps: &'a [Step],
    pub lights: &'a mut dyn LightSource,
    /// The arm carrying the lamp, on an arm rig.
    pub positioner: Option<&'a mut dyn Positioner>,
    pub camera: &'a mut dyn Camera,
    pub session: &'a mut SessionWriter,
    /// The reconstruction worker's queue, if one is listening.
    pub frames_out: Option<mpsc::Sender<FrameReady>>,
    pub on_event: &'a mut (dyn FnMut(CaptureEvent) + Send),
    pub cancel: &'a CancellationToken,
    /// An operator steering the capture between lights (the daemon); None in the CLI,
    /// where a device fault ends the capture.
    pub control: Option<&'a dyn Control>,
}

/// How an operator steers a running capture. Both calls come with every light off.
#[async_trait::async_trait]
pub trait Control: Send + Sync {
    /// A light boundary: return when the capture may go on (a pause is waited out here).
    async fn boundary(&self);
    /// A device failed (`reason`) and the capture is suspended: return true when the
    /// operator resumes (the light is taken again from its start), false to give up.
    async fn suspended(&self, reason: &str) -> bool;
}

/// Walk the steps, then turn every light off and check that they are, then park the arm
/// (halting it first after a cancellation). The first error wins; a failure to turn the
/// lights off or park is reported even after an earlier error (in the log).
pub async fn run(mut capture: Capture<'_>) -> Result<CaptureSummary, CaptureError> {
    let walked = AssertUnwindSafe(walk(&mut capture)).catch_unwind().await;
    let mut result = match walked {
        Ok(result) => result,
        Err(panic) => Err(CaptureError::Panicked(panic_message(&*panic))),
    };
    if let Some(arm) = capture.positioner.as_deref_mut() {
        if matches!(result, Err(CaptureError::Cancelled)) {
            if let Err(e) = arm.halt().await {
                tracing::error!("halting the arm on cancel: {e}");
            }
        }
    }
    let off = lights_off(capture.lights).await;
    let parked = match capture.positioner.as_deref_mut() {
        Some(arm) => arm.park().await.map_err(CaptureError::NotParked),
        None => Ok(()),
    };
    for cleanup in [off, parked] {
        match (&result, cleanup) {
            (_, Ok(())) => {}
            (Ok(_), Err(e)) => result = Err(e),
            (Err(first), Err(e)) => tracing::error!(%first, "after a failed capture: {e}"),
        }
    }
    let event = match &result {
        Ok(s) => serde_json::json!({ "event": "capture-finished", "frames": s.frames }),
        Err(e) => serde_json::json!({ "event": "capture-failed", "error": e.to_string() }),
    };
    if let Err(e) = capture.session.journal(event) {
        tracing::warn!("cannot journal the end of capture: {e}");
    }
    result
}

async fn lights_off(lights: &mut dyn LightSource) -> Result<(), CaptureError> {
    let not_off = |e: DeviceError| CaptureError::LightsNotOff(e.to_string());
    lights.all_off().await.map_err(not_off)?;
    match lights.status().await.map_err(not_off)?.lit {
        None => Ok(()),
        Some((led, ma)) => Err(CaptureError::LightsNotOff(format!(
            "LED {led} still reports {ma} mA"
        ))),
    }
}

/// The light position a step is about.
fn step_light(step: &Step) -> Option<usize> {
    match *step {
        Step::Home => None,
        Step::Move { light, .. }
        | Step::LightOn { light, .. }
        | Step::Expose { light, .. }
        | Step::LightOff { light }
        | Step::Merge { light } => Some(light),
    }
}

/// The message of a caught panic, where it has one.
pub(crate) fn panic_message(panic: &(dyn std::any::Any + Send)) -> String {
    panic
        .downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| panic.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// Why the light is not as the bracket set it, or None when it is.
async fn light_changed(
    lights: &mut dyn LightSource,
    set: Option<(usize, usize, u16, tokio::time::Instant)>,
) -> Result<Option<String>, DeviceError> {
    let status = lights.status().await?;
    let expected = set.map(|(_, source, ma, _)| (source, ma));
    if status.lit == expected {
        return Ok(None);
    }
    let now = match status.lit {
        Some((source, ma)) => format!("light {source} at {ma} mA"),
        None => "all off".into(),
    };
    Ok(Some(match status.last_fault {
        Some(fault) => format!("the controller reports {now}: {fault}"),
        None => format!("the controller reports {now}"),
    }))
}

async fn walk(c: &mut Capture<'_>) -> Result<CaptureSummary, CaptureError> {
    let places = super::plan::places(c.profile);
    let Capture {
        profile,
        target,
        steps,
        lights,
        positioner,
        camera,
        session,
        frames_out,
        on_event,
        cancel,
        control,
    } = c;
    let total = steps
        .iter()
        .filter(|s| matches!(s, Step::Merge { .. }))
        .count();
    let mut bracket: Vec<RawFrame> = Vec::new();
    // The light position that is lit, its source, current and since when.
    let mut lit: Option<(usize, usize, u16, tokio::time::Instant)> = None;
    let (mut on_time_s, mut current_ma) = (0.0, 0);
    let mut summary = CaptureSummary {
        frames: 0,
        exposures: 0,
    };
    // Where the bracket now being taken began, and how often it was retaken; where the
    // light now being taken began (its move, or its light-on).
    let (mut bracket_start, mut retakes, mut light_start) = (0, 0, 0);
    let mut index = 0;
    // A device error in a step: with a control, the capture suspends instead of failing.
    let mut failed: Option<(String, DeviceError)> = None;
    'steps: while index < steps.len() {
        let step = &steps[index];
        index += 1;
        if cancel.is_cancelled() {
            return Err(CaptureError::Cancelled);
        }
        let starts_light = match (step, index.checked_sub(2).map(|i| &steps[i])) {
            (Step::Move { .. } | Step::Home, _) => true,
            (Step::LightOn { light, .. }, Some(Step::Move { light: moved, .. })) => light != moved,
            (Step::LightOn { .. }, _) => true,
            _ => false,
        };
        if starts_light && lit.is_none() {
            light_start = index - 1;
            if let Some(control) = control {
                tokio::select! {
                    _ = control.boundary() => {}
                    _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                }
            }
        }
        // (The label is passed in: labels are hygienic in macros.)
        macro_rules! device {
            ($step:lifetime, $result:expr) => {
                match $result {
                    Ok(value) => value,
                    Err(error) => {
                        failed = Some((format!("{step:?}"), error));
                        break $step;
                    }
                }
            };
        }
        let bad_plan = |problem: &str| CaptureError::BadPlan {
            index: index - 1,
            problem: problem.to_string(),
        };
        let Some(&place) = step_light(step).map_or(Some(&Place::Led(0)), |l| places.get(l)) else {
            return Err(bad_plan("no such light position on this rig"));
        };
        'step: {
            match *step {
                Step::Home => {
                    let arm = positioner
                        .as_deref_mut()
                        .ok_or_else(|| bad_plan("homing on a rig without an arm"))?;
                    tokio::select! {
                        homed = arm.home() => device!('step, homed),
                        _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                    }
                }
                Step::Move { pose, .. } => {
                    if lit.is_some() {
                        return Err(bad_plan("move while a light is on"));
                    }
                    let arm = positioner
                        .as_deref_mut()
                        .ok_or_else(|| bad_plan("a move on a rig without an arm"))?;
                    // A cancelled move stops here; `run` then halts the arm.
                    tokio::select! {
                        moved = arm.move_to(pose) => device!('step, moved),
                        _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                    }
                }
                Step::LightOn {
                    light,
                    source,
                    current_ma,
                } => {
                    if bracket_start != index - 1 {
                        (bracket_start, retakes) = (index - 1, 0);
                    }
                    on_event(CaptureEvent::LightStarted {
                        frame: summary.frames,
                        of: total,
                        light,
                    });
                    device!('step, lights.set(source, current_ma).await);
                    lit = Some((light, source, current_ma, tokio::time::Instant::now()));
                    on_event(CaptureEvent::Light {
                        light,
                        current_ma: Some(current_ma),
                    });
                    bracket.clear();
                }
                Step::Expose { light, exposure_s } => {
                    if lit.map(|l| l.0) != Some(light) {
                        return Err(bad_plan("exposure without its light on"));
                    }
                    let frame = tokio::select! {
                        frame = camera.capture(exposure_s) => device!('step, frame),
                        _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                    };
                    bracket.push(frame);
                    summary.exposures += 1;
                }
                Step::LightOff { light } => {
                    // Every exposure of the bracket must have seen the light as set: if the
                    // controller is not still lighting it, when it stopped is unknown.
                    if let Some(reason) = device!('step, light_changed(&mut **lights, lit).await) {
                        retakes += 1;
                        if retakes > MAX_RETAKES {
                            return Err(CaptureError::LightUnstable { light, reason });
                        }
                        tracing::warn!(light, %reason, "retaking the bracket");
                        let _ = session.journal(serde_json::json!({
                            "event": "bracket-retaken", "light": light, "reason": reason,
                        }));
                        on_event(CaptureEvent::BracketRetaken { light, reason });
                        index = bracket_start;
                        continue 'steps;
                    }
                    device!('step, lights.all_off().await);
                    on_event(CaptureEvent::Light {
                        light,
                        current_ma: None,
                    });
                    if let Some((_, _, ma, since)) = lit.take().filter(|l| l.0 == light) {
                        (on_time_s, current_ma) = (since.elapsed().as_secs_f64(), ma);
                    }
                }
                Step::Merge { light } => {
                    if lit.is_some() {
                        return Err(bad_plan("merge while a light is on"));
                    }
                    let merged = hdr::merge(&bracket, &profile.camera.sensor)
                        .map_err(|error| CaptureError::Hdr { light, error })?;
                    if let Target::WhiteBoard(reflectance) = *target {
                        session.add_flat_field(light, &merged.radiance, reflectance)?;
                        summary.frames += 1;
                        on_event(CaptureEvent::FrameWritten {
                            frame: summary.frames - 1,
                            of: total,
                            stack_index: None,
                            saturated_fraction: merged.saturated_fraction,
                        });
                        continue 'steps;
                    }
                    let frame_index = session.manifest().frames.len();
                    let flat_field = session.flat_field(light).map(str::to_string);
                    let (led, pose) = match place {
                        Place::Led(led) => (Some(led as u32), None),
                        Place::Pose { pose, .. } => (None, Some(pose)),
                    };
                    let entry = FrameEntry {
                        image: format!("frames/light_{light:02}.exr"),
                        light: super::plan::light_spec(profile, place),
                        flat_field: flat_field.clone(),
                        exposures_s: Some(bracket.iter().map(|f| f.exposure_s).collect()),
                        led,
                        azimuth_deg: pose.map(|p| p.azimuth_deg),
                        zenith_deg: pose.map(|p| p.zenith_deg),
                        current_ma: Some(current_ma),
                        captured_at: Some(now_rfc3339()),
                        light_on_s: Some(on_time_s),
                        saturated_fraction: Some(merged.saturated_fraction),
                    };
                    let path = session.add_frame(&merged.radiance, entry)?;
                    summary.frames += 1;
                    on_event(CaptureEvent::FrameWritten {
                        frame: summary.frames - 1,
                        of: total,
                        stack_index: Some(frame_index),
                        saturated_fraction: merged.saturated_fraction,
                    });
                    if let Some(tx) = &frames_out {
                        let ready = FrameReady {
                            index: frame_index,
                            path,
                            radiance: Arc::new(merged.radiance),
                            flat_field: flat_field.map(|name| session.dir().join(name)),
                        };
                        tokio::select! {
                            sent = tx.send(ready) => sent.map_err(|_| CaptureError::WorkerGone)?,
                            _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                        }
                    }
                }
            }
        }
        let Some((step, error)) = failed.take() else {
            continue;
        };
        let failure = CaptureError::Device { step, error };
        let Some(control) = control else {
            return Err(failure);
        };
        // Suspended: dark while the operator looks, then the light again from its start.
        let reason = failure.to_string();
        let light = step_light(&steps[index - 1]);
        if let Err(e) = lights.all_off().await {
            tracing::error!("switching off on suspension: {e}");
        }
        lit = None;
        tracing::warn!(?light, %reason, "capture suspended");
        let _ = session.journal(serde_json::json!({
            "event": "suspended", "light": light, "reason": reason,
        }));
        on_event(CaptureEvent::Suspended {
            light,
            reason: reason.clone(),
        });
        let resumed = tokio::select! {
            resumed = control.suspended(&reason) => resumed,
            _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
        };
        if !resumed {
            return Err(failure);
        }
        let _ = session.journal(serde_json::json!({ "event": "resumed", "light": light }));
        // A fault may have cost the arm its position (a reset, a reconnect): home it,
        // dark, before the light is taken again.
        if let Some(arm) = positioner.as_deref_mut() {
            arm.home().await.map_err(|error| CaptureError::Device {
                step: "Home (after resuming)".into(),
                error,
            })?;
        }
        (index, retakes) = (light_start, 0);
        bracket.clear();
    }
    Ok(summary)
}
