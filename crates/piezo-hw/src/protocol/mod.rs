//! Sans-IO wire protocol between the target computer and the rig.
//!
//! The types in this module are the messages in SI units; the submodules
//! [`classic`], [`fd`] and [`serial`] turn them into bytes for one link type
//! and back. Every encoder writes into a caller-provided buffer and every
//! decoder reads from a borrowed slice: nothing allocates, nothing blocks and
//! no input makes a decoder panic.
//!
//! The byte layouts, scales and CAN ids are documented in `docs/protocol.md`
//! and next to each encoder.

pub mod classic;
pub mod cobs;
pub mod crc;
pub mod fd;
mod framing;
pub mod serial;

use core::time::Duration;

/// Major protocol version. Peers with different majors refuse each other.
pub const PROTOCOL_MAJOR: u8 = 1;
/// Minor protocol version. Minors only append fields or define reserved bits;
/// the lower of the two peers' minors is used.
pub const PROTOCOL_MINOR: u8 = 0;

/// Period at which both sides send a [`Heartbeat`].
pub const HEARTBEAT_PERIOD: Duration = Duration::from_millis(100);
/// A peer whose last heartbeat is older than this is considered lost
/// (three missed heartbeats plus 50 ms of jitter).
pub const HEARTBEAT_TIMEOUT: Duration = Duration::from_millis(350);
/// While enabled, the rig enters its safe state if no valid [`Command`]
/// arrived for this many sample periods.
pub const COMMAND_WATCHDOG_PERIODS: u32 = 5;

/// Timing contract (`docs/protocol.md`, "Timing contract"): the rig samples
/// this fraction of a period after a command took effect, and answers that
/// command with that sample.
pub const SAMPLE_PHASE: f64 = 0.25;
/// How far a rig's sampling instant may lie from [`SAMPLE_PHASE`], as a
/// fraction of the period (the loop is designed for the nominal instant).
pub const SAMPLE_PHASE_TOLERANCE: f64 = 0.05;
/// The target's deadline for the measurement that answers a command, as a
/// fraction of the period after the command was sent (the period's start).
pub const DEADLINE_FRACTION: f64 = 0.8;

/// The loop delay of the timing contract at `sample_rate_hz`, s: a command
/// takes effect `(1 - SAMPLE_PHASE)` periods after the sample it was computed
/// from (`loop.delay_s` of the kernel and of the simulated rig). Not finite
/// for a rate that is not positive.
pub fn contract_delay_s(sample_rate_hz: f64) -> f64 {
    (1.0 - SAMPLE_PHASE) / sample_rate_hz
}

/// Volts per LSB of a voltage set-point on the wire (signed 16 bit, 5 mV).
pub const VOLTAGE_LSB_V: f32 = 0.005;
/// Largest voltage set-point the wire can carry (i16::MAX * 5 mV).
pub const VOLTAGE_MAX_V: f32 = 163.835;
/// Smallest voltage set-point the wire can carry (i16::MIN * 5 mV).
pub const VOLTAGE_MIN_V: f32 = -163.84;

/// Errors of an encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// The output buffer is too small.
    #[error("output buffer too small: need {needed} bytes, have {available}")]
    BufferTooSmall {
        /// Bytes the encoding needs.
        needed: usize,
        /// Bytes the caller provided.
        available: usize,
    },
    /// A field is outside what the wire format can carry.
    #[error("field `{field}` out of range for the wire format")]
    OutOfRange {
        /// Name of the offending field.
        field: &'static str,
    },
    /// A floating-point field is NaN or infinite.
    #[error("field `{field}` is not a finite number")]
    NotFinite {
        /// Name of the offending field.
        field: &'static str,
    },
}

