//! A GRBL 1.1-compatible controller for the simulated arm: it answers the lines and
//! real-time bytes GRBL does (banner, `ok`, `error:N`, `ALARM:N`, `<...>` status reports,
//! `$H`, `$X`, `G90`/`G91` `G0`/`G1` moves, coolant and spindle outputs, `!` `~` and
//! soft reset), moves its axes in real time at the arm's speed, and puts the lamp where
//! the axes are, so the camera renders what the controller was really told. Faults are
//! injected per [`GrblFaults`]. It starts in the alarm state, as GRBL with homing
//! enabled does after power-up.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::Duration;

use tokio::time::Instant;

use super::LampPose;
use super::grbl::{Accessories, State, Status, format_status};
use super::transport::Transport;
use reflectd_core::profile::LampOutput;

/// What the controller drives: the lamp's pose and its output.
pub trait ArmHost: Send + Sync + 'static {
    /// Where the lamp is now; `homed` after a homing cycle ends, until an alarm or a
    /// reset loses the position.
    fn set_pose(&self, pose: LampPose, homed: bool);
    /// The lamp's drive current, or None when off.
    fn set_lamp(&self, current_ma: Option<u16>);
}

/// How the simulated controller is set up: which axes carry azimuth and zenith, their
/// travel (GRBL's soft limits, `$130`/`$131`), the speed, where homing ends, and which
/// output the lamp hangs on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GrblSimConfig {
    pub azimuth_axis: char,
    pub zenith_axis: char,
    pub azimuth_travel_deg: [f64; 2],
    pub zenith_travel_deg: [f64; 2],
    /// The axes' maximum rate (GRBL's `$110`), degrees per second.
    pub speed_deg_per_s: f64,
    pub home: LampPose,
    pub lamp_output: LampOutput,
    /// The current a relay-switched lamp draws, mA.
    pub relay_current_ma: u16,
}

