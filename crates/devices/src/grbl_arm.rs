//! The arm driver: an arm or light ring on a GRBL 1.1 controller, over any
//! [`Transport`]. [`GrblArm`] is the positioner and [`GrblLamp`] the lamp on one of the
//! controller's outputs; both are cheap handles to one private task that owns the link.
//!
//! The handles send requests (home, move, pose, park, lamp on or off, identify) over a
//! bounded channel, one at a time in the order they came, each answered on its own
//! oneshot. A caller that stops waiting (a cancelled `select!`) loses only its answer:
//! the task finishes what it started, so no line is left half-written, and a request
//! nobody waits for any more is not started. `halt` and the lamp's status go over a
//! second, real-time channel that the task listens to while it waits on the controller:
//! a halt during a two-minute homing acts at once, and the lamp's status is answered
//! from what the task knows without waiting for the move (when idle, from a fresh `?`).
//!
//! On connecting, the driver drains whatever the line already holds (a banner sent before
//! it opened is not the reset's), soft-resets the controller and waits for its banner (a
//! board that resets when the port opens sends it a second or two later; one still
//! booting gets three tries), confirms with a status report, then reads the settings
//! (`$$`) and refuses, in words, a controller whose rates, limits or homing disagree
//! with the profile ([`settings_problems`]). The arm finds its origin as the profile
//! says: by homing (`$H`, watched with `?` so a lost line or an alarm is known within
//! about a second), or from an operator who brings the lamp to the park pose and
//! confirms, after which the driver declares that pose with `G92`. Positions are work
//! coordinates, from `WPos` or from `MPos` less the last `WCO` the controller sent.
//! Moves are refused before they are sent when they break the profile's soft limits or
//! keep-out ([`ArmLimits`]); a sent move is followed by `?` polling until the controller
//! is `Idle` at the target, within a time the controller's own rates and accelerations
//! give ([`grbl::move_time`]). An alarm, a move that does not arrive in time (a stalled
//! axis), or a report that stops short ends the move with an error that says what
//! happened. After a soft-limit alarm the position
//! is kept and the next move unlocks with `$X`; otherwise it is unknown and `park` homes
//! again. `halt` is feed hold, then soft reset, which also switches GRBL's outputs, and
//! so the lamp, off. When every handle is gone the task soft-resets the controller too:
//! GRBL has no watchdog of its own.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use tokio::sync::{mpsc, oneshot};
use tokio::time::Instant;

use super::grbl::{self, AxisMap, Command, Line, Realtime, Settings, State, Status};
use super::transport::{Connector, Transport};
use super::{DeviceError, LampPose, LightInfo, LightSource, LightStatus, Positioner};
use reflectd_core::geometry::ArmLimits;
use reflectd_core::profile::{ArmOrigin, LampOutput};

/// The arm as the profile describes it to the driver.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrblConfig {
    pub axes: AxisMap,
    pub limits: ArmLimits,
    /// The arc's radius: every pose is at this distance.
    pub distance_m: f64,
    pub park: LampPose,
    pub lamp_output: LampOutput,
    /// The lamp's drive current (sent as `S` on a spindle output; reported for a relay).
    pub lamp_current_ma: u16,
    /// How the arm finds its origin.
    pub origin: ArmOrigin,
    /// How long an ordinary line may wait for its `ok`.
    pub command_timeout: Duration,
    /// How long homing may take.
    pub homing_timeout: Duration,
    /// How often `?` is sent while a move runs.
    pub poll_interval: Duration,
}

impl GrblConfig {
    /// A profile's arm, with the driver's default timing.
    pub fn from_profile(profile: &reflectd_core::profile::Profile) -> Option<GrblConfig> {
        let arm = profile.arm.as_ref()?;
        Some(GrblConfig {
            axes: arm.axes,
            limits: arm.limits(profile.surface),
            distance_m: arm.distance_m,
            park: arm.park_pose(),
            lamp_output: arm.lamp_output,
            lamp_current_ma: profile.lights.drive_current_ma,
            origin: arm.origin,
            command_timeout: Duration::from_secs(2),
            homing_timeout: Duration::from_secs(120),
            poll_interval: Duration::from_millis(20),
        })
    }

    /// How long a move from `from` to `to` may run before the driver calls it stuck:
    /// twice its time as the controller plans it (its feed capped by `$110`-`$112`, its
    /// accelerations `$120`-`$122`), and a second more.
    fn move_timeout(&self, settings: &Settings, from: &LampPose, to: &LampPose) -> Duration {
        let (from, to) = (self.axes_of(from), self.axes_of(to));
        let planned = grbl::move_time(
            from,
            to,
            self.axes.feed_deg_per_min,
            settings.max_rates(),
            settings.accelerations(),
        );
        2 * planned + Duration::from_secs(1)
    }

    /// A pose as controller coordinates (X, Y, Z).
    fn axes_of(&self, pose: &LampPose) -> [f64; 3] {
        let mut at = [0.0; 3];
        for (letter, value) in [
            (self.axes.azimuth, pose.azimuth_deg),
            (self.axes.zenith, pose.zenith_deg),
        ] {
            if let Some(i) = "XYZ".find(letter.to_ascii_uppercase()) {
                at[i] = value;
            }
        }
        at
    }

    /// How long one `?` waits for its report: GRBL answers within 5-20 ms, so three
    /// unanswered in a row (about a second) mean a dead controller or a lost link.
    fn status_timeout(&self) -> Duration {
        self.command_timeout.min(Duration::from_millis(350))
    }

    /// What the operator is asked to do before the arm can move, on an arm without
    /// homing switches.
    fn origin_instruction(&self) -> String {
        format!(
            "the arm has no homing switches (origin = \"operator\"): bring the lamp to its park pose (azimuth {:.1} deg, zenith {:.1} deg) with the controller's jog or by hand",
            self.park.azimuth_deg, self.park.zenith_deg
        )
    }
}

/// What disagrees between a controller's settings and the profile, one sentence each
/// saying what to change (empty when they agree). The driver refuses to run a rig whose
/// controller would move faster or slower, or farther, than the profile plans.
pub fn settings_problems(config: &GrblConfig, settings: &Settings) -> Vec<String> {
    let mut problems = Vec::new();
    let feed = config.axes.feed_deg_per_min;
    let travel = [
        (
            config.axes.azimuth,
            "azimuth",
            config.limits.azimuth_travel_deg,
        ),
        (
            config.axes.zenith,
            "zenith",
            config.limits.zenith_travel_deg,
        ),
    ];
    for (axis, name, _) in travel {
        let number = 110 + "XYZ".find(axis.to_ascii_uppercase()).unwrap_or(0) as u16;
        match settings.per_axis(110, axis) {
            Some(rate) if rate + 1e-6 < feed => problems.push(format!(
                "the {name} axis's maximum rate ${number}={rate} deg/min is below the profile's feed of {feed} deg/min: raise ${number} or lower arm.axes.feed_deg_per_min"
            )),
            Some(_) => {}
            None => problems.push(format!("the controller lists no ${number} ({name} axis maximum rate)")),
        }
    }
    let homing = config.origin == ArmOrigin::Homing;
    match (settings.homing(), homing) {
        (Some(false), true) => problems.push(
            "homing is disabled on the controller ($22=0) and the profile homes the arm (arm.origin = \"homing\"): set $22=1 if the arm has homing switches, or arm.origin = \"operator\" if it has none".into(),
        ),
        (Some(true), false) => problems.push(
            "homing is enabled on the controller ($22=1) and the profile has the operator give the origin (arm.origin = \"operator\"): set $22=0, or arm.origin = \"homing\" if the arm has homing switches".into(),
        ),
        (None, _) => problems.push("the controller lists no $22 (homing cycle)".into()),
        _ => {}
    }
    match (settings.soft_limits(), homing) {
        // GRBL checks its soft limits only from a homed position.
        (Some(false), true) => problems.push(
            "the controller's soft limits are off ($20=0): set $20=1, with $130/$131 the profile's travel, so the controller stops a move beyond travel too".into(),
        ),
        (Some(true), false) => problems.push(
            "the controller's soft limits are on ($20=1) without homing: GRBL needs homing for them; set $20=0 (the driver keeps the profile's limits and keep-out)".into(),
        ),
        (None, _) => problems.push("the controller lists no $20 (soft limits)".into()),
        _ => {}
    }
    if homing && settings.soft_limits() == Some(true) {
        for (axis, name, [lo, hi]) in travel {
            let number = 130 + "XYZ".find(axis.to_ascii_uppercase()).unwrap_or(0) as u16;
            let width = hi - lo;
            match settings.per_axis(130, axis) {
                Some(t) if (t - width).abs() > 0.01 => problems.push(format!(
                    "the {name} axis's travel ${number}={t} deg does not match the profile's arm.{name}_travel_deg [{lo}, {hi}] ({width} deg): set ${number}={width} or fix the profile"
                )),
                Some(_) => {}
                None => problems.push(format!("the controller lists no ${number} ({name} axis travel)")),
            }
        }
    }
    problems
}

