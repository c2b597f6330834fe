//! The LED panel driver: the firmware's wire protocol ([`reflectd_firmware::wire`]) over
//! any [`Transport`]. One task owns the link; commands reach it over a channel, so the
//! heartbeat that keeps the firmware's watchdog fed runs however long the caller takes
//! between commands (a slow camera, a long exposure).
//!
//! Each command is numbered and sent, then resent with the same number and bytes
//! (which the firmware answers without carrying it out twice) until its answer comes or
//! the retries run out. Garbage and stale answers on the line are skipped. When the link
//! fails (an adapter unplugged reads EIO) the task reopens it through its [`Connector`]
//! for up to [`LinkConfig::reconnect_for`], and the command in flight waits: the caller
//! sees a slow command, not a lost one.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use async_trait::async_trait;
use reflectd_firmware::wire::{self, Decoder, MAX_FRAME, Reply};
use reflectd_firmware::{Command, PanelStatus, Response, Sequence};
use tokio::sync::{mpsc, oneshot};
use tokio::time::{Instant, sleep, timeout_at};

use super::transport::{Connector, Transport};
use super::{DeviceError, LightInfo, LightSource, LightStatus};

/// Timing of the link. The defaults suit the firmware's 500 ms watchdog.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinkConfig {
    /// How long one attempt waits for its answer.
    pub timeout: Duration,
    /// Attempts after the first before a command fails. Many: on a line that garbles
    /// 1 % of its bytes, a Status answer (90 bytes for 16 LEDs) gets through only 40 %
    /// of the time, and 20 retries make a lost command a 1-in-50,000 event.
    pub retries: u32,
    /// Wait before the first retry; it doubles each time, up to ten times this.
    pub backoff: Duration,
    /// A heartbeat goes out when the link has been idle this long.
    pub heartbeat: Duration,
    /// How long a vanished link is waited for before commands fail.
    pub reconnect_for: Duration,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            timeout: Duration::from_millis(100),
            retries: 20,
            backoff: Duration::from_millis(10),
            heartbeat: Duration::from_millis(150),
            reconnect_for: Duration::from_secs(30),
        }
    }
}

/// What the link has been through, for the operator and the tests.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LinkStats {
    pub commands: u64,
    pub retries: u64,
    /// Frames received that failed COBS, CRC or length checks.
    pub bad_frames: u64,
    /// Times the link was opened (the first time included).
    pub reconnects: u64,
    pub heartbeats: u64,
}

struct Request {
    command: Command,
    reply: oneshot::Sender<Result<Response, DeviceError>>,
}

/// An LED panel on the other end of a link.
pub struct WirePanel {
    name: String,
    requests: mpsc::Sender<Request>,
    stats: Arc<Mutex<LinkStats>>,
    /// From the first `identify`.
    led_count: Option<usize>,
}

impl WirePanel {
    /// Start the link's task (it connects on the first command or heartbeat). Needs a
    /// tokio runtime.
    pub fn spawn(connector: Arc<dyn Connector>, config: LinkConfig) -> WirePanel {
        let (requests, rx) = mpsc::channel(8);
        let stats = Arc::new(Mutex::new(LinkStats::default()));
        let name = connector.name();
        let task = LinkTask {
            connector,
            config,
            link: None,
            decoder: Decoder::default(),
            seq: 0,
            stats: stats.clone(),
        };
        super::transport::spawn_link(&name, task.run(rx));
        WirePanel {
            name,
            requests,
            stats,
            led_count: None,
        }
    }

