//! Scan sessions as the daemon holds them: each one's plan, state (moved only through
//! [`super::state::TABLE`]), progress, and a broadcast of its events; the task that runs
//! one (its capture on the rig, then its reconstruction in the daemon's pool, the rig
//! free for the queue's next capture); and the [`Control`] through which the operator
//! pauses and resumes it. Every task is tracked, and every session's token is a child of
//! the daemon's, so shutdown stops and waits for all of them.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use serde::{Deserialize, Serialize};
use tokio::sync::{broadcast, watch};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use super::plan::{PlanError, ScanPlan};
use super::state::{Input, State};
use crate::capture::{CaptureError, CaptureEvent, Control};
use crate::pool::ReconstructionPool;
use crate::scan::{self, Links, Operator, OperatorStep, RigSource, ScanError, Steering};
use reflectd_core::profile::Profile;
use reflectd_devices::sim::SimRig;
use reflectd_reconstruct::pipeline::Stage;

use crate::dose::ledger::{ArtworkDose, Ledger};
use crate::dose::{DoseConfig, DoseSink, FrameDose, LUX_S_PER_LUX_H, SessionDose};

/// How far a session has come.
#[derive(Clone, Debug, Default, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Progress {
    /// Frames written (white-board passes included) and in all.
    pub frames_done: usize,
    pub frames_total: usize,
    /// Estimated seconds of capture left, from the mean time per frame so far.
    pub eta_s: Option<f64>,
    /// Capture is done and the reconstruction runs.
    pub reconstructing: bool,
    /// Where the reconstruction has got to.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub stage: Option<Stage>,
}

/// A session as the API shows it, and as the daemon keeps it on disk.
#[derive(Clone, Debug, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SessionView {
    pub id: String,
    /// Creation order: the queue runs the lowest first.
    pub number: u64,
    /// Waiting in the queue to run unattended when the rig is free.
    pub queued: bool,
    pub plan: ScanPlan,
    pub state: State,
    pub progress: Progress,
    /// Why it failed or is suspended.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub message: Option<String>,
    /// The session folder.
    #[schema(value_type = String)]
    pub dir: PathBuf,
    pub created: String,
    /// The inputs the state allows now.
    pub allowed: Vec<Input>,
    /// The artwork's light dose: predicted, this session's so far, the budget, used and
    /// left (lx·h at its brightest point).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dose: Option<SessionDose>,
}

/// One event of a session's stream.
#[derive(Clone, Debug, Serialize)]
#[serde(tag = "type", rename_all = "kebab-case")]
pub enum Event {
    /// The session now (first on every stream, and after every transition).
    State {
        session: Box<SessionView>,
    },
    Frame {
        /// Frames this pass (the white board's, or the artwork's) has written, less
        /// one, and the frames it takes.
        frame: usize,
        of: usize,
        /// Its index in `stack.json` (for `/frames/{index}`); absent for a white-board
        /// frame.
        #[serde(skip_serializing_if = "Option::is_none")]
        stack_index: Option<usize>,
        saturated_fraction: f64,
    },
    Warning {
        message: String,
    },
    Progress {
        progress: Progress,
    },
    /// A light went on (`current_ma`), or every light went off after a bracket (absent).
    Light {
        light: usize,
        #[serde(skip_serializing_if = "Option::is_none")]
        current_ma: Option<u16>,
    },
    /// The reconstruction reached a stage (the fit reports each hundredth of its pixels).
    Reconstruction {
        #[serde(flatten)]
        stage: Stage,
    },
    /// A bracket's light dose was committed to the ledger: the session's account now.
    Dose {
        dose: SessionDose,
    },
}

impl Event {
    /// Its name on an event stream.
    pub fn name(&self) -> &'static str {
        match self {
            Event::State { .. } => "state",
            Event::Frame { .. } => "frame",
            Event::Warning { .. } => "warning",
            Event::Progress { .. } => "progress",
            Event::Reconstruction { .. } => "reconstruction",
            Event::Light { .. } => "light",
            Event::Dose { .. } => "dose",
        }
    }
}

/// A session's event on the rig-wide stream: which session, and the event.
#[derive(Clone, Debug, Serialize)]
pub struct RigEvent {
    pub session_id: String,
    #[serde(flatten)]
    pub event: Event,
}

/// An item of the rig-wide stream: a session's event, or the rig the moment a session
/// took it or gave it back.
#[derive(Clone, Debug)]
pub enum RigItem {
    Session(Arc<EncodedEvent>),
    Rig(Box<super::rig::RigView>),
}

/// A session's event on the rig-wide stream, encoded once for every subscriber (a
/// hundred clients on the stream would otherwise each encode each event).
#[derive(Debug)]
pub struct EncodedEvent {
    /// The event's name (`Event::name`).
    pub name: &'static str,
    /// The [`RigEvent`] as JSON.
    pub json: String,
}

struct Session {
    view: SessionView,
    events: broadcast::Sender<Event>,
    /// The state, for the capture's [`Control`] to wait on.
    state: watch::Sender<State>,
    cancel: CancellationToken,
    started: Option<std::time::Instant>,
}

