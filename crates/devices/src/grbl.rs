//! GRBL's serial protocol (1.1), the common controller of motorised arcs, light rings and
//! small arms: the lines it sends and what they mean, the commands the driver sends as
//! types ([`Command`] lines and [`Realtime`] bytes), and the pose-to-axes map. The driver
//! that speaks it over a [`super::transport::Transport`] and the simulator that answers
//! it build on this.
//!
//! GRBL answers every line it is sent with `ok` or `error:N`; `?` (a real-time byte, no
//! newline) asks for a status report `<State|MPos:x,y,z|...>`; it reports `ALARM:N` on its
//! own (a limit hit, homing failed) and then refuses G-code (`error:9`) until `$X` or a
//! homing cycle `$H`; a soft reset (byte 0x18) restarts it, which prints its banner
//! `Grbl 1.1h ['$' for help]`.

use super::LampPose;
use reflectd_core::profile::LampOutput;

/// One line from the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum Line {
    Ok,
    Error(u8),
    Alarm(u8),
    Status(Status),
    /// The start-up banner, with GRBL's version.
    Banner(String),
    /// A `[MSG:...]` feedback message (or another bracketed report), without brackets.
    Message(String),
    /// One line of the `$$` listing: `$N=value`.
    Setting(u16, f64),
    /// Anything else (echo, help): not part of the exchange.
    Other(String),
}

/// A status report, every field GRBL 1.1 may send that the driver uses.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Status {
    pub state: State,
    /// The position, in the controller's units (degrees, for a rig mapped so), in the
    /// frame `$10` selects.
    pub position: Position,
    /// The work coordinate offset (`WCO:`, the sum of G54, G92 and tool offsets), which
    /// GRBL sends only now and then: `WPos = MPos - WCO`.
    pub wco: Option<[f64; 3]>,
    /// The spindle speed of the `FS:` field (a PWM-dimmed lamp's drive, in `$30` units).
    pub spindle_speed: f64,
    /// The outputs of the `A:` field. GRBL sends `A:` only in a report that carries the
    /// overrides (`Ov:`), and leaves it out when every output is off: without `Ov:` the
    /// report says nothing of the outputs.
    pub accessories: Option<Accessories>,
    /// The feed, rapid and spindle overrides (`Ov:`), percent.
    pub overrides: Option<[u16; 3]>,
}

/// Where a status report puts the axes: `MPos:` (machine) or `WPos:` (work) coordinates,
/// as the controller's `$10` asks.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Position {
    Machine([f64; 3]),
    Work([f64; 3]),
}

impl Position {
    /// The work position, given the last work coordinate offset the controller reported
    /// (None if a machine position has no offset to go with yet).
    pub fn work(&self, wco: Option<[f64; 3]>) -> Option<[f64; 3]> {
        match *self {
            Position::Work(w) => Some(w),
            Position::Machine(m) => wco.map(|o| [m[0] - o[0], m[1] - o[1], m[2] - o[2]]),
        }
    }
}

/// The outputs the `A:` field reports on: spindle, flood and mist coolant.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Accessories {
    pub spindle: bool,
    pub flood: bool,
    pub mist: bool,
}

/// A status report as GRBL 1.1 prints it (without the line ending): the position, then
/// `FS:`, then `WCO:` and `Ov:` (with `A:`, where an output is on) when present.
pub fn format_status(status: &Status) -> String {
    let state = match status.state {
        State::Hold => "Hold:0".to_string(),
        state => format!("{state:?}"),
    };
    let (frame, [x, y, z]) = match status.position {
        Position::Machine(p) => ("MPos", p),
        Position::Work(p) => ("WPos", p),
    };
    let mut report = format!(
        "<{state}|{frame}:{x:.3},{y:.3},{z:.3}|FS:0,{:.0}",
        status.spindle_speed
    );
    if let Some([x, y, z]) = status.wco {
        report.push_str(&format!("|WCO:{x:.3},{y:.3},{z:.3}"));
    }
    if let Some([feed, rapid, spindle]) = status.overrides {
        report.push_str(&format!("|Ov:{feed},{rapid},{spindle}"));
        let a = status.accessories.unwrap_or_default();
        if a.spindle || a.flood || a.mist {
            report.push_str("|A:");
            for (on, letter) in [(a.spindle, 'S'), (a.flood, 'F'), (a.mist, 'M')] {
                if on {
                    report.push(letter);
                }
            }
        }
    }
    report.push('>');
    report
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Idle,
    Run,
    Hold,
    Jog,
    Alarm,
    Door,
    Check,
    Home,
    Sleep,
}