impl GrblSimConfig {
    /// The controller a profile's simulated arm would have.
    pub fn from_profile(profile: &reflectd_core::profile::Profile) -> Option<GrblSimConfig> {
        let arm = profile.arm.as_ref()?;
        let reflectd_core::profile::ArmDevice::Sim {
            speed_deg_per_s, ..
        } = arm.device
        else {
            return None;
        };
        Some(GrblSimConfig {
            azimuth_axis: arm.axes.azimuth,
            zenith_axis: arm.axes.zenith,
            azimuth_travel_deg: arm.azimuth_travel_deg,
            zenith_travel_deg: arm.zenith_travel_deg,
            speed_deg_per_s,
            home: arm.park_pose(),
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
    /// After the link opens the controller hears nothing for this long (still booting).
    pub busy_for: Duration,
    /// This axis's motor is stalled: it never moves, and the move never ends.
    pub stuck_axis: Option<char>,
    /// The n-th move (1-based) trips a hard limit halfway: `ALARM:1`, position lost.
    pub alarm_at_move: Option<usize>,
    /// As `alarm_at_move`, for every move n (1 to 128) whose bit n - 1 is set.
    pub alarm_moves: u128,
    /// On every move n (1 to 128) whose bit n - 1 is set, every axis stalls: the arm
    /// stays put and the move never ends (homing is never stalled).
    pub stall_moves: u128,
}

/// Whether bit n - 1 of `moves` is set, for a move n of 1 to 128.
fn nth(moves: u128, n: usize) -> bool {
    (1..=128).contains(&n) && (moves >> (n - 1)) & 1 == 1
}

const BANNER: &str = "\r\nGrbl 1.1h ['$' for help]\r\n";
const LOCKED: &str = "[MSG:'$H'|'$X' to unlock]\r\n";

/// One motion in progress: from, to, when it started, how long it takes (machine
/// coordinates, X Y Z degrees).
#[derive(Clone, Copy, Debug)]
struct Motion {
    from: [f64; 3],
    to: [f64; 3],
    started: Instant,
    duration: Duration,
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
    position: [f64; 3],
    motion: Option<Motion>,
    queue: VecDeque<Queued>,
    /// Held by `!`: when the hold began.
    held_since: Option<Instant>,
    absolute: bool,
    feed_deg_per_min: f64,
    moves: usize,
    /// The lamp's drive current, or None.
    lamp: Option<u16>,
    /// A homing cycle has ended and no alarm or reset mid-move has lost the position
    /// since (a soft-limit alarm keeps it).
    homed: bool,
    host: Arc<dyn ArmHost>,
    line: Vec<u8>,
}

impl Machine {
    fn axis(letter: char) -> Option<usize> {
        match letter.to_ascii_uppercase() {
            'X' => Some(0),
            'Y' => Some(1),
            'Z' => Some(2),
            _ => None,
        }
    }

    fn home_position(&self) -> [f64; 3] {
        let mut p = [0.0; 3];
        let c = &self.config;
        if let (Some(a), Some(z)) = (Self::axis(c.azimuth_axis), Self::axis(c.zenith_axis)) {
            p[a] = c.home.azimuth_deg;
            p[z] = c.home.zenith_deg;
        }
        p
    }

    fn pose_at(&self, position: [f64; 3]) -> LampPose {
        let c = &self.config;
        let get = |letter| Self::axis(letter).map_or(0.0, |i| position[i]);
        LampPose {
            azimuth_deg: get(c.azimuth_axis),
            zenith_deg: get(c.zenith_axis),
            distance_m: c.home.distance_m,
        }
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

    fn start(&mut self, to: [f64; 3], homing: bool, alarm: bool, now: Instant) {
        let degrees = (0..3)
            .map(|i| (to[i] - self.position[i]).abs())
            .fold(0.0, f64::max);
        let rate = if homing {
            self.config.speed_deg_per_s
        } else {
            (self.feed_deg_per_min / 60.0).min(self.config.speed_deg_per_s)
        };
        self.motion = Some(Motion {
            from: self.position,
            to,
            started: now,
            duration: Duration::from_secs_f64(degrees / rate.max(1e-3)),
            homing,
            alarm,
        });
        self.state = if homing { State::Home } else { State::Run };
    }

    fn output(&mut self, lamp: Option<u16>) {
        self.lamp = lamp;
        self.host.set_lamp(lamp);
    }

    /// Advance the motion to `now`; the lines it produces (a homing `ok`, an alarm, the
    /// `ok` of a synchronised output) go into `out`.
    fn step(&mut self, now: Instant, out: &mut String) {
        loop {
            if let Some(m) = self.motion {
                let elapsed = match self.held_since {
                    Some(since) => since.duration_since(m.started),
                    None => now.duration_since(m.started),
                };
                let t = if m.duration.is_zero() {
                    1.0
                } else {
                    (elapsed.as_secs_f64() / m.duration.as_secs_f64()).min(1.0)
                };
                let stuck = self.faults.stuck_axis.and_then(Self::axis);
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
                self.host.set_pose(self.pose_at(self.position), self.homed);
                if m.alarm && t >= 0.5 {
                    self.motion = None;
                    self.queue.clear();
                    self.state = State::Alarm;
                    self.homed = false;
                    self.host.set_pose(self.pose_at(self.position), false);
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
                    self.host.set_pose(self.pose_at(self.position), true);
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

    fn status(&self) -> String {
        let lit = self.lamp.is_some();
        let wired = self.config.lamp_output;
        let accessories = Accessories {
            spindle: lit && wired == LampOutput::Spindle,
            flood: lit && wired == LampOutput::Flood,
            mist: lit && wired == LampOutput::Mist,
        };
        let spindle_speed = match wired {
            LampOutput::Spindle => self.lamp.unwrap_or(0) as f64,
            _ => 0.0,
        };
        let state = if self.held_since.is_some() {
            State::Hold
        } else {
            self.state
        };
        let status = Status {
            state,
            machine: self.position,
            spindle_speed,
            accessories,
        };
        format!("{}\r\n", format_status(&status))
    }

    /// A soft reset: motion stops (position lost if it was moving), outputs off, banner.
    fn reset(&mut self, out: &mut String) {
        let moving = self.motion.is_some();
        self.motion = None;
        self.queue.clear();
        self.held_since = None;
        self.output(None);
        self.line.clear();
        if moving {
            self.state = State::Alarm;
            self.homed = false;
            self.host.set_pose(self.pose_at(self.position), false);
            out.push_str("ALARM:3\r\n");
        }
        out.push_str(BANNER);
        if self.state == State::Alarm {
            out.push_str(LOCKED);
        }
    }

    fn byte(&mut self, b: u8, now: Instant, out: &mut String) {
        match b {
            b'?' => {
                self.step(now, out);
                out.push_str(&self.status());
            }
            b'!' => {
                if self.motion.is_some() && self.held_since.is_none() {
                    self.held_since = Some(now);
                }
            }
            b'~' => {
                if let (Some(since), Some(m)) = (self.held_since.take(), &mut self.motion) {
                    m.started += now.duration_since(since);
                }
            }
            0x18 => self.reset(out),
            b'\n' | b'\r' => {
                let line = String::from_utf8_lossy(&std::mem::take(&mut self.line)).to_string();
                if !line.trim().is_empty() {
                    self.line_in(line.trim(), now, out);
                }
            }
            _ => self.line.push(b),
        }
    }

    fn line_in(&mut self, line: &str, now: Instant, out: &mut String) {
        let upper = line.to_ascii_uppercase().replace(' ', "");
        match upper.as_str() {
            "$H" => {
                if self.motion.is_some() {
                    out.push_str("error:8\r\n");
                    return;
                }
                self.state = State::Home;
                let home = self.home_position();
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
        let mut target = if self.absolute {
            self.position_target()
        } else {
            [0.0; 3]
        };
        let (mut motion, mut lamp, mut spindle_speed) = (false, None, None);
        // M-codes: which output, on or off.
        for (letter, value) in words {
            match (letter, value as u32) {
                ('G', 90) => self.absolute = true,
                ('G', 91) => {
                    self.absolute = false;
                    target = [0.0; 3];
                }
                ('G', 0) | ('G', 1) => {}
                ('G', 21) => {}
                ('X' | 'Y' | 'Z', _) => {
                    let axis = Self::axis(letter).ok_or(20u8)?;
                    target[axis] = value;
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
        if motion {
            if !self.absolute {
                let base = self.position_target();
                for (t, b) in target.iter_mut().zip(base) {
                    *t += b;
                }
            }
            for (axis, value) in target.iter().enumerate() {
                if let Some([lo, hi]) = self.travel(axis) {
                    if !(lo..=hi).contains(value) {
                        // GRBL's soft limit: everything stops, position kept.
                        self.queue.clear();
                        self.motion = None;
                        self.state = State::Alarm;
                        return Ok(Some("ALARM:2\r\n"));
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

    /// Where the planner will be once its queue is done.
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

/// Serve the controller on `transport` until the link closes.
pub async fn serve(
    mut transport: impl Transport,
    host: Arc<dyn ArmHost>,
    config: GrblSimConfig,
    faults: GrblFaults,
) {
    let mut machine = Machine {
        config,
        faults,
        state: State::Alarm,
        position: [0.0; 3],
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
    };
    machine.position = machine.home_position();
    machine
        .host
        .set_pose(machine.pose_at(machine.position), false);
    machine.host.set_lamp(None);
    let deaf_until = Instant::now() + faults.busy_for;
    let mut out = String::new();
    if faults.busy_for.is_zero() {
        machine.reset(&mut out);
    }
    loop {
        if !out.is_empty() {
            if !faults.reply_delay.is_zero() {
                tokio::time::sleep(faults.reply_delay).await;
            }
            if transport.send(out.as_bytes()).await.is_err() {
                break;
            }
            out.clear();
        }
        let bytes = tokio::select! {
            bytes = transport.recv() => match bytes {
                Ok(bytes) => bytes,
                Err(_) => break,
            },
            _ = tokio::time::sleep(Duration::from_millis(5)) => {
                machine.step(Instant::now(), &mut out);
                continue;
            }
        };
        let now = Instant::now();
        if now < deaf_until {
            continue;
        }
        for b in bytes {
            machine.byte(b, now, &mut out);
        }
    }
    // The link is gone. Like a real GRBL board, the controller keeps its outputs as they
    // are: GRBL has no host watchdog (see `rig-profiles/arm-halogen.toml`).
}
