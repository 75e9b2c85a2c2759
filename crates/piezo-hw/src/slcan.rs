//! SLCAN (Lawicel ASCII) codec, byte-compatible with python-can's `slcan`
//! interface and with USB adapters (CANable, CANUSB, USBtin, ...).
//!
//! Every line ends in `\r`. Frames as python-can writes them:
//!
//! * `tIIILDD..` classic frame, 11-bit id (3 hex), DLC 0-8 (1 decimal digit)
//! * `TIIIIIIIILDD..` classic frame, 29-bit id (8 hex)
//! * `rIIIL` / `RIIIIIIIIL` remote frames
//! * `dIIILDD..` / `DIIIIIIIILDD..` CAN FD without bit-rate switch, `L` is
//!   the FD DLC code in hex (0-F)
//! * `bIIILDD..` / `BIIIIIIIILDD..` CAN FD with bit-rate switch
//!
//! Hex is written upper-case and read in either case. A received frame may
//! carry 4 extra hex digits of adapter time stamp (milliseconds, after
//! `Z1`). Commands: `O` open, `L` open listen-only, `C` close, `Sn` bit rate,
//! `Yn` FD data bit rate (CANable 2), `V` version, `N` serial number, `F`
//! status flags, `Zn` time stamps. Adapters answer `\r` (OK) or `\x07`
//! (BEL, error), and `z\r` / `Z\r` after a transmitted frame.

use crate::can::{dlc_to_len, len_to_dlc, CanFrame, FD_MAX_LEN};

/// Longest line: `B` + 8 id digits + DLC + 128 data digits + 4 time-stamp
/// digits + `\r`.
pub const MAX_LINE_LEN: usize = 1 + 8 + 1 + 2 * FD_MAX_LEN + 4 + 1;

/// Bell, the adapter's error answer.
pub const BELL: u8 = 0x07;

/// Errors of [`encode_frame`] and [`encode_command`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SlcanEncodeError {
    /// The output buffer is too small.
    #[error("output buffer too small: need {0} bytes")]
    BufferTooSmall(usize),
    /// The frame cannot be expressed (id too large, bad length, FD remote).
    #[error("frame cannot be encoded as SLCAN: {0}")]
    InvalidFrame(&'static str),
}

/// Why a line was not understood.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SlcanLineError {
    /// Unknown first character or wrong length.
    #[error("malformed SLCAN line")]
    Malformed,
    /// A non-hex digit where hex was expected.
    #[error("bad hex digit in SLCAN line")]
    BadHex,
    /// The line exceeded [`MAX_LINE_LEN`] and was discarded.
    #[error("SLCAN line too long")]
    TooLong,
}

/// Host -> adapter commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlcanCommand {
    /// `O`: open the channel.
    Open,
    /// `L`: open listen-only.
    ListenOnly,
    /// `C`: close the channel.
    Close,
    /// `Sn`: nominal bit rate code 0..=9 (see [`bitrate_code`]).
    Bitrate(u8),
    /// `Yn`: CAN FD data bit rate code (CANable 2: `Y2` 2 Mbit/s, `Y5` 5 Mbit/s).
    DataBitrate(u8),
    /// `V`: ask for hardware/software version.
    Version,
    /// `N`: ask for the serial number.
    SerialNumber,
    /// `F`: ask for the status flags.
    StatusFlags,
    /// `Z0`/`Z1`: time stamps off/on.
    Timestamps(bool),
}

/// A decoded SLCAN line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SlcanEvent {
    /// A CAN frame, with the adapter's millisecond time stamp if present.
    Frame(CanFrame, Option<u16>),
    /// A host command (seen by an adapter or an emulator).
    Command(SlcanCommand),
    /// An empty line `\r`: OK.
    Ok,
    /// `\x07`: the adapter refused the last command.
    Error,
    /// `z` / `Z`: the adapter transmitted a frame.
    TxAck,
    /// `Vhhss`: hardware and software version (two BCD digits each).
    Version {
        /// Hardware version.
        hw: u8,
        /// Software version.
        sw: u8,
    },
    /// `Fxx`: status flags.
    Status(u8),
    /// `N....`: serial number (up to 8 ASCII characters; length in `.1`).
    SerialNumber([u8; 8], u8),
}

