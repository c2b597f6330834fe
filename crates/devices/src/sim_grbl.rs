//! A GRBL 1.1-compatible controller for the simulated arm: it answers the lines and
//! real-time bytes GRBL does (banner, `ok`, `error:N`, `ALARM:N`, `<...>` status reports,
//! `$$`, `$H`, `$X`, `G90`/`G91` `G0`/`G1` moves, `G92`, coolant and spindle outputs, `!`
//! `~` and soft reset), moves its axes in real time as GRBL's planner would (the feed
//! capped by each axis's maximum rate, accelerating at its acceleration), and puts the
//! lamp where the axes are, so the camera renders what the controller was really told.
//!
//! It behaves as boards in the field do: with homing enabled (`$22=1`) it starts in the
//! alarm state and `$H` homes it; with homing disabled `$H` is `error:5` and the machine
//! position is zero wherever the lamp was at power-up, until `G92` declares it; a soft
//! reset takes a moment during which it hears nothing; status reports give `MPos` or
//! `WPos` as `$10` says, with `WCO:` only every 10 or 30 reports (and at once after a
//! change) and `Ov:` with `A:` every 10 or 20 (and at once after an output changes);
//! GRBL 1.1 answers no `?` during homing (optionally it reports `Home`, as grblHAL
//! does). Faults are injected per [`GrblFaults`].

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::LampPose;
use super::grbl::{self, Accessories, Position, State, Status, format_status};
use super::transport::Transport;
use reflectd_core::profile::{ArmOrigin, LampOutput};

/// What the controller drives: the lamp's pose and its output.
pub trait ArmHost: Send + Sync + 'static {
    /// Where the lamp is now; `homed` once the controller knows where it is (a homing
    /// cycle ended, or `G92` declared it), until an alarm or a reset loses the position.
    fn set_pose(&self, pose: LampPose, homed: bool);
    /// The lamp's drive current, or None when off.
    fn set_lamp(&self, current_ma: Option<u16>);
    /// Where an operator has jogged the lamp since last asked (from a pendant wired to
    /// the controller), if anywhere: the controller's axes follow.
    fn operator_jog(&self) -> Option<LampPose> {
        None
    }
}

/// How the simulated controller is set up: which axes carry azimuth and zenith, their
/// travel (GRBL's soft limits, `$130`/`$131`), the speed and acceleration, how the arm
/// finds its origin, and which output the lamp hangs on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrblSimConfig {
    pub azimuth_axis: char,
    pub zenith_axis: char,
    pub azimuth_travel_deg: [f64; 2],
    pub zenith_travel_deg: [f64; 2],
    /// The axes' maximum rate (GRBL's `$110`-`$112`), degrees per second.
    pub speed_deg_per_s: f64,
    /// The axes' acceleration (`$120`-`$122`), degrees per second squared.
    pub accel_deg_per_s2: f64,
    /// Where homing ends (the park pose).
    pub home: LampPose,
    /// Homing switches and `$22=1` (with soft limits, `$20=1`), or neither.
    pub origin: ArmOrigin,
    /// Where the lamp is when the controller powers up (its machine position then reads
    /// zero).
    pub power_up: LampPose,
    /// `$10=0`: status reports give work positions (`WPos`), not machine ones.
    pub reports_work_position: bool,
    /// Answer `?` with `Home` during a homing cycle (grblHAL) instead of not at all
    /// (GRBL 1.1).
    pub reports_while_homing: bool,
    pub lamp_output: LampOutput,
    /// The current a relay-switched lamp draws, mA.
    pub relay_current_ma: u16,
}

impl GrblSimConfig {
    /// The controller a profile's simulated arm would have.
    pub fn from_profile(profile: &reflectd_core::profile::Profile) -> Option<GrblSimConfig> {
        let arm = profile.arm.as_ref()?;
        let reflectd_core::profile::ArmDevice::Sim {
            speed_deg_per_s,
            accel_deg_per_s2,
            ..
        } = arm.device
        else {
            return None;
        };
        let park = arm.park_pose();
        Some(GrblSimConfig {
            azimuth_axis: arm.axes.azimuth,
            zenith_axis: arm.axes.zenith,
            azimuth_travel_deg: arm.azimuth_travel_deg,
            zenith_travel_deg: arm.zenith_travel_deg,
            speed_deg_per_s,
            accel_deg_per_s2,
            home: park,
            origin: arm.origin,
            // Left off the park pose: homing, or the operator, has to bring it there.
            power_up: LampPose {
                azimuth_deg: park.azimuth_deg + 25.0,
                zenith_deg: park.zenith_deg + 20.0,
                ..park
            },
            reports_work_position: false,
            reports_while_homing: false,
            lamp_output: arm.lamp_output,
            relay_current_ma: profile.lights.drive_current_ma,
        })
    }
}

