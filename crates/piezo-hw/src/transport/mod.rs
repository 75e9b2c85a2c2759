//! Blocking transports over the sans-IO codecs.
//!
//! A [`Transport`] sends one message and receives one message with a
//! timeout. Timeouts are errors ([`TransportError::Timeout`]), never hangs:
//! byte-stream transports set the stream's read timeout to the time left
//! before every read, so the stream must implement [`TimeoutStream`]
//! (TCP and Unix sockets do; serial ports with the `serialport` feature).
//!
//! * [`SlcanTransport`] — CAN through an SLCAN adapter (or an emulator on
//!   a TCP socket / pseudo-terminal), classic or FD frames.
//! * [`SerialTransport`] — the COBS/CRC serial bridge.
//! * `SocketCanTransport` — Linux SocketCAN, behind the `socketcan` feature.

mod serial;
mod slcan;
#[cfg(all(feature = "socketcan", target_os = "linux"))]
mod socketcan;

pub use self::serial::SerialTransport;
pub use self::slcan::{SlcanConfig, SlcanTransport, SlcanTransportStats};
#[cfg(all(feature = "socketcan", target_os = "linux"))]
pub use self::socketcan::SocketCanTransport;

use crate::protocol::{EncodeError, Msg};
use crate::slcan::SlcanEncodeError;
use std::io::{self, Read, Write};
use std::time::{Duration, Instant};

/// Errors of a transport.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// No message arrived in time.
    #[error("no message within {0:?}")]
    Timeout(Duration),
    /// The peer closed the stream.
    #[error("link closed by the peer")]
    Closed,
    /// An I/O error of the underlying stream or socket.
    #[error("I/O error: {0}")]
    Io(#[from] io::Error),
    /// The message cannot be encoded.
    #[error("cannot encode message: {0}")]
    Encode(#[from] EncodeError),
    /// The CAN frame cannot be written as SLCAN.
    #[error("cannot encode SLCAN line: {0}")]
    Slcan(#[from] SlcanEncodeError),
    /// The SLCAN adapter answered with BEL (command or frame refused).
    #[error("SLCAN adapter reported an error (BEL)")]
    AdapterError,
    /// The configuration cannot be used (for example an unsupported bit rate).
    #[error("invalid transport configuration: {0}")]
    Config(&'static str),
}

/// Send and receive protocol messages.
pub trait Transport {
    /// Send one message.
    fn send(&mut self, msg: &Msg) -> Result<(), TransportError>;
    /// Receive the next message, waiting at most `timeout`.
    fn recv(&mut self, timeout: Duration) -> Result<Msg, TransportError>;
}

/// A byte stream whose reads and writes can time out.
pub trait TimeoutStream: Read + Write {
    /// Set the read timeout (`None` = block).
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()>;
    /// Set the write timeout (`None` = block).
    fn set_write_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()>;
}

impl TimeoutStream for std::net::TcpStream {
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::net::TcpStream::set_read_timeout(self, timeout)
    }
    fn set_write_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::net::TcpStream::set_write_timeout(self, timeout)
    }
}

#[cfg(unix)]
impl TimeoutStream for std::os::unix::net::UnixStream {
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::os::unix::net::UnixStream::set_read_timeout(self, timeout)
    }
    fn set_write_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::os::unix::net::UnixStream::set_write_timeout(self, timeout)
    }
}

#[cfg(feature = "serialport")]
impl TimeoutStream for Box<dyn serialport::SerialPort> {
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        // serialport has one timeout for reads and writes; "block" = 1 hour.
        let t = timeout.unwrap_or(Duration::from_secs(3600));
        serialport::SerialPort::set_timeout(self.as_mut(), t).map_err(io::Error::from)
    }
    fn set_write_timeout(&mut self, _timeout: Option<Duration>) -> io::Result<()> {
        Ok(())
    }
}

/// Default timeout of a single write.
pub const DEFAULT_WRITE_TIMEOUT: Duration = Duration::from_millis(100);

/// Bytes read per `read` call.
const RX_CHUNK: usize = 512;

/// Shared receive machinery of the byte-stream transports: a read buffer
/// whose unconsumed bytes survive between `recv` calls, and a deadline.
#[derive(Debug)]
struct RxBuffer {
    buf: [u8; RX_CHUNK],
    pos: usize,
    len: usize,
}

impl RxBuffer {
    const fn new() -> Self {
        RxBuffer { buf: [0; RX_CHUNK], pos: 0, len: 0 }
    }

    /// Next buffered byte, if any.
    fn next_byte(&mut self) -> Option<u8> {
        if self.pos < self.len {
            let b = self.buf[self.pos];
            self.pos += 1;
            Some(b)
        } else {
            None
        }
    }

    /// Refill from `stream`, waiting until `deadline` at most. Returns
    /// `Ok(false)` if the deadline passed without data.
    fn fill<S: TimeoutStream>(&mut self, stream: &mut S, deadline: Instant) -> Result<bool, TransportError> {
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Ok(false);
            }
            // Sub-millisecond timeouts matter to a 1-10 kHz loop; SO_RCVTIMEO and
            // ppoll take microseconds.
            let left = (deadline - now).max(Duration::from_micros(20));
            stream.set_read_timeout(Some(left))?;
            match stream.read(&mut self.buf) {
                Ok(0) => return Err(TransportError::Closed),
                Ok(n) => {
                    self.pos = 0;
                    self.len = n;
                    return Ok(true);
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                    ) => {}
                Err(e) => return Err(TransportError::Io(e)),
            }
        }
    }
}

/// `now + timeout`, saturating far in the future instead of overflowing.
fn deadline_after(timeout: Duration) -> Instant {
    let now = Instant::now();
    now.checked_add(timeout).or_else(|| now.checked_add(Duration::from_secs(365 * 24 * 3600))).unwrap_or(now)
}