/// SLCAN code `Sn` for a nominal bit rate, as python-can maps them.
pub fn bitrate_code(bitrate: u32) -> Option<u8> {
    Some(match bitrate {
        10_000 => 0,
        20_000 => 1,
        50_000 => 2,
        100_000 => 3,
        125_000 => 4,
        250_000 => 5,
        500_000 => 6,
        750_000 => 7,
        1_000_000 => 8,
        83_300 => 9,
        _ => return None,
    })
}

/// SLCAN code `Yn` for a CAN FD data bit rate (CANable 2 firmware).
pub fn data_bitrate_code(bitrate: u32) -> Option<u8> {
    match bitrate {
        2_000_000 => Some(2),
        5_000_000 => Some(5),
        _ => None,
    }
}

const HEX: &[u8; 16] = b"0123456789ABCDEF";

struct Writer<'a> {
    out: &'a mut [u8],
    n: usize,
}

impl Writer<'_> {
    fn byte(&mut self, b: u8) {
        // Callers check the length up front; this never indexes out of bounds.
        if let Some(slot) = self.out.get_mut(self.n) {
            *slot = b;
        }
        self.n += 1;
    }
    fn hex(&mut self, value: u32, digits: u32) {
        for i in (0..digits).rev() {
            self.byte(HEX[((value >> (4 * i)) & 0xF) as usize]);
        }
    }
}

/// Length of the SLCAN line for `frame`, including `\r`.
pub fn frame_line_len(frame: &CanFrame) -> usize {
    let id = if frame.extended { 8 } else { 3 };
    let data = if frame.remote { 0 } else { 2 * usize::from(frame.len) };
    1 + id + 1 + data + 1
}

/// Write `frame` as an SLCAN line (with `\r`) into `out`; returns the length.
pub fn encode_frame(frame: &CanFrame, out: &mut [u8]) -> Result<usize, SlcanEncodeError> {
    let max_id = if frame.extended { 0x1FFF_FFFF } else { 0x7FF };
    if frame.id > max_id {
        return Err(SlcanEncodeError::InvalidFrame("id out of range"));
    }
    let len = usize::from(frame.len);
    let dlc = if frame.fd {
        if frame.remote {
            return Err(SlcanEncodeError::InvalidFrame("CAN FD has no remote frames"));
        }
        let dlc = len_to_dlc(len).ok_or(SlcanEncodeError::InvalidFrame("length"))?;
        if dlc_to_len(dlc) != Some(len) {
            return Err(SlcanEncodeError::InvalidFrame("not a valid CAN FD length"));
        }
        dlc
    } else {
        if len > 8 {
            return Err(SlcanEncodeError::InvalidFrame("classic length above 8"));
        }
        frame.len
    };
    let need = frame_line_len(frame);
    if out.len() < need {
        return Err(SlcanEncodeError::BufferTooSmall(need));
    }
    let cmd = match (frame.fd, frame.brs, frame.remote, frame.extended) {
        (true, true, _, false) => b'b',
        (true, true, _, true) => b'B',
        (true, false, _, false) => b'd',
        (true, false, _, true) => b'D',
        (false, _, true, false) => b'r',
        (false, _, true, true) => b'R',
        (false, _, false, false) => b't',
        (false, _, false, true) => b'T',
    };
    let mut w = Writer { out, n: 0 };
    w.byte(cmd);
    w.hex(frame.id, if frame.extended { 8 } else { 3 });
    w.hex(u32::from(dlc), 1);
    if !frame.remote {
        for &b in &frame.data[..len.min(FD_MAX_LEN)] {
            w.hex(u32::from(b), 2);
        }
    }
    w.byte(b'\r');
    Ok(w.n)
}

