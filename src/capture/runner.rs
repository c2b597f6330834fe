//! The capture runner executes a plan on real or simulated devices, as its
//! [`Walker`](super::walk::Walker) says (the walk's rules live there). For each light: on
//! -> bracket -> off -> HDR merge -> frame durable on disk and in the manifest -> handed to
//! the intake over a bounded channel. Lights are off when it returns, whatever ended it:
//! success, error, cancellation or a panic inside a device.

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::sync::Arc;

use futures::FutureExt;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::plan::{Place, Step};
use super::walk::{Action, Lit, Outcome, Walker};
use crate::store::StoreError;
use crate::store::journal::JournalEvent;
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
    #[error(
        "light {light}: the camera would not take the bracket's exposures ({MAX_RETAKES} retakes): {reason}; check the camera's exposure mode (manual, no auto-exposure)"
    )]
    ExposureWrong { light: usize, reason: String },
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
    /// The artwork's light budget would be exceeded by the next frame: the capture
    /// stopped before that light went on, every light off.
    #[error(
        "stopped dark at the artwork's light budget: light {light}'s frame would need {needed:.4} lx·h and {left:.4} lx·h is left ({spent:.4} lx·h spent by this capture); the frames before it are kept",
        light = .0.light,
        needed = .0.needed_lux_s / crate::dose::LUX_S_PER_LUX_H,
        left = .0.left_lux_s / crate::dose::LUX_S_PER_LUX_H,
        spent = .0.spent_lux_s / crate::dose::LUX_S_PER_LUX_H
    )]
    OverBudget(crate::dose::OverBudget),
    /// A frame's dose could not be committed to the ledger: the capture stops, dark.
    #[error("the light dose could not be recorded, so the capture stopped dark: {0}")]
    DoseNotRecorded(String),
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
    /// Begin at the plan's `from_light`-th light (0: the first): a resumed capture's
    /// first light that is not durable.
    pub from_light: usize,
    /// The artwork's light dose: each frame's reckoned from the controller's on-time
    /// and committed as it accrues, and the capture stopped dark before a frame that
    /// would exceed the budget. None: not reckoned (the profile gives no illuminance).
    pub dose: Option<&'a mut crate::dose::Meter>,
}

/// How an operator steers a running capture. Both calls come with every light off.
#[async_trait::async_trait]
pub trait Control: Send + Sync {
    /// A light boundary: return when the capture may go on (a pause is waited out here).
    async fn boundary(&self);
    /// A device failed (`reason`) and the capture is suspended: return true when the
    /// operator resumes (the light is taken again from its start), false to give up.
    async fn suspended(&self, reason: &str) -> bool;
    /// The operator must do `instruction` at the rig (bring an arm's lamp to its park
    /// pose): return true once they confirm it is done, false if they cannot.
    async fn confirm(&self, instruction: &str) -> bool {
        let _ = instruction;
        false
    }
}

