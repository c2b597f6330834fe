//! The arm driver: an arm or light ring on a GRBL 1.1 controller, over any
//! [`Transport`]. [`GrblArm`] is the positioner and [`GrblLamp`] the lamp on one of the
//! controller's outputs; both share one [`Controller`], which owns the link.
//!
//! On connecting, the driver soft-resets the controller and waits for its banner (a
//! board still booting gets three tries). Moves are refused before they are sent when
//! they break the profile's soft limits or keep-out ([`ArmLimits`]); a sent move is
//! followed by `?` polling until the controller is `Idle` at the target. An alarm, a
//! move that does not arrive in time (a stalled axis), or a report that stops short ends
//! the move with an error that says what happened. After a soft-limit alarm the position
//! is kept and the next move unlocks with `$X`; otherwise it is unknown and `park` homes
//! again. `halt` is feed hold, then
//! soft reset, which also switches GRBL's outputs, and so the lamp, off.

use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use tokio::sync::Mutex;
use tokio::time::Instant;

use super::grbl::{self, AxisMap, Line, State, Status};
use super::transport::{Connector, Transport};
use super::{DeviceError, LampPose, LightInfo, LightSource, LightStatus, Positioner};
use reflectd_core::geometry::ArmLimits;
use reflectd_core::profile::LampOutput;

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
            command_timeout: Duration::from_secs(2),
            homing_timeout: Duration::from_secs(120),
            poll_interval: Duration::from_millis(20),
        })
    }

    /// How long a move from `from` to `to` may run before the driver calls it stuck:
    /// twice its time at the feed, and a second more.
    fn move_timeout(&self, from: &LampPose, to: &LampPose) -> Duration {
        let degrees = (to.azimuth_deg - from.azimuth_deg)
            .abs()
            .max((to.zenith_deg - from.zenith_deg).abs());
        let seconds = degrees / (self.axes.feed_deg_per_min / 60.0).max(1e-3);
        Duration::from_secs_f64(2.0 * seconds + 1.0)
    }
}

/// A position the controller reports within this of the target has arrived, degrees
/// (GRBL prints three decimals).
const ARRIVED_DEG: f64 = 0.002;
/// Soft resets tried when connecting before giving up on a silent controller.
const RESET_TRIES: usize = 3;
/// How long a soft reset may take to bring the banner.
const BANNER_TIMEOUT: Duration = Duration::from_millis(1500);

/// The one owner of the link to the controller.
pub struct Controller {
    connector: Arc<dyn Connector>,
    config: GrblConfig,
    link: Option<Box<dyn Transport>>,
    /// Bytes received and not yet a whole line.
    pending: Vec<u8>,
    version: String,
    /// The controller's position is known (homed since the last reset or alarm).
    homed: bool,
    /// The last alarm, with its meaning, until the arm is homed again.
    alarm: Option<String>,
    /// In an alarm that kept the position (a soft limit): `$X` unlocks it.
    locked: bool,
    /// When the lamp was last seen switched on, and its on-time before that.
    lamp_since: Option<Instant>,
    lamp_on: Duration,
}

fn failed(message: String) -> DeviceError {
    DeviceError::Failed {
        device: "arm".into(),
        message,
    }
}

fn refused(message: String) -> DeviceError {
    DeviceError::Refused {
        device: "arm".into(),
        message,
    }
}

impl Controller {
    /// The driver for the controller `connector` reaches; it connects on first use.
    pub fn open(connector: Arc<dyn Connector>, config: GrblConfig) -> (GrblArm, GrblLamp) {
        let controller = Arc::new(Mutex::new(Controller {
            connector,
            config,
            link: None,
            pending: Vec::new(),
            version: String::new(),
            homed: false,
            alarm: None,
            locked: false,
            lamp_since: None,
            lamp_on: Duration::ZERO,
        }));
        (
            GrblArm {
                controller: controller.clone(),
            },
            GrblLamp { controller },
        )
    }

    fn disconnected(&mut self, error: std::io::Error) -> DeviceError {
        self.link = None;
        self.homed = false;
        DeviceError::Disconnected {
            device: format!("arm controller on {}", self.connector.name()),
            message: error.to_string(),
        }
    }

    async fn send(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        self.connect().await?;
        self.write(bytes).await
    }

    /// Write to the open link.
    async fn write(&mut self, bytes: &[u8]) -> Result<(), DeviceError> {
        let Some(link) = self.link.as_mut() else {
            return Err(failed("not connected".into()));
        };
        match link.send(bytes).await {
            Ok(()) => Ok(()),
            Err(e) => Err(self.disconnected(e)),
        }
    }