/// Faults the simulated controller can show.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct GrblFaults {
    /// Every reply is this late (a slow controller, a long USB latency).
    pub reply_delay: Duration,
    /// The board resets when the link opens (an Arduino's DTR): it hears nothing for
    /// this long, then prints its banner. Zero: its banner is already in the line when
    /// the link opens.
    pub busy_for: Duration,
    /// This axis's motor stalls on every move: it never moves, and the move never ends
    /// (the homing cycle's slow seek still finds its switch).
    pub stuck_axis: Option<char>,
    /// The n-th move (1-based) trips a hard limit halfway: `ALARM:1`, position lost.
    pub alarm_at_move: Option<usize>,
    /// As `alarm_at_move`, for every move n (1 to 128) whose bit n - 1 is set.
    pub alarm_moves: u128,
    /// On every move n (1 to 128) whose bit n - 1 is set, every axis stalls: the arm
    /// stays put and the move never ends (homing is never stalled).
    pub stall_moves: u128,
    /// The first line that starts with this is lost on the way (never heard).
    pub lose_line: Option<&'static str>,
    /// Half a second after a line that starts with this, the controller goes dead: it
    /// answers nothing more (a crashed board, a cable pulled on its side).
    pub dies_after_line: Option<&'static str>,
}

/// Whether bit n - 1 of `moves` is set, for a move n of 1 to 128.
fn nth(moves: u128, n: usize) -> bool {
    (1..=128).contains(&n) && (moves >> (n - 1)) & 1 == 1
}

/// How long a soft reset keeps the controller deaf before its banner.
const RESET_TAKES: Duration = Duration::from_millis(50);
/// GRBL's refresh counts (`config.h`): `WCO:` every 10 reports idle, 30 busy; `Ov:`
/// every 10 idle, 20 busy.
const WCO_REFRESH: [u8; 2] = [10, 30];
const OVR_REFRESH: [u8; 2] = [10, 20];

const BANNER: &str = "\r\nGrbl 1.1h ['$' for help]\r\n";
const LOCKED: &str = "[MSG:'$H'|'$X' to unlock]\r\n";

/// One motion in progress, in machine coordinates (X Y Z degrees), as GRBL's planner
/// runs it.
#[derive(Clone, Copy, Debug)]
struct Motion {
    from: [f64; 3],
    to: [f64; 3],
    started: Instant,
    block: grbl::Block,
    /// A homing cycle: `ok` is sent when it ends.
    homing: bool,
    /// Trips a hard limit halfway.
    alarm: bool,
}

/// Work the planner holds behind the motion in progress.
#[derive(Clone, Copy, Debug)]
enum Queued {
    Move([f64; 3], bool),
    /// An output change (coolant or spindle) waits for the motion before it, then says
    /// `ok`, as GRBL's synchronised M-codes do.
    Lamp(Option<u16>),
}

struct Machine {
    config: GrblSimConfig,
    faults: GrblFaults,
    state: State,
    /// Machine position.
    position: [f64; 3],
    /// Where the lamp is, less the machine position: fixed by the motors, changed by a
    /// homing cycle (the switches are where the park pose is).
    hand: [f64; 3],
    /// The G92 offset (the work coordinate offset: G54 and tool offsets are zero here).
    g92: [f64; 3],
    motion: Option<Motion>,
    queue: VecDeque<Queued>,
    /// Held by `!`: when the hold began.
    held_since: Option<Instant>,
    absolute: bool,
    feed_deg_per_min: f64,
    moves: usize,
    /// The lamp's drive current, or None.
    lamp: Option<u16>,
    /// The position is known (homed, or declared with G92) and no alarm or reset
    /// mid-move has lost it since (a soft-limit alarm keeps it).
    homed: bool,
    host: Arc<dyn ArmHost>,
    line: Vec<u8>,
    /// Status reports until the next `WCO:` and `Ov:`.
    wco_counter: u8,
    ovr_counter: u8,
    /// A `?` that came during homing, answered when the cycle ends.
    report_owed: bool,
    /// Hears nothing until then (booting, or resetting), and then prints its banner.
    deaf_until: Option<Instant>,
    lost_line: bool,
    /// When it goes dead, per [`GrblFaults::dies_after_line`].
    dies_at: Option<Instant>,
}

