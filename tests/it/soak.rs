//! A fault soak on every device at once, seeded and on tokio's paused clock (the
//! simulated camera renders on the blocking pool, which holds the clock still meanwhile;
//! the device links share the test's one thread). Each session draws its faults from
//! its seed. On the LED rig, through the real panel driver over a simulated link:
//! corrupted, dropped and late bytes, a panel that boots slowly at every connect, its
//! port vanishing (for less than the driver waits, or for longer), a controller that
//! lights the wrong LED or the right one at the wrong current. On the arm rig, through
//! the real GRBL driver: hard-limit alarms, stalled moves, a homing that does not
//! finish, a slow boot. On both, camera frames that time out or come at the wrong
//! exposure, and an operator who pauses at some light boundaries and resumes every
//! suspension. Every session must complete with every frame of its plan on disk, each
//! bit for bit the fault-free run's (the simulated sensor's noise comes from the light
//! and the exposure), dark whenever the operator looks, every light off at the end and
//! no frame lost; a table says what happened. `soak_bounded` runs in the default tests;
//! `soak_long` (ignored) runs many more seeds with the same code:
//! `cargo test --test it soak -- --include-ignored --nocapture`.

use crate::common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reflectd::capture::{self, Capture, CaptureEvent, Control, Step, Target};
use reflectd_core::profile::Profile;
use reflectd_devices::grbl_arm::{Controller, GrblConfig};
use reflectd_devices::panel::{LinkConfig, LinkStats, WirePanel};
use reflectd_devices::sim::{SimCamera, SimRig};
use reflectd_devices::sim_grbl::{GrblFaults, GrblSimConfig};
use reflectd_devices::sim_wire::{Faults, SimPanelConnector};
use reflectd_devices::{Camera, DeviceError, LightSource, Positioner, RawFrame};
use tokio_util::sync::CancellationToken;

/// Frames this wide: the soak is about devices, not pixels.
const WIDTH: u32 = 48;

/// How long the panel driver waits for a vanished port before its command fails (and
/// the capture suspends): a "long" outage is longer.
const RECONNECT_FOR: Duration = Duration::from_secs(2);

/// How long a camera that times out keeps the capture waiting.
const CAMERA_TIMEOUT: Duration = Duration::from_secs(2);

/// A fault the camera's wrapper injects at one exposure.
#[derive(Clone, Copy, Debug)]
enum Fault {
    /// No frame: the camera times out (the capture suspends).
    CameraTimeout,
    /// The camera takes twice the exposure asked and says so (the bracket is retaken).
    WrongExposure,
    /// The panel's port vanishes for this long, less than the driver waits: the
    /// firmware's watchdog may darken the LED meanwhile (the bracket is then retaken).
    PortGone(Duration),
    /// The port vanishes for longer than the driver waits (the capture suspends).
    PortGoneLong(Duration),
}

impl Fault {
    fn kind(&self) -> &'static str {
        match self {
            Fault::CameraTimeout => "camera timeout",
            Fault::WrongExposure => "wrong exposure",
            Fault::PortGone(_) => "port gone < patience",
            Fault::PortGoneLong(_) => "port gone > patience",
        }
    }
}

/// Exposures (1-based, as the camera counts its calls) at which faults strike: at least
/// two brackets apart, so no bracket is hit more than once whichever attempt a fault
/// lands in (a bracket is taken again at most `capture::MAX_RETAKES` times), and all
/// within the plan's own exposures, so every one strikes.
fn schedule(
    rng: &mut ChaCha8Rng,
    bracket: usize,
    exposures: usize,
    mut draw: impl FnMut(&mut ChaCha8Rng) -> Fault,
) -> BTreeMap<usize, Fault> {
    let mut at = rng.random_range(1..=2 * bracket);
    let mut faults = BTreeMap::new();
    while at <= exposures {
        faults.insert(at, draw(rng));
        at += rng.random_range(2 * bracket..=6 * bracket);
    }
    faults
}