/// Write a host command line (with `\r`) into `out`; returns the length.
pub fn encode_command(cmd: SlcanCommand, out: &mut [u8]) -> Result<usize, SlcanEncodeError> {
    let (c, arg): (u8, Option<u8>) = match cmd {
        SlcanCommand::Open => (b'O', None),
        SlcanCommand::ListenOnly => (b'L', None),
        SlcanCommand::Close => (b'C', None),
        SlcanCommand::Bitrate(n) => (b'S', Some(n)),
        SlcanCommand::DataBitrate(n) => (b'Y', Some(n)),
        SlcanCommand::Version => (b'V', None),
        SlcanCommand::SerialNumber => (b'N', None),
        SlcanCommand::StatusFlags => (b'F', None),
        SlcanCommand::Timestamps(on) => (b'Z', Some(u8::from(on))),
    };
    if let Some(a) = arg {
        if a > 15 {
            return Err(SlcanEncodeError::InvalidFrame("command argument above 15"));
        }
    }
    let need = 2 + usize::from(arg.is_some());
    if out.len() < need {
        return Err(SlcanEncodeError::BufferTooSmall(need));
    }
    let mut w = Writer { out, n: 0 };
    w.byte(c);
    if let Some(a) = arg {
        w.hex(u32::from(a), 1);
    }
    w.byte(b'\r');
    Ok(w.n)
}

fn hex_val(c: u8) -> Result<u8, SlcanLineError> {
    match c {
        b'0'..=b'9' => Ok(c - b'0'),
        b'a'..=b'f' => Ok(c - b'a' + 10),
        b'A'..=b'F' => Ok(c - b'A' + 10),
        _ => Err(SlcanLineError::BadHex),
    }
}

fn hex_num(s: &[u8]) -> Result<u32, SlcanLineError> {
    s.iter().try_fold(0u32, |acc, &c| Ok((acc << 4) | u32::from(hex_val(c)?)))
}

fn parse_frame(line: &[u8]) -> Result<SlcanEvent, SlcanLineError> {
    let Some((&cmd, rest)) = line.split_first() else {
        return Err(SlcanLineError::Malformed);
    };
    let extended = cmd.is_ascii_uppercase();
    let (fd, brs, remote) = match cmd.to_ascii_lowercase() {
        b't' => (false, false, false),
        b'r' => (false, false, true),
        b'd' => (true, false, false),
        b'b' => (true, true, false),
        _ => return Err(SlcanLineError::Malformed),
    };
    let id_digits = if extended { 8 } else { 3 };
    if rest.len() < id_digits + 1 {
        return Err(SlcanLineError::Malformed);
    }
    let id = hex_num(&rest[..id_digits])?;
    if (!extended && id > 0x7FF) || id > 0x1FFF_FFFF {
        return Err(SlcanLineError::Malformed);
    }
    let dlc_char = rest[id_digits];
    let len = if fd {
        dlc_to_len(hex_val(dlc_char)?).ok_or(SlcanLineError::Malformed)?
    } else {
        if !dlc_char.is_ascii_digit() {
            return Err(SlcanLineError::Malformed);
        }
        let l = usize::from(dlc_char - b'0');
        if l > 8 {
            return Err(SlcanLineError::Malformed);
        }
        l
    };
    let body = &rest[id_digits + 1..];
    let data_digits = if remote { 0 } else { 2 * len };
    let timestamp = match body.len().checked_sub(data_digits) {
        Some(0) => None,
        Some(4) => Some(hex_num(&body[data_digits..])? as u16),
        _ => return Err(SlcanLineError::Malformed),
    };
    let mut data = [0u8; FD_MAX_LEN];
    for (i, pair) in body[..data_digits].chunks_exact(2).enumerate() {
        data[i] = (hex_val(pair[0])? << 4) | hex_val(pair[1])?;
    }
    Ok(SlcanEvent::Frame(CanFrame { id, extended, remote, fd, brs, len: len as u8, data }, timestamp))
}

