//! Byte links to devices: a serial port (a USB-serial adapter, or a pseudo-terminal of
//! the simulator), a USB bulk endpoint pair, or an in-memory pipe in tests. Drivers speak
//! their protocol over [`Transport`] and reopen it through a [`Connector`] when it fails,
//! so one driver serves every link.

use std::io;
use std::path::PathBuf;
use std::time::Duration;

use async_trait::async_trait;
use tokio::sync::mpsc;

/// Run a device link's task (a driver's, keeping a watchdog fed, or a simulated
/// device's) where nothing heavy can starve it. On a multi-thread runtime (the daemon,
/// the CLI) it gets a thread and a runtime of its own, so the capture's rendering, merging
/// and writing and the fit's threads never delay a heartbeat; on a single-threaded
/// runtime (the tests' paused clock) it shares that runtime, whose clock it must follow.
/// The thread ends when the task does.
pub fn spawn_link<F>(name: &str, task: F)
where
    F: std::future::Future<Output = ()> + Send + 'static,
{
    use tokio::runtime::{Handle, RuntimeFlavor};
    let shared =
        Handle::try_current().is_ok_and(|h| h.runtime_flavor() != RuntimeFlavor::MultiThread);
    if shared {
        tokio::spawn(task);
        return;
    }
    let spawned = std::thread::Builder::new()
        .name(format!("link {name}"))
        .spawn(move || {
            match tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
            {
                Ok(runtime) => runtime.block_on(task),
                Err(e) => tracing::error!("cannot start a link's runtime: {e}"),
            }
        });
    if let Err(e) = spawned {
        tracing::error!("cannot start a link's thread: {e}");
    }
}

/// An open byte link.
#[async_trait]
pub trait Transport: Send {
    /// Write all of `bytes`.
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// The next bytes that arrived (at least one), waiting as long as it takes. An error
    /// means the link is gone (a serial adapter unplugged reads EIO).
    async fn recv(&mut self) -> io::Result<Vec<u8>>;
}

/// Opens (and reopens) a link.
#[async_trait]
pub trait Connector: Send + Sync {
    /// What the link is, for messages: a port path, a USB id.
    fn name(&self) -> String;
    async fn connect(&self) -> io::Result<Box<dyn Transport>>;
}

/// A serial port by path. Use a stable path such as `/dev/serial/by-id/...`: it names the
/// same adapter when it comes back after being unplugged.
pub struct SerialConnector {
    pub path: PathBuf,
    pub baud: u32,
}

/// How long a blocking read waits before it looks whether the link was dropped.
const READ_POLL: Duration = Duration::from_millis(50);

#[async_trait]
impl Connector for SerialConnector {
    fn name(&self) -> String {
        self.path.display().to_string()
    }

    async fn connect(&self) -> io::Result<Box<dyn Transport>> {
        let (path, baud) = (self.path.clone(), self.baud);
        let port = tokio::task::spawn_blocking(move || {
            serialport::new(path.to_string_lossy(), baud)
                .timeout(READ_POLL)
                .data_bits(serialport::DataBits::Eight)
                .parity(serialport::Parity::None)
                .stop_bits(serialport::StopBits::One)
                .flow_control(serialport::FlowControl::None)
                .open_native()
        })
        .await
        .map_err(io::Error::other)?
        .map_err(io::Error::from)?;
        Ok(Box::new(serial_transport(port)?))
    }
}

/// A blocking byte stream (a serial port, a pseudo-terminal) made async: a thread reads
/// and hands bytes over a channel; writes run off the runtime.
pub struct ThreadedTransport {
    writer: Option<Box<dyn io::Write + Send>>,
    incoming: mpsc::Receiver<io::Result<Vec<u8>>>,
}