/// The simulated camera with faults at chosen exposures; it pulls the panel's plug
/// where a fault says so.
struct SoakCamera {
    inner: SimCamera,
    taken: usize,
    faults: BTreeMap<usize, Fault>,
    port: Option<Arc<SimPanelConnector>>,
    injected: BTreeMap<&'static str, usize>,
}

#[async_trait::async_trait]
impl Camera for SoakCamera {
    fn resolution(&self) -> (u32, u32) {
        self.inner.resolution()
    }

    async fn capture(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        self.taken += 1;
        let Some(fault) = self.faults.get(&self.taken).copied() else {
            return self.inner.capture(exposure_s).await;
        };
        *self.injected.entry(fault.kind()).or_default() += 1;
        match fault {
            Fault::CameraTimeout => {
                tokio::time::sleep(CAMERA_TIMEOUT).await;
                Err(DeviceError::Timeout {
                    device: "soak camera".into(),
                    timeout_ms: CAMERA_TIMEOUT.as_millis() as u64,
                })
            }
            Fault::WrongExposure => self.inner.capture(2.0 * exposure_s).await,
            Fault::PortGone(gone) | Fault::PortGoneLong(gone) => {
                let port = self
                    .port
                    .as_ref()
                    .expect("a port fault on a rig with a panel");
                port.unplug_for(gone);
                self.inner.capture(exposure_s).await
            }
        }
    }
}

/// The GRBL arm, whose `fail_home`-th homing (1-based: the plan's first, then one after
/// each resume) does not finish in time.
struct SoakArm {
    inner: reflectd_devices::grbl_arm::GrblArm,
    homes: usize,
    fail_home: Option<usize>,
    failed: usize,
}

#[async_trait::async_trait]
impl Positioner for SoakArm {
    async fn home(&mut self) -> Result<(), DeviceError> {
        self.homes += 1;
        if Some(self.homes) == self.fail_home {
            self.failed += 1;
            return Err(DeviceError::Timeout {
                device: "soak arm (homing)".into(),
                timeout_ms: 120_000,
            });
        }
        self.inner.home().await
    }
    async fn move_to(&mut self, pose: reflectd_devices::LampPose) -> Result<(), DeviceError> {
        self.inner.move_to(pose).await
    }
    async fn pose(&mut self) -> Result<reflectd_devices::LampPose, DeviceError> {
        self.inner.pose().await
    }
    async fn park(&mut self) -> Result<(), DeviceError> {
        self.inner.park().await
    }
    async fn halt(&mut self) -> Result<(), DeviceError> {
        self.inner.halt().await
    }
    async fn origin_needed(&mut self) -> Result<Option<String>, DeviceError> {
        self.inner.origin_needed().await
    }
    async fn declare_origin(&mut self) -> Result<(), DeviceError> {
        self.inner.declare_origin().await
    }
}

/// How a controller gets a `set` wrong.
#[derive(Clone, Copy, Debug)]
enum WrongSet {
    /// It lights the next LED.
    OtherLed,
    /// It lights the LED asked at half the current.
    HalfCurrent,
}

/// The panel's driver, whose chosen `set` calls (1-based) the panel gets wrong: what it
/// lights is what the camera renders and the status reports.
struct Miswired<'a> {
    inner: &'a mut dyn LightSource,
    sets: usize,
    wrong: BTreeMap<usize, WrongSet>,
    injected: BTreeMap<&'static str, usize>,
}

#[async_trait::async_trait]
impl LightSource for Miswired<'_> {
    async fn identify(&mut self) -> Result<reflectd_devices::LightInfo, DeviceError> {
        self.inner.identify().await
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        self.sets += 1;
        let (index, current_ma) = match self.wrong.get(&self.sets) {
            None => (index, current_ma),
            Some(WrongSet::OtherLed) => {
                *self.injected.entry("wrong LED").or_default() += 1;
                ((index + 1) % 16, current_ma)
            }
            Some(WrongSet::HalfCurrent) => {
                *self.injected.entry("wrong current").or_default() += 1;
                (index, current_ma / 2)
            }
        };
        self.inner.set(index, current_ma).await
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.inner.all_off().await
    }

    async fn status(&mut self) -> Result<reflectd_devices::LightStatus, DeviceError> {
        self.inner.status().await
    }
}