    pub fn stats(&self) -> LinkStats {
        *self.stats.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Send one command and wait for the panel's answer.
    pub async fn command(&self, command: Command) -> Result<Response, DeviceError> {
        let (reply, answer) = oneshot::channel();
        let gone = || DeviceError::Disconnected {
            device: self.name.clone(),
            message: "the link task has stopped".into(),
        };
        self.requests
            .send(Request { command, reply })
            .await
            .map_err(|_| gone())?;
        answer.await.map_err(|_| gone())?
    }

    /// A command that the panel answers with `Ack`.
    async fn acked(&self, command: Command) -> Result<(), DeviceError> {
        match self.command(command).await? {
            Response::Ack => Ok(()),
            other => Err(self.unexpected(other)),
        }
    }

    fn unexpected(&self, response: Response) -> DeviceError {
        match response {
            Response::Error(e) => DeviceError::Refused {
                device: self.name.clone(),
                message: e.to_string(),
            },
            other => DeviceError::Failed {
                device: self.name.clone(),
                message: format!("unexpected answer {other:?}"),
            },
        }
    }

    /// The panel's raw status (firmware types).
    pub async fn panel_status(&self) -> Result<PanelStatus, DeviceError> {
        match self.command(Command::Status).await? {
            Response::Status(status) => Ok(status),
            other => Err(self.unexpected(other)),
        }
    }

    /// Load and start a trigger sequence.
    pub async fn start_sequence(&self, sequence: Sequence) -> Result<(), DeviceError> {
        self.acked(Command::LoadSequence(sequence)).await?;
        self.acked(Command::StartSequence).await
    }

    pub async fn trigger(&self) -> Result<(), DeviceError> {
        self.acked(Command::Trigger).await
    }

    /// Stop the sequence; the triggers the panel saw.
    pub async fn stop_sequence(&self) -> Result<u16, DeviceError> {
        match self.command(Command::StopSequence).await? {
            Response::SequenceStopped { triggers, .. } => Ok(triggers),
            other => Err(self.unexpected(other)),
        }
    }

    /// Pulse the camera shutter output.
    pub async fn shutter(&self, pulse_ms: u16) -> Result<(), DeviceError> {
        self.acked(Command::Shutter { pulse_ms }).await
    }
}

#[async_trait]
impl LightSource for WirePanel {
    async fn identify(&mut self) -> Result<LightInfo, DeviceError> {
        match self.command(Command::Identify).await? {
            Response::Identity {
                firmware_version,
                limits,
            } => {
                self.led_count = Some(usize::from(limits.led_count));
                Ok(LightInfo::of_panel(
                    "reflectd LED panel",
                    firmware_version,
                    &limits,
                ))
            }
            other => Err(self.unexpected(other)),
        }
    }

    async fn set(&mut self, index: usize, current_ma: u16) -> Result<(), DeviceError> {
        let index = u8::try_from(index).map_err(|_| DeviceError::Refused {
            device: self.name.clone(),
            message: format!("no LED {index}: a panel has at most 255"),
        })?;
        self.acked(Command::SetLed { index, current_ma }).await
    }

    async fn all_off(&mut self) -> Result<(), DeviceError> {
        self.acked(Command::AllOff).await
    }

    async fn status(&mut self) -> Result<LightStatus, DeviceError> {
        let count = match self.led_count {
            Some(count) => count,
            None => self.identify().await?.count,
        };
        Ok(LightStatus::of_panel(&self.panel_status().await?, count))
    }
}

/// The task that owns the link.
struct LinkTask {
    connector: Arc<dyn Connector>,
    config: LinkConfig,
    link: Option<Box<dyn Transport>>,
    decoder: Decoder,
    seq: u8,
    stats: Arc<Mutex<LinkStats>>,
}

impl LinkTask {
    async fn run(mut self, mut requests: mpsc::Receiver<Request>) {
        loop {
            let request = tokio::select! {
                request = requests.recv() => match request {
                    Some(request) => Some(request),
                    None => break,
                },
                _ = sleep(self.config.heartbeat) => None,
            };
            match request {
                Some(Request { command, reply }) => {
                    self.count(|s| s.commands += 1);
                    let _ = reply.send(self.exchange(command).await);
                }
                // Idle: feed the watchdog (and find out early if the link has gone).
                None => {
                    self.count(|s| s.heartbeats += 1);
                    let _ = self.exchange(Command::Heartbeat).await;
                }
            }
        }
        // Every handle is gone: leave the panel dark (once; the watchdog covers the rest).
        if self.link.is_some() {
            self.config.retries = 0;
            self.config.reconnect_for = Duration::ZERO;
            let _ = self.exchange(Command::AllOff).await;
        }
    }