/// Errors of a decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// The payload is shorter than the message needs.
    #[error("payload too short for {kind:?}: need {needed} bytes, got {got}")]
    TooShort {
        /// Kind of message the id or type byte announced.
        kind: MsgKind,
        /// Minimum payload length of that message.
        needed: usize,
        /// Length received.
        got: usize,
    },
    /// A serial frame or CAN payload is empty.
    #[error("empty frame")]
    Empty,
    /// The serial type byte is not a known message type.
    #[error("unknown message type byte 0x{0:02X}")]
    UnknownType(u8),
    /// The CAN id is not one of the protocol's ids.
    #[error("CAN id 0x{0:03X} is not a piezo-smc protocol id")]
    UnknownCanId(u32),
    /// A field holds a value the protocol does not define.
    #[error("invalid value {value} in field `{field}`")]
    InvalidField {
        /// Name of the offending field.
        field: &'static str,
        /// Value found on the wire.
        value: u32,
    },
    /// The frame's CRC does not match its contents.
    #[error("CRC mismatch: frame says 0x{expected:04X}, contents give 0x{computed:04X}")]
    Crc {
        /// CRC carried by the frame.
        expected: u16,
        /// CRC computed over the received bytes.
        computed: u16,
    },
    /// The COBS encoding of a serial frame is invalid.
    #[error("invalid COBS encoding")]
    Cobs,
    /// A frame is longer than the largest frame of the protocol.
    #[error("frame too long ({0} bytes)")]
    TooLong(usize),
}

/// The kind of a message, independent of its contents.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum MsgKind {
    /// [`Hello`].
    Hello,
    /// [`HelloAck`].
    HelloAck,
    /// [`SensorInfo`].
    SensorInfo,
    /// [`Command`].
    Command,
    /// [`Measurement`].
    Measurement,
    /// [`Heartbeat`] sent by the target.
    HeartbeatTarget,
    /// [`Heartbeat`] sent by the rig.
    HeartbeatRig,
}

impl MsgKind {
    /// All kinds, in type-byte order.
    pub const ALL: [MsgKind; 7] = [
        MsgKind::Hello,
        MsgKind::HelloAck,
        MsgKind::SensorInfo,
        MsgKind::Command,
        MsgKind::Measurement,
        MsgKind::HeartbeatTarget,
        MsgKind::HeartbeatRig,
    ];

    /// Type byte of the serial link; also the function code of the CAN id
    /// (see [`classic::can_id`]).
    pub const fn type_byte(self) -> u8 {
        match self {
            MsgKind::Hello => 0x01,
            MsgKind::HelloAck => 0x02,
            MsgKind::SensorInfo => 0x03,
            MsgKind::Command => 0x10,
            MsgKind::Measurement => 0x11,
            MsgKind::HeartbeatTarget => 0x20,
            MsgKind::HeartbeatRig => 0x21,
        }
    }

    /// Inverse of [`MsgKind::type_byte`].
    pub const fn from_type_byte(b: u8) -> Option<MsgKind> {
        match b {
            0x01 => Some(MsgKind::Hello),
            0x02 => Some(MsgKind::HelloAck),
            0x03 => Some(MsgKind::SensorInfo),
            0x10 => Some(MsgKind::Command),
            0x11 => Some(MsgKind::Measurement),
            0x20 => Some(MsgKind::HeartbeatTarget),
            0x21 => Some(MsgKind::HeartbeatRig),
            _ => None,
        }
    }
}

/// Which side of the link sent a message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Origin {
    /// The target computer running the control loop.
    Target,
    /// The DAC/ADC bridge driving the amplifier.
    Rig,
}

/// Capability bits exchanged in [`Hello`] and [`HelloAck`].
///
/// In a `Hello` they are the capabilities the target wants; in a `HelloAck`
/// those the rig grants (the intersection with what it supports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Capabilities(pub u16);

impl Capabilities {
    /// The rig accepts set-points as DAC codes.
    pub const DAC_SETPOINT: u16 = 1 << 0;
    /// The rig accepts set-points in volts.
    pub const VOLTAGE_SETPOINT: u16 = 1 << 1;
    /// A load cell is fitted (the force channel is meaningful).
    pub const FORCE_SENSOR: u16 = 1 << 2;
    /// The amplifier output voltage is sampled.
    pub const VOLTAGE_MONITOR: u16 = 1 << 3;
    /// The rig time-stamps measurements with its own clock.
    pub const RIG_TIMESTAMPS: u16 = 1 << 4;
    /// The rig runs the command watchdog.
    pub const WATCHDOG: u16 = 1 << 5;
    /// The link is CAN FD (full measurement with time stamp in one frame).
    pub const CAN_FD: u16 = 1 << 6;
    /// The rig's `Measurement.seq` is its period counter: it counts every
    /// period the rig runs, those it runs on its own clock without a command
    /// included, so a gap in it beyond the gap in `cmd_seq` is the number of
    /// such periods. Without it, `seq` counts the measurements the rig sent.
    /// Only on links whose `Measurement` carries the rig's seq (CAN FD,
    /// serial), never on classic CAN.
    pub const RIG_PERIOD_SEQ: u16 = 1 << 7;