/// Parse one line (without its line ending).
pub fn parse_line(line: &str) -> Line {
    let line = line.trim();
    if line == "ok" {
        return Line::Ok;
    }
    if let Some(code) = line.strip_prefix("error:") {
        return code.parse().map_or(Line::Other(line.into()), Line::Error);
    }
    if let Some(code) = line.strip_prefix("ALARM:") {
        return code.parse().map_or(Line::Other(line.into()), Line::Alarm);
    }
    if let Some(report) = line.strip_prefix('<').and_then(|l| l.strip_suffix('>')) {
        return parse_status(report).map_or(Line::Other(line.into()), Line::Status);
    }
    if let Some(rest) = line.strip_prefix("Grbl ") {
        let version = rest.split_whitespace().next().unwrap_or("").to_string();
        return Line::Banner(version);
    }
    if let Some(message) = line.strip_prefix('[').and_then(|l| l.strip_suffix(']')) {
        let message = message.strip_prefix("MSG:").unwrap_or(message);
        return Line::Message(message.into());
    }
    if let Some((number, value)) = line.strip_prefix('$').and_then(|l| l.split_once('=')) {
        // A comment after the value, as some builds print: `$110=1800.000 (x max rate)`.
        let value = value.split_whitespace().next().unwrap_or("");
        if let (Ok(number), Ok(value)) = (number.parse(), value.parse()) {
            return Line::Setting(number, value);
        }
    }
    Line::Other(line.into())
}

fn axes(values: &str) -> Option<[f64; 3]> {
    let mut out = [0.0; 3];
    let mut values = values.split(',');
    for axis in &mut out {
        *axis = values.next()?.parse().ok()?;
    }
    Some(out)
}

fn parse_status(report: &str) -> Option<Status> {
    let mut fields = report.split('|');
    // "Hold:0", "Door:1": the sub-state after the colon is not needed here.
    let state = match fields.next()?.split(':').next()? {
        "Idle" => State::Idle,
        "Run" => State::Run,
        "Hold" => State::Hold,
        "Jog" => State::Jog,
        "Alarm" => State::Alarm,
        "Door" => State::Door,
        "Check" => State::Check,
        "Home" => State::Home,
        "Sleep" => State::Sleep,
        _ => return None,
    };
    let mut position = None;
    let mut status = Status {
        state,
        position: Position::Machine([0.0; 3]),
        wco: None,
        spindle_speed: 0.0,
        accessories: None,
        overrides: None,
    };
    // Fields other than the state and position may come in any order, or not at all.
    for field in fields {
        let Some((name, value)) = field.split_once(':') else {
            continue;
        };
        match name {
            "MPos" => position = Some(Position::Machine(axes(value)?)),
            "WPos" => position = Some(Position::Work(axes(value)?)),
            "WCO" => status.wco = Some(axes(value)?),
            "FS" => status.spindle_speed = value.split(',').nth(1)?.parse().ok()?,
            "Ov" => {
                let mut percent = [0; 3];
                let mut values = value.split(',');
                for p in &mut percent {
                    *p = values.next()?.parse().ok()?;
                }
                status.overrides = Some(percent);
            }
            "A" => {
                status.accessories = Some(Accessories {
                    // `C` is a counter-clockwise spindle: lit all the same.
                    spindle: value.contains('S') || value.contains('C'),
                    flood: value.contains('F'),
                    mist: value.contains('M'),
                });
            }
            _ => {}
        }
    }
    status.position = position?;
    // With `Ov:` and no `A:`, every output is off.
    if status.overrides.is_some() && status.accessories.is_none() {
        status.accessories = Some(Accessories::default());
    }
    Some(status)
}