/// A position the controller reports within this of the target has arrived, degrees
/// (GRBL prints three decimals).
const ARRIVED_DEG: f64 = 0.002;
/// Soft resets tried when connecting before giving up on a silent controller.
const RESET_TRIES: usize = 3;
/// How long a soft reset may take to bring the banner: a board that resets when its port
/// opens (an Arduino's DTR) prints its banner one to two seconds after, and hears
/// nothing until then.
const BANNER_TIMEOUT: Duration = Duration::from_millis(2500);
/// On opening, what the line already holds is read and dropped until it has been quiet
/// this long (at most [`DRAIN_MAX`]): a banner sent before the driver's reset is not the
/// reset's.
const DRAIN_QUIET: Duration = Duration::from_millis(100);
const DRAIN_MAX: Duration = Duration::from_secs(1);
/// How often `?` goes out while the controller homes.
const HOMING_POLL: Duration = Duration::from_millis(250);
/// A controller that answered `?` while homing and then stops answering for this long
/// is gone.
const HOMING_SILENCE: Duration = Duration::from_secs(1);
/// Status reports asked for before a machine position without a work offset is given up
/// on (GRBL sends `WCO:` at least every 30 reports, and in the first after a reset).
const WCO_REPORTS: usize = 32;
/// `?` sent before a status report is given up on.
const STATUS_TRIES: u32 = 3;
/// How long a feed hold may take to bring the arm to rest before the soft reset.
const HOLD_TIMEOUT: Duration = Duration::from_secs(2);

/// What went wrong with the arm, by kind. The trait methods turn it into a
/// [`DeviceError`] whose message says what happened and what to do.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum GrblError {
    /// The controller answered `error:N` to a line and did not carry it out.
    #[error("the controller refused `{line}`: error:{code} ({})", grbl::error_text(*code))]
    Rejected { line: String, code: u8 },
    /// `ALARM:N` came while a line waited for its `ok`.
    #[error("`{line}` raised {}", alarm_name(*code))]
    Alarm { line: String, code: u8 },
    /// A move ended with the controller in alarm (`code`, the last alarm it reported).
    #[error(
        "the move stopped with {} at azimuth {:.3}, zenith {:.3} deg",
        code.map_or("an alarm".to_string(), alarm_name), at.azimuth_deg, at.zenith_deg
    )]
    AlarmInMove { code: Option<u8>, at: LampPose },
    /// No answer in time; `waiting_for` says to what.
    #[error("arm controller ({waiting_for}) did not answer within {} ms", timeout.as_millis())]
    Timeout {
        waiting_for: String,
        timeout: Duration,
    },
    /// No banner after every soft reset on connecting: not a GRBL controller, or dead.
    #[error("arm controller on {port}: no GRBL banner after {tries} soft resets")]
    NoBanner {
        port: String,
        tries: usize,
        timeout: Duration,
    },
    /// A move that did not arrive in time (a stalled axis); the arm was halted.
    #[error(
        "the arm did not reach azimuth {:.3}, zenith {:.3} deg within {:.1} s: it reports {state:?} at azimuth {:.3}, zenith {:.3} deg (a stalled axis?); it was halted and must be homed",
        target.azimuth_deg, target.zenith_deg, timeout.as_secs_f64(), at.azimuth_deg, at.zenith_deg
    )]
    Stalled {
        target: LampPose,
        at: LampPose,
        state: State,
        timeout: Duration,
    },
    /// The controller went idle short of the target: steps were lost.
    #[error(
        "the controller stopped at azimuth {:.3}, zenith {:.3} deg, short of azimuth {:.3}, zenith {:.3} deg (lost steps?): home the arm",
        at.azimuth_deg, at.zenith_deg, target.azimuth_deg, target.zenith_deg
    )]
    StoppedShort { target: LampPose, at: LampPose },
    #[error("the controller's safety door is open: close it and resume")]
    DoorOpen,
    /// The link failed, or could not be opened.
    #[error("arm controller on {port} is not connected: {reason}")]
    Disconnected { port: String, reason: String },
    /// A read or write with no link open (it closed mid-request).
    #[error("not connected: the link closed; the next request reconnects")]
    NotConnected,
    /// The pose breaks the profile's soft limits or keep-out (in [`ArmLimits`]'s words).
    #[error("{0}")]
    OutsideLimits(String),
    /// The pose is at a distance the arm does not hold the lamp at.
    #[error("the arm holds the lamp {rig_m:.3} m from the centre; it cannot go to {asked_m:.3} m")]
    WrongDistance { rig_m: f64, asked_m: f64 },
    /// The controller's settings disagree with the profile (each problem in words).
    #[error("the arm controller on {port} is not set up as the profile says: {}", problems.join("; "))]
    Settings { port: String, problems: Vec<String> },
    /// An arm without homing switches whose origin is not known: the operator must bring
    /// the lamp to the park pose and confirm.
    #[error("{0}, and confirm")]
    NeedsOrigin(String),
    /// `declare_origin` on an arm that homes itself.
    #[error(
        "the arm finds its origin with its homing switches (arm.origin = \"homing\"): there is nothing to confirm"
    )]
    HomesItself,
    /// The controller answered `?` in a state that shows a line never arrived.
    #[error(
        "the controller reports {state:?} and never started `{line}`: the line was lost on the way; try again"
    )]
    LostLine { line: String, state: State },
    /// A move before homing, or after an alarm lost the position.
    #[error("{}", match after_alarm {
        Some(code) => format!("position unknown after {}: home the arm first", alarm_name(*code)),
        None => "not homed: home the arm before moving it".to_string(),
    })]
    NotHomed { after_alarm: Option<u8> },
    #[error("no light {0}: the arm carries one lamp")]
    NoSuchLight(usize),
    #[error("the lamp runs at its profile current of {profile_ma} mA, not {asked_ma} mA")]
    WrongCurrent { profile_ma: u16, asked_ma: u16 },
    /// The profile's axes are not X, Y or Z, so a report has no pose.
    #[error("the arm's axes are not X, Y or Z: fix [arm.axes] in the rig profile")]
    Axes,
    /// A halt stopped this request (feed hold, then soft reset).
    #[error(
        "halted (feed hold, then soft reset): the position is lost; park the arm, which homes it"
    )]
    Halted,
    /// Every handle to the driver was dropped while this ran.
    #[error("the driver was dropped mid-request; the controller was reset")]
    Abandoned,
    /// The driver's task is gone (it panicked, or the runtime is shutting down).
    #[error("arm controller: the driver's task has stopped")]
    TaskGone,
}