/// The operator: pauses at chosen light boundaries, and resumes every suspension after
/// a while, noting each reason and whether the rig was dark while it waited.
struct Operator {
    rig: SimRig,
    resume_after: Duration,
    /// Light boundaries (1-based) to pause at, and for how long.
    pauses: Vec<usize>,
    pause_for: Duration,
    boundaries: std::sync::atomic::AtomicUsize,
    reasons: Mutex<Vec<String>>,
    dark: Mutex<Vec<bool>>,
}

#[async_trait::async_trait]
impl Control for Operator {
    async fn boundary(&self) {
        let n = 1 + self
            .boundaries
            .fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        if self.pauses.contains(&n) {
            self.dark.lock().unwrap().push(self.rig.lit().is_none());
            tokio::time::sleep(self.pause_for).await;
        }
    }

    async fn suspended(&self, reason: &str) -> bool {
        self.reasons.lock().unwrap().push(reason.to_string());
        self.dark.lock().unwrap().push(self.rig.lit().is_none());
        tokio::time::sleep(self.resume_after).await;
        true
    }
}

use reflectd_devices::sim_grbl::SimGrblConnector as GrblLink;

/// What the soak does to one session, drawn from its seed.
#[derive(Clone, Debug, Default)]
struct Injection {
    link: Faults,
    grbl: GrblFaults,
    camera: BTreeMap<usize, Fault>,
    /// The arm's homing (1-based) that fails.
    fail_home: Option<usize>,
    /// The panel's `set` calls (1-based) that light the wrong thing.
    wrong_sets: BTreeMap<usize, WrongSet>,
    resume_after: Duration,
    /// Light boundaries (1-based) the operator pauses at, and for how long.
    pauses: Vec<usize>,
    pause_for: Duration,
}

/// `count` distinct numbers from 1 to `max`.
fn some_of(rng: &mut ChaCha8Rng, max: usize, count: usize) -> Vec<usize> {
    let mut picked = Vec::new();
    while picked.len() < count.min(max) {
        let n = rng.random_range(1..=max);
        if !picked.contains(&n) {
            picked.push(n);
        }
    }
    picked
}

impl Injection {
    /// No fault: the run every faulted one is compared with.
    fn none() -> Injection {
        Injection::default()
    }

    /// `lights`: the plan's lights (as many boundaries and `set` calls, at least).
    fn led(seed: u64, bracket: usize, exposures: usize, lights: usize) -> Injection {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let link = Faults {
            corrupt: rng.random_range(0.0..0.01),
            drop: rng.random_range(0.0..0.005),
            seed,
            reply_delay: Duration::from_millis(rng.random_range(0..60)),
            busy_for: Duration::from_millis(rng.random_range(0..1000)),
        };
        let wrong = rng.random_range(0..=2);
        let wrong_sets = some_of(&mut rng, lights, wrong)
            .into_iter()
            .map(|n| {
                let how = match rng.random_bool(0.5) {
                    true => WrongSet::OtherLed,
                    false => WrongSet::HalfCurrent,
                };
                (n, how)
            })
            .collect();
        let camera = schedule(&mut rng, bracket, exposures, |rng| {
            let ms = |rng: &mut ChaCha8Rng, range: std::ops::Range<u64>| {
                Duration::from_millis(rng.random_range(range))
            };
            match rng.random_range(0..4) {
                0 => Fault::CameraTimeout,
                1 => Fault::WrongExposure,
                2 => Fault::PortGone(ms(rng, 300..1500)),
                _ => Fault::PortGoneLong(ms(rng, 2500..6000)),
            }
        });
        Injection {
            link,
            grbl: GrblFaults::default(),
            camera,
            fail_home: None,
            wrong_sets,
            resume_after: Duration::from_millis(rng.random_range(0..4000)),
            pauses: {
                let pauses = rng.random_range(0..=2);
                some_of(&mut rng, lights, pauses)
            },
            pause_for: Duration::from_millis(rng.random_range(0..3000)),
        }
    }