    /// True if every bit of `bits` is set.
    pub const fn contains(self, bits: u16) -> bool {
        self.0 & bits == bits
    }
}

/// First message of a session, target -> rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Hello {
    /// Target's protocol major version.
    pub major: u8,
    /// Target's protocol minor version.
    pub minor: u8,
    /// Capabilities the target wants.
    pub capabilities: Capabilities,
    /// Requested sample (= loop) rate in Hz.
    pub sample_rate_hz: u32,
}

impl Hello {
    /// A `Hello` for this crate's protocol version.
    pub const fn new(capabilities: Capabilities, sample_rate_hz: u32) -> Self {
        Hello { major: PROTOCOL_MAJOR, minor: PROTOCOL_MINOR, capabilities, sample_rate_hz }
    }
}

/// Answer to [`Hello`], rig -> target. It is followed by one [`SensorInfo`]
/// per channel (position, force, voltage).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HelloAck {
    /// Rig's major version (a mismatch means the rig refuses the session).
    pub major: u8,
    /// Minor version in use: the lower of both peers' minors.
    pub minor: u8,
    /// Capabilities granted.
    pub capabilities: Capabilities,
    /// Sample rate the rig actually runs, in Hz (0 if it refuses).
    pub sample_rate_hz: u32,
}

/// Error of [`negotiate`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum VersionError {
    /// The peers' major versions differ.
    #[error("protocol major version mismatch: ours {ours}, theirs {theirs}")]
    MajorMismatch {
        /// Our major version.
        ours: u8,
        /// The peer's major version.
        theirs: u8,
    },
}

/// Rig side of the version negotiation: the [`HelloAck`] to send for a
/// received [`Hello`], given the rig's supported capabilities and the sample
/// rate it can run (`0` = refuse).
///
/// On a major mismatch the rig answers with its own version, no capabilities
/// and sample rate 0, and the target must give up (see [`check_ack`]).
pub fn negotiate(hello: &Hello, supported: Capabilities, sample_rate_hz: u32) -> HelloAck {
    if hello.major != PROTOCOL_MAJOR {
        return HelloAck {
            major: PROTOCOL_MAJOR,
            minor: PROTOCOL_MINOR,
            capabilities: Capabilities(0),
            sample_rate_hz: 0,
        };
    }
    // PROTOCOL_MINOR is 0 today, so clippy sees a no-op; the rule is what matters.
    #[allow(clippy::unnecessary_min_or_max)]
    let minor = hello.minor.min(PROTOCOL_MINOR);
    HelloAck {
        major: PROTOCOL_MAJOR,
        minor,
        capabilities: Capabilities(hello.capabilities.0 & supported.0),
        sample_rate_hz,
    }
}

/// Target side of the version negotiation: accept a [`HelloAck`] or refuse it.
pub fn check_ack(ack: &HelloAck) -> Result<(), VersionError> {
    if ack.major != PROTOCOL_MAJOR {
        return Err(VersionError::MajorMismatch { ours: PROTOCOL_MAJOR, theirs: ack.major });
    }
    Ok(())
}

/// A sampled channel of the rig.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Channel {
    /// Strain-gauge position sensor; range unit on the wire: 1 nm.
    Position = 0,
    /// Load cell; range unit on the wire: 10 mN.
    Force = 1,
    /// Amplifier output voltage monitor; range unit on the wire: 1 mV.
    Voltage = 2,
}

impl Channel {
    /// SI units per LSB of the range fields of [`SensorInfo`] on the wire.
    pub const fn range_unit(self) -> f64 {
        match self {
            Channel::Position => 1e-9,
            Channel::Force => 1e-2,
            Channel::Voltage => 1e-3,
        }
    }

