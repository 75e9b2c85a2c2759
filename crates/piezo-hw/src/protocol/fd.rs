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

use super::classic::{can_id, parse_can_id};
use super::{
    check_in, check_out, command_flags, decode_small, encode_small, get_u16, get_u32, put_u16, put_u32, Command,
    DecodeError, EncodeError, Measurement, Msg, MsgKind, Setpoint, Status,
};
use crate::can::{fd_padded_len, CanFrame, FD_MAX_LEN};

/// Unpadded payload length of a `Command`.
pub const COMMAND_LEN: usize = 9;
/// Payload length of a `Measurement`.
pub const MEASUREMENT_LEN: usize = 16;
/// Largest unpadded payload of any message.
pub const MAX_PAYLOAD_LEN: usize = 16;

/// Unpadded payload length of a message kind.
pub const fn payload_len(kind: MsgKind) -> usize {
    match kind {
        MsgKind::Command => COMMAND_LEN,
        MsgKind::Measurement => MEASUREMENT_LEN,
        _ => super::SMALL_PAYLOAD_LEN,
    }
}

/// Encode the unpadded payload of `msg` into `out`; returns its length.
pub fn encode_payload(msg: &Msg, out: &mut [u8]) -> Result<usize, EncodeError> {
    match msg {
        Msg::Command(c) => {
            check_out(out, COMMAND_LEN)?;
            let (sp, is_v) = c.setpoint.to_wire()?;
            put_u16(out, 0, c.seq);
            out[2] = c.flags(is_v);
            put_u16(out, 3, sp);
            put_u32(out, 5, c.target_timestamp_us);
            Ok(COMMAND_LEN)
        }
        Msg::Measurement(m) => {
            check_out(out, MEASUREMENT_LEN)?;
            put_u16(out, 0, m.seq);
            put_u16(out, 2, m.cmd_seq);
            put_u32(out, 4, m.rig_timestamp_us);
            put_u16(out, 8, m.position);
            put_u16(out, 10, m.force);
            put_u16(out, 12, m.voltage);
            put_u16(out, 14, m.status.0);
            Ok(MEASUREMENT_LEN)
        }
        _ => encode_small(msg, out),
    }
}

/// Decode the payload of a message of kind `kind`. Trailing bytes (FD
/// padding, minor-version extensions) are ignored.
pub fn decode_payload(kind: MsgKind, data: &[u8]) -> Result<Msg, DecodeError> {
    match kind {
        MsgKind::Command => {
            check_in(kind, data, COMMAND_LEN)?;
            let flags = data[2];
            Ok(Msg::Command(Command {
                seq: get_u16(data, 0),
                setpoint: Setpoint::from_wire(get_u16(data, 3), flags & command_flags::VOLTAGE != 0),
                enable: flags & command_flags::ENABLE != 0,
                safe_state: flags & command_flags::SAFE_STATE != 0,
                target_timestamp_us: get_u32(data, 5),
            }))
        }
        MsgKind::Measurement => {
            check_in(kind, data, MEASUREMENT_LEN)?;
            Ok(Msg::Measurement(Measurement {
                seq: get_u16(data, 0),
                cmd_seq: get_u16(data, 2),
                rig_timestamp_us: get_u32(data, 4),
                position: get_u16(data, 8),
                force: get_u16(data, 10),
                voltage: get_u16(data, 12),
                status: Status(get_u16(data, 14)),
            }))
        }
        _ => decode_small(kind, data),
    }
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
    let (kind, node) = parse_can_id(id).ok_or(DecodeError::UnknownCanId(id))?;
    Ok((node, decode_payload(kind, data)?))
}

/// Encode `msg` for rig `node` as a CAN FD frame with bit-rate switch.
pub fn encode_frame(msg: &Msg, node: u8) -> Result<CanFrame, EncodeError> {
    let mut buf = [0u8; FD_MAX_LEN];
    let (id, n) = encode(msg, node, &mut buf)?;
    CanFrame::fd(id, &buf[..n]).ok_or(EncodeError::OutOfRange { field: "id" })
}

/// Decode a CAN FD frame. Extended, remote and unknown ids are errors.
pub fn decode_frame(frame: &CanFrame) -> Result<(u8, Msg), DecodeError> {
    if frame.extended || frame.remote {
        return Err(DecodeError::UnknownCanId(frame.id));
    }
    decode(frame.id, frame.payload())
}

#[cfg(test)]
mod tests {
    use super::*;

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