impl From<GrblError> for DeviceError {
    fn from(e: GrblError) -> DeviceError {
        let message = e.to_string();
        let arm = || "arm".to_string();
        match e {
            GrblError::Rejected { .. }
            | GrblError::Settings { .. }
            | GrblError::NeedsOrigin(_)
            | GrblError::HomesItself
            | GrblError::OutsideLimits(_)
            | GrblError::WrongDistance { .. }
            | GrblError::NotHomed { .. }
            | GrblError::NoSuchLight(_)
            | GrblError::WrongCurrent { .. } => DeviceError::Refused {
                device: arm(),
                message,
            },
            GrblError::Timeout {
                waiting_for,
                timeout,
            } => DeviceError::Timeout {
                device: format!("arm controller ({waiting_for})"),
                timeout_ms: timeout.as_millis() as u64,
            },
            GrblError::NoBanner {
                port,
                tries,
                timeout,
            } => DeviceError::Timeout {
                device: format!(
                    "arm controller on {port} (no GRBL banner after {tries} soft resets)"
                ),
                timeout_ms: timeout.as_millis() as u64 * tries as u64,
            },
            GrblError::Disconnected { port, reason } => DeviceError::Disconnected {
                device: format!("arm controller on {port}"),
                message: reason,
            },
            GrblError::TaskGone => DeviceError::Disconnected {
                device: "arm controller".into(),
                message: "the driver's task has stopped".into(),
            },
            GrblError::Alarm { .. }
            | GrblError::AlarmInMove { .. }
            | GrblError::Stalled { .. }
            | GrblError::StoppedShort { .. }
            | GrblError::LostLine { .. }
            | GrblError::DoorOpen
            | GrblError::NotConnected
            | GrblError::Axes
            | GrblError::Halted
            | GrblError::Abandoned => DeviceError::Failed {
                device: arm(),
                message,
            },
        }
    }
}

/// What `line` answers to `command`: its `ok`, its `error:N`, or an alarm it raised; None
/// for any other line.
fn answer_to(command: &Command, line: &Line) -> Option<Result<(), GrblError>> {
    match *line {
        Line::Ok => Some(Ok(())),
        Line::Error(code) => Some(Err(GrblError::Rejected {
            line: command.to_line(),
            code,
        })),
        Line::Alarm(code) => Some(Err(GrblError::Alarm {
            line: command.to_line(),
            code,
        })),
        _ => None,
    }
}

/// An alarm as the operator reads it: `ALARM:1 (hard limit triggered: ...)`.
fn alarm_name(code: u8) -> String {
    format!("ALARM:{code} ({})", grbl::alarm_text(code))
}

type Reply<T> = oneshot::Sender<Result<T, GrblError>>;

/// What the handles ask of the task, carried out one at a time.
enum Request {
    Home(Reply<()>),
    MoveTo(LampPose, Reply<()>),
    Pose(Reply<LampPose>),
    Park(Reply<()>),
    Lamp(bool, Reply<()>),
    /// The controller's version (connecting first).
    Identify(Reply<String>),
    /// What the operator must do before the arm can move, if anything.
    OriginNeeded(Reply<Option<String>>),
    /// The operator has brought the lamp to the park pose: declare it.
    DeclareOrigin(Reply<()>),
}

/// What cannot wait behind a move: the task serves these while it waits on the controller.
enum Urgent {
    Halt(Reply<()>),
    LampStatus(Reply<LightStatus>),
}

/// The two channels to the task, shared by the arm's and the lamp's handles.
#[derive(Clone)]
struct Handle {
    requests: mpsc::Sender<Request>,
    urgent: mpsc::Sender<Urgent>,
    config: GrblConfig,
}

impl Handle {
    async fn ask<T>(&self, request: impl FnOnce(Reply<T>) -> Request) -> Result<T, GrblError> {
        let (reply, answer) = oneshot::channel();
        self.requests
            .send(request(reply))
            .await
            .map_err(|_| GrblError::TaskGone)?;
        answer.await.map_err(|_| GrblError::TaskGone)?
    }

    async fn urgent<T>(&self, request: impl FnOnce(Reply<T>) -> Urgent) -> Result<T, GrblError> {
        let (reply, answer) = oneshot::channel();
        self.urgent
            .send(request(reply))
            .await
            .map_err(|_| GrblError::TaskGone)?;
        answer.await.map_err(|_| GrblError::TaskGone)?
    }
}

/// The driver's constructor (the task it starts owns the link).
pub struct Controller;

impl Controller {
    /// The driver for the controller `connector` reaches; it connects on first use.
    /// Starts the driver's task, so it needs a tokio runtime.
    pub fn open(connector: Arc<dyn Connector>, config: GrblConfig) -> (GrblArm, GrblLamp) {
        let (requests, requests_rx) = mpsc::channel(8);
        let (urgent, urgent_rx) = mpsc::channel(8);
        let task = Task {
            port: connector.name(),
            connector,
            config,
            link: None,
            pending: Vec::new(),
            version: String::new(),
            settings: Settings::default(),
            wco: None,
            homed: false,
            alarm: None,
            locked: false,
            lamp: LampClock::default(),
            urgent: urgent_rx,
            abandoned: false,
            halts: Vec::new(),
            halting: false,
            homing: false,
        };
        super::transport::spawn_link("grbl", task.run(requests_rx));
        let handle = Handle {
            requests,
            urgent,
            config,
        };
        (
            GrblArm {
                handle: handle.clone(),
            },
            GrblLamp { handle },
        )
    }
}

/// The arm, as a [`Positioner`]. A clone is another handle to the same driver: one can
/// `halt` while another waits on a move.
#[derive(Clone)]
pub struct GrblArm {
    handle: Handle,
}

#[async_trait]
impl Positioner for GrblArm {
    async fn home(&mut self) -> Result<(), DeviceError> {
        Ok(self.handle.ask(Request::Home).await?)
    }

    async fn move_to(&mut self, pose: LampPose) -> Result<(), DeviceError> {
        Ok(self.handle.ask(|r| Request::MoveTo(pose, r)).await?)
    }

    async fn pose(&mut self) -> Result<LampPose, DeviceError> {
        Ok(self.handle.ask(Request::Pose).await?)
    }

    async fn park(&mut self) -> Result<(), DeviceError> {
        Ok(self.handle.ask(Request::Park).await?)
    }

    async fn halt(&mut self) -> Result<(), DeviceError> {
        Ok(self.handle.urgent(Urgent::Halt).await?)
    }

    async fn origin_needed(&mut self) -> Result<Option<String>, DeviceError> {
        Ok(self.handle.ask(Request::OriginNeeded).await?)
    }

    async fn declare_origin(&mut self) -> Result<(), DeviceError> {
        Ok(self.handle.ask(Request::DeclareOrigin).await?)
    }
}

/// The lamp on the controller's output, as a [`LightSource`] with one light.
#[derive(Clone)]
pub struct GrblLamp {
    handle: Handle,
}

#[async_trait]
impl LightSource for GrblLamp {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        let version = self.handle.ask(Request::Identify).await?;
        let config = &self.handle.config;
        Ok(LightInfo {
            model: format!(
                "lamp on a GRBL controller ({:?} output)",
                config.lamp_output
            ),
            firmware: version,
            count: 1,
            max_current_ma: config.lamp_current_ma,
        })
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        if index != 0 {
            return Err(GrblError::NoSuchLight(index).into());
        }
        let profile_ma = self.handle.config.lamp_current_ma;
        if current_ma != profile_ma {
            return Err(GrblError::WrongCurrent {
                profile_ma,
                asked_ma: current_ma,
            }
            .into());
        }
        Ok(self.handle.ask(|r| Request::Lamp(true, r)).await?)
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        Ok(self.handle.ask(|r| Request::Lamp(false, r)).await?)
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        Ok(self.handle.urgent(Urgent::LampStatus).await?)
    }
}

/// The lamp's state as the task last learnt it (from an acknowledged switch, a status
/// report, or a reset), and its accumulated on-time.
#[derive(Clone, Copy, Debug, Default)]
struct LampClock {
    /// Lit since then.
    since: Option<Instant>,
    /// On-time before `since`.
    on: Duration,
}

impl LampClock {
    fn see(&mut self, lit: bool) {
        match (lit, self.since) {
            (true, None) => self.since = Some(Instant::now()),
            (false, Some(since)) => {
                self.on += since.elapsed();
                self.since = None;
            }
            _ => {}
        }
    }