    fn from_u8(v: u8) -> Option<Channel> {
        match v {
            0 => Some(Channel::Position),
            1 => Some(Channel::Force),
            2 => Some(Channel::Voltage),
            _ => None,
        }
    }
}

/// Scale of one ADC channel, rig -> target after the [`HelloAck`].
///
/// Raw count `c` (0 ..= 2^bits - 1) maps linearly to
/// `min + (max - min) * c / (2^bits - 1)` in SI units (m, N, V).
/// On the wire `min` and `max` are signed 24-bit integers in the channel's
/// [`Channel::range_unit`]; this struct stores those integers so that a
/// round trip is exact.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SensorInfo {
    /// Which channel this describes.
    pub channel: Channel,
    /// ADC resolution, 1 ..= 16 bits.
    pub bits: u8,
    /// SI value of count 0, in units of [`Channel::range_unit`] (i24 range).
    pub min_units: i32,
    /// SI value of the full-scale count, in units of [`Channel::range_unit`] (i24 range).
    pub max_units: i32,
}

/// Largest value of a signed 24-bit field.
pub const I24_MAX: i32 = (1 << 23) - 1;
/// Smallest value of a signed 24-bit field.
pub const I24_MIN: i32 = -(1 << 23);

impl SensorInfo {
    /// Build from SI values (m, N, V), rounding to the wire units.
    pub fn from_si(channel: Channel, bits: u8, min: f64, max: f64) -> Result<Self, EncodeError> {
        let unit = channel.range_unit();
        let conv = |v: f64, field: &'static str| -> Result<i32, EncodeError> {
            if !v.is_finite() {
                return Err(EncodeError::NotFinite { field });
            }
            let u = (v / unit).round();
            if u < f64::from(I24_MIN) || u > f64::from(I24_MAX) {
                return Err(EncodeError::OutOfRange { field });
            }
            Ok(u as i32)
        };
        let info = SensorInfo { channel, bits, min_units: conv(min, "min")?, max_units: conv(max, "max")? };
        info.validate()?;
        Ok(info)
    }

    /// Check that the fields fit the wire format.
    pub fn validate(&self) -> Result<(), EncodeError> {
        if self.bits == 0 || self.bits > 16 {
            return Err(EncodeError::OutOfRange { field: "bits" });
        }
        if !(I24_MIN..=I24_MAX).contains(&self.min_units) {
            return Err(EncodeError::OutOfRange { field: "min" });
        }
        if !(I24_MIN..=I24_MAX).contains(&self.max_units) {
            return Err(EncodeError::OutOfRange { field: "max" });
        }
        Ok(())
    }

    /// Lower end of the range in SI units.
    pub fn min_si(&self) -> f64 {
        f64::from(self.min_units) * self.channel.range_unit()
    }

    /// Upper end of the range in SI units.
    pub fn max_si(&self) -> f64 {
        f64::from(self.max_units) * self.channel.range_unit()
    }

    /// Convert a raw ADC count to SI units (m, N or V).
    pub fn to_si(&self, counts: u16) -> f64 {
        let full = ((1u32 << self.bits.clamp(1, 16)) - 1) as f64;
        self.min_si() + (self.max_si() - self.min_si()) * f64::from(counts) / full
    }
}

/// What the rig should output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    /// Raw DAC code (unsigned 16 bit).
    DacCode(u16),
    /// Amplifier output voltage in volts; on the wire a signed 16-bit
    /// integer in units of [`VOLTAGE_LSB_V`] (5 mV), so -163.84 ..= 163.835 V.
    Voltage(f32),
}

impl Setpoint {
    /// The 16-bit wire value and whether it is a voltage.
    pub fn to_wire(self) -> Result<(u16, bool), EncodeError> {
        match self {
            Setpoint::DacCode(c) => Ok((c, false)),
            Setpoint::Voltage(v) => {
                if !v.is_finite() {
                    return Err(EncodeError::NotFinite { field: "setpoint" });
                }
                let code = (f64::from(v) / f64::from(VOLTAGE_LSB_V)).round();
                if code < f64::from(i16::MIN) || code > f64::from(i16::MAX) {
                    return Err(EncodeError::OutOfRange { field: "setpoint" });
                }
                Ok(((code as i16) as u16, true))
            }
        }
    }