/// Decode one line, without its `\r`.
pub fn decode_line(line: &[u8]) -> Result<SlcanEvent, SlcanLineError> {
    let Some(&first) = line.first() else {
        return Ok(SlcanEvent::Ok);
    };
    let arg = |l: &[u8]| -> Result<u8, SlcanLineError> {
        match l {
            [_, d] => hex_val(*d),
            _ => Err(SlcanLineError::Malformed),
        }
    };
    match first {
        b't' | b'T' | b'r' | b'R' | b'd' | b'D' | b'b' | b'B' => parse_frame(line),
        b'O' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::Open)),
        b'L' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::ListenOnly)),
        b'C' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::Close)),
        b'S' => Ok(SlcanEvent::Command(SlcanCommand::Bitrate(arg(line)?))),
        b'Y' => Ok(SlcanEvent::Command(SlcanCommand::DataBitrate(arg(line)?))),
        b'z' if line.len() == 1 => Ok(SlcanEvent::TxAck),
        b'Z' if line.len() == 1 => Ok(SlcanEvent::TxAck),
        b'Z' => Ok(SlcanEvent::Command(SlcanCommand::Timestamps(arg(line)? != 0))),
        b'V' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::Version)),
        b'V' if line.len() == 5 => {
            Ok(SlcanEvent::Version { hw: hex_num(&line[1..3])? as u8, sw: hex_num(&line[3..5])? as u8 })
        }
        b'F' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::StatusFlags)),
        b'F' if line.len() == 3 => Ok(SlcanEvent::Status(hex_num(&line[1..3])? as u8)),
        b'N' if line.len() == 1 => Ok(SlcanEvent::Command(SlcanCommand::SerialNumber)),
        b'N' if line.len() <= 9 => {
            let mut sn = [0u8; 8];
            let s = &line[1..];
            sn[..s.len()].copy_from_slice(s);
            Ok(SlcanEvent::SerialNumber(sn, s.len() as u8))
        }
        _ => Err(SlcanLineError::Malformed),
    }
}

/// Counters of a [`StreamDecoder`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SlcanStats {
    /// Lines decoded.
    pub lines_ok: u64,
    /// Lines dropped as malformed or too long.
    pub lines_bad: u64,
}