    /// The next line from the controller, waiting until `deadline`.
    async fn line(&mut self, deadline: Instant) -> Result<Option<Line>, DeviceError> {
        loop {
            if let Some(end) = self.pending.iter().position(|&b| b == b'\n') {
                let raw: Vec<u8> = self.pending.drain(..=end).collect();
                let text = String::from_utf8_lossy(&raw);
                if text.trim().is_empty() {
                    continue;
                }
                let line = grbl::parse_line(&text);
                if let Line::Alarm(code) = line {
                    if code == grbl::ALARM_SOFT_LIMIT {
                        self.locked = true;
                    } else {
                        self.homed = false;
                    }
                    self.alarm = Some(format!("ALARM:{code} ({})", grbl::alarm_text(code)));
                }
                return Ok(Some(line));
            }
            let Some(link) = self.link.as_mut() else {
                return Err(failed("not connected".into()));
            };
            match tokio::time::timeout_at(deadline, link.recv()).await {
                Err(_) => return Ok(None),
                Ok(Ok(bytes)) => self.pending.extend_from_slice(&bytes),
                Ok(Err(e)) => return Err(self.disconnected(e)),
            }
        }
    }

    /// Open the link if it is not, soft-reset the controller and read its banner.
    async fn connect(&mut self) -> Result<(), DeviceError> {
        if self.link.is_some() {
            return Ok(());
        }
        let link = self
            .connector
            .connect()
            .await
            .map_err(|e| DeviceError::Disconnected {
                device: format!("arm controller on {}", self.connector.name()),
                message: format!("{e}: is the controller plugged in and the path right?"),
            })?;
        self.link = Some(link);
        self.homed = false;
        for _ in 0..RESET_TRIES {
            self.pending.clear();
            self.write(&[0x18]).await?;
            let deadline = Instant::now() + BANNER_TIMEOUT;
            while let Some(line) = self.line(deadline).await? {
                if let Line::Banner(version) = line {
                    self.version = version;
                    tracing::info!(version = %self.version, "GRBL controller connected");
                    return Ok(());
                }
            }
        }
        self.link = None;
        Err(DeviceError::Timeout {
            device: format!(
                "arm controller on {} (no GRBL banner after {RESET_TRIES} soft resets)",
                self.connector.name()
            ),
            timeout_ms: BANNER_TIMEOUT.as_millis() as u64 * RESET_TRIES as u64,
        })
    }

    /// Send one line and wait for its `ok`.
    async fn command(&mut self, line: &str, timeout: Duration) -> Result<(), DeviceError> {
        self.send(format!("{line}\n").as_bytes()).await?;
        let deadline = Instant::now() + timeout;
        loop {
            match self.line(deadline).await? {
                Some(Line::Ok) => return Ok(()),
                Some(Line::Error(code)) => {
                    return Err(refused(format!(
                        "the controller refused `{line}`: error:{code} ({})",
                        grbl::error_text(code)
                    )));
                }
                Some(Line::Alarm(_)) => {
                    return Err(failed(format!(
                        "`{line}` raised {}",
                        self.alarm.clone().unwrap_or_default()
                    )));
                }
                Some(_) => {}
                None => {
                    return Err(DeviceError::Timeout {
                        device: format!("arm controller (waiting for `ok` to `{line}`)"),
                        timeout_ms: timeout.as_millis() as u64,
                    });
                }
            }
        }
    }

    /// Ask for a status report (`?`), asking again if one is lost.
    async fn status(&mut self) -> Result<Status, DeviceError> {
        for _ in 0..3 {
            self.send(b"?").await?;
            let deadline = Instant::now() + self.config.command_timeout.min(Duration::from_secs(1));
            while let Some(line) = self.line(deadline).await? {
                if let Line::Status(status) = line {
                    self.note_lamp(&status);
                    return Ok(status);
                }
            }
        }
        Err(DeviceError::Timeout {
            device: "arm controller (no status report to `?`)".into(),
            timeout_ms: 3000,
        })
    }

    fn lamp_lit(&self, status: &Status) -> bool {
        let a = status.accessories;
        match self.config.lamp_output {
            LampOutput::Flood => a.flood,
            LampOutput::Mist => a.mist,
            LampOutput::Spindle => a.spindle && status.spindle_speed > 0.0,
        }
    }

    /// Keep the lamp's on-time from what the controller reports.
    fn note_lamp(&mut self, status: &Status) {
        match (self.lamp_lit(status), self.lamp_since) {
            (true, None) => self.lamp_since = Some(Instant::now()),
            (false, Some(since)) => {
                self.lamp_on += since.elapsed();
                self.lamp_since = None;
            }
            _ => {}
        }
    }

