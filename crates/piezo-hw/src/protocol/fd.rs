//! CAN FD encoding: one message per frame, bit-rate switch on, the same
//! 11-bit ids as [`super::classic`], and full-width fields.
//!
//! Payload layouts (little-endian; padding bytes are zero on send and
//! ignored on receive):
//!
//! * `Command` (9 bytes, sent as a 12-byte frame): `[0..2]` seq (u16),
//!   `[2]` flags, `[3..5]` set-point, `[5..9]` target time stamp (u32, us).
//! * `Measurement` (16 bytes): `[0..2]` rig seq, `[2..4]` cmd_seq echo,
//!   `[4..8]` rig time stamp (u32, us), `[8..10]` position, `[10..12]`
//!   force, `[12..14]` voltage (u16 raw counts), `[14..16]` status (u16).
//! * `Hello`, `HelloAck`, `SensorInfo`, `Heartbeat` (8 bytes): as classic.
//!
//! The serial link uses these same payloads, unpadded.

use super::classic::can_id;
use super::framing::{self, CommandLayout, Field, Layout, MeasurementLayout};
use super::{check_out, DecodeError, EncodeError, Msg, MsgKind};
use crate::can::{fd_padded_len, CanFrame, FD_MAX_LEN};

/// Unpadded payload length of a `Command`.
pub const COMMAND_LEN: usize = 9;
/// Payload length of a `Measurement`.
pub const MEASUREMENT_LEN: usize = 16;
/// Largest unpadded payload of any message.
pub const MAX_PAYLOAD_LEN: usize = 16;

/// The FD (and serial) payload layouts (see the module docs).
const LAYOUT: Layout = Layout {
    command: CommandLayout { len: COMMAND_LEN, seq: Field::u16(0), flags: 2, setpoint: 3, timestamp: 5 },
    measurement: MeasurementLayout {
        len: MEASUREMENT_LEN,
        seq: Some(Field::u16(0)),
        cmd_seq: Field::u16(2),
        timestamp: Some(4),
        position: 8,
        force: 10,
        voltage: 12,
        status: Field::u16(14),
    },
};

/// Unpadded payload length of a message kind.
pub const fn payload_len(kind: MsgKind) -> usize {
    LAYOUT.payload_len(kind)
}

/// Encode the unpadded payload of `msg` into `out`; returns its length.
pub fn encode_payload(msg: &Msg, out: &mut [u8]) -> Result<usize, EncodeError> {
    LAYOUT.encode(msg, out)
}

/// Decode the payload of a message of kind `kind`. Trailing bytes (FD
/// padding, minor-version extensions) are ignored.
pub fn decode_payload(kind: MsgKind, data: &[u8]) -> Result<Msg, DecodeError> {
    LAYOUT.decode(kind, data)
}

/// Encode `msg` for rig `node` into `out` (at least the padded length,
/// 16 bytes always suffice). Returns the CAN id and the padded FD length.
pub fn encode(msg: &Msg, node: u8, out: &mut [u8]) -> Result<(u16, usize), EncodeError> {
    let id = can_id(msg.kind(), node)?;
    let n = encode_payload(msg, out)?;
    let padded = fd_padded_len(n).ok_or(EncodeError::OutOfRange { field: "len" })?;
    check_out(out, padded)?;
    out[n..padded].fill(0);
    Ok((id, padded))
}

/// Decode the payload `data` of an FD frame with 11-bit id `id`.
pub fn decode(id: u32, data: &[u8]) -> Result<(u8, Msg), DecodeError> {
    framing::decode_with(&LAYOUT, id, data)
}

/// Encode `msg` for rig `node` as a CAN FD frame with bit-rate switch.
pub fn encode_frame(msg: &Msg, node: u8) -> Result<CanFrame, EncodeError> {
    let mut buf = [0u8; FD_MAX_LEN];
    let (id, n) = encode(msg, node, &mut buf)?;
    CanFrame::fd(id, &buf[..n]).ok_or(EncodeError::OutOfRange { field: "id" })
}

/// Decode a CAN FD frame. Extended, remote and unknown ids are errors.
pub fn decode_frame(frame: &CanFrame) -> Result<(u8, Msg), DecodeError> {
    framing::decode_frame(frame, decode)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{Command, Setpoint};

    #[test]
    fn command_layout() {
        let c = Msg::Command(Command {
            seq: 0x0201,
            setpoint: Setpoint::Voltage(1.0),
            enable: true,
            safe_state: false,
            target_timestamp_us: 0x0A0B0C0D,
        });
        let mut out = [0xEEu8; 16];
        let (id, n) = encode(&c, 2, &mut out).expect("encode");
        assert_eq!((id, n), (0x102, 12));
        assert_eq!(&out[..12], &[0x01, 0x02, 0x05, 200, 0, 0x0D, 0x0C, 0x0B, 0x0A, 0, 0, 0]);
        assert_eq!(decode(u32::from(id), &out[..n]), Ok((2, c)));
    }
}
