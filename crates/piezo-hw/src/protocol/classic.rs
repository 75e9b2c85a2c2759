//! Classic CAN encoding: one message per 8-byte data frame, 11-bit ids.
//!
//! CAN id = function base + node id (0..=127), like CANopen's COB-IDs:
//!
//! | message            | base  | direction     |
//! |--------------------|-------|---------------|
//! | `Command`          | 0x100 | target -> rig |
//! | `Measurement`      | 0x180 | rig -> target |
//! | `SensorInfo`       | 0x500 | rig -> target |
//! | `HelloAck`         | 0x580 | rig -> target |
//! | `Hello`            | 0x600 | target -> rig |
//! | `Heartbeat` target | 0x680 | target -> rig |
//! | `Heartbeat` rig    | 0x700 | rig -> target |
//!
//! Lower ids win arbitration, so commands beat measurements beat the rest.
//! CAN FD uses the same ids. Payload layouts (little-endian):
//!
//! * `Command` (8 bytes): `[0]` seq (low 8 bits), `[1]` flags
//!   ([`super::command_flags`]), `[2..4]` set-point (u16 DAC code or i16 in
//!   5 mV), `[4..8]` target time stamp (u32, us).
//! * `Measurement` (8 bytes): `[0..2]` position, `[2..4]` force, `[4..6]`
//!   voltage (u16 raw counts), `[6]` low 8 bits of `cmd_seq`, `[7]` low byte
//!   of the status. No rig time stamp or rig sequence number: see
//!   [`super::Msg::classic_projection`].
//! * `Hello`, `HelloAck`, `SensorInfo`, `Heartbeat` (8 bytes): shared
//!   layout, see `docs/protocol.md`.

use super::framing::{self, CommandLayout, Field, Layout, MeasurementLayout};
use super::{check_out, DecodeError, EncodeError, Msg, MsgKind};
use crate::can::CanFrame;

/// Payload length of every classic CAN message.
pub const FRAME_LEN: usize = 8;

/// Largest node id.
pub const MAX_NODE_ID: u8 = 127;

/// Function base of the CAN id of a message kind.
pub const fn id_base(kind: MsgKind) -> u16 {
    match kind {
        MsgKind::Command => 0x100,
        MsgKind::Measurement => 0x180,
        MsgKind::SensorInfo => 0x500,
        MsgKind::HelloAck => 0x580,
        MsgKind::Hello => 0x600,
        MsgKind::HeartbeatTarget => 0x680,
        MsgKind::HeartbeatRig => 0x700,
    }
}

/// CAN id of a message kind for rig `node` (0..=127).
pub fn can_id(kind: MsgKind, node: u8) -> Result<u16, EncodeError> {
    if node > MAX_NODE_ID {
        return Err(EncodeError::OutOfRange { field: "node" });
    }
    Ok(id_base(kind) | u16::from(node))
}

/// Message kind and node id of an 11-bit CAN id, `None` if it is not ours.
pub fn parse_can_id(id: u32) -> Option<(MsgKind, u8)> {
    if id > 0x7FF {
        return None;
    }
    let base = (id & 0x780) as u16;
    let node = (id & 0x7F) as u8;
    MsgKind::ALL.iter().find(|k| id_base(**k) == base).map(|k| (*k, node))
}

/// The classic payload layouts (see the module docs).
const LAYOUT: Layout = Layout {
    command: CommandLayout { len: FRAME_LEN, seq: Field::u8(0), flags: 1, setpoint: 2, timestamp: 4 },
    measurement: MeasurementLayout {
        len: FRAME_LEN,
        seq: None,
        cmd_seq: Field::u8(6),
        timestamp: None,
        position: 0,
        force: 2,
        voltage: 4,
        status: Field::u8(7),
    },
};

/// Encode `msg` for rig `node` into `out` (at least 8 bytes). Returns the
/// CAN id and the payload length (always 8).
pub fn encode(msg: &Msg, node: u8, out: &mut [u8]) -> Result<(u16, usize), EncodeError> {
    let id = can_id(msg.kind(), node)?;
    check_out(out, FRAME_LEN)?;
    Ok((id, LAYOUT.encode(msg, out)?))
}

/// Decode the payload `data` of a frame with 11-bit id `id`. Returns the
/// node id and the message. Bytes past the 8th are ignored.
pub fn decode(id: u32, data: &[u8]) -> Result<(u8, Msg), DecodeError> {
    framing::decode_with(&LAYOUT, id, data)
}

/// Encode `msg` for rig `node` as a classic CAN data frame.
pub fn encode_frame(msg: &Msg, node: u8) -> Result<CanFrame, EncodeError> {
    let mut buf = [0u8; FRAME_LEN];
    let (id, n) = encode(msg, node, &mut buf)?;
    CanFrame::classic(id, &buf[..n]).ok_or(EncodeError::OutOfRange { field: "id" })
}

/// Decode a classic (or FD-on-classic-layout) frame. Extended, remote and
/// unknown ids are errors.
pub fn decode_frame(frame: &CanFrame) -> Result<(u8, Msg), DecodeError> {
    framing::decode_frame(frame, decode)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::{FaultCode, Heartbeat, Measurement, Origin, State, Status};

    #[test]
    fn measurement_layout_is_exactly_eight_bytes() {
        let m = Msg::Measurement(Measurement {
            seq: 0x1234,
            cmd_seq: 0xABCD,
            rig_timestamp_us: 99,
            position: 0x0102,
            force: 0x0304,
            voltage: 0x0506,
            status: Status(0x1281),
        });
        let mut out = [0u8; 8];
        let (id, n) = encode(&m, 5, &mut out).expect("encode");
        assert_eq!((id, n), (0x185, 8));
        assert_eq!(out, [0x02, 0x01, 0x04, 0x03, 0x06, 0x05, 0xCD, 0x81]);
        let (node, back) = decode(u32::from(id), &out).expect("decode");
        assert_eq!(node, 5);
        assert_eq!(back, m.classic_projection());
    }

    #[test]
    fn ids() {
        assert_eq!(parse_can_id(0x101), Some((MsgKind::Command, 1)));
        assert_eq!(parse_can_id(0x77F), Some((MsgKind::HeartbeatRig, 127)));
        assert_eq!(parse_can_id(0x000), None);
        assert_eq!(parse_can_id(0x800), None);
        assert!(can_id(MsgKind::Command, 128).is_err());
    }

    #[test]
    fn heartbeat_and_short_payload() {
        let hb = Msg::Heartbeat(Heartbeat {
            origin: Origin::Rig,
            state: State::Fault,
            fault: FaultCode::WATCHDOG,
            fault_reason: 7,
            frames_dropped: 3,
            crc_errors: 65535,
        });
        let f = encode_frame(&hb, 1).expect("encode");
        assert_eq!(f.id, 0x701);
        assert_eq!(decode_frame(&f), Ok((1, hb)));
        assert!(matches!(decode(0x701, &f.payload()[..7]), Err(DecodeError::TooShort { .. })));
    }
}
