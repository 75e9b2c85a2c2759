//! Linux SocketCAN transport (feature `socketcan`).

use super::{deadline_after, Transport, TransportError};
use crate::can::CanFrame;
use crate::protocol::{classic, fd, Msg};
use socketcan::{CanAnyFrame, CanDataFrame, CanFdFrame, CanFdSocket, EmbeddedFrame, Frame, Socket, StandardId};
use std::io;
use std::time::{Duration, Instant};

/// [`Transport`] over a SocketCAN interface (`can0`, `vcan0`, ...). Frames
/// for other nodes and foreign ids are skipped.
#[derive(Debug)]
pub struct SocketCanTransport {
    socket: CanFdSocket,
    node: u8,
    fd: bool,
}

impl SocketCanTransport {
    /// Open interface `ifname` for rig `node`; `fd` sends CAN FD frames with
    /// bit-rate switch (the interface must be configured for FD).
    pub fn open(ifname: &str, node: u8, fd: bool) -> Result<Self, TransportError> {
        if node > classic::MAX_NODE_ID {
            return Err(TransportError::Config("node id above 127"));
        }
        let socket = CanFdSocket::open(ifname)?;
        socket.set_write_timeout(super::DEFAULT_WRITE_TIMEOUT)?;
        Ok(SocketCanTransport { socket, node, fd })
    }

    fn to_ours(frame: &CanAnyFrame) -> Option<CanFrame> {
        match frame {
            CanAnyFrame::Normal(f) if !f.is_extended() => CanFrame::classic(f.raw_id() as u16, f.data()),
            CanAnyFrame::Fd(f) if !f.is_extended() => {
                let mut c = CanFrame::fd(f.raw_id() as u16, f.data())?;
                c.brs = f.is_brs();
                Some(c)
            }
            _ => None,
        }
    }
}

impl Transport for SocketCanTransport {
    fn send(&mut self, msg: &Msg) -> Result<(), TransportError> {
        let frame = if self.fd { fd::encode_frame(msg, self.node)? } else { classic::encode_frame(msg, self.node)? };
        let id = StandardId::new(frame.id as u16).ok_or(TransportError::Config("CAN id out of range"))?;
        if self.fd {
            let mut f = CanFdFrame::new(id, frame.payload()).ok_or(TransportError::Config("bad CAN FD frame"))?;
            f.set_brs(true);
            self.socket.write_frame(&f)?;
        } else {
            let f = CanDataFrame::new(id, frame.payload()).ok_or(TransportError::Config("bad CAN frame"))?;
            self.socket.write_frame(&f)?;
        }
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Msg, TransportError> {
        let deadline = deadline_after(timeout);
        loop {
            let now = Instant::now();
            if now >= deadline {
                return Err(TransportError::Timeout(timeout));
            }
            // ppoll: a high-resolution wait (a socket timeout waits for the kernel's tick).
            if !crate::sys::wait_readable(std::os::fd::AsRawFd::as_raw_fd(&self.socket), Some(deadline - now))? {
                continue;
            }
            let frame = match self.socket.read_frame() {
                Ok(f) => f,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                    ) =>
                {
                    continue
                }
                Err(e) => return Err(TransportError::Io(e)),
            };
            let Some(ours) = Self::to_ours(&frame) else {
                continue;
            };
            let r = if ours.fd { fd::decode_frame(&ours) } else { classic::decode_frame(&ours) };
            if let Ok((node, msg)) = r {
                if node == self.node {
                    return Ok(msg);
                }
            }
        }
    }
}
