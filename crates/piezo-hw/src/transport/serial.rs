//! The COBS/CRC serial bridge over any byte stream.

use super::DEFAULT_WRITE_TIMEOUT;
use super::{deadline_after, RxBuffer, TimeoutStream, Transport, TransportError};
use crate::protocol::serial::{self, StreamDecoder, StreamStats, MAX_SENT_FRAME_LEN};
use crate::protocol::Msg;
use std::time::Duration;

/// [`Transport`] for the serial bridge ([`crate::protocol::serial`]) over
/// a byte stream: a serial port, a pseudo-terminal, a TCP socket.
///
/// Bad frames are counted (see [`SerialTransport::stats`]) and skipped;
/// they are not returned as errors.
#[derive(Debug)]
pub struct SerialTransport<S: TimeoutStream> {
    stream: S,
    rx: RxBuffer,
    decoder: StreamDecoder,
    flushed: bool,
}

impl<S: TimeoutStream> SerialTransport<S> {
    /// Wrap `stream`; sets its write timeout to [`DEFAULT_WRITE_TIMEOUT`].
    pub fn new(mut stream: S) -> Result<Self, TransportError> {
        stream.set_write_timeout(Some(DEFAULT_WRITE_TIMEOUT))?;
        Ok(SerialTransport { stream, rx: RxBuffer::new(), decoder: StreamDecoder::new(), flushed: false })
    }

    /// Counters of the receive decoder (frames good, bad, overflowed).
    pub fn stats(&self) -> StreamStats {
        self.decoder.stats()
    }

    /// The underlying stream.
    pub fn get_mut(&mut self) -> &mut S {
        &mut self.stream
    }

    /// Unwrap the stream.
    pub fn into_inner(self) -> S {
        self.stream
    }
}

impl<S: TimeoutStream> Transport for SerialTransport<S> {
    fn send(&mut self, msg: &Msg) -> Result<(), TransportError> {
        let mut buf = [0u8; MAX_SENT_FRAME_LEN + 1];
        let mut start = 1;
        if !self.flushed {
            // A leading delimiter flushes whatever partial frame the peer holds.
            buf[0] = 0;
            start = 0;
            self.flushed = true;
        }
        let n = serial::encode(msg, &mut buf[1..])?;
        self.stream.write_all(&buf[start..1 + n])?;
        self.stream.flush()?;
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Msg, TransportError> {
        let deadline = deadline_after(timeout);
        loop {
            while let Some(b) = self.rx.next_byte() {
                if let Some(Ok(msg)) = self.decoder.push(b) {
                    return Ok(msg);
                }
            }
            if !self.rx.fill(&mut self.stream, deadline)? {
                return Err(TransportError::Timeout(timeout));
            }
        }
    }

    fn decode_errors(&self) -> u64 {
        self.decoder.stats().frames_bad
    }
}
