//! CAN through an SLCAN (Lawicel) adapter over any byte stream.

use super::DEFAULT_WRITE_TIMEOUT;
use super::{deadline_after, RxBuffer, TimeoutStream, Transport, TransportError};
use crate::protocol::{classic, fd, Msg};
use crate::slcan::{
    bitrate_code, data_bitrate_code, encode_command, encode_frame, SlcanCommand, SlcanEvent, StreamDecoder,
    MAX_LINE_LEN,
};
use std::time::Duration;

/// Settings of an [`SlcanTransport`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlcanConfig {
    /// Node id of the rig (0..=127).
    pub node: u8,
    /// Nominal bit rate in bit/s (one of the `Sn` rates, e.g. 1_000_000).
    pub bitrate: u32,
    /// CAN FD data bit rate (2 or 5 Mbit/s, CANable 2 `Yn`); `None` = classic CAN.
    pub data_bitrate: Option<u32>,
}

/// Receive-side counters of an [`SlcanTransport`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SlcanTransportStats {
    /// Frames decoded into messages.
    pub messages: u64,
    /// Frames with a foreign id or node, skipped.
    pub foreign_frames: u64,
    /// Frames with our id that did not decode, skipped.
    pub bad_frames: u64,
    /// Lines the SLCAN decoder could not parse.
    pub bad_lines: u64,
}

/// [`Transport`] for CAN through an SLCAN adapter: sends `t`/`b` lines,
/// receives frames for its node and ignores the adapter's `\r`/`z`
/// acknowledgements and other traffic on the bus.
#[derive(Debug)]
pub struct SlcanTransport<S: TimeoutStream> {
    stream: S,
    node: u8,
    fd: bool,
    rx: RxBuffer,
    decoder: StreamDecoder,
    /// Answers to set-up commands still to swallow (BEL to `C` is normal).
    setup_answers: u32,
    stats: SlcanTransportStats,
}

impl<S: TimeoutStream> SlcanTransport<S> {
    /// Configure the adapter (`C`, `Sn`, `Yn` if FD, `O`) and wrap it.
    ///
    /// Like python-can, this does not wait for the adapter's answers; they
    /// are consumed (and a BEL to the initial `C` forgiven) by later reads.
    pub fn open(stream: S, config: SlcanConfig) -> Result<Self, TransportError> {
        let s = bitrate_code(config.bitrate)
            .ok_or(TransportError::Config("bit rate is not an SLCAN rate (10k..1M, 83.3k)"))?;
        let y = match config.data_bitrate {
            Some(b) => {
                Some(data_bitrate_code(b).ok_or(TransportError::Config("CAN FD data bit rate must be 2 or 5 Mbit/s"))?)
            }
            None => None,
        };
        let mut t = Self::new(stream, config.node, y.is_some())?;
        let mut cmds = vec![SlcanCommand::Close, SlcanCommand::Bitrate(s)];
        if let Some(y) = y {
            cmds.push(SlcanCommand::DataBitrate(y));
        }
        cmds.push(SlcanCommand::Open);
        let mut line = [0u8; 4];
        for c in &cmds {
            let n = encode_command(*c, &mut line)?;
            t.stream.write_all(&line[..n])?;
        }
        t.stream.flush()?;
        t.setup_answers = cmds.len() as u32;
        Ok(t)
    }

    /// Wrap a stream to an adapter that is already open (no set-up
    /// commands). `fd` selects CAN FD frames with bit-rate switch.
    pub fn new(mut stream: S, node: u8, fd: bool) -> Result<Self, TransportError> {
        if node > classic::MAX_NODE_ID {
            return Err(TransportError::Config("node id above 127"));
        }
        stream.set_write_timeout(Some(DEFAULT_WRITE_TIMEOUT))?;
        Ok(SlcanTransport {
            stream,
            node,
            fd,
            rx: RxBuffer::new(),
            decoder: StreamDecoder::new(),
            setup_answers: 0,
            stats: SlcanTransportStats::default(),
        })
    }

    /// Receive-side counters.
    pub fn stats(&self) -> SlcanTransportStats {
        self.stats
    }

    /// The underlying stream.
    pub fn get_mut(&mut self) -> &mut S {
        &mut self.stream
    }

    /// Send `C` (close the channel) and unwrap the stream.
    pub fn close(mut self) -> Result<S, TransportError> {
        let mut line = [0u8; 4];
        let n = encode_command(SlcanCommand::Close, &mut line)?;
        self.stream.write_all(&line[..n])?;
        self.stream.flush()?;
        Ok(self.stream)
    }

    /// Handle one decoded line: `Some(result)` ends `recv`.
    fn on_event(&mut self, ev: SlcanEvent) -> Option<Result<Msg, TransportError>> {
        match ev {
            SlcanEvent::Frame(frame, _) => {
                let ours = !frame.extended
                    && !frame.remote
                    && matches!(classic::parse_can_id(frame.id), Some((_, n)) if n == self.node);
                if !ours {
                    self.stats.foreign_frames += 1;
                    return None;
                }
                let r = if frame.fd { fd::decode_frame(&frame) } else { classic::decode_frame(&frame) };
                match r {
                    Ok((_, msg)) => {
                        self.stats.messages += 1;
                        Some(Ok(msg))
                    }
                    Err(_) => {
                        self.stats.bad_frames += 1;
                        None
                    }
                }
            }
            SlcanEvent::Ok => {
                self.setup_answers = self.setup_answers.saturating_sub(1);
                None
            }
            SlcanEvent::Error => {
                if self.setup_answers > 0 {
                    self.setup_answers -= 1;
                    None
                } else {
                    Some(Err(TransportError::AdapterError))
                }
            }
            _ => None,
        }
    }
}

impl<S: TimeoutStream> Transport for SlcanTransport<S> {
    fn send(&mut self, msg: &Msg) -> Result<(), TransportError> {
        let frame = if self.fd { fd::encode_frame(msg, self.node)? } else { classic::encode_frame(msg, self.node)? };
        let mut line = [0u8; MAX_LINE_LEN];
        let n = encode_frame(&frame, &mut line)?;
        self.stream.write_all(&line[..n])?;
        self.stream.flush()?;
        Ok(())
    }

    fn recv(&mut self, timeout: Duration) -> Result<Msg, TransportError> {
        let deadline = deadline_after(timeout);
        loop {
            while let Some(b) = self.rx.next_byte() {
                match self.decoder.push(b) {
                    Some(Ok(ev)) => {
                        if let Some(r) = self.on_event(ev) {
                            return r;
                        }
                    }
                    Some(Err(_)) => self.stats.bad_lines += 1,
                    None => {}
                }
            }
            if !self.rx.fill(&mut self.stream, deadline)? {
                return Err(TransportError::Timeout(timeout));
            }
        }
    }

    fn decode_errors(&self) -> u64 {
        self.stats.bad_lines.saturating_add(self.stats.bad_frames)
    }
}