/// How often the rig watcher looks at the rig for a change, seconds.
const RIG_WATCH_S: f64 = 0.2;

/// Every session of this daemon's rig.
pub struct Sessions {
    profile: Profile,
    /// The simulated rig, built once; None for a rig of real devices, opened for each
    /// session.
    rig: Option<SimRig>,
    /// What the capture last reported lit (a real rig's view of its lights).
    lit: Mutex<Option<(usize, u16)>>,
    data_dir: PathBuf,
    inner: Mutex<BTreeMap<String, Session>>,
    next_number: std::sync::atomic::AtomicU64,
    /// Every session's events, for the rig-wide stream.
    rig_events: broadcast::Sender<RigItem>,
    pub metrics: super::metrics::Metrics,
    /// Where every session's reconstruction runs, one after another.
    pool: ReconstructionPool,
    /// Where the sessions' tasks run (see [`super::capture_runtime`]).
    capture: tokio::runtime::Handle,
    /// Every session's task, for shutdown to wait on.
    tasks: TaskTracker,
    /// The parent of every session's token.
    shutdown: CancellationToken,
    /// The artworks' budgets.
    dose_config: DoseConfig,
    /// Every frame's dose on every artwork, durable across restarts.
    ledger: Mutex<Ledger>,
    /// Held while a plan is checked against its artwork's budget and made a session.
    admission: Mutex<()>,
}

/// Where the ledger lives by default, inside the data folder.
const LEDGER: &str = ".reflectd-daemon/dose.sqlite";

/// Where the daemon keeps its session records (one JSON file each), inside the data
/// folder.
const RECORDS: &str = ".reflectd-daemon/sessions";

/// Why a session request was refused.
#[derive(Debug, thiserror::Error)]
pub enum SessionError {
    #[error("no session {0}")]
    NotFound(String),
    #[error("session {id} is {state:?}, which allows {allowed:?}; `{input:?}` is not among them")]
    NotAllowed {
        id: String,
        state: State,
        input: Input,
        allowed: Vec<Input>,
    },
    #[error("the rig is busy with session {0}: wait for it to finish, or abort it")]
    RigBusy(String),
    #[error(
        "session {0} is not finished: only a completed, aborted or failed session's data can be deleted"
    )]
    NotFinished(String),
    #[error("cannot delete the session folder {path}: {error}")]
    Delete {
        path: PathBuf,
        error: std::io::Error,
    },
}

impl Sessions {
    /// The sessions recorded in `data_dir`, the queue among them. A session that was
    /// live when the daemon stopped is interrupted (the panel's watchdog has switched its
    /// lights off); resuming goes on from its first frame not on disk. Sessions capture
    /// on `capture`.
    pub fn open(
        profile: Profile,
        rig: Option<SimRig>,
        data_dir: PathBuf,
        pool: ReconstructionPool,
        capture: tokio::runtime::Handle,
        dose_config: DoseConfig,
    ) -> Result<Arc<Sessions>, super::ServeError> {
        let shutdown = CancellationToken::new();
        // The captures run on their own runtime, but the sessions last only as long as
        // the one that opened them (the daemon's, or a test's): when it ends, every
        // session still running is stopped, its lights off.
        if let Ok(opener) = tokio::runtime::Handle::try_current() {
            let stop = shutdown.clone().drop_guard();
            opener.spawn(async move {
                let _stop = stop;
                std::future::pending::<()>().await
            });
        }
        let records = data_dir.join(RECORDS);
        std::fs::create_dir_all(&records).map_err(|error| crate::store::StoreError::Write {
            path: records.clone(),
            error,
        })?;
        let mut inner = BTreeMap::new();
        let mut next = 1;
        let entries =
            std::fs::read_dir(&records).map_err(|error| crate::store::StoreError::Read {
                path: records.clone(),
                error,
            })?;
        for entry in entries.flatten() {
            let path = entry.path();
            let Some(mut view) = std::fs::read_to_string(&path)
                .ok()
                .and_then(|text| serde_json::from_str::<SessionView>(&text).ok())
            else {
                tracing::warn!(path = %path.display(), "skipping an unreadable session record");
                continue;
            };
            // The folder is where this data folder keeps it, wherever it was before.
            view.dir = data_dir.join(&view.id);
            if !matches!(view.state, State::Idle | State::Interrupted) && !view.state.is_final() {
                // The lights are off (the panel's watchdog, the lamp's controller); what
                // is on disk is kept, and resuming goes on from there.
                view.state = State::Interrupted;
                // The manifest's count, read cheaply: resuming checks each frame.
                let listed = crate::store::manifest::Stack::read_manifest(&view.dir)
                    .map_or(0, |m| m.frames.len());
                view.message = Some(format!(
                    "the daemon stopped while this session ran ({listed} frames of the artwork on disk); resume to go on from its first frame not on disk, or abort"
                ));
                view.allowed = view.state.allowed();
            }
            next = next.max(view.number + 1);
            let (events, _) = broadcast::channel(256);
            let (state, _) = watch::channel(view.state);
            inner.insert(
                view.id.clone(),
                Session {
                    view,
                    events,
                    state,
                    cancel: shutdown.child_token(),
                    started: None,
                },
            );
        }
        let ledger_path = dose_config
            .database
            .clone()
            .unwrap_or_else(|| data_dir.join(LEDGER));
        let ledger = Ledger::open(&ledger_path)?;
        let sessions = Arc::new(Sessions {
            profile,
            rig,
            lit: Mutex::new(None),
            data_dir,
            inner: Mutex::new(inner),
            next_number: next.into(),
            rig_events: broadcast::channel(1024).0,
            metrics: Default::default(),
            pool,
            capture,
            tasks: TaskTracker::new(),
            shutdown,
            dose_config,
            ledger: Mutex::new(ledger),
            admission: Mutex::new(()),
        });
        for view in sessions.list() {
            sessions.persist(&view);
        }
        Ok(sessions)
    }