/// What an `error:N` means (GRBL 1.1's codes), for messages that say what to fix.
pub fn error_text(code: u8) -> &'static str {
    match code {
        1 => "a G-code word has no letter",
        2 => "a number is missing or malformed",
        3 => "unknown $ command",
        5 => "homing is not enabled in the controller's settings ($22=0)",
        8 => "a $ command needs the controller idle",
        9 => "G-code is locked out during an alarm: home ($H) or unlock ($X) first",
        15 => "the jog target exceeds the machine's travel",
        20 => "unsupported G-code",
        22 => "no feed rate set",
        _ => "see GRBL's error codes",
    }
}

/// GRBL 1.1's `$$` settings, as the driver reads them on connecting: the controller, not
/// the profile, decides how fast and how far the axes go, so the driver checks the two
/// agree and times every move from these.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Settings {
    values: std::collections::BTreeMap<u16, f64>,
}

impl Settings {
    pub fn set(&mut self, number: u16, value: f64) {
        self.values.insert(number, value);
    }

    pub fn get(&self, number: u16) -> Option<f64> {
        self.values.get(&number).copied()
    }

    /// `$10` bit 0: status reports give machine positions (`MPos`), else work ones.
    pub fn reports_machine_position(&self) -> bool {
        self.get(10).is_none_or(|mask| mask as u32 & 1 == 1)
    }

    /// `$20`: the controller's own soft limits.
    pub fn soft_limits(&self) -> Option<bool> {
        self.get(20).map(|v| v != 0.0)
    }

    /// `$22`: homing cycle enabled (the board has homing switches).
    pub fn homing(&self) -> Option<bool> {
        self.get(22).map(|v| v != 0.0)
    }

    /// An axis's setting of a per-axis group (`$110` max rate, `$120` acceleration,
    /// `$130` travel): X, Y, Z are `base`, `base + 1`, `base + 2`.
    pub fn per_axis(&self, base: u16, axis: char) -> Option<f64> {
        let offset = match axis.to_ascii_uppercase() {
            'X' => 0,
            'Y' => 1,
            'Z' => 2,
            _ => return None,
        };
        self.get(base + offset)
    }

    /// Maximum rate of each axis (`$110`-`$112`), units per minute.
    pub fn max_rates(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.get(110 + i).unwrap_or(f64::INFINITY))
    }

    /// Acceleration of each axis (`$120`-`$122`), units per second squared.
    pub fn accelerations(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.get(120 + i).unwrap_or(DEFAULT_ACCELERATION))
    }
}

/// GRBL's default acceleration, units/s² (what `$120`-`$122` are out of the box).
pub const DEFAULT_ACCELERATION: f64 = 10.0;

/// One straight move as GRBL 1.1's planner runs it from rest to rest (`planner.c`): the
/// feed is the speed along the path, capped where the path's direction would take an axis
/// past its own maximum rate; the acceleration is the largest no axis exceeds; the speed
/// then follows a trapezoid (a triangle when the move is too short to reach it).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    /// Path length, units.
    pub length: f64,
    /// Cruise speed along the path, units per second.
    pub speed: f64,
    /// Acceleration along the path, units per second squared.
    pub accel: f64,
    pub duration: std::time::Duration,
}

impl Block {
    /// Positions in units, feed and rates in units per minute, accelerations in units
    /// per second squared.
    pub fn plan(
        from: [f64; 3],
        to: [f64; 3],
        feed_per_min: f64,
        max_rate_per_min: [f64; 3],
        acceleration: [f64; 3],
    ) -> Block {
        let delta = [0, 1, 2].map(|i| to[i] - from[i]);
        let length = delta.iter().map(|d| d * d).sum::<f64>().sqrt();
        let (mut speed, mut accel) = (feed_per_min / 60.0, f64::INFINITY);
        for ((d, rate), a) in delta.iter().zip(max_rate_per_min).zip(acceleration) {
            let share = d.abs() / length.max(f64::MIN_POSITIVE);
            if share > 0.0 {
                speed = speed.min(rate / 60.0 / share);
                accel = accel.min(a / share);
            }
        }
        let (speed, accel) = (speed.max(1e-6), accel.clamp(1e-6, f64::MAX));
        let seconds = if length == 0.0 {
            0.0
        } else if length >= speed * speed / accel {
            length / speed + speed / accel
        } else {
            2.0 * (length / accel).sqrt()
        };
        Block {
            length,
            speed,
            accel,
            duration: std::time::Duration::from_secs_f64(seconds),
        }
    }

