//! The LED panel on its USB vendor-class interface: the same wire frames as on a serial
//! port, carried on a pair of bulk endpoints (libusb through `rusb`, built from source).
//! A device is found by vendor id, product id and, where several are plugged in, serial
//! number: an identity that survives unplugging, as a `/dev/serial/by-id/` path does.

use std::io;
use std::sync::Arc;
use std::time::Duration;

use async_trait::async_trait;
use rusb::UsbContext;

use super::transport::{Connector, ThreadedTransport, Transport};

/// Which device to open.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UsbId {
    pub vendor_id: u16,
    pub product_id: u16,
    /// The device's serial-number string, where more than one may be plugged in.
    pub serial: Option<String>,
}

impl std::fmt::Display for UsbId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "USB {:04x}:{:04x}", self.vendor_id, self.product_id)?;
        if let Some(serial) = &self.serial {
            write!(f, " serial {serial}")?;
        }
        Ok(())
    }
}

/// One interface of a device's active configuration, as far as choosing it goes.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InterfaceSummary {
    pub number: u8,
    pub class: u8,
    pub bulk_endpoints: Vec<BulkEndpoint>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BulkEndpoint {
    pub address: u8,
    pub is_in: bool,
    pub max_packet_size: u16,
}

/// The vendor-specific interface class.
const VENDOR_CLASS: u8 = 0xff;

/// The first vendor-class interface with a bulk IN and a bulk OUT endpoint:
/// (interface, IN endpoint, OUT endpoint).
pub fn pick_interface(interfaces: &[InterfaceSummary]) -> Option<(u8, BulkEndpoint, BulkEndpoint)> {
    interfaces
        .iter()
        .filter(|i| i.class == VENDOR_CLASS)
        .find_map(|i| {
            let ep_in = *i.bulk_endpoints.iter().find(|e| e.is_in)?;
            let ep_out = *i.bulk_endpoints.iter().find(|e| !e.is_in)?;
            Some((i.number, ep_in, ep_out))
        })
}

/// Opens the panel's vendor interface by [`UsbId`].
pub struct UsbConnector {
    pub id: UsbId,
}

/// How long a bulk read waits before the reader looks whether the link was dropped.
const READ_POLL: Duration = Duration::from_millis(50);
const WRITE_TIMEOUT: Duration = Duration::from_secs(1);

#[async_trait]
impl Connector for UsbConnector {
    fn name(&self) -> String {
        self.id.to_string()
    }

    async fn connect(&self) -> io::Result<Box<dyn Transport>> {
        let id = self.id.clone();
        let (handle, ep_in, ep_out) = tokio::task::spawn_blocking(move || open(&id))
            .await
            .map_err(io::Error::other)??;
        let handle = Arc::new(handle);
        let reader = BulkReader {
            handle: handle.clone(),
            endpoint: ep_in.address,
            packet: usize::from(ep_in.max_packet_size.max(8)),
        };
        let writer = BulkWriter {
            handle,
            endpoint: ep_out.address,
        };
        Ok(Box::new(ThreadedTransport::new(reader, writer)?))
    }
}

fn usb_error(e: rusb::Error) -> io::Error {
    let kind = match e {
        rusb::Error::Timeout => io::ErrorKind::TimedOut,
        rusb::Error::NoDevice | rusb::Error::NotFound => io::ErrorKind::NotFound,
        rusb::Error::Access => io::ErrorKind::PermissionDenied,
        rusb::Error::Busy => io::ErrorKind::ResourceBusy,
        rusb::Error::Interrupted => io::ErrorKind::Interrupted,
        _ => io::ErrorKind::Other,
    };
    io::Error::new(kind, e)
}

type Handle = rusb::DeviceHandle<rusb::Context>;