impl Machine {
    fn new(config: GrblSimConfig, faults: GrblFaults, host: Arc<dyn ArmHost>) -> Machine {
        let mut machine = Machine {
            config,
            faults,
            state: State::Idle,
            position: [0.0; 3],
            hand: [0.0; 3],
            g92: [0.0; 3],
            motion: None,
            queue: VecDeque::new(),
            held_since: None,
            absolute: true,
            feed_deg_per_min: config.speed_deg_per_s * 60.0,
            moves: 0,
            lamp: None,
            homed: false,
            host,
            line: Vec::new(),
            wco_counter: 0,
            ovr_counter: 1,
            report_owed: false,
            deaf_until: None,
            lost_line: false,
            dies_at: None,
        };
        // The machine position is zero wherever the lamp was; with homing switches,
        // power-up is the alarm lock until a homing cycle.
        machine.hand = machine.axes_of(&config.power_up);
        if config.origin == ArmOrigin::Homing {
            machine.state = State::Alarm;
        }
        machine.show_pose();
        machine.host.set_lamp(None);
        machine
    }

    fn axis(letter: char) -> Option<usize> {
        match letter.to_ascii_uppercase() {
            'X' => Some(0),
            'Y' => Some(1),
            'Z' => Some(2),
            _ => None,
        }
    }

    fn axes_of(&self, pose: &LampPose) -> [f64; 3] {
        let mut p = [0.0; 3];
        let c = &self.config;
        if let (Some(a), Some(z)) = (Self::axis(c.azimuth_axis), Self::axis(c.zenith_axis)) {
            p[a] = pose.azimuth_deg;
            p[z] = pose.zenith_deg;
        }
        p
    }

    /// The lamp's pose with the axes at `position` (machine coordinates).
    fn pose_at(&self, position: [f64; 3]) -> LampPose {
        let c = &self.config;
        let get = |letter| Self::axis(letter).map_or(0.0, |i| position[i] + self.hand[i]);
        LampPose {
            azimuth_deg: get(c.azimuth_axis),
            zenith_deg: get(c.zenith_axis),
            distance_m: c.home.distance_m,
        }
    }

    fn show_pose(&self) {
        self.host.set_pose(self.pose_at(self.position), self.homed);
    }

    fn travel(&self, axis: usize) -> Option<[f64; 2]> {
        let c = &self.config;
        if Self::axis(c.azimuth_axis) == Some(axis) {
            Some(c.azimuth_travel_deg)
        } else if Self::axis(c.zenith_axis) == Some(axis) {
            Some(c.zenith_travel_deg)
        } else {
            None
        }
    }

    /// The settings `$$` lists (the ones a GRBL 1.1 board prints, these rigs' values).
    fn settings(&self) -> Vec<(u16, f64)> {
        let c = &self.config;
        let homing = c.origin == ArmOrigin::Homing;
        let rate = c.speed_deg_per_s * 60.0;
        let width = |axis: usize| self.travel(axis).map_or(0.0, |[lo, hi]| hi - lo);
        vec![
            (0, 10.0),
            (1, 25.0),
            (2, 0.0),
            (3, 0.0),
            (4, 0.0),
            (5, 0.0),
            (6, 0.0),
            (10, if c.reports_work_position { 0.0 } else { 1.0 }),
            (11, 0.010),
            (12, 0.002),
            (13, 0.0),
            (20, if homing { 1.0 } else { 0.0 }),
            (21, 0.0),
            (22, if homing { 1.0 } else { 0.0 }),
            (23, 0.0),
            (24, 25.0),
            (25, 500.0),
            (26, 250.0),
            (27, 1.0),
            (30, 1000.0),
            (31, 0.0),
            (32, 0.0),
            (100, 80.0),
            (101, 80.0),
            (102, 80.0),
            (110, rate),
            (111, rate),
            (112, rate),
            (120, c.accel_deg_per_s2),
            (121, c.accel_deg_per_s2),
            (122, c.accel_deg_per_s2),
            (130, width(0)),
            (131, width(1)),
            (132, width(2)),
        ]
    }