/// Streaming SLCAN line decoder over arbitrarily chunked input, with a
/// fixed buffer of [`MAX_LINE_LEN`] bytes. `\n` bytes are ignored (some
/// tools send `\r\n`); `\x07` ends a line as an error answer.
#[derive(Debug, Clone)]
pub struct StreamDecoder {
    buf: [u8; MAX_LINE_LEN],
    len: usize,
    overflow: bool,
    stats: SlcanStats,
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
            buf: [0; MAX_LINE_LEN],
            len: 0,
            overflow: false,
            stats: SlcanStats { lines_ok: 0, lines_bad: 0 },
        }
    }

    /// Counters so far.
    pub const fn stats(&self) -> SlcanStats {
        self.stats
    }

    /// Feed one byte; returns `Some` when it completed a line.
    pub fn push(&mut self, byte: u8) -> Option<Result<SlcanEvent, SlcanLineError>> {
        match byte {
            b'\n' => None,
            b'\r' | BELL => {
                let (len, overflow) = (self.len, self.overflow);
                self.len = 0;
                self.overflow = false;
                let r = if overflow {
                    Err(SlcanLineError::TooLong)
                } else if byte == BELL {
                    if len == 0 {
                        Ok(SlcanEvent::Error)
                    } else {
                        // A partial line followed by BEL: drop the line.
                        Err(SlcanLineError::Malformed)
                    }
                } else {
                    decode_line(&self.buf[..len])
                };
                match r {
                    Ok(_) => self.stats.lines_ok += 1,
                    Err(_) => self.stats.lines_bad += 1,
                }
                Some(r)
            }
            _ => {
                if self.len < self.buf.len() {
                    self.buf[self.len] = byte;
                    self.len += 1;
                } else {
                    self.overflow = true;
                }
                None
            }
        }
    }

    /// Feed a chunk, calling `on_line` for every completed line.
    pub fn feed(&mut self, bytes: &[u8], mut on_line: impl FnMut(Result<SlcanEvent, SlcanLineError>)) {
        for &b in bytes {
            if let Some(r) = self.push(b) {
                on_line(r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn enc(f: &CanFrame) -> String {
        let mut out = [0u8; MAX_LINE_LEN];
        let n = encode_frame(f, &mut out).expect("encode");
        String::from_utf8_lossy(&out[..n]).into_owned()
    }

    #[test]
    fn python_can_formats() {
        // python-can: f"t{id:03X}{dlc:d}" + data.hex().upper()
        let f = CanFrame::classic(0x1AB, &[0xDE, 0xAD, 0x01]).expect("frame");
        assert_eq!(enc(&f), "t1AB3DEAD01\r");
        let mut e = f;
        e.extended = true;
        e.id = 0x1234567;
        assert_eq!(enc(&e), "T012345673DEAD01\r");
        let fd = CanFrame::fd(0x101, &[0x11; 9]).expect("fd");
        assert_eq!(enc(&fd), format!("b1019{}\r", "11".repeat(9) + "000000"));
        let mut nobrs = fd;
        nobrs.brs = false;
        assert!(enc(&nobrs).starts_with("d1019"));
        let mut r = CanFrame::classic(0x7FF, &[]).expect("frame");
        r.remote = true;
        r.len = 4;
        assert_eq!(enc(&r), "r7FF4\r");
    }

    #[test]
    fn decode_lines() {
        let Ok(SlcanEvent::Frame(f, None)) = decode_line(b"t1AB3dead01") else {
            panic!("frame expected");
        };
        assert_eq!((f.id, f.len, f.payload()), (0x1AB, 3, &[0xDE, 0xAD, 1][..]));
        let Ok(SlcanEvent::Frame(f, Some(ts))) = decode_line(b"t1230EA60") else {
            panic!("frame with time stamp expected");
        };
        assert_eq!((f.len, ts), (0, 0xEA60));
        assert_eq!(decode_line(b""), Ok(SlcanEvent::Ok));
        assert_eq!(decode_line(b"z"), Ok(SlcanEvent::TxAck));
        assert_eq!(decode_line(b"S8"), Ok(SlcanEvent::Command(SlcanCommand::Bitrate(8))));
        assert_eq!(decode_line(b"V1013"), Ok(SlcanEvent::Version { hw: 0x10, sw: 0x13 }));
        assert_eq!(decode_line(b"t1239"), Err(SlcanLineError::Malformed));
        assert_eq!(decode_line(b"t12X0"), Err(SlcanLineError::BadHex));
        assert_eq!(decode_line(b"t8000"), Err(SlcanLineError::Malformed));
        assert_eq!(decode_line(b"t12311"), Err(SlcanLineError::Malformed));
    }

    #[test]
    fn stream_chunking_and_bell() {
        let mut d = StreamDecoder::new();
        let mut got = Vec::new();
        let input = b"\rz\r\x07t1001AA\rjunk\rt10";
        for chunk in input.chunks(3) {
            d.feed(chunk, |r| got.push(r));
        }
        d.feed(b"01BB\r", |r| got.push(r));
        assert_eq!(got.len(), 6);
        assert_eq!(got[0], Ok(SlcanEvent::Ok));
        assert_eq!(got[1], Ok(SlcanEvent::TxAck));
        assert_eq!(got[2], Ok(SlcanEvent::Error));
        assert!(matches!(got[3], Ok(SlcanEvent::Frame(f, None)) if f.data[0] == 0xAA));
        assert!(got[4].is_err());
        assert!(matches!(got[5], Ok(SlcanEvent::Frame(f, None)) if f.data[0] == 0xBB));
        assert_eq!(d.stats().lines_bad, 1);
    }
}