/// Find the device, claim its vendor interface, and say which endpoints carry frames.
fn open(id: &UsbId) -> io::Result<(Handle, BulkEndpoint, BulkEndpoint)> {
    let no_bus = |e: rusb::Error| {
        io::Error::new(
            usb_error(e).kind(),
            format!("cannot list USB devices (libusb: {e}): does this machine have /dev/bus/usb?"),
        )
    };
    let context = rusb::Context::new().map_err(no_bus)?;
    let mut seen = 0;
    for device in context.devices().map_err(no_bus)?.iter() {
        let Ok(descriptor) = device.device_descriptor() else {
            continue;
        };
        if (descriptor.vendor_id(), descriptor.product_id()) != (id.vendor_id, id.product_id) {
            continue;
        }
        seen += 1;
        let handle = device.open().map_err(|e| {
            let e = usb_error(e);
            match e.kind() {
                io::ErrorKind::PermissionDenied => io::Error::new(
                    e.kind(),
                    format!("{id}: permission denied: install deploy/udev rules or add the user to the device's group ({e})"),
                ),
                _ => e,
            }
        })?;
        if let Some(wanted) = &id.serial {
            let serial = handle
                .read_serial_number_string_ascii(&descriptor)
                .unwrap_or_default();
            if &serial != wanted {
                continue;
            }
        }
        let config = device.active_config_descriptor().map_err(usb_error)?;
        let interfaces: Vec<InterfaceSummary> = config
            .interfaces()
            .flat_map(|i| i.descriptors())
            .map(|d| InterfaceSummary {
                number: d.interface_number(),
                class: d.class_code(),
                bulk_endpoints: d
                    .endpoint_descriptors()
                    .filter(|e| e.transfer_type() == rusb::TransferType::Bulk)
                    .map(|e| BulkEndpoint {
                        address: e.address(),
                        is_in: e.direction() == rusb::Direction::In,
                        max_packet_size: e.max_packet_size(),
                    })
                    .collect(),
            })
            .collect();
        let (interface, ep_in, ep_out) = pick_interface(&interfaces).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::NotFound,
                format!("{id} has no vendor-class interface with bulk IN and OUT endpoints: is it running the reflectd panel firmware?"),
            )
        })?;
        // A kernel driver bound to the interface would keep it from us.
        let _ = handle.set_auto_detach_kernel_driver(true);
        handle.claim_interface(interface).map_err(usb_error)?;
        return Ok((handle, ep_in, ep_out));
    }
    Err(io::Error::new(
        io::ErrorKind::NotFound,
        match (seen, &id.serial) {
            (0, _) => format!("no {id} is plugged in"),
            (n, Some(_)) => format!(
                "{n} devices {:04x}:{:04x} are plugged in, none with that serial number",
                id.vendor_id, id.product_id
            ),
            (_, None) => format!("{id} could not be opened"),
        },
    ))
}

struct BulkReader {
    handle: Arc<Handle>,
    endpoint: u8,
    /// The endpoint's packet size: each read asks for one packet, so that a read that
    /// times out has lost nothing (libusb drops a partial transfer's bytes on timeout).
    packet: usize,
}

impl io::Read for BulkReader {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let len = buf.len().min(self.packet);
        match self
            .handle
            .read_bulk(self.endpoint, &mut buf[..len], READ_POLL)
        {
            // A zero-length packet is not the end of the link.
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::TimedOut,
                "zero-length packet",
            )),
            Ok(n) => Ok(n),
            Err(e) => Err(usb_error(e)),
        }
    }
}

struct BulkWriter {
    handle: Arc<Handle>,
    endpoint: u8,
}

impl io::Write for BulkWriter {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.handle
            .write_bulk(self.endpoint, buf, WRITE_TIMEOUT)
            .map_err(usb_error)
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_vendor_interface_with_both_bulk_endpoints_is_chosen() {
        let ep = |address, is_in| BulkEndpoint {
            address,
            is_in,
            max_packet_size: 64,
        };
        let cdc = InterfaceSummary {
            number: 0,
            class: 0x0a,
            bulk_endpoints: vec![ep(0x81, true), ep(0x01, false)],
        };
        let half = InterfaceSummary {
            number: 1,
            class: VENDOR_CLASS,
            bulk_endpoints: vec![ep(0x82, true)],
        };
        let panel = InterfaceSummary {
            number: 2,
            class: VENDOR_CLASS,
            bulk_endpoints: vec![ep(0x03, false), ep(0x83, true)],
        };
        assert_eq!(
            pick_interface(&[cdc.clone(), half.clone(), panel]),
            Some((2, ep(0x83, true), ep(0x03, false)))
        );
        assert_eq!(pick_interface(&[cdc, half]), None);
    }

    #[test]
    fn a_device_is_named_by_its_ids() {
        let id = UsbId {
            vendor_id: 0x2e8a,
            product_id: 0x000a,
            serial: Some("E6614103E7".into()),
        };
        assert_eq!(id.to_string(), "USB 2e8a:000a serial E6614103E7");
    }
}