    fn lit(&self) -> bool {
        self.since.is_some()
    }

    fn on_time(&self) -> Duration {
        self.on + self.since.map_or(Duration::ZERO, |s| s.elapsed())
    }
}

/// The task that owns the link to the controller.
struct Task {
    connector: Arc<dyn Connector>,
    /// The connector's name, for messages.
    port: String,
    config: GrblConfig,
    link: Option<Box<dyn Transport>>,
    /// Bytes received and not yet a whole line.
    pending: Vec<u8>,
    version: String,
    /// The controller's settings, read on connecting.
    settings: Settings,
    /// The last work coordinate offset the controller reported.
    wco: Option<[f64; 3]>,
    /// The controller's position is known (homed, or declared by the operator, since the
    /// last reset or alarm).
    homed: bool,
    /// The last alarm, until the arm is homed again.
    alarm: Option<u8>,
    /// In an alarm that kept the position (a soft limit): `$X` unlocks it.
    locked: bool,
    lamp: LampClock,
    urgent: mpsc::Receiver<Urgent>,
    /// Every handle is gone (the urgent channel closed).
    abandoned: bool,
    /// Halts waiting for the halt sequence to end.
    halts: Vec<Reply<()>>,
    /// The halt sequence is running: a halt that comes now joins it.
    halting: bool,
    /// A homing cycle may be running (`$H` sent, its `ok` not seen): GRBL then ignores a
    /// feed hold, and GRBL 1.1 answers no `?` until it ends.
    homing: bool,
}

/// What the task waits for between requests.
enum Next {
    Request(Request),
    Urgent(Urgent),
}

/// What came first while waiting on the controller.
enum Event {
    Urgent(Option<Urgent>),
    Bytes(std::io::Result<Vec<u8>>),
    Elapsed,
}

impl Task {
    async fn run(mut self, mut requests: mpsc::Receiver<Request>) {
        loop {
            // Real-time first: a halt goes ahead of any request queued before it.
            let next = tokio::select! {
                biased;
                urgent = self.urgent.recv(), if !self.abandoned => match urgent {
                    Some(urgent) => Next::Urgent(urgent),
                    None => {
                        self.abandoned = true;
                        continue;
                    }
                },
                request = requests.recv() => match request {
                    Some(request) => Next::Request(request),
                    None => break,
                },
            };
            match next {
                Next::Request(request) => self.serve(request).await,
                Next::Urgent(Urgent::Halt(reply)) => self.halts.push(reply),
                Next::Urgent(Urgent::LampStatus(reply)) => {
                    // Idle: ask the controller, as it may have switched outputs itself.
                    let status = match self.status().await {
                        Ok(status) => Ok(self.lamp_status(Some(&status))),
                        Err(GrblError::Halted) => Ok(self.lamp_status(None)),
                        Err(e) => Err(e),
                    };
                    let _ = reply.send(status);
                }
            }
            if !self.halts.is_empty() {
                // Its result goes to those who asked for it.
                let _ = self.halt().await;
            }
        }
        // Every handle is gone: a soft reset stops any motion and switches the lamp off,
        // since GRBL has no watchdog of its own.
        if let Some(link) = self.link.as_mut() {
            let reset = [Realtime::SoftReset.to_byte()];
            let _ = tokio::time::timeout(Duration::from_millis(200), link.send(&reset)).await;
        }
    }

    /// Carry out one request and answer it. One whose asker has stopped waiting is not
    /// started; one started runs to its end (or a halt), answered or not.
    async fn serve(&mut self, request: Request) {
        macro_rules! answer {
            ($reply:expr, $work:expr) => {{
                let reply = $reply;
                if !reply.is_closed() {
                    let result = $work.await;
                    let _ = reply.send(result);
                }
            }};
        }
        match request {
            Request::Home(reply) => answer!(reply, self.home()),
            Request::MoveTo(pose, reply) => answer!(reply, self.move_to(pose)),
            Request::Pose(reply) => answer!(reply, self.pose()),
            Request::Park(reply) => answer!(reply, self.park()),
            Request::Lamp(on, reply) => answer!(reply, self.lamp(on)),
            Request::Identify(reply) => answer!(reply, self.identify()),
            Request::OriginNeeded(reply) => {
                let needed = (self.config.origin == ArmOrigin::Operator && !self.homed)
                    .then(|| self.config.origin_instruction());
                let _ = reply.send(Ok(needed));
            }
            Request::DeclareOrigin(reply) => answer!(reply, self.declare_origin()),
        }
    }

    /// The lamp's status: from `report` when there is a fresh one, else from what the
    /// task knows.
    fn lamp_status(&self, report: Option<&Status>) -> LightStatus {
        let lit = report
            .and_then(|s| self.lamp_lit(s))
            .unwrap_or(self.lamp.lit());
        LightStatus {
            lit: lit.then_some((0, self.config.lamp_current_ma)),
            on_time_ms: vec![self.lamp.on_time().as_millis().min(u32::MAX as u128) as u32],
            last_fault: self.alarm.map(alarm_name),
        }
    }

    /// Serve a real-time request that came while the task waits on the controller. A
    /// halt ends the wait (`Halted`), unless the halt sequence is what is running.
    fn serve_urgent(&mut self, urgent: Option<Urgent>) -> Result<(), GrblError> {
        match urgent {
            Some(Urgent::LampStatus(reply)) => {
                let _ = reply.send(Ok(self.lamp_status(None)));
                Ok(())
            }
            Some(Urgent::Halt(reply)) => {
                self.halts.push(reply);
                if self.halting {
                    Ok(())
                } else {
                    Err(GrblError::Halted)
                }
            }
            None => {
                // No one is left to ask for a halt: `run` resets the controller.
                self.abandoned = true;
                if self.halting {
                    Ok(())
                } else {
                    Err(GrblError::Abandoned)
                }
            }
        }
    }

    /// Wait until `deadline` for bytes from the controller (None if none came), serving
    /// real-time requests meanwhile.
    async fn wait_bytes(&mut self, deadline: Instant) -> Result<Option<Vec<u8>>, GrblError> {
        loop {
            let Some(link) = self.link.as_mut() else {
                return Err(GrblError::NotConnected);
            };
            // Both are cancel-safe: a channel's recv, and a transport's (as `timeout`
            // relies on too). Writes are never raced, so a line always goes out whole.
            let event = tokio::select! {
                biased;
                urgent = self.urgent.recv(), if !self.abandoned => Event::Urgent(urgent),
                bytes = tokio::time::timeout_at(deadline, link.recv()) => match bytes {
                    Ok(bytes) => Event::Bytes(bytes),
                    Err(_) => Event::Elapsed,
                },
            };
            match event {
                Event::Urgent(urgent) => self.serve_urgent(urgent)?,
                Event::Bytes(Ok(bytes)) => return Ok(Some(bytes)),
                Event::Bytes(Err(e)) => return Err(self.disconnected(e)),
                Event::Elapsed => return Ok(None),
            }
        }
    }

    /// Sleep for `duration`, serving real-time requests meanwhile.
    async fn pause(&mut self, duration: Duration) -> Result<(), GrblError> {
        let until = Instant::now() + duration;
        loop {
            let urgent = tokio::select! {
                biased;
                urgent = self.urgent.recv(), if !self.abandoned => urgent,
                _ = tokio::time::sleep_until(until) => return Ok(()),
            };
            self.serve_urgent(urgent)?;
        }
    }

    fn disconnected(&mut self, error: std::io::Error) -> GrblError {
        self.link = None;
        self.homed = false;
        GrblError::Disconnected {
            port: self.port.clone(),
            reason: error.to_string(),
        }
    }

    /// Connect if need be, and write.
    async fn send(&mut self, bytes: &[u8]) -> Result<(), GrblError> {
        self.connect().await?;
        self.write(bytes).await
    }

    /// Write to the open link.
    async fn write(&mut self, bytes: &[u8]) -> Result<(), GrblError> {
        let Some(link) = self.link.as_mut() else {
            return Err(GrblError::NotConnected);
        };
        match link.send(bytes).await {
            Ok(()) => Ok(()),
            Err(e) => Err(self.disconnected(e)),
        }
    }

