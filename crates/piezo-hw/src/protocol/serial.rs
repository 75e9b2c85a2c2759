//! Serial bridge encoding: COBS-framed, CRC-protected messages over a byte
//! stream (UART, USB CDC, TCP).
//!
//! A frame on the wire is `COBS(type | payload | crc16) 0x00`:
//!
//! * `type` is [`MsgKind::type_byte`];
//! * `payload` is the unpadded [`super::fd`] payload (9 bytes for a
//!   command, 16 for a measurement, 8 for the others);
//! * `crc16` is CRC-16/CCITT-FALSE ([`super::crc::crc16`]) over `type |
//!   payload`, big-endian;
//! * COBS removes all zeros, so `0x00` only ever ends a frame.
//!
//! The receiver ([`StreamDecoder`]) collects bytes up to each `0x00` and
//! decodes that frame; anything malformed is counted and dropped, and the
//! next `0x00` resynchronises it. A sender may send extra `0x00` bytes at
//! any time (for example on start-up) to flush a receiver's partial frame.
//! The link is point-to-point, so there is no node id.

use super::{cobs, crc::crc16, fd, DecodeError, EncodeError, Msg, MsgKind};

/// Largest frame body (`type | payload | crc`) a receiver accepts; larger
/// than this crate ever sends, so that minor versions can append fields.
pub const MAX_BODY_LEN: usize = 64;
/// Largest encoded frame including its `0x00` delimiter.
pub const MAX_FRAME_LEN: usize = cobs::max_encoded_len(MAX_BODY_LEN) + 1;
/// Largest frame this crate sends (a measurement), including the delimiter.
pub const MAX_SENT_FRAME_LEN: usize = cobs::max_encoded_len(1 + fd::MAX_PAYLOAD_LEN + 2) + 1;

/// Bytes on the wire for a message of kind `kind`, including the delimiter.
/// COBS adds exactly one byte to bodies shorter than 254 bytes.
pub const fn encoded_len(kind: MsgKind) -> usize {
    1 + fd::payload_len(kind) + 2 + 1 + 1
}

/// Encode `msg` as a complete serial frame (with trailing `0x00`) into
/// `out`; [`MAX_SENT_FRAME_LEN`] bytes always suffice. Returns the length.
pub fn encode(msg: &Msg, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut body = [0u8; 1 + fd::MAX_PAYLOAD_LEN + 2];
    body[0] = msg.kind().type_byte();
    let n = fd::encode_payload(msg, &mut body[1..1 + fd::MAX_PAYLOAD_LEN])?;
    let crc = crc16(&body[..1 + n]);
    body[1 + n..3 + n].copy_from_slice(&crc.to_be_bytes());
    let body = &body[..3 + n];
    let needed = cobs::max_encoded_len(body.len()) + 1;
    if out.len() < needed {
        return Err(EncodeError::BufferTooSmall { needed, available: out.len() });
    }
    let m = cobs::encode(body, out).map_err(|_| EncodeError::BufferTooSmall { needed, available: out.len() })?;
    out[m] = 0;
    Ok(m + 1)
}

/// Decode one serial frame, with or without its trailing `0x00`.
pub fn decode(frame: &[u8]) -> Result<Msg, DecodeError> {
    let frame = match frame.split_last() {
        Some((0, rest)) => rest,
        _ => frame,
    };
    if frame.is_empty() {
        return Err(DecodeError::Empty);
    }
    if frame.len() > MAX_FRAME_LEN - 1 {
        return Err(DecodeError::TooLong(frame.len()));
    }
    let mut body = [0u8; MAX_FRAME_LEN];
    let n = cobs::decode(frame, &mut body).map_err(|_| DecodeError::Cobs)?;
    if n > MAX_BODY_LEN {
        return Err(DecodeError::TooLong(n));
    }
    if n < 3 {
        return Err(DecodeError::Empty);
    }
    let (content, crc) = body[..n].split_at(n - 2);
    let expected = u16::from_be_bytes([crc[0], crc[1]]);
    let computed = crc16(content);
    if expected != computed {
        return Err(DecodeError::Crc { expected, computed });
    }
    let kind = MsgKind::from_type_byte(content[0]).ok_or(DecodeError::UnknownType(content[0]))?;
    fd::decode_payload(kind, &content[1..])
}

