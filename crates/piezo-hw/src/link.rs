//! Opening a [`Transport`] from a link address and a protocol name.
//!
//! | `--link` | what |
//! | --- | --- |
//! | `tcp://HOST:PORT` | TCP socket (an emulator, or a TCP serial/SLCAN bridge) |
//! | `pty:/dev/pts/N` or `serial:/dev/ttyX` | a terminal device, raw mode |
//! | `socketcan:IFNAME` | Linux SocketCAN (feature `socketcan`) |
//!
//! `--protocol slcan` carries classic CAN frames as SLCAN lines;
//! `--protocol serial` uses the COBS/CRC serial bridge.

use crate::busload::LinkConfig;
use crate::sys::FdStream;
use crate::transport::{SerialTransport, SlcanConfig, SlcanTransport, Transport, TransportError};
use std::net::TcpStream;
use std::time::Duration;

/// Framing on a byte stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// Lawicel SLCAN lines carrying classic CAN frames.
    Slcan,
    /// COBS + CRC-16 serial bridge.
    Serial,
}

impl Protocol {
    /// Parse `slcan` or `serial`.
    pub fn parse(s: &str) -> Option<Protocol> {
        match s {
            "slcan" => Some(Protocol::Slcan),
            "serial" => Some(Protocol::Serial),
            _ => None,
        }
    }

    /// Lower-case name.
    pub const fn name(self) -> &'static str {
        match self {
            Protocol::Slcan => "slcan",
            Protocol::Serial => "serial",
        }
    }
}

/// Where the link goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkAddr {
    /// `tcp://HOST:PORT`.
    Tcp(String),
    /// `pty:PATH` / `serial:PATH`: a terminal device.
    Tty(String),
    /// `socketcan:IFNAME`.
    SocketCan(String),
}

impl LinkAddr {
    /// Parse a `--link` value.
    ///
    /// # Errors
    /// A message naming the accepted forms.
    pub fn parse(s: &str) -> Result<LinkAddr, String> {
        if let Some(a) = s.strip_prefix("tcp://") {
            Ok(LinkAddr::Tcp(a.to_string()))
        } else if let Some(p) = s.strip_prefix("pty:").or_else(|| s.strip_prefix("serial:")) {
            Ok(LinkAddr::Tty(p.to_string()))
        } else if let Some(i) = s.strip_prefix("socketcan:") {
            Ok(LinkAddr::SocketCan(i.to_string()))
        } else {
            Err(format!(
                "bad --link `{s}`: expected tcp://HOST:PORT, pty:/dev/pts/N, serial:/dev/ttyX or socketcan:IFNAME"
            ))
        }
    }
}

/// The physical link a loop runs over, for the bus-load check.
///
/// SLCAN and SocketCAN are classic CAN at `bitrate` (default 1 Mbit/s);
/// the serial bridge is 8N1 at `bitrate` baud (default 4 Mbaud). A TCP or
/// pty connection to an emulator is checked as the link it stands in for.
pub fn link_config(addr: &LinkAddr, protocol: Protocol, bitrate: Option<u32>) -> LinkConfig {
    match (addr, protocol) {
        (LinkAddr::SocketCan(_), _) | (_, Protocol::Slcan) => {
            LinkConfig::ClassicCan { bitrate: bitrate.unwrap_or(1_000_000) }
        }
        (_, Protocol::Serial) => LinkConfig::Serial { baud: bitrate.unwrap_or(4_000_000) },
    }
}

/// Open the transport to the rig (node `node` on CAN links).
///
/// # Errors
/// The connection cannot be made, or the combination is not supported.
pub fn open(
    addr: &LinkAddr,
    protocol: Protocol,
    node: u8,
    bitrate: Option<u32>,
) -> Result<Box<dyn Transport + Send>, TransportError> {
    let slcan_cfg = SlcanConfig { node, bitrate: bitrate.unwrap_or(1_000_000), data_bitrate: None };
    match addr {
        LinkAddr::Tcp(a) => {
            let s = connect_tcp(a)?;
            match protocol {
                Protocol::Slcan => Ok(Box::new(SlcanTransport::open(s, slcan_cfg)?)),
                Protocol::Serial => Ok(Box::new(SerialTransport::new(s)?)),
            }
        }
        LinkAddr::Tty(p) => {
            let s = FdStream::open_tty(p)?;
            match protocol {
                Protocol::Slcan => Ok(Box::new(SlcanTransport::open(s, slcan_cfg)?)),
                Protocol::Serial => Ok(Box::new(SerialTransport::new(s)?)),
            }
        }
        #[cfg(all(feature = "socketcan", target_os = "linux"))]
        LinkAddr::SocketCan(i) => Ok(Box::new(crate::transport::SocketCanTransport::open(i, node, false)?)),
        #[cfg(not(all(feature = "socketcan", target_os = "linux")))]
        LinkAddr::SocketCan(_) => Err(TransportError::Config("built without the `socketcan` feature")),
    }
}

fn connect_tcp(addr: &str) -> Result<TcpStream, TransportError> {
    use std::net::ToSocketAddrs;
    let mut last = None;
    for a in addr.to_socket_addrs()? {
        match TcpStream::connect_timeout(&a, Duration::from_secs(2)) {
            Ok(s) => {
                s.set_nodelay(true)?;
                return Ok(s);
            }
            Err(e) => last = Some(e),
        }
    }
    Err(TransportError::Io(
        last.unwrap_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "address resolved to nothing")),
    ))
}