    /// Write a session's record (atomically); a failure is logged, not fatal.
    fn persist(&self, view: &SessionView) {
        let path = self
            .data_dir
            .join(RECORDS)
            .join(format!("{}.json", view.id));
        let json = serde_json::to_vec_pretty(view).unwrap_or_default();
        if let Err(e) = crate::store::write_atomic(&path, &json) {
            tracing::error!("cannot record session {}: {e}", view.id);
        }
    }

    pub fn profile(&self) -> &Profile {
        &self.profile
    }

    /// The rig as the API shows it.
    pub fn rig_view(&self) -> super::rig::RigView {
        let lit = *self.lit.lock().unwrap_or_else(|e| e.into_inner());
        super::rig::RigView::of(&self.profile, self.rig.as_ref(), self.holding_rig(), lit)
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, Session>> {
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// A new session, to start by hand (`queued` false) or to run from the queue; the
    /// plan is refused where it cannot run on this rig.
    pub fn create(&self, plan: ScanPlan, queued: bool) -> Result<SessionView, PlanError> {
        let plan = plan.normalised();
        let resolved = plan.resolve(&self.profile)?;
        let lights = resolved.light_count();
        // One admission at a time: two plans for one artwork cannot both be promised
        // the same part of its budget.
        let _admission = self.admission.lock().unwrap_or_else(|e| e.into_inner());
        // Before anything is made: refused where its dose would exceed the budget.
        let dose = self.dose_check(&plan, &resolved, None)?;
        let id = uuid::Uuid::new_v4().simple().to_string()[..12].to_string();
        let number = self
            .next_number
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let passes = 1 + usize::from(self.profile.calibration.white_board.is_some());
        let view = SessionView {
            dir: self.data_dir.join(&id),
            id: id.clone(),
            number,
            queued,
            plan,
            state: State::Idle,
            progress: Progress {
                frames_total: passes * lights,
                ..Progress::default()
            },
            message: None,
            created: crate::store::session::now_rfc3339(),
            allowed: State::Idle.allowed(),
            dose: Some(dose),
        };
        let (events, _) = broadcast::channel(256);
        let (state, _) = watch::channel(State::Idle);
        self.lock().insert(
            id,
            Session {
                view: view.clone(),
                events,
                state,
                cancel: self.shutdown.child_token(),
                started: None,
            },
        );
        self.persist(&view);
        Ok(view)
    }

    /// The budget of the plan's artwork, lx·h per twelve months (None: unlimited), and
    /// where it comes from.
    fn budget_of(&self, plan: &ScanPlan) -> (Option<f64>, String) {
        if let Some(budget) = plan.artwork.light_budget_lx_h {
            return (Some(budget), "plan".into());
        }
        let sensitivity = plan
            .artwork
            .sensitivity
            .unwrap_or(self.dose_config.default_sensitivity);
        (
            self.dose_config.budgets_lx_h.of(sensitivity),
            format!("sensitivity {}", sensitivity.name()),
        )
    }

    fn ledger(&self) -> std::sync::MutexGuard<'_, Ledger> {
        self.ledger.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// An artwork's account in the ledger.
    pub fn artwork_dose(
        &self,
        accession_number: &str,
    ) -> Result<ArtworkDose, crate::dose::ledger::LedgerError> {
        self.ledger().artwork(accession_number)
    }

    /// What the artwork's sessions not yet ended (made, queued, running, interrupted),
    /// other than `except`, are still predicted to give it, lx·h, and which they are: a
    /// budget is promised to the plans already accepted before a new one is.
    fn held_for(&self, accession_number: &str, except: Option<&str>) -> (f64, Vec<String>) {
        let mut held = (0.0, Vec::new());
        for s in self.lock().values() {
            let v = &s.view;
            if v.state.is_final()
                || Some(v.id.as_str()) == except
                || v.plan.artwork.accession_number != accession_number
            {
                continue;
            }
            let Some(dose) = &v.dose else { continue };
            let still = dose.predicted_lx_h.unwrap_or(0.0) - dose.session_lx_h;
            if still > 0.0 {
                held.0 += still;
                held.1.push(v.id.clone());
            }
        }
        held
    }

    /// The plan's dose against its artwork's budget, less what is held for the artwork's
    /// other sessions (all of them but `session`'s own): the account it starts with, or
    /// why it cannot run (its predicted dose is more than is left, or it cannot be known).
    pub fn dose_check(
        &self,
        plan: &ScanPlan,
        resolved: &super::plan::Resolved,
        session: Option<&str>,
    ) -> Result<SessionDose, PlanError> {
        let accession_number = resolved.artwork.accession_number.clone();
        let (budget_lx_h, budget_from) = self.budget_of(plan);
        let used_lx_h = self
            .artwork_dose(&accession_number)
            .map_err(|e| PlanError::Ledger(e.to_string()))?
            .last_12_months_lx_h;
        let (held_lx_h, held_for) = self.held_for(&accession_number, session);
        let allowance = self.dose_config.allowance_s_per_exposure;
        let prediction =
            crate::dose::predict(&resolved.profile, resolved.lights.as_deref(), allowance);
        let predicted_lx_h = prediction
            .as_ref()
            .map(|p| p.total_lux_s() / LUX_S_PER_LUX_H);
        let left_lx_h = budget_lx_h.map(|b| (b - used_lx_h).max(0.0));
        let unheld_lx_h = left_lx_h.map(|l| (l - held_lx_h).max(0.0));
        match (budget_lx_h, predicted_lx_h, unheld_lx_h) {
            (Some(budget_lx_h), None, _) => {
                return Err(PlanError::NoIlluminance {
                    accession_number,
                    budget_lx_h,
                });
            }
            (Some(budget_lx_h), Some(needed_lx_h), Some(left_lx_h)) if needed_lx_h > left_lx_h => {
                return Err(PlanError::OverBudget {
                    fits: crate::dose::what_fits(
                        &resolved.profile,
                        resolved.lights.as_deref(),
                        left_lx_h * LUX_S_PER_LUX_H,
                        allowance,
                        crate::dose::FitsAs::Plan,
                    ),
                    accession_number,
                    needed_lx_h,
                    left_lx_h,
                    budget_lx_h,
                    used_lx_h,
                    held: match held_for.len() {
                        0 => String::new(),
                        n => format!(
                            ", {held_lx_h:.4} lx·h held for its {n} other session{} not yet ended: {}",
                            if n == 1 { "" } else { "s" },
                            held_for.join(", ")
                        ),
                    },
                });
            }
            _ => {}
        }
        Ok(SessionDose {
            predicted_lx_h,
            budget_lx_h,
            budget_from,
            used_lx_h,
            left_lx_h,
            ..SessionDose::default()
        })
    }

    /// A bracket's dose was committed: the session's account, its stream and the
    /// counters.
    fn on_dose(&self, id: &str, dose: &FrameDose) {
        self.metrics.dose(dose.lux_s);
        let mut sessions = self.lock();
        let Some(s) = sessions.get_mut(id) else {
            return;
        };
        let account = s.view.dose.get_or_insert_with(SessionDose::default);
        account.add(dose.lux_s);
        let dose = account.clone();
        self.publish(&s.events, id, Event::Dose { dose });
    }

    /// Every session, in creation order.
    pub fn list(&self) -> Vec<SessionView> {
        let mut all: Vec<SessionView> = self.lock().values().map(|s| s.view.clone()).collect();
        all.sort_by_key(|v| v.number);
        all
    }

    /// The queue: sessions waiting to run unattended, next first.
    pub fn queue(&self) -> Vec<SessionView> {
        self.list()
            .into_iter()
            .filter(|v| v.queued && v.state == State::Idle)
            .collect()
    }

    /// Start the next queued session if the rig is free.
    pub fn schedule(self: &Arc<Self>) {
        if self.holding_rig().is_some() {
            return;
        }
        if let Some(next) = self.queue().first() {
            if let Err(e) = self.start(&next.id) {
                tracing::warn!(session = next.id, "the queue could not start it: {e}");
            }
        }
    }

    pub fn get(&self, id: &str) -> Result<SessionView, SessionError> {
        self.lock()
            .get(id)
            .map(|s| s.view.clone())
            .ok_or_else(|| SessionError::NotFound(id.into()))
    }

    /// The session now, and its events from here on (a late client first gets the state).
    pub fn subscribe(
        &self,
        id: &str,
    ) -> Result<(SessionView, broadcast::Receiver<Event>), SessionError> {
        let sessions = self.lock();
        let s = sessions
            .get(id)
            .ok_or_else(|| SessionError::NotFound(id.into()))?;
        Ok((s.view.clone(), s.events.subscribe()))
    }

    /// Watch the rig for what no session event tells (a real rig's lights as the capture
    /// reports them, the simulated arm's pose) and tell the rig streams when it changes;
    /// one watcher for every stream, idle while none listens. It ends at shutdown.
    pub fn watch_rig(self: &Arc<Self>) {
        let sessions = self.clone();
        let shutdown = self.shutdown.clone();
        self.tasks.spawn(async move {
            let mut tick = tokio::time::interval(std::time::Duration::from_secs_f64(RIG_WATCH_S));
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut told: Option<super::rig::RigView> = None;
            loop {
                tokio::select! {
                    _ = shutdown.cancelled() => return,
                    _ = tick.tick() => {}
                }
                if sessions.rig_events.receiver_count() == 0 {
                    told = None;
                    continue;
                }
                let now = sessions.rig_view();
                if told.as_ref() != Some(&now) {
                    let _ = sessions
                        .rig_events
                        .send(RigItem::Rig(Box::new(now.clone())));
                    told = Some(now);
                }
            }
        });
    }

    /// Every session's events from here on.
    pub fn subscribe_rig(&self) -> broadcast::Receiver<RigItem> {
        self.rig_events.subscribe()
    }

    /// Tell a session's listeners, and the rig's.
    fn publish(&self, session: &broadcast::Sender<Event>, id: &str, event: Event) {
        if self.rig_events.receiver_count() > 0 {
            let rig_event = RigEvent {
                session_id: id.to_string(),
                event: event.clone(),
            };
            let encoded = match serde_json::to_string(&rig_event) {
                Ok(json) => EncodedEvent {
                    name: event.name(),
                    json,
                },
                // As `api::sse` says it of an event it cannot encode.
                Err(_) => EncodedEvent {
                    name: "warning",
                    json: "unencodable event".into(),
                },
            };
            let _ = self.rig_events.send(RigItem::Session(Arc::new(encoded)));
        }
        let _ = session.send(event);
    }

    fn on_stage(&self, id: &str, stage: Stage) {
        let mut sessions = self.lock();
        let Some(s) = sessions.get_mut(id) else {
            return;
        };
        // The fit's threads report as they go: a count overtaken by another is news to
        // nobody.
        if let (Some(Stage::Fit { done: shown, .. }), Stage::Fit { done, .. }) =
            (s.view.progress.stage, stage)
        {
            if done <= shown {
                return;
            }
        }
        s.view.progress.stage = Some(stage);
        self.publish(&s.events, id, Event::Reconstruction { stage });
    }

    /// The session holding the rig, if any.
    pub fn holding_rig(&self) -> Option<String> {
        self.lock()
            .values()
            .find(|s| s.view.state.holds_rig())
            .map(|s| s.view.id.clone())
    }

    /// Move session `id` by `input` if its state allows it, and tell its listeners.
    fn apply(
        &self,
        id: &str,
        input: Input,
        message: Option<String>,
    ) -> Result<State, SessionError> {
        let mut sessions = self.lock();
        let from = sessions
            .get(id)
            .ok_or_else(|| SessionError::NotFound(id.into()))?
            .view
            .state;
        let to = from.next(input).ok_or_else(|| SessionError::NotAllowed {
            id: id.into(),
            state: from,
            input,
            allowed: from.allowed(),
        })?;
        // Taking the rig (a start, or resuming an interrupted session): one at a time.
        if to.holds_rig() && !from.holds_rig() {
            if let Some(busy) = sessions.values().find(|s| s.view.state.holds_rig()) {
                return Err(SessionError::RigBusy(busy.view.id.clone()));
            }
        }
        // The ledger hears how a session ended before anyone hears it ended: whoever
        // sees the final state sees the ledger closed.
        if to.is_final() && !from.is_final() {
            if let Err(e) = self.ledger().end_session(id, &to.name()) {
                tracing::error!(session = id, "{e}");
            }
        }
        let s = sessions.get_mut(id).expect("found above");
        s.view.state = to;
        s.view.allowed = to.allowed();
        if message.is_some() || to == State::Running {
            s.view.message = message;
        }
        s.state.send_replace(to);
        let view = s.view.clone();
        self.publish(
            &s.events,
            id,
            Event::State {
                session: Box::new(view.clone()),
            },
        );
        drop(sessions);
        tracing::info!(session = id, ?from, ?input, ?to, "session state");
        if from.holds_rig() != to.holds_rig() {
            // Taken or given back: the rig's stream shows it now, not at its next poll.
            let _ = self
                .rig_events
                .send(RigItem::Rig(Box::new(self.rig_view())));
        }
        // Written outside the lock: other requests need not wait for the disk.
        self.persist(&view);
        Ok(to)
    }

    /// An operator's request: pause, resume or abort.
    pub fn request(self: &Arc<Self>, id: &str, input: Input) -> Result<State, SessionError> {
        let interrupted = self.get(id)?.state == State::Interrupted;
        if interrupted && input == Input::Resume {
            return self.launch(id, Input::Resume, true);
        }
        self.steer(id, input)
    }

    /// A request to a session whose task runs (or that has none to run).
    fn steer(&self, id: &str, input: Input) -> Result<State, SessionError> {
        let to = self.apply(id, input, None)?;
        if input == Input::Abort {
            if let Some(s) = self.lock().get(id) {
                s.cancel.cancel();
            }
        }
        Ok(to)
    }

    /// Start session `id` on the rig, if the rig is free.
    pub fn start(self: &Arc<Self>, id: &str) -> Result<State, SessionError> {
        self.launch(id, Input::Start, false)
    }

    /// Take the rig for session `id` (`input` starts or resumes it) and run its task;
    /// `resume` goes on with what its folder holds.
    fn launch(
        self: &Arc<Self>,
        id: &str,
        input: Input,
        resume: bool,
    ) -> Result<State, SessionError> {
        let to = self.apply(id, input, None)?;
        let (plan, dir, cancel) = {
            let mut sessions = self.lock();
            let s = sessions.get_mut(id).expect("applied above");
            s.started = Some(std::time::Instant::now());
            (s.view.plan.clone(), s.view.dir.clone(), s.cancel.clone())
        };
        let sessions = self.clone();
        let id = id.to_string();
        self.capture.spawn(
            self.tasks
                .track_future(async move { sessions.run(id, plan, dir, cancel, resume).await }),
        );
        Ok(to)
    }

    /// Delete a finished session's folder and record.
    pub fn delete(&self, id: &str) -> Result<(), SessionError> {
        let mut sessions = self.lock();
        let s = sessions
            .get(id)
            .ok_or_else(|| SessionError::NotFound(id.into()))?;
        if !s.view.state.is_final() {
            return Err(SessionError::NotFinished(id.into()));
        }
        let dir = s.view.dir.clone();
        if dir.exists() {
            std::fs::remove_dir_all(&dir).map_err(|error| SessionError::Delete {
                path: dir.clone(),
                error,
            })?;
        }
        sessions.remove(id);
        let _ = std::fs::remove_file(self.data_dir.join(RECORDS).join(format!("{id}.json")));
        Ok(())
    }

    fn on_capture_event(&self, id: &str, event: CaptureEvent) {
        let mut sessions = self.lock();
        let Some(s) = sessions.get_mut(id) else {
            return;
        };
        match event {
            CaptureEvent::FrameWritten {
                frame,
                of,
                stack_index,
                saturated_fraction,
            } => {
                s.view.progress.frames_done += 1;
                self.metrics.frame();
                let p = &mut s.view.progress;
                if let Some(started) = s.started {
                    let per_frame = started.elapsed().as_secs_f64() / p.frames_done as f64;
                    p.eta_s = Some(per_frame * p.frames_total.saturating_sub(p.frames_done) as f64);
                }
                p.reconstructing = p.frames_done >= p.frames_total;
                self.publish(
                    &s.events,
                    id,
                    Event::Frame {
                        frame,
                        of,
                        stack_index,
                        saturated_fraction,
                    },
                );
                self.publish(
                    &s.events,
                    id,
                    Event::Progress {
                        progress: s.view.progress.clone(),
                    },
                );
            }
            CaptureEvent::BracketRetaken { light, reason } => {
                self.metrics.retake();
                self.publish(
                    &s.events,
                    id,
                    Event::Warning {
                        message: format!("light {light}: bracket taken again ({reason})"),
                    },
                );
            }
            CaptureEvent::Suspended { .. } => self.metrics.device_fault(),
            CaptureEvent::LightStarted { .. } => {}
            CaptureEvent::Light { light, current_ma } => {
                *self.lit.lock().unwrap_or_else(|e| e.into_inner()) =
                    current_ma.map(|ma| (light, ma));
                self.publish(&s.events, id, Event::Light { light, current_ma });
            }
        }
    }

    async fn run(
        self: Arc<Self>,
        id: String,
        plan: ScanPlan,
        dir: PathBuf,
        cancel: CancellationToken,
        resume: bool,
    ) {
        let started = std::time::Instant::now();
        let control = SessionControl {
            sessions: self.clone(),
            id: id.clone(),
            state: self.lock().get(&id).map(|s| s.state.subscribe()),
        };
        let captured = self
            .capture(&id, &plan, &dir, &cancel, &control, resume)
            .await;
        // Every exit of a capture ends with every light off.
        *self.lit.lock().unwrap_or_else(|e| e.into_inner()) = None;
        let result = match captured {
            Ok(captured) => {
                // The rig is free: the queue's next capture starts while this one's
                // reconstruction runs.
                let to = self.apply(&id, Input::Captured, None);
                self.schedule();
                match to {
                    Ok(_) => {
                        let stages = self.clone();
                        let stage_id = id.clone();
                        let on_stage = Arc::new(move |stage| stages.on_stage(&stage_id, stage));
                        self.pool
                            .reconstruct(captured.intake, on_stage, cancel.clone())
                            .await
                            .map_err(ScanError::from)
                    }
                    // Aborted as the capture ended: nothing to reconstruct.
                    Err(_) => Err(ScanError::Capture(CaptureError::Cancelled)),
                }
            }
            Err(e) => Err(e),
        };
        let fit_s = match &result {
            Ok(report) => report.timings.fit_s,
            Err(_) => 0.0,
        };
        // An abort while the reconstruction ran stands, however the fit ended.
        let aborted = self.get(&id).is_ok_and(|v| v.state == State::Aborted);
        let how = match &result {
            _ if aborted => super::metrics::Ended::Aborted,
            Ok(_) => super::metrics::Ended::Completed,
            Err(e) if e.is_cancelled() => super::metrics::Ended::Aborted,
            Err(_) => super::metrics::Ended::Failed,
        };
        self.metrics.ended(
            how,
            started.elapsed().as_secs_f64(),
            fit_s,
            light_dose_s(&dir),
        );
        // The report carries the dose before anyone hears the session is complete.
        if result.is_ok() {
            self.dose_to_report(&id, &dir);
        }
        let outcome = match result {
            _ if aborted => Ok(State::Aborted),
            Ok(_) => self.apply(&id, Input::Finished, None),
            Err(e) if e.is_cancelled() => self.apply(&id, Input::Stopped, None),
            Err(e) => {
                let message = format!("{e:#}");
                tracing::error!(session = id, %message, "session failed");
                self.apply(&id, Input::Error, Some(message))
            }
        };
        match outcome {
            // Aborted in the moment since: the abort stands.
            Err(SessionError::NotAllowed { state, .. }) if state.is_final() => {}
            Err(e) => tracing::error!(session = id, "{e}"),
            Ok(_) => {}
        }
        // The rig is free (if a failed capture held it until now): the queue goes on.
        self.schedule();
    }

    /// The session's capture on the daemon's rig, through the one session flow; the rig
    /// is given back when it returns.
    async fn capture(
        self: &Arc<Self>,
        id: &str,
        plan: &ScanPlan,
        dir: &std::path::Path,
        cancel: &CancellationToken,
        control: &SessionControl,
        resume: bool,
    ) -> Result<scan::Captured, ScanError> {
        // Resolved when the session was made; the rig's profile has not changed since.
        let resolved = plan
            .resolve(&self.profile)
            .map_err(|e| ScanError::Plan(e.to_string()))?;
        // `resolve` ran the recipe check; `scan::capture` runs it again on what it takes.
        let scan_plan: &ScanPlan = plan;
        let plan = resolved.plan();
        let source = match &self.rig {
            Some(rig) => RigSource::Simulated {
                rig,
                links: Links::of_profile(&resolved.profile),
            },
            None => RigSource::Real,
        };
        // The artwork's account as it is now (another session may have lit it since this
        // one was made): a new session's whole plan must still fit, and every frame of
        // it, resumed or not, is guarded as it goes.
        let fresh = !(resume && dir.join(crate::store::manifest::MANIFEST_FILE).is_file());
        let mut account = match self.dose_check(scan_plan, &resolved, Some(id)) {
            Ok(account) => account,
            Err(PlanError::OverBudget { .. } | PlanError::NoIlluminance { .. }) if !fresh => {
                // Resumed: what is left of the plan is guarded frame by frame.
                let (budget_lx_h, budget_from) = self.budget_of(scan_plan);
                let used_lx_h = self
                    .artwork_dose(&resolved.artwork.accession_number)
                    .map_err(|e| ScanError::Plan(e.to_string()))?
                    .last_12_months_lx_h;
                SessionDose {
                    budget_lx_h,
                    budget_from,
                    used_lx_h,
                    left_lx_h: budget_lx_h.map(|b| (b - used_lx_h).max(0.0)),
                    ..SessionDose::default()
                }
            }
            Err(e) => return Err(ScanError::Plan(e.to_string())),
        };
        let accession_number = resolved.artwork.accession_number.clone();
        {
            let mut ledger = self.ledger();
            ledger
                .begin_session(id, &accession_number, account.budget_lx_h)
                .map_err(|e| ScanError::Plan(e.to_string()))?;
            // A resumed session's account goes on from what the ledger holds.
            let (lux_s, frames) = ledger
                .session_lux_s(id)
                .map_err(|e| ScanError::Plan(e.to_string()))?;
            account.session_lx_h = lux_s / LUX_S_PER_LUX_H;
            account.frames = frames;
        }
        // The artwork's other sessions keep what they were promised.
        let (held_lx_h, _) = self.held_for(&accession_number, Some(id));
        let left_lux_s = account
            .left_lx_h
            .map(|l| (l - held_lx_h).max(0.0) * LUX_S_PER_LUX_H);
        if let Some(s) = self.lock().get_mut(id) {
            s.view.dose = Some(account);
        }
        let sink = LedgerSink {
            sessions: self.clone(),
            id: id.to_string(),
            accession_number,
        };
        let mut meter = crate::dose::Meter::new(
            &resolved.profile,
            left_lux_s,
            Some(Box::new(sink)),
            self.dose_config.allowance_s_per_exposure,
        );
        let rig = scan::open_rig(&resolved.profile, source).await?;
        let events = self.clone();
        let event_id = id.to_string();
        let mut on_event = move |e: CaptureEvent| events.on_capture_event(&event_id, e);
        let steering = Steering {
            on_event: &mut on_event,
            cancel,
            control: Some(control),
            dose: meter.as_mut(),
        };
        let mut operator = OperatorAtThePage { control };
        // A session interrupted before its manifest's first write has nothing to keep.
        if resume && dir.join(crate::store::manifest::MANIFEST_FILE).is_file() {
            let (_, session, reopened) = scan::reopen_session(dir)?;
            let durable = reopened.frames + session.flat_fields().len();
            if let Some(s) = self.lock().get_mut(id) {
                s.view.progress.frames_done = durable;
            }
            for why in &reopened.rejected {
                tracing::warn!(session = id, "not trusted, taken again: {why}");
            }
            return scan::resume_capture(plan, rig, session, Some(&mut operator), steering).await;
        }
        scan::capture(plan, rig, dir, Some(&mut operator), steering).await
    }

    /// Stop every live session (lights off, arms parked, fits cancelled) and wait for
    /// every task the sessions started.
    pub async fn shut_down(&self) {
        let live: Vec<String> = self
            .list()
            .into_iter()
            .filter(|v| v.state != State::Idle && !v.state.is_final())
            .map(|v| v.id)
            .collect();
        for id in live {
            let _ = self.steer(&id, Input::Abort);
        }
        self.shutdown.cancel();
        self.tasks.close();
        self.tasks.wait().await;
    }
}

impl Sessions {
    /// The session's dose into its `report.json`.
    fn dose_to_report(&self, id: &str, dir: &std::path::Path) {
        if let Some(dose) = self.get(id).ok().and_then(|v| v.dose) {
            if let Err(e) = crate::dose::add_to_report(dir, &dose) {
                tracing::warn!(session = id, "the report's light dose: {e}");
            }
        }
    }
}

/// Where a session's meter commits each bracket's dose: the daemon's ledger (its own
/// transaction, before the next light), then the session's account.
struct LedgerSink {
    sessions: Arc<Sessions>,
    id: String,
    accession_number: String,
}

impl DoseSink for LedgerSink {
    fn record(&mut self, dose: &FrameDose) -> Result<(), String> {
        self.sessions
            .ledger()
            .record(&self.id, &self.accession_number, dose)
            .map_err(|e| e.to_string())?;
        self.sessions.on_dose(&self.id, dose);
        Ok(())
    }
}

/// Seconds the session's lights were on, from its manifest (white-board frames are not
/// on the artwork and are not listed there).
fn light_dose_s(dir: &std::path::Path) -> f64 {
    crate::store::manifest::Stack::open(dir)
        .map(|s| s.manifest.frames.iter().filter_map(|f| f.light_on_s).sum())
        .unwrap_or(0.0)
}

/// The operator's hand on a running capture: it waits out a pause at the light boundary
/// and holds a suspended capture until resumed or aborted.
struct SessionControl {
    sessions: Arc<Sessions>,
    id: String,
    state: Option<watch::Receiver<State>>,
}

impl SessionControl {
    /// Wait until the state is none of `held`; the state it reached.
    async fn wait_out(&self, held: &[State]) -> State {
        let Some(mut state) = self.state.clone() else {
            return State::Failed;
        };
        loop {
            let now = *state.borrow_and_update();
            if !held.contains(&now) {
                return now;
            }
            if state.changed().await.is_err() {
                return State::Failed;
            }
        }
    }
}

#[async_trait::async_trait]
impl Control for SessionControl {
    async fn boundary(&self) {
        let pausing = self
            .state
            .as_ref()
            .is_some_and(|s| *s.borrow() == State::Pausing);
        if pausing
            && self
                .sessions
                .apply(&self.id, Input::BoundaryReached, None)
                .is_ok()
        {
            self.wait_out(&[State::Paused]).await;
        }
    }

    async fn suspended(&self, reason: &str) -> bool {
        self.hold(Input::Fault, State::Suspended, reason).await
    }

    async fn confirm(&self, instruction: &str) -> bool {
        let ask = format!("{instruction}, then confirm");
        self.hold(Input::Prompt, State::Waiting, &ask).await
    }
}

impl SessionControl {
    /// Move the session by `input` to `held` with `why` as its message, and wait for
    /// the operator; whether it runs on (false: aborted, or the move was refused).
    async fn hold(&self, input: Input, held: State, why: &str) -> bool {
        if self
            .sessions
            .apply(&self.id, input, Some(why.to_string()))
            .is_err()
        {
            return false;
        }
        self.wait_out(&[held]).await == State::Running
    }
}

/// The operator at the page (or any API client): a session that needs them waits
/// (`waiting`, its message saying what to do) until they confirm it is done.
struct OperatorAtThePage<'a> {
    control: &'a SessionControl,
}

#[async_trait::async_trait]
impl Operator for OperatorAtThePage<'_> {
    async fn ask(&mut self, step: OperatorStep) -> Result<(), ScanError> {
        if !self.control.confirm(&step.instruction()).await {
            return Err(ScanError::Capture(CaptureError::Cancelled));
        }
        Ok(())
    }
}
