//! The daemon operators drive through HTTP: `reflectd serve`. One rig per daemon (its
//! profile), scan sessions moved only through the transition table of [`state`], each
//! run as a task that captures on the rig (the operator's pause, resume and abort reaching
//! the capture between lights) and then reconstructs in the daemon's one pool while the
//! rig takes the queue's next capture ([`sessions`]), the JSON API with server-sent
//! events ([`api`]), and the operator's web page ([`web`]). With no arguments it serves
//! the embedded simulated 16-LED rig on 127.0.0.1:8080.

pub mod access;
pub mod api;
mod contract;
mod extract;
pub mod metrics;
pub mod notify;
pub mod plan;
pub mod problem;
pub mod rig;
pub mod sessions;
pub mod state;
pub mod tls;
pub mod web;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use reflectd_core::profile::Profile;

/// The runtime `reflectd serve` runs on. Its threads answer the API at
/// [`Work::Api`](crate::priority::Work)'s priority, below the captures', which run on a
/// runtime of their own ([`capture_runtime`]): built here first, from this thread, so
/// that its threads keep the process's priority.
pub fn runtime() -> std::io::Result<tokio::runtime::Runtime> {
    capture_runtime()?;
    // The simulated rig renders and every capture merges its brackets on rayon's global
    // pool: built here too, so its threads keep this one's priority. (Already built: a
    // pool someone made first stays as it is.)
    let _ = rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("capture-rayon-{i}"))
        .build_global();
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("api")
        .on_thread_start(|| crate::priority::set_current_thread(crate::priority::Work::Api))
        .build()
}

/// Where every session's capture runs, whichever runtime serves the API: two threads
/// of its own at the priority of the thread that first asks for it (see
/// [`crate::priority`]), so that a busy API never slows the rig. It is built once, on
/// first use, and lives as long as the process.
pub fn capture_runtime() -> std::io::Result<tokio::runtime::Handle> {
    static CAPTURE: OnceLock<Result<tokio::runtime::Runtime, String>> = OnceLock::new();
    let built = CAPTURE.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .thread_name("capture")
            .build()
            .map_err(|e| e.to_string())
    });
    match built {
        Ok(runtime) => Ok(runtime.handle().clone()),
        Err(e) => Err(std::io::Error::other(format!(
            "starting the capture's threads: {e}"
        ))),
    }
}

/// How the daemon is set up.
#[derive(Clone, Debug)]
pub struct Config {
    pub bind: SocketAddr,
    pub profile: Profile,
    /// Where session folders go.
    pub data_dir: PathBuf,
    /// Who may use the API; empty: anyone local (a local bind only).
    pub tokens: Vec<access::TokenEntry>,
    /// Requests one client may make per 10 s.
    pub requests_per_10s: u32,
    /// Serve HTTPS with this certificate; None: plain HTTP.
    pub tls: Option<tls::TlsFiles>,
    /// The light-dose ledger and the artworks' budgets.
    pub dose: crate::dose::DoseConfig,
}

impl Config {
    /// The embedded simulated rig on `bind`, sessions in `data_dir`, no tokens.
    pub fn local(bind: SocketAddr, profile: Profile, data_dir: PathBuf) -> Config {
        Config {
            bind,
            profile,
            data_dir,
            tokens: Vec::new(),
            requests_per_10s: DEFAULT_REQUESTS_PER_10S,
            tls: None,
            dose: crate::dose::DoseConfig::default(),
        }
    }
}

pub const DEFAULT_REQUESTS_PER_10S: u32 = 300;

/// The daemon's configuration file (`reflectd serve --config FILE`; an example is
/// `deploy/reflectd.toml`).
#[derive(Clone, Debug, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConfigFile {
    #[serde(default = "default_bind")]
    pub bind: SocketAddr,
    /// The rig profile; absent: the embedded simulated rig.
    pub profile: Option<PathBuf>,
    /// Where session folders go; absent: the profile's output.root.
    pub data: Option<PathBuf>,
    #[serde(default = "default_rate")]
    pub requests_per_10s: u32,
    #[serde(default)]
    pub tokens: Vec<access::TokenEntry>,
    /// HTTPS: `[tls] cert = "server.pem"`, `key = "server.key"` (PEM; relative to the
    /// configuration file's folder).
    pub tls: Option<tls::TlsFiles>,
    /// The light-dose ledger's file and the budgets of the sensitivity categories.
    #[serde(default)]
    pub dose: crate::dose::DoseConfig,
}

fn default_bind() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], 8080))
}

fn default_rate() -> u32 {
    DEFAULT_REQUESTS_PER_10S
}

impl ConfigFile {
    pub fn from_toml(text: &str) -> Result<ConfigFile, String> {
        let de = toml::Deserializer::new(text);
        let file: ConfigFile = serde_path_to_error::deserialize(de)
            .map_err(|e| format!("key `{}`: {}", e.path(), e.inner()))?;
        let mut problems = file.dose.budgets_lx_h.problems();
        let allowance = file.dose.allowance_s_per_exposure;
        if !(allowance.is_finite() && (0.0..=10.0).contains(&allowance)) {
            problems.push(format!(
                "dose.allowance_s_per_exposure is {allowance}; allowed range is 0 to 10 seconds"
            ));
        }
        if !problems.is_empty() {
            return Err(problems.join("; "));
        }
        Ok(file)
    }
}