    /// Inverse of [`Setpoint::to_wire`].
    pub fn from_wire(raw: u16, is_voltage: bool) -> Setpoint {
        if is_voltage {
            Setpoint::Voltage(voltage_from_code(raw as i16))
        } else {
            Setpoint::DacCode(raw)
        }
    }
}

/// Voltage in volts for a wire code (5 mV per LSB).
pub fn voltage_from_code(code: i16) -> f32 {
    (f64::from(code) * f64::from(VOLTAGE_LSB_V)) as f32
}

/// A set-point for one sample period, target -> rig.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Command sequence number, incremented by one per command (wraps).
    /// Classic CAN carries only its low 8 bits.
    pub seq: u16,
    /// What to output.
    pub setpoint: Setpoint,
    /// Amplifier output enabled. While false the rig outputs 0 V.
    pub enable: bool,
    /// Ask the rig to enter its safe state (ramp to 0 V, then disable).
    pub safe_state: bool,
    /// Target's clock when the command was sent, in microseconds (wraps
    /// after 2^32 us, about 71.6 minutes).
    pub target_timestamp_us: u32,
}

/// Bits of the command flags byte on the wire.
pub mod command_flags {
    /// [`super::Command::enable`].
    pub const ENABLE: u8 = 1 << 0;
    /// [`super::Command::safe_state`].
    pub const SAFE_STATE: u8 = 1 << 1;
    /// The set-point is a voltage (else a DAC code).
    pub const VOLTAGE: u8 = 1 << 2;
}

impl Command {
    /// Flags byte for the wire (requires the set-point kind).
    pub(crate) fn flags(&self, is_voltage: bool) -> u8 {
        let mut f = 0;
        if self.enable {
            f |= command_flags::ENABLE;
        }
        if self.safe_state {
            f |= command_flags::SAFE_STATE;
        }
        if is_voltage {
            f |= command_flags::VOLTAGE;
        }
        f
    }
}

/// Status and fault bits of a [`Measurement`]. Classic CAN carries the low
/// byte only; the high byte is reserved for minor versions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Status(pub u16);

impl Status {
    /// Amplifier output enabled.
    pub const ENABLED: u16 = 1 << 0;
    /// The rig is in its safe state.
    pub const SAFE_STATE: u16 = 1 << 1;
    /// A sensor reading is implausible (open/short, out of range).
    pub const SENSOR_FAULT: u16 = 1 << 2;
    /// The amplifier reports a fault (over-current, over-temperature).
    pub const AMP_FAULT: u16 = 1 << 3;
    /// The rig missed its sample deadline.
    pub const OVERRUN: u16 = 1 << 4;
    /// The command watchdog expired.
    pub const WATCHDOG: u16 = 1 << 5;
    /// The set-point was clipped to the rig's limits.
    pub const CLIPPED: u16 = 1 << 6;
    /// No new command arrived for this period; the previous one was reused.
    pub const STALE_COMMAND: u16 = 1 << 7;

    /// True if every bit of `bits` is set.
    pub const fn contains(self, bits: u16) -> bool {
        self.0 & bits == bits
    }

    /// True if any fault bit (sensor, amplifier, overrun, watchdog) is set.
    pub const fn any_fault(self) -> bool {
        self.0 & (Self::SENSOR_FAULT | Self::AMP_FAULT | Self::OVERRUN | Self::WATCHDOG) != 0
    }
}

/// One sample, rig -> target, sent once per sample period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Measurement {
    /// Rig's own measurement counter (wraps).
    pub seq: u16,
    /// `seq` of the last command the rig applied before sampling (wraps).
    pub cmd_seq: u16,
    /// Rig's clock at the sampling instant, microseconds (wraps).
    pub rig_timestamp_us: u32,
    /// Position sensor, raw ADC counts (see [`SensorInfo`]).
    pub position: u16,
    /// Load cell, raw ADC counts.
    pub force: u16,
    /// Amplifier voltage monitor, raw ADC counts.
    pub voltage: u16,
    /// Status and fault flags.
    pub status: Status,
}

