//! systemd's service notification (`Type=notify`): "READY=1" once the daemon listens,
//! and "WATCHDOG=1" at half the watchdog interval while it runs, so a hung daemon is
//! restarted. Without `NOTIFY_SOCKET` (not under systemd) it does nothing.

use std::path::PathBuf;
use std::time::Duration;

/// Where systemd listens for this service's notifications.
#[derive(Clone, Debug)]
pub struct Notifier {
    socket: PathBuf,
    /// Ping this often (half of `WATCHDOG_USEC`), where the unit sets a watchdog.
    pub watchdog_every: Option<Duration>,
}

impl Notifier {
    /// From systemd's environment, if the daemon runs under it.
    pub fn from_env() -> Option<Notifier> {
        let socket = std::env::var_os("NOTIFY_SOCKET")?;
        // An abstract socket ("@...") is not reachable by path.
        if socket.to_string_lossy().starts_with('@') {
            tracing::warn!("NOTIFY_SOCKET is an abstract socket; not notifying systemd");
            return None;
        }
        let watchdog_every = std::env::var("WATCHDOG_USEC")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
            .map(|us| Duration::from_micros(us / 2));
        Some(Notifier::new(socket.into(), watchdog_every))
    }

    pub fn new(socket: PathBuf, watchdog_every: Option<Duration>) -> Notifier {
        Notifier {
            socket,
            watchdog_every,
        }
    }

    /// Send one notification, e.g. "READY=1".
    pub fn send(&self, state: &str) -> std::io::Result<()> {
        #[cfg(unix)]
        {
            let socket = std::os::unix::net::UnixDatagram::unbound()?;
            socket.send_to(state.as_bytes(), &self.socket)?;
        }
        Ok(())
    }

    /// Ping the watchdog for as long as the returned task runs.
    pub fn spawn_watchdog(&self) -> Option<tokio::task::JoinHandle<()>> {
        let every = self.watchdog_every?;
        let notifier = self.clone();
        Some(tokio::spawn(async move {
            let mut tick = tokio::time::interval(every);
            loop {
                tick.tick().await;
                if let Err(e) = notifier.send("WATCHDOG=1") {
                    tracing::warn!("systemd watchdog: {e}");
                }
            }
        }))
    }
}

#[cfg(all(test, unix))]
mod tests {
    use super::*;

    #[tokio::test(start_paused = true)]
    async fn ready_and_watchdog_pings_reach_the_socket() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify");
        let systemd = std::os::unix::net::UnixDatagram::bind(&path).unwrap();
        let notifier = Notifier::new(path, Some(Duration::from_secs(5)));
        notifier.send("READY=1").unwrap();
        let watchdog = notifier.spawn_watchdog().unwrap();
        tokio::time::sleep(Duration::from_secs(11)).await;
        watchdog.abort();
        let mut buf = [0u8; 64];
        let mut got = Vec::new();
        systemd.set_nonblocking(true).unwrap();
        while let Ok(n) = systemd.recv(&mut buf) {
            got.push(String::from_utf8_lossy(&buf[..n]).to_string());
        }
        assert_eq!(got, ["READY=1", "WATCHDOG=1", "WATCHDOG=1", "WATCHDOG=1"]);
    }
}