    fn pose_of(&self, status: &Status) -> Result<LampPose, DeviceError> {
        grbl::pose_of(&self.config.axes, status, self.config.distance_m)
            .ok_or_else(|| failed("the arm's axes are not X, Y or Z".into()))
    }

    /// Poll until the controller is idle at `target`.
    async fn wait_until_at(
        &mut self,
        target: &LampPose,
        timeout: Duration,
    ) -> Result<(), DeviceError> {
        let deadline = Instant::now() + timeout;
        loop {
            let status = self.status().await?;
            let at = self.pose_of(&status)?;
            match status.state {
                State::Idle => {
                    let off = (at.azimuth_deg - target.azimuth_deg)
                        .abs()
                        .max((at.zenith_deg - target.zenith_deg).abs());
                    if off <= ARRIVED_DEG {
                        return Ok(());
                    }
                    self.homed = false;
                    return Err(failed(format!(
                        "the controller stopped at azimuth {:.3}, zenith {:.3} deg, short of azimuth {:.3}, zenith {:.3} deg",
                        at.azimuth_deg, at.zenith_deg, target.azimuth_deg, target.zenith_deg
                    )));
                }
                State::Alarm => {
                    let alarm = self.alarm.clone().unwrap_or_else(|| "an alarm".into());
                    return Err(failed(format!(
                        "the move stopped with {alarm} at azimuth {:.3}, zenith {:.3} deg",
                        at.azimuth_deg, at.zenith_deg
                    )));
                }
                State::Door => {
                    return Err(failed(
                        "the controller's safety door is open: close it and resume".into(),
                    ));
                }
                _ => {}
            }
            if Instant::now() >= deadline {
                // Stop it before saying so: a stalled axis must not lurch on later.
                self.halt().await?;
                return Err(failed(format!(
                    "the arm did not reach azimuth {:.3}, zenith {:.3} deg within {:.1} s: it reports {:?} at azimuth {:.3}, zenith {:.3} deg (a stalled axis?); it was halted and must be homed",
                    target.azimuth_deg,
                    target.zenith_deg,
                    timeout.as_secs_f64(),
                    status.state,
                    at.azimuth_deg,
                    at.zenith_deg
                )));
            }
            tokio::time::sleep(self.config.poll_interval).await;
        }
    }

    async fn home(&mut self) -> Result<(), DeviceError> {
        self.connect().await?;
        self.command("$H", self.config.homing_timeout).await?;
        (self.homed, self.locked, self.alarm) = (true, false, None);
        let park = self.config.park;
        let status = self.status().await?;
        let at = self.pose_of(&status)?;
        tracing::info!(?at, "arm homed");
        // Homing ends where the profile says it parks, or the profile is wrong.
        if (at.azimuth_deg - park.azimuth_deg).abs() > ARRIVED_DEG
            || (at.zenith_deg - park.zenith_deg).abs() > ARRIVED_DEG
        {
            self.move_to(park).await?;
        }
        Ok(())
    }

    async fn move_to(&mut self, pose: LampPose) -> Result<(), DeviceError> {
        if (pose.distance_m - self.config.distance_m).abs() > 1e-6 {
            return Err(refused(format!(
                "the arm holds the lamp {:.3} m from the centre; it cannot go to {:.3} m",
                self.config.distance_m, pose.distance_m
            )));
        }
        if let Some(problem) = self.config.limits.violation(&pose) {
            return Err(refused(problem));
        }
        if !self.homed {
            return Err(refused(match &self.alarm {
                Some(alarm) => format!("position unknown after {alarm}: home the arm first"),
                None => "not homed: home the arm before moving it".into(),
            }));
        }
        if self.locked {
            // The alarm kept the position: unlocking is enough.
            tracing::warn!(alarm = ?self.alarm, "unlocking the arm ($X)");
            self.command("$X", self.config.command_timeout).await?;
            self.locked = false;
        }
        let status = self.status().await?;
        let from = self.pose_of(&status)?;
        self.command(
            &grbl::move_line(&self.config.axes, &pose),
            self.config.command_timeout,
        )
        .await?;
        let timeout = self.config.move_timeout(&from, &pose);
        self.wait_until_at(&pose, timeout).await
    }