    /// `moves`: the plan's moves; alarms and stalls strike among them (each once: a
    /// move taken again after a resume has a later number).
    fn arm(seed: u64, bracket: usize, exposures: usize, moves: usize, lights: usize) -> Injection {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xa11);
        let bits = |rng: &mut ChaCha8Rng, taken: u128, count: usize| {
            let mut mask = 0u128;
            while (mask.count_ones() as usize) < count {
                let bit = 1u128 << rng.random_range(0..moves);
                if bit & taken == 0 {
                    mask |= bit;
                }
            }
            mask
        };
        let alarms = rng.random_range(1..=3);
        let alarm_moves = bits(&mut rng, 0, alarms);
        let stalls = rng.random_range(1..=2);
        let stall_moves = bits(&mut rng, alarm_moves, stalls);
        // The homing after the first or second resume (there are at least two: an alarm
        // and a stall), where there is one.
        let fail_home = [None, Some(2), Some(3)][rng.random_range(0..3)];
        let camera = schedule(&mut rng, bracket, exposures, |rng| {
            match rng.random_range(0..2) {
                0 => Fault::CameraTimeout,
                _ => Fault::WrongExposure,
            }
        });
        Injection {
            link: Faults::default(),
            grbl: GrblFaults {
                alarm_moves,
                stall_moves,
                busy_for: Duration::from_millis(rng.random_range(0..1500)),
                reply_delay: Duration::from_millis(rng.random_range(0..20)),
                ..GrblFaults::default()
            },
            camera,
            fail_home,
            wrong_sets: BTreeMap::new(),
            resume_after: Duration::from_millis(rng.random_range(0..4000)),
            pauses: {
                let pauses = rng.random_range(0..=2);
                some_of(&mut rng, lights, pauses)
            },
            pause_for: Duration::from_millis(rng.random_range(0..3000)),
        }
    }
}

/// What one session went through.
#[derive(Debug, Default)]
struct Row {
    rig: &'static str,
    seed: u64,
    /// Frames the plan takes, and those on disk.
    planned: usize,
    on_disk: usize,
    exposures: usize,
    /// Exposures in a bracket.
    bracket: usize,
    faults: BTreeMap<&'static str, usize>,
    retakes: usize,
    suspensions: usize,
    /// Frames of the plan missing from disk, or not the fault-free run's.
    lost: usize,
    link: Option<LinkStats>,
}

/// A session's plan, its lights, exposures and moves.
fn plan_of(profile: &Profile) -> (Vec<Step>, usize, usize, usize) {
    let steps = capture::plan(profile, None);
    let count = |f: fn(&Step) -> bool| steps.iter().filter(|s| f(s)).count();
    let frames = count(|s| matches!(s, Step::Merge { .. }));
    let exposures = count(|s| matches!(s, Step::Expose { .. }));
    let moves = count(|s| matches!(s, Step::Move { .. }));
    (steps, frames, exposures, moves)
}