    fn start(&mut self, to: [f64; 3], homing: bool, alarm: bool, now: Instant) {
        let rate = self.config.speed_deg_per_s * 60.0;
        let feed = if homing { rate } else { self.feed_deg_per_min };
        let accel = self.config.accel_deg_per_s2;
        self.motion = Some(Motion {
            from: self.position,
            to,
            started: now,
            block: grbl::Block::plan(self.position, to, feed, [rate; 3], [accel; 3]),
            homing,
            alarm,
        });
        self.state = if homing { State::Home } else { State::Run };
    }

    fn output(&mut self, lamp: Option<u16>) {
        if lamp != self.lamp {
            // GRBL reports an output change in the very next report.
            self.ovr_counter = 0;
        }
        self.lamp = lamp;
        self.host.set_lamp(lamp);
    }

    /// Advance the motion to `now`; the lines it produces (a homing `ok`, an alarm, the
    /// `ok` of a synchronised output) go into `out`.
    fn step(&mut self, now: Instant, out: &mut String) {
        if let Some(pose) = self.host.operator_jog() {
            // The operator's jog: the motors move the lamp, the machine position follows.
            let (to, at) = (
                self.axes_of(&pose),
                self.axes_of(&self.pose_at(self.position)),
            );
            for i in 0..3 {
                self.position[i] += to[i] - at[i];
            }
            self.show_pose();
        }
        loop {
            if let Some(m) = self.motion {
                let elapsed = match self.held_since {
                    Some(since) => since.duration_since(m.started),
                    None => now.duration_since(m.started),
                };
                let t = m.block.progress(elapsed.as_secs_f64());
                let stuck = match m.homing {
                    true => None,
                    false => self.faults.stuck_axis.and_then(Self::axis),
                };
                // Moves are carried out one at a time: `moves` numbers the one running.
                let stalled = !m.homing && nth(self.faults.stall_moves, self.moves);
                for i in 0..3 {
                    if Some(i) != stuck && !stalled {
                        // At the end, exactly the target (no rounding from the blend).
                        self.position[i] = if t >= 1.0 {
                            m.to[i]
                        } else {
                            m.from[i] + (m.to[i] - m.from[i]) * t
                        };
                    }
                }
                self.show_pose();
                if m.alarm && t >= 0.5 {
                    self.motion = None;
                    self.queue.clear();
                    self.state = State::Alarm;
                    self.homed = false;
                    self.show_pose();
                    self.output(None);
                    out.push_str("ALARM:1\r\n");
                    return;
                }
                let arrived = t >= 1.0 && !stalled && stuck.is_none_or(|i| m.from[i] == m.to[i]);
                if !arrived {
                    return;
                }
                self.motion = None;
                if m.homing {
                    self.state = State::Idle;
                    self.homed = true;
                    // The switches are where the park pose is: the lamp is there now.
                    self.hand = [0.0; 3];
                    self.show_pose();
                    if std::mem::take(&mut self.report_owed) {
                        out.push_str(&self.status());
                    }
                    out.push_str("ok\r\n");
                }
            }
            match self.queue.pop_front() {
                Some(Queued::Move(to, alarm)) => self.start(to, false, alarm, now),
                Some(Queued::Lamp(lamp)) => {
                    self.output(lamp);
                    out.push_str("ok\r\n");
                }
                None => {
                    if self.state == State::Run {
                        self.state = State::Idle;
                    }
                    return;
                }
            }
        }
    }

    /// A status report, with `WCO:` and `Ov:` (and `A:`) when GRBL would send them.
    fn status(&mut self) -> String {
        let lit = self.lamp.is_some();
        let wired = self.config.lamp_output;
        let state = if self.held_since.is_some() {
            State::Hold
        } else {
            self.state
        };
        let busy = usize::from(matches!(
            state,
            State::Home | State::Run | State::Hold | State::Jog | State::Door
        ));
        let wco = if self.wco_counter == 0 {
            self.wco_counter = WCO_REFRESH[busy] - 1;
            if self.ovr_counter == 0 {
                // Never both in one report: the overrides wait one.
                self.ovr_counter = 1;
            }
            Some(self.g92)
        } else {
            self.wco_counter -= 1;
            None
        };
        let overrides = if wco.is_none() && self.ovr_counter == 0 {
            self.ovr_counter = OVR_REFRESH[busy] - 1;
            Some([100, 100, 100])
        } else {
            self.ovr_counter = self.ovr_counter.saturating_sub(u8::from(wco.is_none()));
            None
        };
        let position = if self.config.reports_work_position {
            Position::Work([0, 1, 2].map(|i| self.position[i] - self.g92[i]))
        } else {
            Position::Machine(self.position)
        };
        let status = Status {
            state,
            position,
            wco,
            spindle_speed: match wired {
                LampOutput::Spindle => self.lamp.unwrap_or(0) as f64,
                _ => 0.0,
            },
            accessories: overrides.map(|_| Accessories {
                spindle: lit && wired == LampOutput::Spindle,
                flood: lit && wired == LampOutput::Flood,
                mist: lit && wired == LampOutput::Mist,
            }),
            overrides,
        };
        format!("{}\r\n", format_status(&status))
    }

