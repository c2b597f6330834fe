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

use super::hdr::{self, HdrError};
use super::plan::Step;
use crate::device::{Camera, DeviceError, LightSource, RawFrame};
use crate::image::Image;
use crate::profile::Profile;
use crate::store::StoreError;
use crate::store::manifest::FrameEntry;
use crate::store::session::{SessionWriter, now_rfc3339};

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
        led: usize,
    },
    FrameWritten {
        frame: usize,
        of: usize,
        saturated_fraction: f64,
    },
    /// The light was not as set when its bracket ended (the controller switched it off:
    /// its watchdog while the link was down, or a limit): the bracket is taken again.
    BracketRetaken {
        led: usize,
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
    #[error("merging the bracket of LED {led}: {error}")]
    Hdr { led: usize, error: HdrError },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("capture was cancelled")]
    Cancelled,
    #[error("LED {led} would not stay lit through its bracket ({MAX_RETAKES} retakes): {reason}")]
    LightUnstable { led: usize, reason: String },
    #[error("the reconstruction worker stopped taking frames")]
    WorkerGone,
    #[error("the plan is malformed at step {index}: {problem}")]
    BadPlan { index: usize, problem: String },
    #[error("a device panicked during capture: {0}")]
    Panicked(String),
    #[error("lights could not be confirmed off after capture: {0}")]
    LightsNotOff(String),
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
    pub camera: &'a mut dyn Camera,
    pub session: &'a mut SessionWriter,
    /// The reconstruction worker's queue, if one is listening.
    pub frames_out: Option<mpsc::Sender<FrameReady>>,
    pub on_event: &'a mut (dyn FnMut(CaptureEvent) + Send),
    pub cancel: &'a CancellationToken,
}

/// Walk the steps, then turn every light off and check that they are. The first error
/// wins; a failure to turn the lights off is reported even after an earlier error (in the
/// log).
pub async fn run(mut capture: Capture<'_>) -> Result<CaptureSummary, CaptureError> {
    let walked = AssertUnwindSafe(walk(&mut capture)).catch_unwind().await;
    let off = lights_off(capture.lights).await;
    let result = match walked {
        Ok(result) => result,
        Err(panic) => Err(CaptureError::Panicked(panic_message(&*panic))),
    };
    match (&result, off) {
        (_, Ok(())) => {}
        (Ok(_), Err(e)) => return Err(e),
        (Err(first), Err(e)) => tracing::error!(%first, "after a failed capture: {e}"),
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
    set: Option<(usize, u16, tokio::time::Instant)>,
) -> Result<Option<String>, DeviceError> {
    let status = lights.status().await?;
    let expected = set.map(|(led, ma, _)| (led, ma));
    if status.lit == expected {
        return Ok(None);
    }
    let now = match status.lit {
        Some((led, ma)) => format!("LED {led} at {ma} mA"),
        None => "all off".into(),
    };
    Ok(Some(match status.last_fault {
        Some(fault) => format!("the controller reports {now}: {fault}"),
        None => format!("the controller reports {now}"),
    }))
}

async fn walk(c: &mut Capture<'_>) -> Result<CaptureSummary, CaptureError> {
    let Capture {
        profile,
        target,
        steps,
        lights,
        camera,
        session,
        frames_out,
        on_event,
        cancel,
    } = c;
    let total = steps
        .iter()
        .filter(|s| matches!(s, Step::Merge { .. }))
        .count();
    let mut bracket: Vec<RawFrame> = Vec::new();
    let mut lit: Option<(usize, u16, tokio::time::Instant)> = None;
    let mut on_time_s = 0.0;
    let mut summary = CaptureSummary {
        frames: 0,
        exposures: 0,
    };
    let device = |step: &Step| {
        let step = format!("{step:?}");
        move |error| CaptureError::Device { step, error }
    };
    // Where the bracket now being taken began, and how often it was retaken.
    let (mut bracket_start, mut retakes) = (0, 0);
    let mut index = 0;
    while index < steps.len() {
        let step = &steps[index];
        index += 1;
        if cancel.is_cancelled() {
            return Err(CaptureError::Cancelled);
        }
        let bad_plan = |problem: &str| CaptureError::BadPlan {
            index: index - 1,
            problem: problem.to_string(),
        };
        match *step {
            Step::LightOn { light, current_ma } => {
                if bracket_start != index - 1 {
                    (bracket_start, retakes) = (index - 1, 0);
                }
                on_event(CaptureEvent::LightStarted {
                    frame: summary.frames,
                    of: total,
                    led: light,
                });
                lights.set(light, current_ma).await.map_err(device(step))?;
                lit = Some((light, current_ma, tokio::time::Instant::now()));
                bracket.clear();
            }
            Step::Expose { light, exposure_s } => {
                if lit.map(|l| l.0) != Some(light) {
                    return Err(bad_plan("exposure without its light on"));
                }
                let frame = tokio::select! {
                    frame = camera.capture(exposure_s) => frame.map_err(device(step))?,
                    _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
                };
                bracket.push(frame);
                summary.exposures += 1;
            }
            Step::LightOff { light } => {
                // Every exposure of the bracket must have seen the light as set: if the
                // controller is not still lighting it, when it stopped is unknown.
                if let Some(reason) = light_changed(&mut **lights, lit)
                    .await
                    .map_err(device(step))?
                {
                    retakes += 1;
                    if retakes > MAX_RETAKES {
                        return Err(CaptureError::LightUnstable { led: light, reason });
                    }
                    tracing::warn!(led = light, %reason, "retaking the bracket");
                    let _ = session.journal(serde_json::json!({
                        "event": "bracket-retaken", "led": light, "reason": reason,
                    }));
                    on_event(CaptureEvent::BracketRetaken { led: light, reason });
                    index = bracket_start;
                    continue;
                }
                lights.all_off().await.map_err(device(step))?;
                if let Some((_, _, since)) = lit.take().filter(|l| l.0 == light) {
                    on_time_s = since.elapsed().as_secs_f64();
                }
            }
            Step::Merge { light } => {
                if lit.is_some() {
                    return Err(bad_plan("merge while a light is on"));
                }
                let merged = hdr::merge(&bracket, &profile.camera.sensor)
                    .map_err(|error| CaptureError::Hdr { led: light, error })?;
                if let Target::WhiteBoard(reflectance) = *target {
                    session.add_flat_field(light, &merged.radiance, reflectance)?;
                    summary.frames += 1;
                    on_event(CaptureEvent::FrameWritten {
                        frame: summary.frames - 1,
                        of: total,
                        saturated_fraction: merged.saturated_fraction,
                    });
                    continue;
                }
                let frame_index = session.manifest().frames.len();
                let flat_field = session.flat_field(light).map(str::to_string);
                let entry = FrameEntry {
                    image: format!("frames/light_{light:02}.exr"),
                    light: super::plan::light_spec(profile, light),
                    flat_field: flat_field.clone(),
                    exposures_s: Some(bracket.iter().map(|f| f.exposure_s).collect()),
                    led: Some(light as u32),
                    current_ma: Some(profile.lights.drive_current_ma),
                    captured_at: Some(now_rfc3339()),
                    light_on_s: Some(on_time_s),
                    saturated_fraction: Some(merged.saturated_fraction),
                };
                let path = session.add_frame(&merged.radiance, entry)?;
                summary.frames += 1;
                on_event(CaptureEvent::FrameWritten {
                    frame: frame_index,
                    of: total,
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
    Ok(summary)
}