/// Why the daemon could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot listen on {addr}: {error}")]
    Bind {
        addr: SocketAddr,
        error: std::io::Error,
    },
    #[error(
        "listening on {0}, beyond this machine, needs access tokens: add [[tokens]] to the configuration (`reflectd token` makes one), or bind 127.0.0.1"
    )]
    NoTokens(SocketAddr),
    #[error(transparent)]
    Rig(#[from] crate::scan::ScanError),
    #[error("serving: {0}")]
    Io(std::io::Error),
    #[error(transparent)]
    Tls(#[from] tls::TlsError),
    #[error("the session records: {0}")]
    Store(#[from] crate::store::StoreError),
    #[error(transparent)]
    Pool(#[from] reflectd_reconstruct::pipeline::PipelineError),
    #[error(transparent)]
    Ledger(#[from] crate::dose::ledger::LedgerError),
}

/// A daemon listening and ready: its address, and the future that serves until
/// `shutdown` resolves.
pub struct Daemon {
    pub addr: SocketAddr,
    pub sessions: Arc<sessions::Sessions>,
    access: Arc<access::Access>,
    listener: tokio::net::TcpListener,
    /// Where the configuration named a certificate.
    tls: Option<tokio_rustls::TlsAcceptor>,
}

impl Daemon {
    /// Build the rig and bind (port 0 picks a free port; see [`Daemon::addr`]).
    pub async fn bind(config: Config) -> Result<Daemon, ServeError> {
        if !config.bind.ip().is_loopback() && config.tokens.is_empty() {
            return Err(ServeError::NoTokens(config.bind));
        }
        // The certificate is read before anything else starts: a wrong one stops here.
        let tls = config.tls.as_ref().map(tls::acceptor).transpose()?;
        if tls.is_none() && !config.bind.ip().is_loopback() {
            tracing::warn!(
                bind = %config.bind,
                "serving plain HTTP beyond this machine: bearer tokens cross the network in the clear; name a certificate in [tls], or bind 127.0.0.1 behind a TLS reverse proxy"
            );
        }
        let tokens = (!config.tokens.is_empty()).then(|| config.tokens.clone());
        let access = access::Access::new(tokens, config.requests_per_10s);
        // A simulated rig is built once; real devices are opened for each session.
        let rig = match config.profile.is_simulated() {
            true => Some(crate::scan::build_sim_rig(&config.profile).await?),
            false => None,
        };
        let listener = tokio::net::TcpListener::bind(config.bind)
            .await
            .map_err(|error| ServeError::Bind {
                addr: config.bind,
                error,
            })?;
        let addr = listener.local_addr().map_err(ServeError::Io)?;
        // Sessions fit while the queue's next one captures: the pool leaves it a core.
        let pool = crate::pool::ReconstructionPool::start(crate::pool::Threads::LeaveOneCore)?;
        let capture = capture_runtime().map_err(ServeError::Io)?;
        Ok(Daemon {
            addr,
            sessions: sessions::Sessions::open(
                config.profile,
                rig,
                config.data_dir,
                pool,
                capture,
                config.dose,
            )?,
            access,
            listener,
            tls,
        })
    }

    /// Whether it serves HTTPS.
    pub fn is_tls(&self) -> bool {
        self.tls.is_some()
    }

    /// Serve until `shutdown`; then abort what runs and wait for its lights to go off.
    pub async fn serve(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServeError> {
        let app = api::router(self.sessions.clone(), self.access.clone())
            .merge(web::router())
            // Every error the daemon sends is a problem, axum's own included.
            .layer(axum::middleware::from_fn(problem::errors_as_problems));
        tracing::info!(addr = %self.addr, "serving");
        // What was queued before a restart runs now.
        self.sessions.schedule();
        self.sessions.watch_rig();
        let notifier = notify::Notifier::from_env();
        let watchdog = notifier.as_ref().and_then(|n| {
            if let Err(e) = n.send("READY=1") {
                tracing::warn!("telling systemd the daemon is ready: {e}");
            }
            n.spawn_watchdog()
        });
        let result = match self.tls {
            Some(acceptor) => tls::serve(self.listener, acceptor, app, shutdown).await,
            None => {
                axum::serve(
                    self.listener,
                    app.into_make_service_with_connect_info::<SocketAddr>(),
                )
                .with_graceful_shutdown(shutdown)
                .await
            }
        }
        .map_err(ServeError::Io);
        if let Some(n) = &notifier {
            let _ = n.send("STOPPING=1");
        }
        if let Some(watchdog) = watchdog {
            watchdog.abort();
        }
        // Every capture's exit path switches the lights off and parks the arm; wait for
        // each of them, and for every reconstruction to stop.
        self.sessions.shut_down().await;
        result
    }
}