/// Run one session into `dir` with `inject`'s faults, through the real panel driver
/// (an LED rig) or the real GRBL driver (an arm rig).
async fn session(profile: &Profile, dir: &Path, inject: &Injection) -> Row {
    let (steps, planned, _, _) = plan_of(profile);
    let rig = SimRig::from_profile(profile).unwrap();
    let (mut port, mut panel, mut arm, mut lamp) = (None, None, None, None);
    match profile.arm {
        None => {
            let connector = Arc::new(SimPanelConnector::new(Arc::new(rig.clone()), inject.link));
            port = Some(connector.clone());
            let config = LinkConfig {
                reconnect_for: RECONNECT_FOR,
                ..LinkConfig::default()
            };
            panel = Some(WirePanel::spawn(connector, config));
        }
        Some(_) => {
            let link = GrblLink {
                host: Arc::new(rig.clone()),
                config: GrblSimConfig::from_profile(profile).unwrap(),
                faults: inject.grbl,
            };
            let (a, l) =
                Controller::open(Arc::new(link), GrblConfig::from_profile(profile).unwrap());
            let a = SoakArm {
                inner: a,
                homes: 0,
                fail_home: inject.fail_home,
                failed: 0,
            };
            (arm, lamp) = (Some(a), Some(l));
        }
    }
    let mut lights = Miswired {
        inner: match (&mut panel, &mut lamp) {
            (Some(panel), _) => panel,
            (_, Some(lamp)) => lamp,
            _ => unreachable!("a rig has a panel or an arm's lamp"),
        },
        sets: 0,
        wrong: inject.wrong_sets.clone(),
        injected: BTreeMap::new(),
    };
    let mut camera = SoakCamera {
        inner: rig.camera(),
        taken: 0,
        faults: inject.camera.clone(),
        port: port.clone(),
        injected: BTreeMap::new(),
    };
    let operator = Operator {
        rig: rig.clone(),
        resume_after: inject.resume_after,
        pauses: inject.pauses.clone(),
        pause_for: inject.pause_for,
        boundaries: Default::default(),
        reasons: Mutex::default(),
        dark: Mutex::default(),
    };
    let mut writer = common::session(profile, dir);
    let (mut retakes, mut suspended) = (0, Vec::new());
    let summary = capture::run(Capture {
        profile,
        target: Target::Object,
        steps: &steps,
        lights: &mut lights,
        positioner: arm.as_mut().map(|a| a as &mut dyn Positioner),
        camera: &mut camera,
        session: &mut writer,
        frames_out: None,
        on_event: &mut |e| match e {
            CaptureEvent::BracketRetaken { .. } => retakes += 1,
            CaptureEvent::Suspended { reason, .. } => suspended.push(reason),
            _ => {}
        },
        cancel: &CancellationToken::new(),
        control: Some(&operator),
        from_light: 0,
        dose: None,
    })
    .await;
    let summary = summary.unwrap_or_else(|e| panic!("{dir:?}: the capture failed: {e}"));
    assert_eq!(summary.frames, planned, "{dir:?}");
    // Every light off at the end, and while the operator paused or looked at a fault.
    assert_eq!(rig.lit(), None, "{dir:?}: a light was left on");
    let dark = operator.dark.lock().unwrap();
    assert!(
        dark.iter().all(|d| *d),
        "{dir:?}: lit while paused or suspended"
    );
    assert_eq!(
        dark.len(),
        inject.pauses.len() + suspended.len(),
        "{dir:?}: a pause was not reached"
    );
    // Each suspension reached the operator with its reason, and the journal has them all.
    assert_eq!(*operator.reasons.lock().unwrap(), suspended, "{dir:?}");
    let journal = std::fs::read_to_string(dir.join("journal.jsonl")).unwrap();
    let lines = |event: &str| journal.matches(&format!("\"event\":\"{event}\"")).count();
    assert_eq!(lines("bracket-retaken"), retakes, "{dir:?}");
    assert_eq!(lines("suspended"), suspended.len(), "{dir:?}");
    assert_eq!(lines("resumed"), suspended.len(), "{dir:?}");
    let mut faults = camera.injected;
    faults.extend(lights.injected);
    if let Some(arm) = &arm {
        if arm.failed > 0 {
            faults.insert("homing fails", arm.failed);
        }
    }
    if let Some((pose, homed)) = rig.lamp_pose() {
        let park = profile.arm.as_ref().unwrap().park_pose();
        assert_eq!((pose, homed), (park, true), "{dir:?}: not parked");
    }
    Row {
        rig: if profile.arm.is_some() { "arm" } else { "led" },
        planned,
        on_disk: writer.manifest().frames.len(),
        exposures: summary.exposures,
        bracket: profile.bracket.exposures.len(),
        faults,
        retakes,
        suspensions: suspended.len(),
        // The panel driver's own count of what the line did to it.
        link: panel.map(|p| p.stats()),
        ..Row::default()
    }
}