    async fn halt(&mut self) -> Result<(), DeviceError> {
        if self.link.is_none() {
            return Ok(());
        }
        // Feed hold decelerates without losing steps; then the reset clears the planner.
        self.send(b"!").await?;
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            let status = self.status().await?;
            if matches!(status.state, State::Hold | State::Idle | State::Alarm) {
                break;
            }
            tokio::time::sleep(self.config.poll_interval).await;
        }
        self.send(&[0x18]).await?;
        (self.homed, self.locked) = (false, false);
        let deadline = Instant::now() + BANNER_TIMEOUT;
        while let Some(line) = self.line(deadline).await? {
            if matches!(line, Line::Banner(_)) {
                return Ok(());
            }
        }
        Err(DeviceError::Timeout {
            device: "arm controller (no banner after the soft reset)".into(),
            timeout_ms: BANNER_TIMEOUT.as_millis() as u64,
        })
    }

    async fn park(&mut self) -> Result<(), DeviceError> {
        self.connect().await?;
        if self.homed {
            return self.move_to(self.config.park).await;
        }
        // Position unknown: homing is the way back, and it ends at the park pose.
        if self.status().await?.state == State::Alarm {
            tracing::warn!(alarm = ?self.alarm, "homing the arm after an alarm");
        }
        self.home().await
    }

    async fn lamp(&mut self, on: bool) -> Result<(), DeviceError> {
        let line = match (self.config.lamp_output, on) {
            (LampOutput::Flood, true) => "M8".to_string(),
            (LampOutput::Mist, true) => "M7".to_string(),
            (LampOutput::Flood | LampOutput::Mist, false) => "M9".to_string(),
            (LampOutput::Spindle, true) => format!("M3 S{}", self.config.lamp_current_ma),
            (LampOutput::Spindle, false) => "M5".to_string(),
        };
        match self.command(&line, self.config.command_timeout).await {
            // In an alarm GRBL refuses M-codes, but an alarm has switched its outputs off.
            Err(DeviceError::Refused { .. }) if !on && self.alarm.is_some() => Ok(()),
            other => other,
        }
    }
}

/// The arm, as a [`Positioner`].
pub struct GrblArm {
    controller: Arc<Mutex<Controller>>,
}

#[async_trait]
impl Positioner for GrblArm {
    async fn home(&mut self) -> Result<(), DeviceError> {
        self.controller.lock().await.home().await
    }

    async fn move_to(&mut self, pose: LampPose) -> Result<(), DeviceError> {
        self.controller.lock().await.move_to(pose).await
    }

    async fn pose(&mut self) -> Result<LampPose, DeviceError> {
        let mut c = self.controller.lock().await;
        let status = c.status().await?;
        c.pose_of(&status)
    }

    async fn park(&mut self) -> Result<(), DeviceError> {
        self.controller.lock().await.park().await
    }

    async fn halt(&mut self) -> Result<(), DeviceError> {
        self.controller.lock().await.halt().await
    }
}

/// The lamp on the controller's output, as a [`LightSource`] with one light.
pub struct GrblLamp {
    controller: Arc<Mutex<Controller>>,
}

#[async_trait]
impl LightSource for GrblLamp {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        let mut c = self.controller.lock().await;
        c.connect().await?;
        Ok(LightInfo {
            model: format!(
                "lamp on a GRBL controller ({:?} output)",
                c.config.lamp_output
            ),
            firmware: c.version.clone(),
            count: 1,
            max_current_ma: c.config.lamp_current_ma,
        })
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        let mut c = self.controller.lock().await;
        if index != 0 {
            return Err(refused(format!(
                "no light {index}: the arm carries one lamp"
            )));
        }
        if current_ma != c.config.lamp_current_ma {
            return Err(refused(format!(
                "the lamp runs at its profile current of {} mA, not {current_ma} mA",
                c.config.lamp_current_ma
            )));
        }
        c.lamp(true).await
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.controller.lock().await.lamp(false).await
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        let mut c = self.controller.lock().await;
        let status = c.status().await?;
        let running = c.lamp_since.map_or(Duration::ZERO, |s| s.elapsed());
        Ok(LightStatus {
            lit: c.lamp_lit(&status).then_some((0, c.config.lamp_current_ma)),
            on_time_ms: vec![(c.lamp_on + running).as_millis().min(u32::MAX as u128) as u32],
            last_fault: c.alarm.clone(),
        })
    }
}

impl Drop for Controller {
    /// The driver is going away: a soft reset stops any motion and switches the lamp
    /// off, since GRBL has no watchdog of its own.
    fn drop(&mut self) {
        let (Some(mut link), Ok(runtime)) =
            (self.link.take(), tokio::runtime::Handle::try_current())
        else {
            return;
        };
        runtime.spawn(async move {
            let _ = tokio::time::timeout(Duration::from_millis(200), link.send(&[0x18])).await;
        });
    }
}
