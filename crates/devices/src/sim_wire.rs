//! The simulated panel's end of a link: the firmware's own [`Link`] and state machine
//! behind a [`Transport`], with faults injected on the bytes, so the real driver
//! ([`super::panel::WirePanel`]) is tested against the real firmware logic.

use std::sync::{Arc, Mutex};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use reflectd_firmware::Panel;
use reflectd_firmware::wire::{Link, MAX_FRAME};
use tokio::time::Instant;

use super::transport::Transport;

/// Faults on a simulated link, each per byte, in both directions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Faults {
    /// Probability that a byte is replaced by a random one.
    pub corrupt: f64,
    /// Probability that a byte is lost.
    pub drop: f64,
    pub seed: u64,
    /// Every answer is this late (a slow board, a long USB latency).
    pub reply_delay: std::time::Duration,
    /// After the link opens the panel hears nothing for this long (still booting).
    pub busy_for: std::time::Duration,
}

/// What a wire link drives: a firmware panel and the clock it runs on.
pub trait PanelHost: Send + Sync + 'static {
    /// Run `f` on the panel, with its clock's time now (milliseconds).
    fn with_panel(&self, f: &mut dyn FnMut(&mut Panel, u64));
}

/// A panel with its own clock: milliseconds since `start` (tokio time, so paused time
/// in tests runs it deterministically).
pub struct ClockedPanel {
    pub panel: Panel,
    pub start: Instant,
}

impl ClockedPanel {
    pub fn new(panel: Panel) -> Arc<Mutex<ClockedPanel>> {
        Arc::new(Mutex::new(ClockedPanel {
            panel,
            start: Instant::now(),
        }))
    }

    pub fn now_ms(&self) -> u64 {
        self.start.elapsed().as_millis() as u64
    }
}

impl PanelHost for Mutex<ClockedPanel> {
    fn with_panel(&self, f: &mut dyn FnMut(&mut Panel, u64)) {
        let mut p = self.lock().unwrap_or_else(|e| e.into_inner());
        let now = p.now_ms();
        f(&mut p.panel, now);
    }
}

/// Serve `panel` on `transport` until the link closes. The panel's timer runs between
/// bytes too: its watchdog acts while the host is silent.
pub async fn serve(mut transport: impl Transport, panel: Arc<dyn PanelHost>, faults: Faults) {
    let mut link = Link::default();
    let mut rng = ChaCha8Rng::seed_from_u64(faults.seed);
    let mut out = [0u8; MAX_FRAME];
    let deaf_until = Instant::now() + faults.busy_for;
    loop {
        let bytes = tokio::select! {
            bytes = transport.recv() => match bytes {
                Ok(bytes) => bytes,
                Err(_) => return,
            },
            // The board's timer: deadlines apply even with no bytes arriving.
            _ = tokio::time::sleep(std::time::Duration::from_millis(10)) => {
                panel.with_panel(&mut |p, now| p.tick(now));
                continue;
            }
        };
        if Instant::now() < deaf_until {
            continue;
        }
        let mut replies = Vec::new();
        let received = damage(&bytes, &faults, &mut rng);
        panel.with_panel(&mut |p, now| {
            for &b in &received {
                if let Some(n) = link.receive(p, b, now, &mut out) {
                    replies.extend_from_slice(&out[..n]);
                }
            }
        });
        if !replies.is_empty() {
            if !faults.reply_delay.is_zero() {
                tokio::time::sleep(faults.reply_delay).await;
            }
            let replies = damage(&replies, &faults, &mut rng);
            if transport.send(&replies).await.is_err() {
                return;
            }
        }
    }
}

/// The bytes as a faulty line delivers them.
fn damage(bytes: &[u8], faults: &Faults, rng: &mut ChaCha8Rng) -> Vec<u8> {
    if faults.corrupt == 0.0 && faults.drop == 0.0 {
        return bytes.to_vec();
    }
    let mut out = Vec::with_capacity(bytes.len());
    for &b in bytes {
        if rng.random_bool(faults.drop) {
            continue;
        }
        out.push(if rng.random_bool(faults.corrupt) {
            rng.random()
        } else {
            b
        });
    }
    out
}

/// Opens in-memory links to a simulated panel, each served by [`serve`]; can pull the
/// plug (the link fails, and reopening fails until a given time) as an unplugged USB
/// adapter would.
pub struct SimPanelConnector {
    pub panel: Arc<dyn PanelHost>,
    pub faults: Faults,
    state: Mutex<PlugState>,
}

#[derive(Default)]
struct PlugState {
    server: Option<tokio::task::JoinHandle<()>>,
    gone_until: Option<Instant>,
    connects: u64,
}

impl SimPanelConnector {
    pub fn new(panel: Arc<dyn PanelHost>, faults: Faults) -> SimPanelConnector {
        SimPanelConnector {
            panel,
            faults,
            state: Mutex::new(PlugState::default()),
        }
    }

    /// Break the open link now; the port comes back after `gone`.
    pub fn unplug_for(&self, gone: std::time::Duration) {
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(server) = state.server.take() {
            server.abort();
        }
        state.gone_until = Some(Instant::now() + gone);
    }
}

#[async_trait::async_trait]
impl super::transport::Connector for SimPanelConnector {
    fn name(&self) -> String {
        "simulated panel link".into()
    }

    async fn connect(&self) -> std::io::Result<Box<dyn Transport>> {
        let mut state = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if state.gone_until.is_some_and(|t| Instant::now() < t) {
            return Err(std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "no such device (unplugged)",
            ));
        }
        let (host, device) = super::transport::PipeTransport::pair();
        state.connects += 1;
        // Each connection gets its own fault stream, so a reconnect is not a replay.
        let faults = Faults {
            seed: self.faults.seed.wrapping_add(state.connects),
            ..self.faults
        };
        state.server = Some(tokio::spawn(serve(device, self.panel.clone(), faults)));
        Ok(Box::new(host))
    }
}