/// Frames of `planned` in `dir` that are not, bit for bit, those in `clean`.
fn lost(clean: &Path, dir: &Path, planned: usize) -> usize {
    (0..planned)
        .filter(|k| {
            let read = |d: &Path| {
                reflectd_core::store::exr_io::read_rgb(&d.join(format!("frames/light_{k:02}.exr")))
                    .ok()
                    .map(|i| i.data)
            };
            let faulted = read(dir);
            faulted.is_none() || faulted != read(clean)
        })
        .count()
}

/// Soak `seeds` sessions of each rig, print the table, and check every session.
async fn soak(seeds: std::ops::Range<u64>) {
    let dir = tempfile::tempdir().unwrap();
    let mut rows = Vec::new();
    for profile in [
        common::small_profile(WIDTH),
        common::small_arm_profile(WIDTH, "in-process"),
    ] {
        let (_, planned, exposures, moves) = plan_of(&profile);
        let bracket = profile.bracket.exposures.len();
        let name = if profile.arm.is_some() { "arm" } else { "led" };
        let clean = dir.path().join(format!("{name}-clean"));
        let row = session(&profile, &clean, &Injection::none()).await;
        assert_eq!((row.retakes, row.suspensions), (0, 0), "a fault-free run");
        for seed in seeds.clone() {
            let inject = match profile.arm {
                None => Injection::led(seed, bracket, exposures, planned),
                Some(_) => Injection::arm(seed, bracket, exposures, moves, planned),
            };
            let faulted = dir.path().join(format!("{name}-{seed}"));
            let mut row = session(&profile, &faulted, &inject).await;
            row.seed = seed;
            let (alarms, stalls) = (
                inject.grbl.alarm_moves.count_ones() as usize,
                inject.grbl.stall_moves.count_ones() as usize,
            );
            if alarms > 0 {
                row.faults.insert("arm alarm", alarms);
            }
            if stalls > 0 {
                row.faults.insert("arm stall", stalls);
            }
            row.lost = lost(&clean, &faulted, planned);
            rows.push((row, inject, clean.clone(), faulted));
        }
    }
    print_table(&rows);
    for (row, inject, clean, faulted) in &rows {
        let what = format!("{} seed {}: {row:?}", row.rig, row.seed);
        assert_eq!(row.on_disk, row.planned, "{what}");
        assert_eq!(row.lost, 0, "{what}");
        // Both ways: no frame more, none less, each the same.
        assert_eq!(common::assert_same_frames(faulted, clean), row.planned);
        assert_eq!(common::assert_same_frames(clean, faulted), row.planned);
        let n = |kind| row.faults.get(kind).copied().unwrap_or(0);
        // Every wrong light the soak chose was lit (all lie within the plan's lights).
        assert_eq!(
            n("wrong LED") + n("wrong current"),
            inject.wrong_sets.len(),
            "{what}"
        );
        // Every scheduled camera fault struck (all lie within the plan's exposures).
        assert_eq!(
            n("camera timeout")
                + n("wrong exposure")
                + n("port gone < patience")
                + n("port gone > patience"),
            inject.camera.len(),
            "{what}"
        );
        // Each wrong exposure cost a retake and each timeout a suspension; each long
        // outage at least one suspension (more where the operator resumed before the
        // port came back), each short one a retake only where the watchdog tripped.
        assert!(row.retakes >= n("wrong exposure"), "{what}");
        assert!(
            row.suspensions >= n("camera timeout") + n("port gone > patience"),
            "{what}"
        );
        if row.rig == "arm" {
            // Nothing on the arm rig depends on timing: each alarm and stall is one
            // suspension (the arm homed on resume), each wrong exposure one retake.
            assert_eq!(
                row.suspensions,
                n("camera timeout") + n("arm alarm") + n("arm stall") + n("homing fails"),
                "{what}"
            );
            assert_eq!(row.retakes, n("wrong exposure"), "{what}");
            // The chosen homing was reached.
            assert_eq!(
                n("homing fails"),
                usize::from(inject.fail_home.is_some()),
                "{what}"
            );
        }
        // A retake takes again at least the exposure that failed.
        assert!(
            row.exposures >= row.planned * row.bracket + row.retakes,
            "{what}"
        );
    }
}