    /// A soft reset: motion stops (position lost if it was moving), outputs off, G92
    /// forgotten; the banner comes once the controller has restarted.
    fn reset(&mut self, now: Instant, out: &mut String) {
        let moving = self.motion.is_some();
        self.motion = None;
        self.queue.clear();
        self.held_since = None;
        self.report_owed = false;
        self.output(None);
        self.line.clear();
        self.g92 = [0.0; 3];
        (self.wco_counter, self.ovr_counter) = (0, 1);
        if moving {
            self.state = State::Alarm;
            self.homed = false;
            self.show_pose();
            out.push_str("ALARM:3\r\n");
        }
        self.deaf_until = Some(now + RESET_TAKES);
    }

    /// The restart is over: the banner (and the alarm lock's message).
    fn restarted(&mut self, out: &mut String) {
        out.push_str(BANNER);
        if self.state == State::Alarm {
            out.push_str(LOCKED);
        }
    }

    fn byte(&mut self, b: u8, now: Instant, out: &mut String) {
        match b {
            b'?' => {
                self.step(now, out);
                if self.state == State::Home && !self.config.reports_while_homing {
                    self.report_owed = true;
                } else {
                    let report = self.status();
                    out.push_str(&report);
                }
            }
            b'!' => {
                // GRBL ignores a feed hold while homing.
                if self.motion.is_some_and(|m| !m.homing) && self.held_since.is_none() {
                    self.held_since = Some(now);
                }
            }
            b'~' => {
                if let (Some(since), Some(m)) = (self.held_since.take(), &mut self.motion) {
                    m.started += now.duration_since(since);
                }
            }
            0x18 => self.reset(now, out),
            b'\n' | b'\r' => {
                let line = String::from_utf8_lossy(&std::mem::take(&mut self.line)).to_string();
                let line = line.trim();
                if line.is_empty() {
                    return;
                }
                if let Some(lost) = self.faults.lose_line {
                    if !self.lost_line && line.starts_with(lost) {
                        self.lost_line = true;
                        return;
                    }
                }
                self.line_in(line, now, out);
                if self
                    .faults
                    .dies_after_line
                    .is_some_and(|dies| line.starts_with(dies))
                {
                    self.dies_at.get_or_insert(now + Duration::from_millis(500));
                }
            }
            _ => self.line.push(b),
        }
    }

    fn line_in(&mut self, line: &str, now: Instant, out: &mut String) {
        let upper = line.to_ascii_uppercase().replace(' ', "");
        match upper.as_str() {
            "$H" => {
                if self.config.origin != ArmOrigin::Homing {
                    // Homing cycle not enabled ($22=0).
                    out.push_str("error:5\r\n");
                    return;
                }
                if self.motion.is_some() {
                    out.push_str("error:8\r\n");
                    return;
                }
                self.state = State::Home;
                // The cycle runs to the switches from where the lamp really is.
                for i in 0..3 {
                    self.position[i] += self.hand[i];
                }
                self.hand = [0.0; 3];
                let home = self.axes_of(&self.config.home);
                self.start(home, true, false, now);
                return;
            }
            "$X" => {
                if self.state == State::Alarm {
                    self.state = State::Idle;
                    out.push_str("[MSG:Caution: Unlocked]\r\n");
                }
                out.push_str("ok\r\n");
                return;
            }
            "$$" => {
                for (number, value) in self.settings() {
                    if value.fract() == 0.0 && number < 100 {
                        out.push_str(&format!("${number}={value}\r\n"));
                    } else {
                        out.push_str(&format!("${number}={value:.3}\r\n"));
                    }
                }
                out.push_str("ok\r\n");
                return;
            }
            "$I" => {
                out.push_str("[VER:1.1h.20190825:reflectd-sim]\r\n[OPT:V,15,128]\r\nok\r\n");
                return;
            }
            _ if upper.starts_with('$') => {
                out.push_str("error:3\r\n");
                return;
            }
            _ => {}
        }
        if self.state == State::Alarm {
            out.push_str("error:9\r\n");
            return;
        }
        match self.gcode(&upper, now) {
            Ok(Some(reply)) => out.push_str(reply),
            Ok(None) => {}
            Err(code) => out.push_str(&format!("error:{code}\r\n")),
        }
        self.step(now, out);
    }