/// Home the arm. One without homing switches whose origin is lost (an alarm, a reset)
/// first asks the operator, through `control`, to bring the lamp to its park pose, and
/// declares that pose on their word; without an operator `home` says what is needed.
async fn home_arm(
    arm: &mut dyn Positioner,
    control: Option<&dyn Control>,
) -> Result<(), DeviceError> {
    if let (Some(instruction), Some(control)) = (arm.origin_needed().await?, control) {
        if control.confirm(&instruction).await {
            arm.declare_origin().await?;
        }
    }
    arm.home().await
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
    // A light the walk left on the artwork (an error, a cancel) is accounted now it is off.
    if let Some(meter) = capture.dose.as_deref_mut() {
        let counters = capture.lights.status().await.ok().map(|s| s.on_time_ms);
        if let Err(e) = meter.settle(counters.as_deref()) {
            if result.is_ok() {
                result = Err(CaptureError::DoseNotRecorded(e));
            } else {
                tracing::error!("recording the last light's dose: {e}");
            }
        }
    }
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
        Ok(s) => JournalEvent::CaptureFinished { frames: s.frames },
        Err(e) => JournalEvent::CaptureFailed {
            error: e.to_string(),
        },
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

/// Why the light is not as the bracket set it (what the controller reports, beside what
/// was set), or None when it is: another source, another current, or none at all.
async fn light_changed(
    lights: &mut dyn LightSource,
    set: Option<Lit>,
) -> Result<Option<String>, DeviceError> {
    let status = lights.status().await?;
    let expected = set.map(|l| (l.source, l.current_ma));
    if status.lit == expected {
        return Ok(None);
    }
    // Sources by the controller's numbering (an LED, or an arm's lamp, 0), which is not
    // the light position's where a plan takes a subset.
    let shown = |lit: Option<(usize, u16)>| match lit {
        Some((source, ma)) => format!("source {source} at {ma} mA"),
        None => "all off".into(),
    };
    let said = format!(
        "the controller reports {} (set: {})",
        shown(status.lit),
        shown(expected)
    );
    Ok(Some(match status.last_fault {
        // Never cleared by the controller: the last it took, perhaps not this one.
        Some(fault) => format!("{said}; its last safety action: {fault}"),
        None => said,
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
        from_light,
        dose,
    } = c;
    let total = steps
        .iter()
        .filter(|s| matches!(s, Step::Merge { .. }))
        .count();
    let mut walker = Walker::new(steps, places.len(), positioner.is_some(), control.is_some())
        .from_light(*from_light);
    let mut bracket: Vec<RawFrame> = Vec::new();
    // When the light now lit went on; the last bracket's on-time and current.
    let mut lit_since = tokio::time::Instant::now();
    let (mut on_time_s, mut current_ma) = (0.0, 0);
    // The last bracket's dose on the artwork, as the controller accounted it.
    let mut last_dose: Option<crate::dose::FrameDose> = None;
    let on_artwork = matches!(target, Target::Object);
    let mut summary = CaptureSummary {
        frames: 0,
        exposures: 0,
    };
    // Stop at once when cancelled; `run` then halts the arm and switches off.
    macro_rules! or_cancelled {
        ($future:expr) => {
            tokio::select! {
                done = $future => done,
                _ = cancel.cancelled() => return Err(CaptureError::Cancelled),
            }
        };
    }
    loop {
        if cancel.is_cancelled() {
            return Err(CaptureError::Cancelled);
        }
        let step = match walker.next_action()? {
            Action::Done => return Ok(summary),
            Action::Boundary => {
                if let Some(control) = control {
                    or_cancelled!(control.boundary());
                }
                continue;
            }
            Action::Retake { light, reason } => {
                tracing::warn!(light, %reason, "retaking the bracket");
                let _ = session.journal(JournalEvent::BracketRetaken {
                    light,
                    reason: reason.clone(),
                });
                on_event(CaptureEvent::BracketRetaken { light, reason });
                continue;
            }
            Action::Suspend { light, reason } => {
                // Suspended: dark while the operator looks.
                if let Err(e) = lights.all_off().await {
                    tracing::error!("switching off on suspension: {e}");
                }
                // What the light gave the artwork before the fault counts.
                if let Some(meter) = dose.as_deref_mut() {
                    let counters = lights.status().await.ok().map(|s| s.on_time_ms);
                    meter
                        .settle(counters.as_deref())
                        .map_err(CaptureError::DoseNotRecorded)?;
                }
                tracing::warn!(?light, %reason, "capture suspended");
                let _ = session.journal(JournalEvent::Suspended {
                    light,
                    reason: reason.clone(),
                });
                on_event(CaptureEvent::Suspended {
                    light,
                    reason: reason.clone(),
                });
                let resumed = match control {
                    Some(control) => or_cancelled!(control.suspended(&reason)),
                    None => false,
                };
                walker.resume(resumed)?;
                let _ = session.journal(JournalEvent::Resumed { light });
                bracket.clear();
                continue;
            }
            Action::HomeAfterResume => {
                let arm = positioner.as_deref_mut().ok_or(CaptureError::BadPlan {
                    index: walker.position(),
                    problem: "homing on a rig without an arm".into(),
                })?;
                let homed = or_cancelled!(home_arm(arm, *control));
                walker.record(outcome(homed))?;
                continue;
            }
            Action::Step { step, .. } => step,
        };
        let done = match *step {
            Step::Home => {
                let arm = positioner
                    .as_deref_mut()
                    .expect("the walker checks for an arm");
                outcome(or_cancelled!(home_arm(arm, *control)))
            }
            // A cancelled move stops here; `run` then halts the arm.
            Step::Move { pose, .. } => {
                let arm = positioner
                    .as_deref_mut()
                    .expect("the walker checks for an arm");
                outcome(or_cancelled!(arm.move_to(pose)))
            }
            Step::LightOn {
                light,
                source,
                current_ma,
            } => {
                on_event(CaptureEvent::LightStarted {
                    frame: summary.frames,
                    of: total,
                    light,
                });
                bracket.clear();
                if let Some(meter) = dose.as_deref_mut() {
                    if on_artwork {
                        // The frame's flat field, where one was captured, says how much
                        // brighter the brightest point is than the metered centre.
                        if !meter.has_flat(light) {
                            if let Some(name) = session.flat_field(light) {
                                match crate::store::exr_io::read_rgb(&session.dir().join(name)) {
                                    Ok(flat) => meter.flat_field(profile, light, &flat),
                                    Err(e) => tracing::warn!(
                                        light,
                                        "the flat field cannot be read for the dose ({e}); the light's geometry is used"
                                    ),
                                }
                            }
                        }
                        // Before the light goes on: stop here, dark, if its frame would
                        // exceed the budget.
                        meter
                            .allow(light, current_ma, &profile.bracket.exposures)
                            .map_err(CaptureError::OverBudget)?;
                    }
                    if meter.needs_counters() {
                        if let Ok(status) = lights.status().await {
                            meter.observe(&status.on_time_ms);
                        }
                    }
                }
                let set = lights.set(source, current_ma).await;
                if set.is_ok() {
                    if let (Some(meter), true) = (dose.as_deref_mut(), on_artwork) {
                        meter.lit(light, source, current_ma, &profile.bracket.exposures);
                    }
                    lit_since = tokio::time::Instant::now();
                    on_event(CaptureEvent::Light {
                        light,
                        current_ma: Some(current_ma),
                    });
                }
                outcome(set)
            }
            Step::Expose { exposure_s, .. } => match or_cancelled!(camera.capture(exposure_s)) {
                // A frame is kept only at the exposure the step asked for, as the camera
                // reports it (within 0.5 %: its shutter's own rounding).
                Ok(frame) if (frame.exposure_s - exposure_s).abs() > 0.005 * exposure_s => {
                    summary.exposures += 1;
                    Outcome::WrongExposure(format!(
                        "the camera reports a {} s exposure for the {} s asked",
                        frame.exposure_s, exposure_s
                    ))
                }
                Ok(frame) => {
                    bracket.push(frame);
                    summary.exposures += 1;
                    Outcome::Done
                }
                Err(e) => Outcome::Failed(e),
            },
            Step::LightOff { light } => {
                // Every exposure of the bracket must have seen the light as set: if the
                // controller is not still lighting it, when it stopped is unknown.
                let done = match light_changed(&mut **lights, walker.lit()).await {
                    Err(e) => Outcome::Failed(e),
                    Ok(Some(reason)) => {
                        // Dark before anything else: the bracket is taken again (or the
                        // budget refuses it) from a light the controller switches on
                        // anew, and what this one gave is settled below with it off.
                        match lights.all_off().await {
                            Ok(()) => on_event(CaptureEvent::Light {
                                light,
                                current_ma: None,
                            }),
                            Err(e) => tracing::error!("switching off a changed light: {e}"),
                        }
                        Outcome::LightChanged(reason)
                    }
                    Ok(None) => {
                        let off = lights.all_off().await;
                        if off.is_ok() {
                            on_event(CaptureEvent::Light {
                                light,
                                current_ma: None,
                            });
                            if let Some(lit) = walker.lit().filter(|l| l.light == light) {
                                (on_time_s, current_ma) =
                                    (lit_since.elapsed().as_secs_f64(), lit.current_ma);
                            }
                        }
                        outcome(off)
                    }
                };
                // The bracket's dose, from the controller's own on-time counter (read
                // now the light is off), committed before anything else happens. A
                // bracket taken again lit the artwork too.
                if let Some(meter) = dose.as_deref_mut() {
                    let counters = lights.status().await.ok().map(|s| s.on_time_ms);
                    last_dose = meter
                        .settle(counters.as_deref())
                        .map_err(CaptureError::DoseNotRecorded)?;
                }
                done
            }
            Step::Merge { light } => {
                let merged = off_the_runtime(|| hdr::merge(&bracket, &profile.camera.sensor))
                    .map_err(|error| CaptureError::Hdr { light, error })?;
                summary.frames += 1;
                let frame = summary.frames - 1;
                let saturated_fraction = merged.saturated_fraction;
                if let Target::WhiteBoard(reflectance) = *target {
                    if let Err(e) = off_the_runtime(|| {
                        session.add_flat_field(light, &merged.radiance, reflectance)
                    }) {
                        summary.frames -= 1;
                        walker.record(Outcome::NotStored(e))?;
                        continue;
                    }
                    on_event(CaptureEvent::FrameWritten {
                        frame,
                        of: total,
                        stack_index: None,
                        saturated_fraction,
                    });
                } else {
                    let frame_index = session.manifest().frames.len();
                    let flat_field = session.flat_field(light).map(str::to_string);
                    let this_dose = last_dose.as_ref().filter(|d| d.light == light);
                    let (led, pose) = match places[light] {
                        Place::Led(led) => (Some(led as u32), None),
                        Place::Pose { pose, .. } => (None, Some(pose)),
                    };
                    let entry = FrameEntry {
                        image: format!("frames/light_{light:02}.exr"),
                        light: super::plan::light_spec(profile, places[light]),
                        flat_field: flat_field.clone(),
                        exposures_s: Some(bracket.iter().map(|f| f.exposure_s).collect()),
                        led,
                        azimuth_deg: pose.map(|p| p.azimuth_deg),
                        zenith_deg: pose.map(|p| p.zenith_deg),
                        current_ma: Some(current_ma),
                        captured_at: Some(now_rfc3339()),
                        light_on_s: Some(on_time_s),
                        controller_on_s: this_dose.map(|d| d.on_s),
                        lux: this_dose.map(|d| d.lux),
                        dose_lux_s: this_dose.map(|d| d.lux_s),
                        saturated_fraction: Some(saturated_fraction),
                    };
                    let path = match off_the_runtime(|| session.add_frame(&merged.radiance, entry))
                    {
                        Ok(path) => path,
                        Err(e) => {
                            summary.frames -= 1;
                            walker.record(Outcome::NotStored(e))?;
                            continue;
                        }
                    };
                    on_event(CaptureEvent::FrameWritten {
                        frame,
                        of: total,
                        stack_index: Some(frame_index),
                        saturated_fraction,
                    });
                    if let Some(tx) = &frames_out {
                        let ready = FrameReady {
                            index: frame_index,
                            path,
                            radiance: Arc::new(merged.radiance),
                            flat_field: flat_field.map(|name| session.dir().join(name)),
                        };
                        or_cancelled!(tx.send(ready)).map_err(|_| CaptureError::WorkerGone)?;
                    }
                }
                Outcome::Done
            }
        };
        walker.record(done)?;
    }
}

/// Run CPU or disk work (an HDR merge, a frame made durable) without holding up the
/// runtime's other tasks (a serial link's reader, the rig watcher): in place on a
/// multi-threaded runtime, which hands this thread's other tasks to another; simply
/// inline on a single-threaded one, which has no other thread to give them.
fn off_the_runtime<T>(work: impl FnOnce() -> T) -> T {
    use tokio::runtime::{Handle, RuntimeFlavor};
    match Handle::try_current() {
        Ok(h) if h.runtime_flavor() == RuntimeFlavor::MultiThread => {
            tokio::task::block_in_place(work)
        }
        _ => work(),
    }
}

/// A device call's result as the walker takes it.
fn outcome<T>(result: Result<T, DeviceError>) -> Outcome {
    match result {
        Ok(_) => Outcome::Done,
        Err(e) => Outcome::Failed(e),
    }
}