fn print_table(rows: &[(Row, Injection, PathBuf, PathBuf)]) {
    let kinds = [
        "camera timeout",
        "wrong exposure",
        "port gone < patience",
        "port gone > patience",
        "arm alarm",
        "arm stall",
        "homing fails",
        "wrong LED",
        "wrong current",
    ];
    let short = [
        "timeout",
        "wrong-exp",
        "port<",
        "port>",
        "alarm",
        "stall",
        "home-fail",
        "wrong-led",
        "wrong-ma",
    ];
    let mut head = format!(
        "{:<4} {:>4} {:>6} {:>7} {:>5}",
        "rig", "seed", "frames", "on-disk", "exps"
    );
    for s in short {
        head += &format!(" {s:>9}");
    }
    head += &format!(
        " {:>7} {:>7} {:>4} | {:>8} {:>5} {:>7} {:>8} {:>7} {:>7}",
        "retakes",
        "suspend",
        "lost",
        "corrupt%",
        "drop%",
        "busy ms",
        "bad-frm",
        "retries",
        "connects"
    );
    eprintln!("{head}");
    let mut total = Row::default();
    for (row, inject, _, _) in rows {
        let mut line = format!(
            "{:<4} {:>4} {:>6} {:>7} {:>5}",
            row.rig, row.seed, row.planned, row.on_disk, row.exposures
        );
        for kind in kinds {
            let n = row.faults.get(kind).copied().unwrap_or(0);
            *total.faults.entry(kind).or_default() += n;
            line += &format!(" {n:>9}");
        }
        line += &format!(" {:>7} {:>7} {:>4}", row.retakes, row.suspensions, row.lost);
        if let Some(link) = row.link {
            line += &format!(
                " | {:>8.2} {:>5.2} {:>7} {:>8} {:>7} {:>7}",
                100.0 * inject.link.corrupt,
                100.0 * inject.link.drop,
                inject.link.busy_for.as_millis(),
                link.bad_frames,
                link.retries,
                link.reconnects
            );
        }
        eprintln!("{line}");
        total.planned += row.planned;
        total.on_disk += row.on_disk;
        total.exposures += row.exposures;
        total.retakes += row.retakes;
        total.suspensions += row.suspensions;
        total.lost += row.lost;
    }
    let mut line = format!(
        "{:<4} {:>4} {:>6} {:>7} {:>5}",
        "all",
        rows.len(),
        total.planned,
        total.on_disk,
        total.exposures
    );
    for kind in kinds {
        line += &format!(" {:>9}", total.faults.get(kind).copied().unwrap_or(0));
    }
    line += &format!(
        " {:>7} {:>7} {:>4}",
        total.retakes, total.suspensions, total.lost
    );
    eprintln!("{line}");
}

/// A few seeds of each rig: part of the default tests.
#[tokio::test(start_paused = true)]
async fn soak_bounded() {
    soak(0..5).await;
}

/// Many seeds of each rig, the same code.
#[tokio::test(start_paused = true)]
#[ignore = "long: many seeds; run with --include-ignored"]
async fn soak_long() {
    soak(0..40).await;
}