/// Counters of a [`StreamDecoder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct StreamStats {
    /// Frames decoded successfully.
    pub frames_ok: u64,
    /// Frames dropped: bad COBS, bad CRC, unknown type, too short or too long.
    pub frames_bad: u64,
    /// Frames that overflowed the buffer (also counted in `frames_bad`).
    pub overflows: u64,
}

/// Resynchronising decoder of a serial byte stream, with a fixed buffer of
/// [`MAX_FRAME_LEN`] bytes. Feed it bytes in chunks of any size.
#[derive(Debug, Clone)]
pub struct StreamDecoder {
    buf: [u8; MAX_FRAME_LEN],
    len: usize,
    overflow: bool,
    stats: StreamStats,
}

impl Default for StreamDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl StreamDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        StreamDecoder {
            buf: [0; MAX_FRAME_LEN],
            len: 0,
            overflow: false,
            stats: StreamStats { frames_ok: 0, frames_bad: 0, overflows: 0 },
        }
    }

    /// Counters so far.
    pub const fn stats(&self) -> StreamStats {
        self.stats
    }

    /// Drop a partial frame (for example after reopening the port).
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = false;
    }

    /// Feed one byte. Returns `Some` when the byte ended a frame: the
    /// decoded message, or why that frame was dropped.
    pub fn push(&mut self, byte: u8) -> Option<Result<Msg, DecodeError>> {
        if byte != 0 {
            if self.overflow {
                return None;
            }
            if self.len >= self.buf.len() {
                self.overflow = true;
                return None;
            }
            self.buf[self.len] = byte;
            self.len += 1;
            return None;
        }
        // Delimiter.
        let len = self.len;
        let overflow = self.overflow;
        self.reset();
        if overflow {
            self.stats.frames_bad += 1;
            self.stats.overflows += 1;
            return Some(Err(DecodeError::TooLong(len)));
        }
        if len == 0 {
            return None; // idle / flush delimiter
        }
        let r = decode(&self.buf[..len]);
        match r {
            Ok(_) => self.stats.frames_ok += 1,
            Err(_) => self.stats.frames_bad += 1,
        }
        Some(r)
    }

    /// Feed a chunk, calling `on_frame` for every frame it completes.
    pub fn feed(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<Msg, DecodeError>)) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                on_frame(r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{Measurement, Status};

    fn meas(seq: u16) -> Msg {
        Msg::Measurement(Measurement {
            seq,
            cmd_seq: seq.wrapping_sub(1),
            rig_timestamp_us: 1000 * u32::from(seq),
            position: 0,
            force: 0x00FF,
            voltage: 0xFF00,
            status: Status(0),
        })
    }

    #[test]
    fn frame_round_trip_and_length() {
        let mut out = [0u8; MAX_SENT_FRAME_LEN];
        let n = encode(&meas(3), &mut out).expect("encode");
        assert_eq!(n, encoded_len(MsgKind::Measurement));
        assert_eq!(n, MAX_SENT_FRAME_LEN);
        assert_eq!(out[n - 1], 0);
        assert!(!out[..n - 1].contains(&0));
        assert_eq!(decode(&out[..n]), Ok(meas(3)));
        assert_eq!(decode(&out[..n - 1]), Ok(meas(3)));
    }

    #[test]
    fn stream_resyncs_after_garbage() {
        let mut stream = Vec::new();
        let mut out = [0u8; MAX_SENT_FRAME_LEN];
        for s in 0..3 {
            let n = encode(&meas(s), &mut out).expect("encode");
            stream.extend_from_slice(&out[..n]);
            stream.extend_from_slice(&[0x55; 100]); // junk, overflows the buffer
            stream.push(0);
        }
        // Corrupt one byte of the second frame.
        let second = encoded_len(MsgKind::Measurement) + 101 + 3;
        stream[second] ^= 0x40;
        let mut dec = StreamDecoder::new();
        let mut got = Vec::new();
        dec.feed(&stream, |r| got.push(r));
        let ok: Vec<_> = got.iter().filter_map(|r| r.ok()).collect();
        assert_eq!(ok, vec![meas(0), meas(2)]);
        assert_eq!(dec.stats().frames_ok, 2);
        assert_eq!(dec.stats().frames_bad, 4);
        assert_eq!(dec.stats().overflows, 3);
    }

    #[test]
    fn crc_error_reported() {
        let mut out = [0u8; MAX_SENT_FRAME_LEN];
        let n = encode(&meas(1), &mut out).expect("encode");
        out[5] ^= 1;
        assert!(matches!(decode(&out[..n]), Err(DecodeError::Crc { .. })));
    }
}