    /// Carry out one G-code line: Ok(Some(reply)) to answer now, Ok(None) where the
    /// answer waits for the planner (a synchronised output), or the error code.
    fn gcode(&mut self, line: &str, now: Instant) -> Result<Option<&'static str>, u8> {
        let mut words = Vec::new();
        let mut chars = line.chars().peekable();
        while let Some(letter) = chars.next() {
            let mut number = String::new();
            while let Some(&c) = chars.peek() {
                if c.is_ascii_digit() || c == '.' || c == '-' || c == '+' {
                    number.push(c);
                    chars.next();
                } else {
                    break;
                }
            }
            if !letter.is_ascii_alphabetic() {
                return Err(1);
            }
            let value: f64 = number.parse().map_err(|_| 2u8)?;
            words.push((letter, value));
        }
        // Work coordinates throughout: machine = work + the G92 offset.
        let mut target = if self.absolute {
            self.work(self.position_target())
        } else {
            [0.0; 3]
        };
        let (mut motion, mut declare, mut lamp, mut spindle_speed) = (false, false, None, None);
        let mut axes_given = [None; 3];
        for (letter, value) in words {
            match (letter, value as u32) {
                ('G', 90) => self.absolute = true,
                ('G', 91) => {
                    self.absolute = false;
                    target = [0.0; 3];
                }
                ('G', 0) | ('G', 1) | ('G', 21) => {}
                ('G', 92) if value.fract() == 0.0 => declare = true,
                ('X' | 'Y' | 'Z', _) => {
                    let axis = Self::axis(letter).ok_or(20u8)?;
                    target[axis] = value;
                    axes_given[axis] = Some(value);
                    motion = true;
                }
                ('F', _) => self.feed_deg_per_min = value,
                ('S', _) => spindle_speed = Some(value.round().clamp(0.0, 65535.0) as u16),
                ('M', 3) => lamp = Some((LampOutput::Spindle, true)),
                ('M', 5) => lamp = Some((LampOutput::Spindle, false)),
                ('M', 7) => lamp = Some((LampOutput::Mist, true)),
                ('M', 8) => lamp = Some((LampOutput::Flood, true)),
                ('M', 9) => lamp = Some((LampOutput::Flood, false)),
                _ => return Err(20),
            }
        }
        if declare {
            // G92 syncs the planner first (GRBL 1.1), then sets the offset so that the
            // position now reads as the given work coordinates.
            if self.motion.is_some() || !self.queue.is_empty() {
                return Err(8);
            }
            for (axis, value) in axes_given.iter().enumerate() {
                if let Some(v) = value {
                    self.g92[axis] = self.position[axis] - v;
                }
            }
            self.homed = true;
            self.wco_counter = 0;
            self.show_pose();
            return Ok(Some("ok\r\n"));
        }
        if motion {
            if !self.absolute {
                let base = self.work(self.position_target());
                for (t, b) in target.iter_mut().zip(base) {
                    *t += b;
                }
            }
            let target = [0, 1, 2].map(|i| target[i] + self.g92[i]);
            // GRBL's soft limits ($20=1, only with homing), in machine coordinates.
            if self.config.origin == ArmOrigin::Homing {
                for (axis, value) in target.iter().enumerate() {
                    if let Some([lo, hi]) = self.travel(axis) {
                        if !(lo..=hi).contains(value) {
                            // Everything stops, position kept.
                            self.queue.clear();
                            self.motion = None;
                            self.state = State::Alarm;
                            return Ok(Some("ALARM:2\r\n"));
                        }
                    }
                }
            }
            self.moves += 1;
            let alarm = self.faults.alarm_at_move == Some(self.moves)
                || nth(self.faults.alarm_moves, self.moves);
            if self.motion.is_none() && self.queue.is_empty() {
                self.start(target, false, alarm, now);
            } else {
                self.queue.push_back(Queued::Move(target, alarm));
            }
        }
        match lamp {
            Some((output, on)) => self.lamp_change(output, on, spindle_speed),
            None => Ok(Some("ok\r\n")),
        }
    }

    /// Work coordinates of a machine position.
    fn work(&self, machine: [f64; 3]) -> [f64; 3] {
        [0, 1, 2].map(|i| machine[i] - self.g92[i])
    }

    /// Where the planner will be once its queue is done (machine coordinates).
    fn position_target(&self) -> [f64; 3] {
        self.queue
            .iter()
            .rev()
            .find_map(|q| match q {
                Queued::Move(to, _) => Some(*to),
                Queued::Lamp(_) => None,
            })
            .or(self.motion.map(|m| m.to))
            .unwrap_or(self.position)
    }

    /// Switch an output: the lamp follows only the output it is wired to.
    fn lamp_change(
        &mut self,
        output: LampOutput,
        on: bool,
        speed: Option<u16>,
    ) -> Result<Option<&'static str>, u8> {
        let wired = self.config.lamp_output;
        // M9 turns off both coolant outputs.
        let affects =
            output == wired || (output == LampOutput::Flood && wired == LampOutput::Mist && !on);
        let lamp = match (on, output) {
            (false, _) => None,
            (true, LampOutput::Spindle) => Some(speed.unwrap_or(0)).filter(|s| *s > 0),
            (true, _) => Some(self.config.relay_current_ma),
        };
        if !affects {
            return Ok(Some("ok\r\n"));
        }
        if self.motion.is_none() && self.queue.is_empty() {
            self.output(lamp);
            Ok(Some("ok\r\n"))
        } else {
            self.queue.push_back(Queued::Lamp(lamp));
            Ok(None)
        }
    }
}