    /// The next line from the controller, waiting until `deadline` (None if none came).
    async fn line(&mut self, deadline: Instant) -> Result<Option<Line>, GrblError> {
        loop {
            if let Some(end) = self.pending.iter().position(|&b| b == b'\n') {
                let raw: Vec<u8> = self.pending.drain(..=end).collect();
                let text = String::from_utf8_lossy(&raw);
                if text.trim().is_empty() {
                    continue;
                }
                let line = grbl::parse_line(&text);
                match line {
                    Line::Alarm(code) => {
                        if code == grbl::ALARM_SOFT_LIMIT {
                            self.locked = true;
                        } else {
                            self.homed = false;
                        }
                        self.alarm = Some(code);
                    }
                    // A (soft) reset switches every output off.
                    Line::Banner(_) => self.lamp.see(false),
                    _ => {}
                }
                return Ok(Some(line));
            }
            match self.wait_bytes(deadline).await? {
                Some(bytes) => self.pending.extend_from_slice(&bytes),
                None => return Ok(None),
            }
        }
    }

    /// Open the link if it is not, and start the controller up ([`Task::start_up`]).
    async fn connect(&mut self) -> Result<(), GrblError> {
        if self.link.is_some() {
            return Ok(());
        }
        let link = self
            .connector
            .connect()
            .await
            .map_err(|e| GrblError::Disconnected {
                port: self.port.clone(),
                reason: format!("{e}: is the controller plugged in and the path right?"),
            })?;
        self.link = Some(link);
        (self.homed, self.homing, self.locked, self.wco) = (false, false, false, None);
        let started = self.start_up().await;
        if started.is_err() {
            // Halted, gone or refused mid-connect: the controller has had its reset, so
            // nothing moves; the next request connects afresh.
            self.link = None;
        }
        started
    }

    /// Drain the line, soft-reset the controller, wait for its banner, confirm with a
    /// status report, then read its settings and check them against the profile.
    async fn start_up(&mut self) -> Result<(), GrblError> {
        self.drain().await?;
        if !self.banner().await? {
            return Err(GrblError::NoBanner {
                port: self.port.clone(),
                tries: RESET_TRIES,
                timeout: BANNER_TIMEOUT,
            });
        }
        // Up and answering: a line sent while it was still resetting would be lost.
        self.query().await?;
        self.read_settings().await?;
        let problems = settings_problems(&self.config, &self.settings);
        if !problems.is_empty() {
            return Err(GrblError::Settings {
                port: self.port.clone(),
                problems,
            });
        }
        Ok(())
    }

    /// Read and drop what the line holds until it has been quiet for [`DRAIN_QUIET`].
    async fn drain(&mut self) -> Result<(), GrblError> {
        let end = Instant::now() + DRAIN_MAX;
        loop {
            let quiet = (Instant::now() + DRAIN_QUIET).min(end);
            if self.wait_bytes(quiet).await?.is_none() || Instant::now() >= end {
                self.pending.clear();
                return Ok(());
            }
        }
    }

