//! The daemon operators drive through HTTP: `reflectd serve`. One rig per daemon (its
//! profile), scan sessions moved only through the transition table of [`state`], each
//! run as a task on the rig with the operator's pause, resume and abort reaching the
//! capture between lights ([`sessions`]), and the JSON API with server-sent events
//! ([`api`]). With no arguments it serves the embedded simulated 16-LED rig on
//! 127.0.0.1:8080.

pub mod api;
pub mod sessions;
pub mod state;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use crate::profile::Profile;

/// How the daemon is set up.
#[derive(Clone, Debug)]
pub struct Config {
    pub bind: SocketAddr,
    pub profile: Profile,
    /// Where session folders go.
    pub data_dir: PathBuf,
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {error}")]
    Bind {
        addr: SocketAddr,
        error: std::io::Error,
    },
    #[error("rig profile {0} names real devices; `reflectd serve` runs simulated rigs so far")]
    RealRig(String),
    #[error(transparent)]
    Rig(#[from] crate::scan::ScanError),
    #[error("serving: {0}")]
    Io(std::io::Error),
    #[error("the session records: {0}")]
    Store(#[from] crate::store::StoreError),
}

/// A daemon listening and ready: its address, and the future that serves until
/// `shutdown` resolves.
pub struct Daemon {
    pub addr: SocketAddr,
    pub sessions: Arc<sessions::Sessions>,
    listener: tokio::net::TcpListener,
}

impl Daemon {
    /// Build the rig and bind (port 0 picks a free port; see [`Daemon::addr`]).
    pub async fn bind(config: Config) -> Result<Daemon, ServeError> {
        if !config.profile.is_simulated() {
            return Err(ServeError::RealRig(config.profile.name.clone()));
        }
        let rig = crate::scan::build_sim_rig(&config.profile).await?;
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .map_err(|error| ServeError::Bind {
                addr: config.bind,
                error,
            })?;
        let addr = listener.local_addr().map_err(ServeError::Io)?;
        Ok(Daemon {
            addr,
            sessions: sessions::Sessions::open(config.profile, rig, config.data_dir)?,
            listener,
        })
    }

    /// Serve until `shutdown`; then abort what runs and wait for its lights to go off.
    pub async fn serve(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let app = api::router(self.sessions.clone());
        tracing::info!(addr = %self.addr, "serving");
        // What was queued before a restart runs now.
        self.sessions.schedule();
        let result = axum::serve(self.listener, app)
            .with_graceful_shutdown(shutdown)
            .await
            .map_err(ServeError::Io);
        if let Some(id) = self.sessions.holding_rig() {
            let _ = self.sessions.request(&id, state::Input::Abort);
            // The capture's exit path switches the lights off; give it the time it takes.
            for _ in 0..100 {
                if self.sessions.holding_rig().is_none() {
                    break;
                }
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            }
        }
        result
    }
}