    /// The share of the path covered `t` seconds in.
    pub fn progress(&self, t: f64) -> f64 {
        let total = self.duration.as_secs_f64();
        if self.length == 0.0 || t >= total {
            return 1.0;
        }
        // The speed the move reaches: the cruise, or the top of a triangle.
        let top = self.speed.min((self.length * self.accel).sqrt());
        let ramp = top / self.accel;
        let covered = if t < ramp {
            0.5 * self.accel * t * t
        } else if t < total - ramp {
            0.5 * top * ramp + top * (t - ramp)
        } else {
            let left = total - t;
            self.length - 0.5 * self.accel * left * left
        };
        (covered / self.length).clamp(0.0, 1.0)
    }
}

/// How long [`Block::plan`]'s move takes.
pub fn move_time(
    from: [f64; 3],
    to: [f64; 3],
    feed_per_min: f64,
    max_rate_per_min: [f64; 3],
    acceleration: [f64; 3],
) -> std::time::Duration {
    Block::plan(from, to, feed_per_min, max_rate_per_min, acceleration).duration
}

/// GRBL's soft-limit alarm: the target was beyond travel, the position is kept, and `$X`
/// unlocks the controller.
pub const ALARM_SOFT_LIMIT: u8 = 2;

/// What an `ALARM:N` means.
pub fn alarm_text(code: u8) -> &'static str {
    match code {
        1 => "hard limit triggered: position lost, home again",
        2 => "soft limit: the target is outside the machine's travel (position kept)",
        3 => "reset while in motion: position lost, home again",
        6 => "homing failed: the cycle was reset",
        7 => "homing failed: the safety door opened",
        8 => "homing failed: could not pull off the limit switch",
        9 => "homing failed: no limit switch found",
        _ => "see GRBL's alarm codes",
    }
}

/// How a rig's lamp pose maps onto the controller's axes: azimuth and zenith in degrees
/// on two axes (a motorised arc on a turntable, or a light ring), as the profile's
/// `[arm.axes]` gives them.
pub type AxisMap = reflectd_core::profile::ArmAxes;

/// A line the driver sends. [`Command::to_line`] is its exact text: the simulated
/// controller and a real board read the same bytes, so change them only with both.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Command {
    /// `$H`: the homing cycle; its `ok` comes when the cycle ends.
    Home,
    /// `$X`: leave an alarm that kept the position (a soft limit), or the power-up lock.
    Unlock,
    /// `$$`: list the settings, one `$N=value` line each, then `ok`.
    ReadSettings,
    /// `G92 X.. Y..`: the lamp is where the operator says (the park pose): declare its
    /// work coordinates so. G92, not `G10 L20`, because G92 is not written to the
    /// controller's EEPROM: a reset or power cut forgets it, as the driver then must.
    DeclarePosition {
        azimuth_axis: char,
        azimuth_deg: f64,
        zenith_axis: char,
        zenith_deg: f64,
    },
    /// `G90 G1 X.. Y.. F..`: an absolute move at the feed, azimuth first.
    Move {
        azimuth_axis: char,
        azimuth_deg: f64,
        zenith_axis: char,
        zenith_deg: f64,
        feed_deg_per_min: f64,
    },
    /// `M3 S..`: the spindle output on at `speed` (a dimmable lamp's drive, in mA).
    SpindleOn { speed: u16 },
    /// `M5`: the spindle output off.
    SpindleOff,
    /// `M8`: the flood-coolant output on.
    FloodOn,
    /// `M7`: the mist-coolant output on.
    MistOn,
    /// `M9`: both coolant outputs off.
    CoolantOff,
}

impl Command {
    /// The absolute move to `pose` (its distance is the rig's, fixed).
    pub fn move_to(axes: &AxisMap, pose: &LampPose) -> Command {
        Command::Move {
            azimuth_axis: axes.azimuth,
            azimuth_deg: pose.azimuth_deg,
            zenith_axis: axes.zenith,
            zenith_deg: pose.zenith_deg,
            feed_deg_per_min: axes.feed_deg_per_min,
        }
    }

    /// Declare the lamp's pose now to be `pose` (an operator brought it there).
    pub fn declare(axes: &AxisMap, pose: &LampPose) -> Command {
        Command::DeclarePosition {
            azimuth_axis: axes.azimuth,
            azimuth_deg: pose.azimuth_deg,
            zenith_axis: axes.zenith,
            zenith_deg: pose.zenith_deg,
        }
    }