/// Operating state reported in a [`Heartbeat`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum State {
    /// Booting or waiting for `Hello`.
    Init = 0,
    /// Session established, output disabled.
    Idle = 1,
    /// Loop running, output enabled.
    Running = 2,
    /// Safe state: output ramped to 0 V and disabled until re-enabled.
    SafeState = 3,
    /// Latched fault; see the fault code.
    Fault = 4,
}

impl State {
    fn from_u8(v: u8) -> Option<State> {
        match v {
            0 => Some(State::Init),
            1 => Some(State::Idle),
            2 => Some(State::Running),
            3 => Some(State::SafeState),
            4 => Some(State::Fault),
            _ => None,
        }
    }
}

/// Fault code of a [`Heartbeat`]. Unknown codes are kept as they are, so
/// that a newer peer's codes pass through an older decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct FaultCode(pub u8);

impl FaultCode {
    /// No fault.
    pub const NONE: FaultCode = FaultCode(0);
    /// Sensor implausible; reason = channel (0 position, 1 force, 2 voltage).
    pub const SENSOR: FaultCode = FaultCode(1);
    /// Amplifier fault; reason = amplifier-specific code.
    pub const AMPLIFIER: FaultCode = FaultCode(2);
    /// Sample deadline missed; reason = number of overruns.
    pub const OVERRUN: FaultCode = FaultCode(3);
    /// Command watchdog expired; reason = periods without command.
    pub const WATCHDOG: FaultCode = FaultCode(4);
    /// Voltage limit exceeded; reason = voltage in units of 10 mV.
    pub const OVER_VOLTAGE: FaultCode = FaultCode(5);
    /// Protocol version mismatch; reason = peer major << 8 | minor.
    pub const VERSION: FaultCode = FaultCode(6);
    /// Peer heartbeat lost; reason = milliseconds since the last one.
    pub const LINK_LOST: FaultCode = FaultCode(7);
    /// Internal error; reason = implementation-specific.
    pub const INTERNAL: FaultCode = FaultCode(8);

    /// Human-readable name.
    pub const fn name(self) -> &'static str {
        match self.0 {
            0 => "none",
            1 => "sensor fault",
            2 => "amplifier fault",
            3 => "overrun",
            4 => "watchdog",
            5 => "over-voltage",
            6 => "protocol version mismatch",
            7 => "link lost",
            8 => "internal error",
            _ => "unknown fault",
        }
    }
}

/// Liveness and health, sent by both sides every [`HEARTBEAT_PERIOD`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Heartbeat {
    /// Who sent it (selects the CAN id / type byte).
    pub origin: Origin,
    /// Sender's state.
    pub state: State,
    /// Latched fault, [`FaultCode::NONE`] if none.
    pub fault: FaultCode,
    /// Fault-specific detail (see each [`FaultCode`]).
    pub fault_reason: u16,
    /// Frames the sender dropped or found missing (sequence gaps), saturating.
    pub frames_dropped: u16,
    /// Frames the sender received with a bad CRC or encoding, saturating.
    pub crc_errors: u16,
}

/// Any message of the protocol.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Msg {
    /// See [`Hello`].
    Hello(Hello),
    /// See [`HelloAck`].
    HelloAck(HelloAck),
    /// See [`SensorInfo`].
    SensorInfo(SensorInfo),
    /// See [`Command`].
    Command(Command),
    /// See [`Measurement`].
    Measurement(Measurement),
    /// See [`Heartbeat`].
    Heartbeat(Heartbeat),
}

impl Msg {
    /// The kind of this message.
    pub const fn kind(&self) -> MsgKind {
        match self {
            Msg::Hello(_) => MsgKind::Hello,
            Msg::HelloAck(_) => MsgKind::HelloAck,
            Msg::SensorInfo(_) => MsgKind::SensorInfo,
            Msg::Command(_) => MsgKind::Command,
            Msg::Measurement(_) => MsgKind::Measurement,
            Msg::Heartbeat(h) => match h.origin {
                Origin::Target => MsgKind::HeartbeatTarget,
                Origin::Rig => MsgKind::HeartbeatRig,
            },
        }
    }