    fn count(&self, update: impl FnOnce(&mut LinkStats)) {
        update(&mut self.stats.lock().unwrap_or_else(|e| e.into_inner()));
    }

    /// Send `command` until its answer comes.
    async fn exchange(&mut self, command: Command) -> Result<Response, DeviceError> {
        self.seq = self.seq.wrapping_add(1);
        let seq = self.seq;
        let mut frame = [0u8; MAX_FRAME];
        let len = wire::encode_command(seq, &command, &mut frame);
        let mut attempt = 0;
        let mut down_since: Option<Instant> = None;
        loop {
            let Some(link) = self.link.as_mut() else {
                let since = *down_since.get_or_insert_with(Instant::now);
                match self.connector.connect().await {
                    Ok(link) => {
                        self.link = Some(link);
                        self.decoder = Decoder::default();
                        self.count(|s| s.reconnects += 1);
                    }
                    Err(e) if since.elapsed() >= self.config.reconnect_for => {
                        return Err(DeviceError::Disconnected {
                            device: self.connector.name(),
                            message: format!(
                                "{e}; still gone after {} s",
                                self.config.reconnect_for.as_secs_f64()
                            ),
                        });
                    }
                    Err(_) => sleep(self.config.backoff * 10).await,
                }
                continue;
            };
            if link.send(&frame[..len]).await.is_err() {
                self.link = None;
                continue;
            }
            match self.answer(seq).await {
                Answer::Got(reply) => {
                    return match *reply {
                        Reply::Response(response) => Ok(response),
                        Reply::Malformed(e) => Err(DeviceError::Failed {
                            device: self.connector.name(),
                            message: format!(
                                "the panel could not read a command ({e}): is its firmware this version?"
                            ),
                        }),
                    };
                }
                Answer::LinkFailed => {
                    self.link = None;
                    continue;
                }
                Answer::TimedOut => {}
            }
            attempt += 1;
            if attempt > self.config.retries {
                return Err(DeviceError::Timeout {
                    device: self.connector.name(),
                    timeout_ms: self.config.timeout.as_millis() as u64,
                });
            }
            self.count(|s| s.retries += 1);
            let backoff = self.config.backoff * 2u32.saturating_pow(attempt - 1);
            sleep(backoff.min(self.config.backoff * 10)).await;
        }
    }

    /// Read until the answer numbered `seq` arrives, the attempt times out, or the link
    /// fails.
    async fn answer(&mut self, seq: u8) -> Answer {
        let deadline = Instant::now() + self.config.timeout;
        let Some(link) = self.link.as_mut() else {
            return Answer::LinkFailed;
        };
        loop {
            let bytes = match timeout_at(deadline, link.recv()).await {
                Err(_) => return Answer::TimedOut,
                Ok(Err(_)) => return Answer::LinkFailed,
                Ok(Ok(bytes)) => bytes,
            };
            for b in bytes {
                let bad = match self.decoder.push(b) {
                    None => false,
                    Some(Err(_)) => true,
                    Some(Ok(payload)) => match wire::parse_reply(&payload) {
                        // The rest of this read is a stale or duplicate answer at most.
                        Ok((s, reply)) if s == seq => return Answer::Got(Box::new(reply)),
                        Ok(_) => false,
                        Err(_) => true,
                    },
                };
                if bad {
                    self.stats
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .bad_frames += 1;
                }
            }
        }
    }
}

enum Answer {
    Got(Box<Reply>),
    TimedOut,
    LinkFailed,
}