    /// Switch the lamp wired to `output` on (at `current_ma`, on a spindle output) or off.
    pub fn lamp(output: LampOutput, on: bool, current_ma: u16) -> Command {
        match (output, on) {
            (LampOutput::Flood, true) => Command::FloodOn,
            (LampOutput::Mist, true) => Command::MistOn,
            (LampOutput::Flood | LampOutput::Mist, false) => Command::CoolantOff,
            (LampOutput::Spindle, true) => Command::SpindleOn { speed: current_ma },
            (LampOutput::Spindle, false) => Command::SpindleOff,
        }
    }

    /// The line's text, without its line ending.
    pub fn to_line(&self) -> String {
        match *self {
            Command::Home => "$H".into(),
            Command::Unlock => "$X".into(),
            Command::ReadSettings => "$$".into(),
            Command::DeclarePosition {
                azimuth_axis,
                azimuth_deg,
                zenith_axis,
                zenith_deg,
            } => format!("G92 {azimuth_axis}{azimuth_deg:.3} {zenith_axis}{zenith_deg:.3}"),
            Command::Move {
                azimuth_axis,
                azimuth_deg,
                zenith_axis,
                zenith_deg,
                feed_deg_per_min,
            } => format!(
                "G90 G1 {azimuth_axis}{azimuth_deg:.3} {zenith_axis}{zenith_deg:.3} F{feed_deg_per_min:.0}"
            ),
            Command::SpindleOn { speed } => format!("M3 S{speed}"),
            Command::SpindleOff => "M5".into(),
            Command::FloodOn => "M8".into(),
            Command::MistOn => "M7".into(),
            Command::CoolantOff => "M9".into(),
        }
    }

    /// The bytes on the wire: the line and its `\n` (GRBL takes `\n` or `\r\n`).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut bytes = self.to_line().into_bytes();
        bytes.push(b'\n');
        bytes
    }
}

/// GRBL's real-time commands: single bytes it acts on the moment they arrive, even
/// mid-line and while a move or homing runs (they bypass its line buffer).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Realtime {
    /// `?`: a status report.
    StatusQuery,
    /// `!`: feed hold, a decelerating stop that keeps the position.
    FeedHold,
    /// `~`: resume after a feed hold.
    CycleStart,
    /// 0x18 (Ctrl-X): soft reset; stops at once and switches every output off.
    SoftReset,
}

impl Realtime {
    pub const fn to_byte(self) -> u8 {
        match self {
            Realtime::StatusQuery => b'?',
            Realtime::FeedHold => b'!',
            Realtime::CycleStart => b'~',
            Realtime::SoftReset => 0x18,
        }
    }
}

/// The G-code line for an absolute move to `pose` (its distance is the rig's, fixed).
pub fn move_line(axes: &AxisMap, pose: &LampPose) -> String {
    Command::move_to(axes, pose).to_line()
}