    /// What survives a trip over classic CAN: the command `seq` keeps its
    /// low 8 bits; a measurement keeps the low 8 bits of `cmd_seq` (its
    /// `seq` decodes equal to that), no time stamp and the low status byte.
    /// Other messages are unchanged. For CAN FD and serial the round trip
    /// is exact.
    pub fn classic_projection(&self) -> Msg {
        match *self {
            Msg::Command(c) => Msg::Command(Command { seq: c.seq & 0xFF, ..c }),
            Msg::Measurement(m) => Msg::Measurement(Measurement {
                seq: m.cmd_seq & 0xFF,
                cmd_seq: m.cmd_seq & 0xFF,
                rig_timestamp_us: 0,
                status: Status(m.status.0 & 0xFF),
                ..m
            }),
            other => other,
        }
    }
}

// ---- shared payload layouts (little-endian) -------------------------------

/// Payload length of `Hello`, `HelloAck`, `SensorInfo` and `Heartbeat` on every link.
pub const SMALL_PAYLOAD_LEN: usize = 8;

pub(crate) fn put_u16(buf: &mut [u8], at: usize, v: u16) {
    buf[at..at + 2].copy_from_slice(&v.to_le_bytes());
}

pub(crate) fn put_u32(buf: &mut [u8], at: usize, v: u32) {
    buf[at..at + 4].copy_from_slice(&v.to_le_bytes());
}

pub(crate) fn get_u16(buf: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([buf[at], buf[at + 1]])
}

pub(crate) fn get_u32(buf: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([buf[at], buf[at + 1], buf[at + 2], buf[at + 3]])
}

fn put_i24(buf: &mut [u8], at: usize, v: i32) {
    let b = v.to_le_bytes();
    buf[at..at + 3].copy_from_slice(&b[..3]);
}

fn get_i24(buf: &[u8], at: usize) -> i32 {
    // Sign-extend from bit 23.
    let raw = i32::from_le_bytes([buf[at], buf[at + 1], buf[at + 2], 0]);
    (raw << 8) >> 8
}

pub(crate) fn check_out(buf: &[u8], needed: usize) -> Result<(), EncodeError> {
    if buf.len() < needed {
        return Err(EncodeError::BufferTooSmall { needed, available: buf.len() });
    }
    Ok(())
}

pub(crate) fn check_in(kind: MsgKind, data: &[u8], needed: usize) -> Result<(), DecodeError> {
    if data.len() < needed {
        return Err(DecodeError::TooShort { kind, needed, got: data.len() });
    }
    Ok(())
}

/// Encode the 8-byte payloads shared by all links (Hello, HelloAck,
/// SensorInfo, Heartbeat). Link modules encode `Command` and `Measurement`
/// themselves and never pass them here.
pub(crate) fn encode_small(msg: &Msg, out: &mut [u8]) -> Result<usize, EncodeError> {
    check_out(out, SMALL_PAYLOAD_LEN)?;
    match msg {
        Msg::Hello(Hello { major, minor, capabilities, sample_rate_hz })
        | Msg::HelloAck(HelloAck { major, minor, capabilities, sample_rate_hz }) => {
            out[0] = *major;
            out[1] = *minor;
            put_u16(out, 2, capabilities.0);
            put_u32(out, 4, *sample_rate_hz);
        }
        Msg::SensorInfo(s) => {
            s.validate()?;
            out[0] = s.channel as u8;
            out[1] = s.bits;
            put_i24(out, 2, s.min_units);
            put_i24(out, 5, s.max_units);
        }
        Msg::Heartbeat(h) => {
            out[0] = h.state as u8;
            out[1] = h.fault.0;
            put_u16(out, 2, h.fault_reason);
            put_u16(out, 4, h.frames_dropped);
            put_u16(out, 6, h.crc_errors);
        }
        Msg::Command(_) | Msg::Measurement(_) => return Err(EncodeError::OutOfRange { field: "kind" }),
    }
    Ok(SMALL_PAYLOAD_LEN)
}

