//! Blocking transports over the sans-IO codecs.
//!
//! A [`Transport`] sends one message and receives one message with a
//! timeout. Timeouts are errors ([`TransportError::Timeout`]), never hangs:
//! byte-stream transports read with [`TimeoutStream::read_within`] the time
//! left before the deadline (TCP and Unix sockets and terminals wait with
//! `ppoll`, a high-resolution timer: the wait ends within microseconds of
//! the deadline, where a socket timeout, `SO_RCVTIMEO`, waits for the
//! kernel's next tick; serial ports with the `serialport` feature use the
//! port's own timeout).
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
    /// Received frames or lines that did not decode (bad CRC, COBS, hex,
    /// length, an unknown id of ours), saturating. What a `Heartbeat`
    /// reports as its decode errors.
    fn decode_errors(&self) -> u64 {
        0
    }
}

/// A byte stream whose reads and writes can time out.
pub trait TimeoutStream: Read + Write {
    /// Set the read timeout (`None` = block).
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()>;
    /// Set the write timeout (`None` = block).
    fn set_write_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()>;
    /// Read what is there, waiting at most `timeout` for something to
    /// arrive: `Ok(n > 0)` bytes, `Ok(0)` the peer closed, an error of kind
    /// `TimedOut` or `WouldBlock` when nothing came. The default sets the
    /// read timeout and reads; sockets and terminals override it with a
    /// high-resolution `ppoll` wait.
    fn read_within(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        self.set_read_timeout(Some(timeout.max(Duration::from_micros(1))))?;
        self.read(buf)
    }
}

/// `ppoll` until readable, then a non-blocking `recv`.
#[cfg(target_os = "linux")]
fn socket_read_within(fd: std::os::fd::RawFd, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
    if !crate::sys::wait_readable(fd, Some(timeout))? {
        return Err(io::Error::new(io::ErrorKind::TimedOut, "read timed out"));
    }
    crate::sys::recv_nonblocking(fd, buf)
}

impl TimeoutStream for std::net::TcpStream {
    fn set_read_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::net::TcpStream::set_read_timeout(self, timeout)
    }
    fn set_write_timeout(&mut self, timeout: Option<Duration>) -> io::Result<()> {
        std::net::TcpStream::set_write_timeout(self, timeout)
    }
    #[cfg(target_os = "linux")]
    fn read_within(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        socket_read_within(std::os::fd::AsRawFd::as_raw_fd(self), buf, timeout)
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
    #[cfg(target_os = "linux")]
    fn read_within(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        socket_read_within(std::os::fd::AsRawFd::as_raw_fd(self), buf, timeout)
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
            // Sub-millisecond timeouts matter to a 1-10 kHz loop: read_within
            // waits on a high-resolution timer.
            match stream.read_within(&mut self.buf, deadline - now) {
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
