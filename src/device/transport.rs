//! Byte links to devices: a serial port (a USB-serial adapter, or a pseudo-terminal of
//! the simulator), a USB bulk endpoint pair, or an in-memory pipe in tests. Drivers speak
//! their protocol over [`Transport`] and reopen it through a [`Connector`] when it fails,
//! so one driver serves every link.

use std::io;
use std::path::PathBuf;
use std::time::Duration;

use async_trait::async_trait;
use tokio::sync::mpsc;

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
        Ok(Box::new(SerialTransport::new(port)?))
    }
}

/// A serial port driven from two blocking threads (serialport has no async API): a reader
/// that hands bytes over a channel, and writes done off the runtime.
pub struct SerialTransport {
    writer: Option<serialport::TTYPort>,
    incoming: mpsc::Receiver<io::Result<Vec<u8>>>,
}

impl SerialTransport {
    fn new(port: serialport::TTYPort) -> io::Result<SerialTransport> {
        let mut reader = port.try_clone_native().map_err(io::Error::from)?;
        let (tx, incoming) = mpsc::channel(64);
        std::thread::Builder::new()
            .name("serial-read".into())
            .spawn(move || {
                let mut buf = [0u8; 512];
                loop {
                    let result = match io::Read::read(&mut reader, &mut buf) {
                        Ok(0) => Err(io::Error::new(io::ErrorKind::UnexpectedEof, "port closed")),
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
        Ok(SerialTransport {
            writer: Some(port),
            incoming,
        })
    }
}

#[async_trait]
impl Transport for SerialTransport {
    async fn send(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut port = self.writer.take().ok_or_else(|| {
            io::Error::new(io::ErrorKind::NotConnected, "an earlier write failed")
        })?;
        let bytes = bytes.to_vec();
        let (port, result) = tokio::task::spawn_blocking(move || {
            let result =
                io::Write::write_all(&mut port, &bytes).and_then(|_| io::Write::flush(&mut port));
            (port, result)
        })
        .await
        .map_err(io::Error::other)?;
        if result.is_ok() {
            self.writer = Some(port);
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