    /// Soft-reset the controller until its banner comes, up to [`RESET_TRIES`] times.
    async fn banner(&mut self) -> Result<bool, GrblError> {
        for _ in 0..RESET_TRIES {
            self.pending.clear();
            self.write(&[Realtime::SoftReset.to_byte()]).await?;
            let deadline = Instant::now() + BANNER_TIMEOUT;
            while let Some(line) = self.line(deadline).await? {
                if let Line::Banner(version) = line {
                    self.version = version;
                    tracing::info!(version = %self.version, "GRBL controller connected");
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// `$$`: every setting, until its `ok`.
    async fn read_settings(&mut self) -> Result<(), GrblError> {
        let command = Command::ReadSettings;
        self.write(&command.to_bytes()).await?;
        let timeout = self.config.command_timeout;
        let deadline = Instant::now() + timeout;
        let mut settings = Settings::default();
        loop {
            match self.line(deadline).await? {
                Some(Line::Setting(number, value)) => settings.set(number, value),
                Some(Line::Ok) => break,
                Some(Line::Error(code)) => {
                    return Err(GrblError::Rejected {
                        line: command.to_line(),
                        code,
                    });
                }
                Some(_) => {}
                None => {
                    return Err(GrblError::Timeout {
                        waiting_for: "the settings listing to `$$`".into(),
                        timeout,
                    });
                }
            }
        }
        tracing::debug!(?settings, "GRBL settings");
        self.settings = settings;
        Ok(())
    }

    /// Send one line and wait for its `ok`.
    async fn command(&mut self, command: Command, timeout: Duration) -> Result<(), GrblError> {
        self.send(&command.to_bytes()).await?;
        let deadline = Instant::now() + timeout;
        loop {
            match self.line(deadline).await? {
                Some(line) => {
                    if let Some(answer) = answer_to(&command, &line) {
                        return answer;
                    }
                }
                None => {
                    return Err(GrblError::Timeout {
                        waiting_for: format!("waiting for `ok` to `{}`", command.to_line()),
                        timeout,
                    });
                }
            }
        }
    }

    /// Ask for a status report (`?`), asking again if one is lost; what it says of the
    /// work offset and the lamp is kept.
    async fn status(&mut self) -> Result<Status, GrblError> {
        self.connect().await?;
        self.query().await
    }

    /// [`Task::status`] on the open link.
    async fn query(&mut self) -> Result<Status, GrblError> {
        let per_try = self.config.status_timeout();
        for _ in 0..STATUS_TRIES {
            self.write(&[Realtime::StatusQuery.to_byte()]).await?;
            let deadline = Instant::now() + per_try;
            while let Some(line) = self.line(deadline).await? {
                if let Line::Status(status) = line {
                    self.heard(&status);
                    return Ok(status);
                }
            }
        }
        Err(GrblError::Timeout {
            waiting_for: "no status report to `?`".into(),
            timeout: per_try * STATUS_TRIES,
        })
    }

    /// Keep what a report says of the work offset and the lamp (where it says it).
    fn heard(&mut self, status: &Status) {
        if let Some(wco) = status.wco {
            self.wco = Some(wco);
        }
        if let Some(lit) = self.lamp_lit(status) {
            self.lamp.see(lit);
        }
    }

    /// Whether the report shows the lamp's output on; None if it does not say (GRBL
    /// reports the outputs only with the overrides, every few reports).
    fn lamp_lit(&self, status: &Status) -> Option<bool> {
        let a = status.accessories?;
        Some(match self.config.lamp_output {
            LampOutput::Flood => a.flood,
            LampOutput::Mist => a.mist,
            LampOutput::Spindle => a.spindle && status.spindle_speed > 0.0,
        })
    }

    /// A status report and the lamp's pose in it (work coordinates), asking again while
    /// a machine position has no work offset to go with it yet.
    async fn located(&mut self) -> Result<(Status, LampPose), GrblError> {
        for _ in 0..WCO_REPORTS {
            let status = self.status().await?;
            if let Some(work) = status.position.work(self.wco) {
                let pose = grbl::pose_at(&self.config.axes, work, self.config.distance_m)
                    .ok_or(GrblError::Axes)?;
                return Ok((status, pose));
            }
        }
        Err(GrblError::Timeout {
            waiting_for: format!("a work coordinate offset (WCO:) in {WCO_REPORTS} status reports"),
            timeout: self.config.status_timeout() * WCO_REPORTS as u32,
        })
    }

    async fn pose(&mut self) -> Result<LampPose, GrblError> {
        Ok(self.located().await?.1)
    }

    async fn identify(&mut self) -> Result<String, GrblError> {
        self.connect().await?;
        Ok(self.version.clone())
    }

    /// Poll until the controller is idle at `target`.
    async fn wait_until_at(
        &mut self,
        target: &LampPose,
        timeout: Duration,
    ) -> Result<(), GrblError> {
        let deadline = Instant::now() + timeout;
        loop {
            let (status, at) = self.located().await?;
            match status.state {
                State::Idle => {
                    let off = (at.azimuth_deg - target.azimuth_deg)
                        .abs()
                        .max((at.zenith_deg - target.zenith_deg).abs());
                    if off <= ARRIVED_DEG {
                        return Ok(());
                    }
                    self.homed = false;
                    return Err(GrblError::StoppedShort {
                        target: *target,
                        at,
                    });
                }
                State::Alarm => {
                    return Err(GrblError::AlarmInMove {
                        code: self.alarm,
                        at,
                    });
                }
                State::Door => return Err(GrblError::DoorOpen),
                _ => {}
            }
            if Instant::now() >= deadline {
                // Stop it before saying so: a stalled axis must not lurch on later.
                self.halt().await?;
                return Err(GrblError::Stalled {
                    target: *target,
                    at,
                    state: status.state,
                    timeout,
                });
            }
            self.pause(self.config.poll_interval).await?;
        }
    }

    /// Find the origin as the profile says, and end at the park pose.
    async fn home(&mut self) -> Result<(), GrblError> {
        self.connect().await?;
        if self.config.origin == ArmOrigin::Operator {
            if !self.homed {
                return Err(GrblError::NeedsOrigin(self.config.origin_instruction()));
            }
            return self.move_to(self.config.park).await;
        }
        self.homing = true;
        self.alarm = None;
        let homed = self.watched_homing().await;
        // A cycle that ended (its `ok`, a refusal, an alarm, a lost line) clears it; after
        // a halt, a timeout or a lost link GRBL may still be homing.
        if matches!(
            homed,
            Ok(())
                | Err(GrblError::Rejected { .. }
                    | GrblError::Alarm { .. }
                    | GrblError::LostLine { .. })
        ) {
            self.homing = false;
        }
        homed?;
        (self.homed, self.locked, self.alarm) = (true, false, None);
        let park = self.config.park;
        let at = self.pose().await?;
        tracing::info!(?at, "arm homed");
        // Homing ends where the profile says it parks, or the profile is wrong.
        if (at.azimuth_deg - park.azimuth_deg).abs() > ARRIVED_DEG
            || (at.zenith_deg - park.zenith_deg).abs() > ARRIVED_DEG
        {
            self.move_to(park).await?;
        }
        Ok(())
    }

    /// `$H` and its `ok`, watching the controller with `?` meanwhile. GRBL 1.1 answers
    /// no `?` during the cycle (the report comes when it ends; grblHAL and others report
    /// `Home`), so silence is a cycle running. A report of any other state before the
    /// `ok`, twice, means the line never arrived (or, after an `ALARM`, the cycle failed);
    /// a controller that reported `Home` and then stops answering is gone.
    async fn watched_homing(&mut self) -> Result<(), GrblError> {
        let command = Command::Home;
        self.send(&command.to_bytes()).await?;
        let deadline = Instant::now() + self.config.homing_timeout;
        let mut last_home_report: Option<Instant> = None;
        let mut not_homing = 0;
        let mut next_poll = Instant::now();
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(GrblError::Timeout {
                    waiting_for: format!("waiting for `ok` to `{}`", command.to_line()),
                    timeout: self.config.homing_timeout,
                });
            }
            if last_home_report.is_some_and(|t| now.duration_since(t) > HOMING_SILENCE) {
                return Err(GrblError::Timeout {
                    waiting_for: "reports stopped while homing: is it powered?".into(),
                    timeout: HOMING_SILENCE,
                });
            }
            if now >= next_poll {
                self.write(&[Realtime::StatusQuery.to_byte()]).await?;
                next_poll = now + HOMING_POLL;
            }
            let line = self.line(next_poll.min(deadline)).await?;
            if let Some(answer) = line.as_ref().and_then(|l| answer_to(&command, l)) {
                return answer;
            }
            let Some(Line::Status(status)) = line else {
                continue;
            };
            self.heard(&status);
            if status.state == State::Home {
                (last_home_report, not_homing) = (Some(Instant::now()), 0);
                continue;
            }
            // The first report may predate the cycle's start.
            not_homing += 1;
            if not_homing >= 2 {
                return Err(GrblError::LostLine {
                    line: command.to_line(),
                    state: status.state,
                });
            }
        }
    }

    /// The operator has brought the lamp to the park pose and confirmed: unlock the
    /// controller if an alarm locked it, and declare that pose (`G92`).
    async fn declare_origin(&mut self) -> Result<(), GrblError> {
        if self.config.origin != ArmOrigin::Operator {
            return Err(GrblError::HomesItself);
        }
        self.connect().await?;
        if self.status().await?.state == State::Alarm {
            tracing::warn!(alarm = ?self.alarm, "unlocking the arm ($X) at the operator's word");
            self.command(Command::Unlock, self.config.command_timeout)
                .await?;
        }
        let park = self.config.park;
        self.command(
            Command::declare(&self.config.axes, &park),
            self.config.command_timeout,
        )
        .await?;
        // The offset changed: GRBL sends the new one in its next report.
        self.wco = None;
        (self.homed, self.locked, self.alarm) = (true, false, None);
        let at = self.pose().await?;
        tracing::info!(?at, "arm origin declared by the operator");
        Ok(())
    }

    async fn move_to(&mut self, pose: LampPose) -> Result<(), GrblError> {
        if (pose.distance_m - self.config.distance_m).abs() > 1e-6 {
            return Err(GrblError::WrongDistance {
                rig_m: self.config.distance_m,
                asked_m: pose.distance_m,
            });
        }
        if let Some(problem) = self.config.limits.violation(&pose) {
            return Err(GrblError::OutsideLimits(problem));
        }
        if !self.homed {
            return Err(match self.config.origin {
                ArmOrigin::Operator => GrblError::NeedsOrigin(format!(
                    "position unknown{}: {}",
                    self.alarm
                        .map_or(String::new(), |code| format!(" after {}", alarm_name(code))),
                    self.config.origin_instruction()
                )),
                ArmOrigin::Homing => GrblError::NotHomed {
                    after_alarm: self.alarm,
                },
            });
        }
        if self.locked {
            // The alarm kept the position: unlocking is enough.
            tracing::warn!(alarm = ?self.alarm, "unlocking the arm ($X)");
            self.command(Command::Unlock, self.config.command_timeout)
                .await?;
            self.locked = false;
        }
        let from = self.pose().await?;
        self.command(
            Command::move_to(&self.config.axes, &pose),
            self.config.command_timeout,
        )
        .await?;
        let timeout = self.config.move_timeout(&self.settings, &from, &pose);
        self.wait_until_at(&pose, timeout).await
    }

    /// Feed hold, then soft reset; every halt waiting is answered with the result.
    async fn halt(&mut self) -> Result<(), GrblError> {
        self.halting = true;
        let result = self.halt_sequence().await;
        self.halting = false;
        for reply in self.halts.drain(..) {
            let _ = reply.send(result.clone());
        }
        result
    }

    async fn halt_sequence(&mut self) -> Result<(), GrblError> {
        if self.link.is_none() {
            return Ok(());
        }
        // Feed hold decelerates without losing steps; then the reset clears the planner.
        self.write(&[Realtime::FeedHold.to_byte()]).await?;
        // While homing, GRBL ignores the hold and leaves `?` unanswered: reset at once.
        if !self.homing {
            let deadline = Instant::now() + HOLD_TIMEOUT;
            while Instant::now() < deadline {
                match self.status().await {
                    Ok(status)
                        if matches!(status.state, State::Hold | State::Idle | State::Alarm) =>
                    {
                        break;
                    }
                    Ok(_) => {}
                    Err(e @ (GrblError::Disconnected { .. } | GrblError::NotConnected)) => {
                        return Err(e);
                    }
                    // No report: the reset stops it all the same.
                    Err(_) => break,
                }
                self.pause(self.config.poll_interval).await?;
            }
        }
        self.write(&[Realtime::SoftReset.to_byte()]).await?;
        (self.homed, self.locked, self.homing) = (false, false, false);
        let deadline = Instant::now() + BANNER_TIMEOUT;
        while let Some(line) = self.line(deadline).await? {
            if matches!(line, Line::Banner(_)) {
                return Ok(());
            }
        }
        Err(GrblError::Timeout {
            waiting_for: "no banner after the soft reset".into(),
            timeout: BANNER_TIMEOUT,
        })
    }

    async fn park(&mut self) -> Result<(), GrblError> {
        self.connect().await?;
        if self.homed {
            return self.move_to(self.config.park).await;
        }
        if self.config.origin == ArmOrigin::Operator {
            // No switches to find the way back by: only the operator can.
            return Err(GrblError::NeedsOrigin(format!(
                "position unknown: {}",
                self.config.origin_instruction()
            )));
        }
        // Position unknown: homing is the way back, and it ends at the park pose.
        if self.status().await?.state == State::Alarm {
            tracing::warn!(alarm = ?self.alarm, "homing the arm after an alarm");
        }
        self.home().await
    }

    async fn lamp(&mut self, on: bool) -> Result<(), GrblError> {
        let command = Command::lamp(self.config.lamp_output, on, self.config.lamp_current_ma);
        match self.command(command, self.config.command_timeout).await {
            // GRBL switches the output before its `ok` (M-codes wait for the planner).
            Ok(()) => {
                self.lamp.see(on);
                Ok(())
            }
            // In an alarm GRBL refuses M-codes, but an alarm has switched its outputs off.
            Err(GrblError::Rejected { .. }) if !on && self.alarm.is_some() => Ok(()),
            Err(e) => Err(e),
        }
    }
}

#[cfg(all(test, feature = "sim"))]
mod tests {
    use std::sync::Mutex;

    use super::*;
    use crate::sim_grbl::{self, ArmHost, GrblFaults, GrblSimConfig};
    use crate::transport::PipeTransport;
    use glam::DVec3;
    use reflectd_core::geometry::{ArmGeometry, Plane};

    fn pose(azimuth_deg: f64, zenith_deg: f64) -> LampPose {
        LampPose {
            azimuth_deg,
            zenith_deg,
            distance_m: 0.6,
        }
    }

    /// Where the simulated controller has put the arm (and whether homed), and its lamp.
    #[derive(Default)]
    struct Seen {
        pose: Mutex<Option<(LampPose, bool)>>,
        lamp: Mutex<Option<u16>>,
    }

    impl ArmHost for Seen {
        fn set_pose(&self, pose: LampPose, homed: bool) {
            *self.pose.lock().unwrap() = Some((pose, homed));
        }
        fn set_lamp(&self, current_ma: Option<u16>) {
            *self.lamp.lock().unwrap() = current_ma;
        }
    }

    impl Seen {
        fn pose(&self) -> (LampPose, bool) {
            self.pose.lock().unwrap().unwrap()
        }
    }

    /// Every write the driver makes, with when it made it.
    type Wire = Arc<Mutex<Vec<(Instant, Vec<u8>)>>>;

    struct Tapped {
        link: PipeTransport,
        wire: Wire,
    }

    #[async_trait]
    impl Transport for Tapped {
        async fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
            self.wire
                .lock()
                .unwrap()
                .push((Instant::now(), bytes.to_vec()));
            self.link.send(bytes).await
        }
        async fn recv(&mut self) -> std::io::Result<Vec<u8>> {
            self.link.recv().await
        }
    }

    /// In-memory links to a simulated controller, tapped on the driver's side.
    struct Sim {
        seen: Arc<Seen>,
        wire: Wire,
    }

    #[async_trait]
    impl Connector for Sim {
        fn name(&self) -> String {
            "simulated GRBL".into()
        }
        async fn connect(&self) -> std::io::Result<Box<dyn Transport>> {
            let (link, device) = PipeTransport::pair();
            let config = GrblSimConfig {
                azimuth_axis: 'X',
                zenith_axis: 'Y',
                azimuth_travel_deg: [-360.0, 360.0],
                zenith_travel_deg: [0.0, 80.0],
                speed_deg_per_s: 30.0,
                accel_deg_per_s2: 1000.0,
                home: pose(0.0, 0.0),
                origin: ArmOrigin::Homing,
                power_up: pose(0.0, 0.0),
                reports_work_position: false,
                reports_while_homing: false,
                lamp_output: LampOutput::Spindle,
                relay_current_ma: 350,
            };
            tokio::spawn(sim_grbl::serve(
                device,
                self.seen.clone(),
                config,
                GrblFaults::default(),
            ));
            Ok(Box::new(Tapped {
                link,
                wire: self.wire.clone(),
            }))
        }
    }

    /// A slow arm (30 deg/s: 300 degrees take 10 s) with a dimmable lamp.
    fn config() -> GrblConfig {
        GrblConfig {
            axes: AxisMap {
                azimuth: 'X',
                zenith: 'Y',
                feed_deg_per_min: 1800.0,
            },
            limits: ArmLimits {
                geometry: ArmGeometry {
                    centre: DVec3::ZERO,
                    surface: Plane {
                        point: DVec3::ZERO,
                        normal: DVec3::Z,
                    },
                },
                azimuth_travel_deg: [-360.0, 360.0],
                zenith_travel_deg: [0.0, 80.0],
                min_clearance_m: 0.1,
            },
            distance_m: 0.6,
            park: pose(0.0, 0.0),
            lamp_output: LampOutput::Spindle,
            lamp_current_ma: 350,
            origin: ArmOrigin::Homing,
            command_timeout: Duration::from_secs(2),
            homing_timeout: Duration::from_secs(120),
            poll_interval: Duration::from_millis(20),
        }
    }

    fn open() -> (GrblArm, GrblLamp, Arc<Seen>, Wire) {
        let seen = Arc::new(Seen::default());
        let wire = Wire::default();
        let (arm, lamp) = Controller::open(
            Arc::new(Sim {
                seen: seen.clone(),
                wire: wire.clone(),
            }),
            config(),
        );
        (arm, lamp, seen, wire)
    }

    /// The writes from the `from`-th on.
    fn writes(wire: &Wire, from: usize) -> Vec<(Instant, Vec<u8>)> {
        wire.lock().unwrap()[from..].to_vec()
    }

    const HOLD: u8 = b'!';
    const RESET: u8 = 0x18;

    #[tokio::test(start_paused = true)]
    async fn a_halt_during_homing_reaches_the_controller_at_once() {
        let (mut arm, _lamp, seen, wire) = open();
        arm.home().await.unwrap();
        arm.move_to(pose(300.0, 60.0)).await.unwrap();
        // Homing back from 300 degrees takes 10 s.
        let mut homing = arm.clone();
        let started = Instant::now();
        let home = tokio::spawn(async move { homing.home().await });
        tokio::time::sleep(Duration::from_secs(1)).await;
        let before = wire.lock().unwrap().len();
        // `$H`, then `?` every quarter second, which GRBL 1.1 leaves unanswered while it
        // homes.
        let sent: Vec<Vec<u8>> = writes(&wire, before - 5).into_iter().map(|w| w.1).collect();
        assert_eq!(sent[0], b"$H\n");
        assert!(sent[1..].iter().all(|w| w == b"?"), "{sent:?}");
        let asked = Instant::now();
        arm.halt().await.unwrap();
        // GRBL's real-time bytes, the moment the halt was asked for: no `?` between, as
        // GRBL answers none while it homes.
        let after = writes(&wire, before);
        assert_eq!(
            after.iter().map(|(_, b)| b.clone()).collect::<Vec<_>>(),
            [vec![HOLD], vec![RESET]]
        );
        assert!(after.iter().all(|(t, _)| *t == asked), "{after:?}");
        let e = home.await.unwrap().unwrap_err();
        assert_eq!(e, GrblError::Halted.into());
        assert!(started.elapsed() < Duration::from_secs(2), "{started:?}");
        // Stopped part-way home, position lost.
        let (at, homed) = seen.pose();
        assert!(
            !homed && at.azimuth_deg > 200.0 && at.azimuth_deg < 300.0,
            "{at:?}"
        );
        // And the arm comes back from it.
        arm.park().await.unwrap();
        assert_eq!(seen.pose(), (pose(0.0, 0.0), true));
    }

    #[tokio::test(start_paused = true)]
    async fn the_lamps_status_answers_during_a_long_move() {
        let (mut arm, mut lamp, seen, _wire) = open();
        arm.home().await.unwrap();
        lamp.set(0, 350).await.unwrap();
        let mut mover = arm.clone();
        let moving = tokio::spawn(async move { mover.move_to(pose(300.0, 60.0)).await });
        tokio::time::sleep(Duration::from_secs(2)).await;
        let asked = Instant::now();
        let status = lamp.status().await.unwrap();
        // At once, not behind the 8 s of move still to go.
        assert!(asked.elapsed() < config().poll_interval, "{asked:?}");
        assert!(!moving.is_finished());
        assert!(seen.pose().0.azimuth_deg < 300.0);
        assert_eq!(status.lit, Some((0, 350)));
        assert!(status.on_time_ms[0] >= 2000, "{:?}", status.on_time_ms);
        assert_eq!(status.last_fault, None);
        moving.await.unwrap().unwrap();
        assert_eq!(seen.pose().0, pose(300.0, 60.0));
        lamp.all_off().await.unwrap();
        assert_eq!(*seen.lamp.lock().unwrap(), None);
        assert_eq!(lamp.status().await.unwrap().lit, None);
    }

    #[tokio::test(start_paused = true)]
    async fn a_halt_mid_move_holds_then_resets_and_park_homes() {
        let (mut arm, _lamp, seen, wire) = open();
        arm.home().await.unwrap();
        let before = wire.lock().unwrap().len();
        let mut mover = arm.clone();
        let moving = tokio::spawn(async move { mover.move_to(pose(300.0, 60.0)).await });
        tokio::time::sleep(Duration::from_secs(1)).await;
        let asked = Instant::now();
        arm.halt().await.unwrap();
        assert_eq!(moving.await.unwrap().unwrap_err(), GrblError::Halted.into());
        let after = writes(&wire, before);
        let at = |byte: u8| after.iter().position(|(_, b)| b == &[byte]).unwrap();
        let (hold, reset) = (at(HOLD), at(RESET));
        // The hold went out when asked, then `?` until the arm was held, then the reset.
        assert_eq!(after[hold].0, asked);
        assert!(hold < reset && after[hold + 1].1 == b"?", "{after:?}");
        assert!(asked.elapsed() < Duration::from_millis(100), "{asked:?}");
        let (at, homed) = seen.pose();
        assert!(
            !homed && at.azimuth_deg > 20.0 && at.azimuth_deg < 40.0,
            "{at:?}"
        );
        let e = arm.move_to(pose(90.0, 20.0)).await.unwrap_err().to_string();
        assert!(e.contains("home the arm"), "{e}");
        arm.park().await.unwrap();
        assert_eq!(seen.pose(), (pose(0.0, 0.0), true));
    }

    /// A caller that stops waiting (a cancelled `select!`) leaves the link whole: the
    /// task finishes the move it started, and does not start one nobody waits for.
    #[tokio::test(start_paused = true)]
    async fn a_request_given_up_is_finished_whole_or_never_started() {
        let (mut arm, mut lamp, seen, wire) = open();
        arm.home().await.unwrap();
        tokio::select! {
            _ = arm.move_to(pose(90.0, 30.0)) => panic!("a 3 s move ended in 100 ms"),
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
        }
        // Queued behind the move the caller dropped, which the task saw through.
        assert_eq!(arm.pose().await.unwrap(), pose(90.0, 30.0));
        let mut mover = arm.clone();
        let moving = tokio::spawn(async move { mover.move_to(pose(300.0, 60.0)).await });
        tokio::time::sleep(Duration::from_millis(100)).await;
        tokio::select! {
            _ = arm.move_to(pose(10.0, 10.0)) => panic!("queued behind a 7 s move"),
            _ = tokio::time::sleep(Duration::from_millis(100)) => {}
        }
        moving.await.unwrap().unwrap();
        assert_eq!(arm.pose().await.unwrap(), pose(300.0, 60.0));
        lamp.set(0, 350).await.unwrap();
        lamp.all_off().await.unwrap();
        let lines: Vec<Vec<u8>> = writes(&wire, 0)
            .into_iter()
            .map(|(_, b)| b)
            .filter(|b| b.starts_with(b"G90"))
            .collect();
        assert_eq!(
            lines,
            [
                b"G90 G1 X90.000 Y30.000 F1800\n".to_vec(),
                b"G90 G1 X300.000 Y60.000 F1800\n".to_vec()
            ]
        );
        assert_eq!(seen.pose(), (pose(300.0, 60.0), true));
    }

    /// Dropping the driver mid-move resets the controller: GRBL has no watchdog, and
    /// nothing is left to stop the arm or switch the lamp off.
    #[tokio::test(start_paused = true)]
    async fn dropping_the_driver_mid_move_resets_the_controller() {
        let (mut arm, mut lamp, seen, wire) = open();
        arm.home().await.unwrap();
        lamp.set(0, 350).await.unwrap();
        tokio::select! {
            _ = arm.move_to(pose(300.0, 60.0)) => panic!("a 10 s move ended in 1 s"),
            _ = tokio::time::sleep(Duration::from_secs(1)) => {}
        }
        drop((arm, lamp));
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert_eq!(wire.lock().unwrap().last().unwrap().1, [RESET]);
        assert_eq!(*seen.lamp.lock().unwrap(), None);
        let (at, homed) = seen.pose();
        assert!(!homed && at.azimuth_deg < 60.0, "{at:?}");
    }

    #[test]
    fn errors_say_what_to_do_at_the_trait_boundary() {
        let e = DeviceError::from(GrblError::Rejected {
            line: "G90 G1 X1.000 Y2.000 F1800".into(),
            code: 9,
        });
        assert!(matches!(e, DeviceError::Refused { .. }), "{e:?}");
        assert!(
            e.to_string()
                .contains("`G90 G1 X1.000 Y2.000 F1800`: error:9 (G-code is locked out during an alarm: home ($H) or unlock ($X) first)"),
            "{e}"
        );
        let e = DeviceError::from(GrblError::Alarm {
            line: "$H".into(),
            code: 9,
        });
        assert!(matches!(e, DeviceError::Failed { .. }), "{e:?}");
        assert!(
            e.to_string()
                .contains("ALARM:9 (homing failed: no limit switch found)")
        );
        assert_eq!(
            DeviceError::from(GrblError::Timeout {
                waiting_for: "waiting for `ok` to `$H`".into(),
                timeout: Duration::from_secs(120),
            }),
            DeviceError::Timeout {
                device: "arm controller (waiting for `ok` to `$H`)".into(),
                timeout_ms: 120_000,
            }
        );
        let e = DeviceError::from(GrblError::NoBanner {
            port: "/dev/ttyUSB0".into(),
            tries: 3,
            timeout: BANNER_TIMEOUT,
        });
        assert_eq!(
            e,
            DeviceError::Timeout {
                device: "arm controller on /dev/ttyUSB0 (no GRBL banner after 3 soft resets)"
                    .into(),
                timeout_ms: 7500,
            }
        );
        let e = DeviceError::from(GrblError::Disconnected {
            port: "/dev/ttyUSB0".into(),
            reason: "EIO".into(),
        });
        assert_eq!(
            e.to_string(),
            "arm controller on /dev/ttyUSB0 is not connected: EIO"
        );
        let e = DeviceError::from(GrblError::NotHomed {
            after_alarm: Some(1),
        });
        assert!(matches!(e, DeviceError::Refused { .. }));
        assert!(
            e.to_string().contains(
                "position unknown after ALARM:1 (hard limit triggered: position lost, home again): home the arm first"
            ),
            "{e}"
        );
        let e = DeviceError::from(GrblError::Halted);
        assert!(e.to_string().contains("park the arm"), "{e}");
    }
}