/// Decode the 8-byte payloads shared by all links. Extra trailing bytes are
/// ignored (minor-version extensions). Link modules decode `Command` and
/// `Measurement` themselves.
pub(crate) fn decode_small(kind: MsgKind, data: &[u8]) -> Result<Msg, DecodeError> {
    check_in(kind, data, SMALL_PAYLOAD_LEN)?;
    Ok(match kind {
        MsgKind::Hello | MsgKind::HelloAck => {
            let (major, minor) = (data[0], data[1]);
            let capabilities = Capabilities(get_u16(data, 2));
            let sample_rate_hz = get_u32(data, 4);
            if kind == MsgKind::Hello {
                Msg::Hello(Hello { major, minor, capabilities, sample_rate_hz })
            } else {
                Msg::HelloAck(HelloAck { major, minor, capabilities, sample_rate_hz })
            }
        }
        MsgKind::SensorInfo => {
            let channel = Channel::from_u8(data[0])
                .ok_or(DecodeError::InvalidField { field: "channel", value: u32::from(data[0]) })?;
            let bits = data[1];
            if bits == 0 || bits > 16 {
                return Err(DecodeError::InvalidField { field: "bits", value: u32::from(bits) });
            }
            Msg::SensorInfo(SensorInfo { channel, bits, min_units: get_i24(data, 2), max_units: get_i24(data, 5) })
        }
        MsgKind::HeartbeatTarget | MsgKind::HeartbeatRig => {
            let state = State::from_u8(data[0])
                .ok_or(DecodeError::InvalidField { field: "state", value: u32::from(data[0]) })?;
            Msg::Heartbeat(Heartbeat {
                origin: if kind == MsgKind::HeartbeatTarget { Origin::Target } else { Origin::Rig },
                state,
                fault: FaultCode(data[1]),
                fault_reason: get_u16(data, 2),
                frames_dropped: get_u16(data, 4),
                crc_errors: get_u16(data, 6),
            })
        }
        MsgKind::Command | MsgKind::Measurement => return Err(DecodeError::UnknownType(kind.type_byte())),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn i24_round_trip() {
        let mut b = [0u8; 3];
        for v in [0, 1, -1, I24_MAX, I24_MIN, 123_456, -654_321] {
            put_i24(&mut b, 0, v);
            assert_eq!(get_i24(&b, 0), v);
        }
    }

    #[test]
    fn setpoint_voltage_scale() {
        assert_eq!(Setpoint::Voltage(150.0).to_wire(), Ok((30000, true)));
        assert_eq!(Setpoint::Voltage(-0.005).to_wire(), Ok((0xFFFF, true)));
        assert!(Setpoint::Voltage(200.0).to_wire().is_err());
        assert!(Setpoint::Voltage(f32::NAN).to_wire().is_err());
        assert_eq!(Setpoint::from_wire(30000, true), Setpoint::Voltage(150.0));
    }

    #[test]
    fn sensor_scale() {
        let s = SensorInfo::from_si(Channel::Position, 16, 0.0, 100e-6).expect("valid");
        assert_eq!(s.max_units, 100_000);
        assert!((s.to_si(65535) - 100e-6).abs() < 1e-15);
        assert!((s.to_si(0)).abs() < 1e-15);
        assert!(SensorInfo::from_si(Channel::Position, 17, 0.0, 1e-6).is_err());
        assert!(SensorInfo::from_si(Channel::Position, 16, 0.0, 1.0).is_err());
    }

    #[test]
    fn negotiation() {
        let hello =
            Hello { major: PROTOCOL_MAJOR, minor: 9, capabilities: Capabilities(0b111), sample_rate_hz: 10_000 };
        let ack = negotiate(&hello, Capabilities(0b101), 10_000);
        assert_eq!(ack.minor, PROTOCOL_MINOR);
        assert_eq!(ack.capabilities, Capabilities(0b101));
        assert!(check_ack(&ack).is_ok());
        let bad = negotiate(&Hello { major: 2, ..hello }, Capabilities(0xFFFF), 10_000);
        assert_eq!(bad.capabilities, Capabilities(0));
        assert_eq!(bad.sample_rate_hz, 0);
        let theirs = HelloAck { major: 2, ..ack };
        assert!(matches!(check_ack(&theirs), Err(VersionError::MajorMismatch { theirs: 2, .. })));
    }
}