impl ThreadedTransport {
    /// `reader` may return `TimedOut` now and then (a serial port's read timeout): the
    /// thread then checks whether the transport is still wanted.
    pub fn new(
        mut reader: impl io::Read + Send + 'static,
        writer: impl io::Write + Send + 'static,
    ) -> io::Result<ThreadedTransport> {
        let (tx, incoming) = mpsc::channel(64);
        std::thread::Builder::new()
            .name("link-read".into())
            .spawn(move || {
                let mut buf = [0u8; 512];
                loop {
                    let result = match reader.read(&mut buf) {
                        Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "link closed")),
                        Ok(n) => Ok(buf[..n].to_vec()),
                        Err(e) if e.kind() == io::ErrorKind::TimedOut => {
                            if tx.is_closed() {
                                return;
                            }
                            continue;
                        }
                        Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                        Err(e) => Err(e),
                    };
                    let failed = result.is_err();
                    if tx.blocking_send(result).is_err() || failed {
                        return;
                    }
                }
            })?;
        Ok(ThreadedTransport {
            writer: Some(Box::new(writer)),
            incoming,
        })
    }
}

/// Open a serial port's two halves as one transport.
fn serial_transport(port: serialport::TTYPort) -> io::Result<ThreadedTransport> {
    let reader = port.try_clone_native().map_err(io::Error::from)?;
    ThreadedTransport::new(reader, port)
}

#[async_trait]
impl Transport for ThreadedTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut writer = self.writer.take().ok_or_else(|| {
            io::Error::new(io::ErrorKind::NotConnected, "an earlier write failed")
        })?;
        let bytes = bytes.to_vec();
        let (writer, result) = tokio::task::spawn_blocking(move || {
            let result = writer.write_all(&bytes).and_then(|_| writer.flush());
            (writer, result)
        })
        .await
        .map_err(io::Error::other)?;
        if result.is_ok() {
            self.writer = Some(writer);
        }
        result
    }

    async fn recv(&mut self) -> io::Result<Vec<u8>> {
        self.incoming
            .recv()
            .await
            .unwrap_or_else(|| Err(io::Error::new(io::ErrorKind::BrokenPipe, "reader stopped")))
    }
}

/// An in-memory link (tests, and the in-process simulator): bytes written to one end
/// arrive at the other.
pub struct PipeTransport {
    tx: mpsc::UnboundedSender<Vec<u8>>,
    rx: mpsc::UnboundedReceiver<Vec<u8>>,
}

impl PipeTransport {
    /// Two connected ends.
    pub fn pair() -> (PipeTransport, PipeTransport) {
        let (a_tx, b_rx) = mpsc::unbounded_channel();
        let (b_tx, a_rx) = mpsc::unbounded_channel();
        (
            PipeTransport { tx: a_tx, rx: a_rx },
            PipeTransport { tx: b_tx, rx: b_rx },
        )
    }
}

#[async_trait]
impl Transport for PipeTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.tx
            .send(bytes.to_vec())
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "the other end is gone"))
    }

    async fn recv(&mut self) -> io::Result<Vec<u8>> {
        self.rx
            .recv()
            .await
            .ok_or_else(|| io::Error::new(io::ErrorKind::BrokenPipe, "the other end is gone"))
    }
}

/// A pseudo-terminal: the simulator serves a device on its master end, and the daemon
/// opens the slave's path as a serial port. The slave is opened raw, without echo, and
/// held open by the simulator, so the master keeps reading when a client closes its end
/// (with no slave open, the master reads EIO, not EOF).
#[cfg(unix)]
pub struct Pty {
    pub path: PathBuf,
    master: std::fs::File,
    _slave: std::os::fd::OwnedFd,
}

#[cfg(unix)]
impl Pty {
    pub fn open() -> io::Result<Pty> {
        use nix::sys::termios;
        let pty = nix::pty::openpty(None, None).map_err(io::Error::from)?;
        let mut raw = termios::tcgetattr(&pty.slave).map_err(io::Error::from)?;
        termios::cfmakeraw(&mut raw);
        termios::tcsetattr(&pty.slave, termios::SetArg::TCSANOW, &raw).map_err(io::Error::from)?;
        let path = nix::unistd::ttyname(&pty.slave).map_err(io::Error::from)?;
        Ok(Pty {
            path,
            master: std::fs::File::from(pty.master),
            _slave: pty.slave,
        })
    }

    /// The master end as a transport (the device's side of the line).
    pub fn transport(&self) -> io::Result<ThreadedTransport> {
        ThreadedTransport::new(self.master.try_clone()?, self.master.try_clone()?)
    }
}
