//! The framing shared by the [`super::classic`] and [`super::fd`] codecs (and,
//! through [`super::fd`]'s payloads, the serial link): one table of byte
//! offsets per link for the two messages whose layout differs between them,
//! `Command` and `Measurement`, and one encoder and decoder that read those
//! tables. The other messages share one 8-byte layout everywhere
//! ([`super::encode_small`]). The tables are the layouts of `docs/protocol.md`;
//! a field of one byte carries the low 8 bits of its value.

use super::{
    check_in, check_out, command_flags, decode_small, encode_small, get_u16, get_u32, put_u16, put_u32, Command,
    DecodeError, EncodeError, Measurement, Msg, MsgKind, Setpoint, Status,
};
use crate::can::CanFrame;

/// A little-endian unsigned field of 1 or 2 bytes at a byte offset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Field {
    /// Byte offset in the payload.
    pub at: usize,
    /// Width in bytes: 1 (the low 8 bits of the value) or 2.
    pub bytes: usize,
}

impl Field {
    /// A one-byte field at `at`.
    pub const fn u8(at: usize) -> Self {
        Field { at, bytes: 1 }
    }

    /// A two-byte field at `at`.
    pub const fn u16(at: usize) -> Self {
        Field { at, bytes: 2 }
    }

    fn put(self, out: &mut [u8], v: u16) {
        if self.bytes == 1 {
            out[self.at] = v as u8;
        } else {
            put_u16(out, self.at, v);
        }
    }

    fn get(self, data: &[u8]) -> u16 {
        if self.bytes == 1 {
            u16::from(data[self.at])
        } else {
            get_u16(data, self.at)
        }
    }
}

/// Where a link puts the fields of a `Command`.
#[derive(Debug, Clone, Copy)]
pub(super) struct CommandLayout {
    /// Payload length (unpadded).
    pub len: usize,
    /// `seq`.
    pub seq: Field,
    /// The flags byte ([`command_flags`]).
    pub flags: usize,
    /// The set-point (u16 DAC code or i16 in 5 mV).
    pub setpoint: usize,
    /// The target time stamp (u32, us).
    pub timestamp: usize,
}

/// Where a link puts the fields of a `Measurement`.
#[derive(Debug, Clone, Copy)]
pub(super) struct MeasurementLayout {
    /// Payload length (unpadded).
    pub len: usize,
    /// The rig's `seq`; `None`: not carried (decoded as the `cmd_seq` echo).
    pub seq: Option<Field>,
    /// The `cmd_seq` echo.
    pub cmd_seq: Field,
    /// The rig time stamp (u32, us); `None`: not carried (decoded as 0).
    pub timestamp: Option<usize>,
    /// Position, force and voltage (u16 raw counts).
    pub position: usize,
    /// See `position`.
    pub force: usize,
    /// See `position`.
    pub voltage: usize,
    /// The status bits.
    pub status: Field,
}

/// The layouts of one link.
#[derive(Debug, Clone, Copy)]
pub(super) struct Layout {
    /// `Command`.
    pub command: CommandLayout,
    /// `Measurement`.
    pub measurement: MeasurementLayout,
}

impl Layout {
    /// Unpadded payload length of a message kind.
    pub const fn payload_len(&self, kind: MsgKind) -> usize {
        match kind {
            MsgKind::Command => self.command.len,
            MsgKind::Measurement => self.measurement.len,
            _ => super::SMALL_PAYLOAD_LEN,
        }
    }

    /// Encode the unpadded payload of `msg` into `out`; returns its length.
    pub fn encode(&self, msg: &Msg, out: &mut [u8]) -> Result<usize, EncodeError> {
        match msg {
            Msg::Command(c) => {
                let l = &self.command;
                check_out(out, l.len)?;
                let (sp, is_v) = c.setpoint.to_wire()?;
                l.seq.put(out, c.seq);
                out[l.flags] = c.flags(is_v);
                put_u16(out, l.setpoint, sp);
                put_u32(out, l.timestamp, c.target_timestamp_us);
                Ok(l.len)
            }
            Msg::Measurement(m) => {
                let l = &self.measurement;
                check_out(out, l.len)?;
                if let Some(f) = l.seq {
                    f.put(out, m.seq);
                }
                l.cmd_seq.put(out, m.cmd_seq);
                if let Some(at) = l.timestamp {
                    put_u32(out, at, m.rig_timestamp_us);
                }
                put_u16(out, l.position, m.position);
                put_u16(out, l.force, m.force);
                put_u16(out, l.voltage, m.voltage);
                l.status.put(out, m.status.0);
                Ok(l.len)
            }
            _ => encode_small(msg, out),
        }
    }

    /// Decode the payload of a message of kind `kind`. Trailing bytes (FD
    /// padding, minor-version extensions) are ignored.
    pub fn decode(&self, kind: MsgKind, data: &[u8]) -> Result<Msg, DecodeError> {
        match kind {
            MsgKind::Command => {
                let l = &self.command;
                check_in(kind, data, l.len)?;
                let flags = data[l.flags];
                Ok(Msg::Command(Command {
                    seq: l.seq.get(data),
                    setpoint: Setpoint::from_wire(get_u16(data, l.setpoint), flags & command_flags::VOLTAGE != 0),
                    enable: flags & command_flags::ENABLE != 0,
                    safe_state: flags & command_flags::SAFE_STATE != 0,
                    target_timestamp_us: get_u32(data, l.timestamp),
                }))
            }
            MsgKind::Measurement => {
                let l = &self.measurement;
                check_in(kind, data, l.len)?;
                let cmd_seq = l.cmd_seq.get(data);
                Ok(Msg::Measurement(Measurement {
                    seq: l.seq.map_or(cmd_seq, |f| f.get(data)),
                    cmd_seq,
                    rig_timestamp_us: l.timestamp.map_or(0, |at| get_u32(data, at)),
                    position: get_u16(data, l.position),
                    force: get_u16(data, l.force),
                    voltage: get_u16(data, l.voltage),
                    status: Status(l.status.get(data)),
                }))
            }
            _ => decode_small(kind, data),
        }
    }
}

/// Decode a CAN frame with `decode` (id, payload): extended and remote frames
/// are errors (they are not ours).
pub(super) fn decode_frame(
    frame: &CanFrame,
    decode: impl FnOnce(u32, &[u8]) -> Result<(u8, Msg), DecodeError>,
) -> Result<(u8, Msg), DecodeError> {
    if frame.extended || frame.remote {
        return Err(DecodeError::UnknownCanId(frame.id));
    }
    decode(frame.id, frame.payload())
}

/// Decode the payload `data` of a frame with 11-bit id `id` with `layout`:
/// the node id and the message.
pub(super) fn decode_with(layout: &Layout, id: u32, data: &[u8]) -> Result<(u8, Msg), DecodeError> {
    let (kind, node) = super::classic::parse_can_id(id).ok_or(DecodeError::UnknownCanId(id))?;
    Ok((node, layout.decode(kind, data)?))
}