/// The pose at work position `work` (`distance_m` is the rig's).
pub fn pose_at(axes: &AxisMap, work: [f64; 3], distance_m: f64) -> Option<LampPose> {
    let axis = |letter: char| match letter.to_ascii_uppercase() {
        'X' => Some(work[0]),
        'Y' => Some(work[1]),
        'Z' => Some(work[2]),
        _ => None,
    };
    Some(LampPose {
        azimuth_deg: axis(axes.azimuth)?,
        zenith_deg: axis(axes.zenith)?,
        distance_m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_controllers_lines_parse() {
        assert_eq!(parse_line("ok\r"), Line::Ok);
        assert_eq!(parse_line("error:9"), Line::Error(9));
        assert_eq!(parse_line("ALARM:2"), Line::Alarm(2));
        assert_eq!(
            parse_line("Grbl 1.1h ['$' for help]"),
            Line::Banner("1.1h".into())
        );
        assert_eq!(
            parse_line("[MSG:'$H'|'$X' to unlock]"),
            Line::Message("'$H'|'$X' to unlock".into())
        );
        assert_eq!(parse_line("$130=360.000"), Line::Setting(130, 360.0));
        assert_eq!(parse_line("$22=0"), Line::Setting(22, 0.0));
        assert_eq!(
            parse_line("$110=1800.000 (x max rate, mm/min)"),
            Line::Setting(110, 1800.0)
        );
        // A report without `Ov:` says nothing of the outputs.
        assert_eq!(
            parse_line("<Idle|MPos:30.000,45.500,0.000|FS:0,0>"),
            Line::Status(Status {
                state: State::Idle,
                position: Position::Machine([30.0, 45.5, 0.0]),
                wco: None,
                spindle_speed: 0.0,
                accessories: None,
                overrides: None,
            })
        );
        // With `Ov:` and no `A:`, every output is off.
        let Line::Status(off) = parse_line("<Idle|WPos:1.000,2.000,3.000|FS:0,0|Ov:100,100,100>")
        else {
            panic!("not a report")
        };
        assert_eq!(off.accessories, Some(Accessories::default()));
        assert_eq!(off.position, Position::Work([1.0, 2.0, 3.0]));
        let held = Status {
            state: State::Hold,
            position: Position::Machine([-1.25, 2.0, 0.0]),
            wco: Some([-40.0, -30.0, 0.0]),
            spindle_speed: 350.0,
            accessories: Some(Accessories {
                spindle: true,
                flood: true,
                mist: false,
            }),
            overrides: Some([100, 100, 100]),
        };
        // GRBL 1.1's fields in its order, with the ones the driver does not use.
        assert_eq!(
            parse_line(
                "<Hold:0|MPos:-1.250,2.000,0.000|Bf:15,128|FS:0,350|Pn:X|WCO:-40.000,-30.000,0.000|Ov:100,100,100|A:SF>"
            ),
            Line::Status(held)
        );
        // What the simulator prints is what the driver reads.
        assert_eq!(
            format_status(&held),
            "<Hold:0|MPos:-1.250,2.000,0.000|FS:0,350|WCO:-40.000,-30.000,0.000|Ov:100,100,100|A:SF>"
        );
        assert_eq!(parse_line(&format_status(&held)), Line::Status(held));
        // WPos = MPos - WCO; a machine position waits for an offset.
        assert_eq!(held.position.work(held.wco), Some([38.75, 32.0, 0.0]));
        assert_eq!(held.position.work(None), None);
        // Malformed reports are not mistaken for positions.
        assert!(matches!(parse_line("<Idle|MPos:1,2>"), Line::Other(_)));
        assert!(matches!(parse_line("<Idle|FS:0,0>"), Line::Other(_)));
        assert!(matches!(parse_line("<Dance|MPos:1,2,3>"), Line::Other(_)));
        assert!(matches!(
            parse_line("<Idle|MPos:1,2,3|WCO:x>"),
            Line::Other(_)
        ));
        assert!(matches!(parse_line("error:x"), Line::Other(_)));
        assert!(matches!(parse_line("$N0="), Line::Other(_)));
    }

    /// GRBL's planner: a move too short to reach the feed is a triangle, a long one a
    /// trapezoid, and the feed is the speed along the path, capped by each axis's rate.
    #[test]
    fn moves_take_the_time_grbls_planner_gives_them() {
        let secs =
            |from, to, feed, rate, accel| move_time(from, to, feed, rate, accel).as_secs_f64();
        let (origin, ten) = ([0.0; 3], [10.0, 0.0, 0.0]);
        // 10 degrees at 30 deg/s with GRBL's default 10 deg/s²: it never reaches 30 deg/s
        // (that takes 45 degrees), so 2 sqrt(10 / 10) = 2 s, not 10 / 30 = 0.33 s.
        assert!((secs(origin, ten, 1800.0, [1e9; 3], [10.0; 3]) - 2.0).abs() < 1e-9);
        // 300 degrees: 3 s up and 3 s down (45 degrees each), 210 at 30 deg/s: 13 s.
        let far = [300.0, 0.0, 0.0];
        assert!((secs(origin, far, 1800.0, [1e9; 3], [10.0; 3]) - 13.0).abs() < 1e-9);
        // $110 below the feed caps it: 300 degrees at 10 deg/s, 1 s of ramps: 31 s.
        let capped = secs(origin, far, 1800.0, [600.0, 1e9, 1e9], [10.0; 3]);
        assert!((capped - 31.0).abs() < 1e-9, "{capped}");
        // Two axes together: the path is the diagonal, at the feed along it.
        let diagonal = secs(origin, [30.0, 40.0, 0.0], 1800.0, [1e9; 3], [1e6; 3]);
        assert!((diagonal - 50.0 / 30.0).abs() < 1e-3, "{diagonal}");
        assert_eq!(
            move_time(ten, ten, 1800.0, [1e9; 3], [10.0; 3]),
            std::time::Duration::ZERO
        );
    }

    #[test]
    fn settings_answer_by_axis() {
        let mut settings = Settings::default();
        for (n, v) in [
            (10, 0.0),
            (20, 1.0),
            (22, 0.0),
            (110, 900.0),
            (121, 25.0),
            (131, 80.0),
        ] {
            settings.set(n, v);
        }
        assert!(!settings.reports_machine_position());
        assert_eq!(settings.soft_limits(), Some(true));
        assert_eq!(settings.homing(), Some(false));
        assert_eq!(settings.per_axis(110, 'x'), Some(900.0));
        assert_eq!(settings.per_axis(131, 'Y'), None);
        assert_eq!(settings.per_axis(130, 'Y'), Some(80.0));
        assert_eq!(settings.per_axis(110, 'A'), None);
        assert_eq!(settings.max_rates(), [900.0, f64::INFINITY, f64::INFINITY]);
        assert_eq!(
            settings.accelerations(),
            [DEFAULT_ACCELERATION, 25.0, DEFAULT_ACCELERATION]
        );
    }

    /// The exact bytes the driver puts on the wire: what the old string-built lines were,
    /// and what GRBL and the simulated controller read.
    #[test]
    fn commands_are_these_bytes() {
        let map = AxisMap {
            azimuth: 'X',
            zenith: 'Y',
            feed_deg_per_min: 1800.0,
        };
        let pose = |azimuth_deg, zenith_deg| LampPose {
            azimuth_deg,
            zenith_deg,
            distance_m: 0.6,
        };
        let golden: [(Command, &[u8]); 14] = [
            (Command::Home, b"$H\n"),
            (Command::Unlock, b"$X\n"),
            (Command::ReadSettings, b"$$\n"),
            (
                Command::declare(&map, &pose(0.0, 0.0)),
                b"G92 X0.000 Y0.000\n",
            ),
            (
                Command::move_to(&map, &pose(112.5, 36.0)),
                b"G90 G1 X112.500 Y36.000 F1800\n",
            ),
            (
                Command::move_to(&map, &pose(-0.0004, 79.9996)),
                b"G90 G1 X-0.000 Y80.000 F1800\n",
            ),
            (
                Command::move_to(
                    &AxisMap {
                        azimuth: 'Z',
                        zenith: 'X',
                        feed_deg_per_min: 600.4,
                    },
                    &pose(330.0, 5.25),
                ),
                b"G90 G1 Z330.000 X5.250 F600\n",
            ),
            (Command::SpindleOn { speed: 350 }, b"M3 S350\n"),
            (Command::SpindleOff, b"M5\n"),
            (Command::FloodOn, b"M8\n"),
            (Command::MistOn, b"M7\n"),
            (Command::CoolantOff, b"M9\n"),
            (Command::lamp(LampOutput::Spindle, true, 700), b"M3 S700\n"),
            (Command::lamp(LampOutput::Mist, false, 700), b"M9\n"),
        ];
        for (command, bytes) in golden {
            assert_eq!(command.to_bytes(), bytes, "{command:?}");
            assert_eq!(command.to_line().as_bytes(), &bytes[..bytes.len() - 1]);
        }
        let lamp = |output, on| Command::lamp(output, on, 350).to_line();
        assert_eq!(lamp(LampOutput::Flood, true), "M8");
        assert_eq!(lamp(LampOutput::Flood, false), "M9");
        assert_eq!(lamp(LampOutput::Mist, true), "M7");
        assert_eq!(lamp(LampOutput::Spindle, false), "M5");
        assert_eq!(
            [
                Realtime::StatusQuery,
                Realtime::FeedHold,
                Realtime::CycleStart,
                Realtime::SoftReset
            ]
            .map(Realtime::to_byte),
            [b'?', b'!', b'~', 0x18]
        );
    }
}