/// Opens in-memory links to a simulated controller, each served by [`serve`] from
/// power-up (as a board its port's DTR resets starts afresh with each connection).
pub struct SimGrblConnector {
    pub host: Arc<dyn ArmHost>,
    pub config: GrblSimConfig,
    pub faults: GrblFaults,
}

#[async_trait::async_trait]
impl super::transport::Connector for SimGrblConnector {
    fn name(&self) -> String {
        "simulated GRBL".into()
    }

    async fn connect(&self) -> std::io::Result<Box<dyn Transport>> {
        let (host, device) = super::transport::PipeTransport::pair();
        tokio::spawn(serve(device, self.host.clone(), self.config, self.faults));
        Ok(Box::new(host))
    }
}

/// Serve the controller on `transport` until the link closes.
pub async fn serve(
    mut transport: impl Transport,
    host: Arc<dyn ArmHost>,
    config: GrblSimConfig,
    faults: GrblFaults,
) {
    let mut machine = Machine::new(config, faults, host);
    let mut out = String::new();
    if faults.busy_for.is_zero() {
        // Its banner is in the line before anyone asks.
        machine.restarted(&mut out);
    } else {
        machine.deaf_until = Some(Instant::now() + faults.busy_for);
    }
    loop {
        let dead = machine.dies_at.is_some_and(|t| Instant::now() >= t);
        if !out.is_empty() && !dead {
            if !faults.reply_delay.is_zero() {
                tokio::time::sleep(faults.reply_delay).await;
            }
            if transport.send(out.as_bytes()).await.is_err() {
                break;
            }
        }
        out.clear();
        let bytes = tokio::select! {
            bytes = transport.recv() => match bytes {
                Ok(bytes) => bytes,
                Err(_) => break,
            },
            _ = tokio::time::sleep(Duration::from_millis(5)) => {
                let now = Instant::now();
                if machine.deaf_until.is_some_and(|t| now >= t) {
                    machine.deaf_until = None;
                    machine.restarted(&mut out);
                }
                machine.step(now, &mut out);
                continue;
            }
        };
        let now = Instant::now();
        if machine.deaf_until.is_some_and(|t| now < t) || dead {
            continue;
        }
        for b in bytes {
            machine.byte(b, now, &mut out);
        }
    }
    // The link is gone. Like a real GRBL board, the controller keeps its outputs as they
    // are: GRBL has no host watchdog (see `rig-profiles/arm-halogen.toml`).
}
