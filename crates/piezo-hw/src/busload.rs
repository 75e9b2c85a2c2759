//! Bus load of the cyclic traffic, and a check that refuses a link that
//! cannot carry a loop rate.
//!
//! The cyclic traffic per loop period is one `Command` and one
//! `Measurement`; on top of that each side sends a `Heartbeat` every
//! [`HEARTBEAT_PERIOD`]. CAN is a shared bus, so all frames add up; a
//! serial link is full duplex, so each direction is counted on its own and
//! the busier direction is the load.
//!
//! CAN frames are counted with worst-case bit stuffing (11-bit ids):
//!
//! * classic: `8n + 47 + floor((34 + 8n - 1) / 4)` bits for `n` data bytes
//!   (an 8-byte frame: 111 bits unstuffed, 135 worst case, including the
//!   3-bit interframe space);
//! * CAN FD: see [`fd_frame_bits`] (arbitration and data phase separately,
//!   stuff-count field, CRC-17/21 with its fixed stuff bits).
//!
//! Serial bytes are 10 bits (start, 8 data, stop).

use crate::protocol::{classic, fd, serial, MsgKind, HEARTBEAT_PERIOD};
use core::fmt;

/// Default load limit: 70 % of the link's capacity.
pub const DEFAULT_LOAD_LIMIT: f64 = 0.70;

/// A link and its bit rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LinkConfig {
    /// Classic CAN at `bitrate` bit/s.
    ClassicCan {
        /// Bit rate in bit/s.
        bitrate: u32,
    },
    /// CAN FD with bit-rate switch.
    CanFd {
        /// Nominal (arbitration) bit rate in bit/s.
        arbitration_bitrate: u32,
        /// Data-phase bit rate in bit/s.
        data_bitrate: u32,
    },
    /// Serial bridge (8N1, 10 bits per byte), full duplex.
    Serial {
        /// Baud rate in bit/s.
        baud: u32,
    },
}

impl fmt::Display for LinkConfig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkConfig::ClassicCan { bitrate } => write!(f, "classic CAN at {bitrate} bit/s"),
            LinkConfig::CanFd { arbitration_bitrate, data_bitrate } => {
                write!(f, "CAN FD at {arbitration_bitrate}/{data_bitrate} bit/s")
            }
            LinkConfig::Serial { baud } => write!(f, "serial at {baud} baud"),
        }
    }
}

/// Errors of [`bus_load`] and [`check`].
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum BusLoadError {
    /// The traffic needs more than the allowed share of the link.
    #[error(
        "bus load {:.2} % exceeds the limit of {:.1} % ({link}, {loop_hz} Hz loop)",
        load * 100.0,
        limit * 100.0
    )]
    Overloaded {
        /// Computed load fraction (may exceed 1).
        load: f64,
        /// Allowed load fraction.
        limit: f64,
        /// The link.
        link: LinkConfig,
        /// The loop rate in Hz.
        loop_hz: f64,
    },
    /// A bit rate is zero or the loop rate is not a positive finite number.
    #[error("invalid configuration: {0}")]
    Invalid(&'static str),
}

/// Load of a configuration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusLoad {
    /// Fraction of the link's capacity used (busier direction on serial).
    pub load: f64,
    /// Time on the wire of one loop period's command + measurement, seconds
    /// (on serial: the busier direction's frame).
    pub cycle_time_s: f64,
    /// Highest loop rate that stays under 100 % load, Hz.
    pub max_loop_hz: f64,
}

/// Bits on a classic CAN bus of a data frame with an 11-bit id and `n`
/// data bytes (0..=8), including the 3-bit interframe space. With
/// `worst_case` every possible stuff bit is counted, else none.
pub const fn classic_frame_bits(n: u32, worst_case: bool) -> u32 {
    // SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8n, CRC 15: 34 + 8n stuffable bits.
    let stuffable = 34 + 8 * n;
    // CRC delimiter 1, ACK 2, EOF 7, IFS 3.
    let fixed = 13;
    let stuff = if worst_case { (stuffable - 1) / 4 } else { 0 };
    stuffable + fixed + stuff
}

/// Bits of a CAN FD frame (11-bit id, bit-rate switch, `n` data bytes, a
/// valid FD length) as `(nominal_bits, data_bits)`: the bits sent at the
/// arbitration rate and at the data rate. With `worst_case` every possible
/// dynamic stuff bit is counted.
///
/// * Arbitration phase: SOF, 11-bit id, RRS, IDE, FDF, res, BRS (17 bits,
///   up to 4 stuff bits), then CRC delimiter, ACK slot, ACK delimiter, EOF
///   7, IFS 3 (13 bits) — counted at the nominal rate (the CRC delimiter is
///   partly at the data rate; counting it nominal is conservative).
/// * Data phase: ESI, DLC 4, data `8n` (dynamic stuffing continues over
///   the whole region from SOF, `floor((L - 1) / 4)` in all), stuff count
///   4 bits, CRC 17 (n <= 16) or 21, and fixed stuff bits: one per 4 bits
///   of stuff count + CRC (6 for CRC-17, 7 for CRC-21).
pub const fn fd_frame_bits(n: u32, worst_case: bool) -> (u32, u32) {
    let arb_stuffable = 17;
    let data_stuffable = 5 + 8 * n;
    let (dyn_arb, dyn_data) = if worst_case {
        let total = (arb_stuffable + data_stuffable - 1) / 4;
        let arb = (arb_stuffable - 1) / 4;
        (arb, total - arb)
    } else {
        (0, 0)
    };
    let (crc, fixed_stuff) = if n <= 16 { (17, 6) } else { (21, 7) };
    let nominal = arb_stuffable + dyn_arb + 13;
    let data = data_stuffable + dyn_data + 4 + crc + fixed_stuff;
    (nominal, data)
}

/// Seconds on the wire of one CAN FD frame of `n` data bytes.
pub fn fd_frame_time(n: u32, arbitration_bitrate: u32, data_bitrate: u32, worst_case: bool) -> f64 {
    let (nom, data) = fd_frame_bits(n, worst_case);
    f64::from(nom) / f64::from(arbitration_bitrate) + f64::from(data) / f64::from(data_bitrate)
}

fn fd_len(kind: MsgKind) -> u32 {
    let n = crate::can::fd_padded_len(fd::payload_len(kind)).unwrap_or(64);
    n as u32
}

/// Load of the cyclic traffic of a `loop_hz` loop on `link`.
pub fn bus_load(link: &LinkConfig, loop_hz: f64) -> Result<BusLoad, BusLoadError> {
    if !(loop_hz.is_finite() && loop_hz > 0.0) {
        return Err(BusLoadError::Invalid("loop rate must be positive and finite"));
    }
    // Heartbeats per second, per direction.
    let hb_hz = 1.0 / HEARTBEAT_PERIOD.as_secs_f64();
    let (cycle, per_second) = match *link {
        LinkConfig::ClassicCan { bitrate } => {
            if bitrate == 0 {
                return Err(BusLoadError::Invalid("bit rate is zero"));
            }
            let bit = 1.0 / f64::from(bitrate);
            let frame = f64::from(classic_frame_bits(classic::FRAME_LEN as u32, true)) * bit;
            let cycle = 2.0 * frame;
            (cycle, cycle * loop_hz + 2.0 * hb_hz * frame)
        }
        LinkConfig::CanFd { arbitration_bitrate, data_bitrate } => {
            if arbitration_bitrate == 0 || data_bitrate == 0 {
                return Err(BusLoadError::Invalid("bit rate is zero"));
            }
            let t = |k| fd_frame_time(fd_len(k), arbitration_bitrate, data_bitrate, true);
            let cycle = t(MsgKind::Command) + t(MsgKind::Measurement);
            let hb = t(MsgKind::HeartbeatRig);
            (cycle, cycle * loop_hz + 2.0 * hb_hz * hb)
        }
        LinkConfig::Serial { baud } => {
            if baud == 0 {
                return Err(BusLoadError::Invalid("baud rate is zero"));
            }
            let byte = 10.0 / f64::from(baud);
            let t = |k| serial::encoded_len(k) as f64 * byte;
            let hb = t(MsgKind::HeartbeatRig);
            let down = t(MsgKind::Command);
            let up = t(MsgKind::Measurement);
            let busier = down.max(up);
            (busier, busier * loop_hz + hb_hz * hb)
        }
    };
    Ok(BusLoad { load: per_second, cycle_time_s: cycle, max_loop_hz: 1.0 / cycle })
}

/// [`bus_load`], refused with [`BusLoadError::Overloaded`] if the load
/// exceeds `limit` (a fraction, e.g. [`DEFAULT_LOAD_LIMIT`]).
pub fn check(link: &LinkConfig, loop_hz: f64, limit: f64) -> Result<BusLoad, BusLoadError> {
    if !(limit.is_finite() && limit > 0.0) {
        return Err(BusLoadError::Invalid("load limit must be positive and finite"));
    }
    let l = bus_load(link, loop_hz)?;
    if l.load > limit {
        return Err(BusLoadError::Overloaded { load: l.load, limit, link: *link, loop_hz });
    }
    Ok(l)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classic_frame_sizes() {
        assert_eq!(classic_frame_bits(8, false), 111);
        assert_eq!(classic_frame_bits(8, true), 135);
        assert_eq!(classic_frame_bits(0, true), 55);
    }

    #[test]
    fn fd_frame_sizes() {
        // 16 bytes: nominal 17 + 4 + 13 = 34; data 5 + 128 + 33 + 4 + 17 + 6 = 193.
        assert_eq!(fd_frame_bits(16, true), (34, 193));
        assert_eq!(fd_frame_bits(16, false), (30, 160));
        // 64 bytes: CRC-21, 7 fixed stuff bits.
        assert_eq!(fd_frame_bits(64, true), (34, 5 + 512 + 129 + 4 + 21 + 7));
    }

    #[test]
    fn ten_khz_on_classic_can_is_refused() {
        let link = LinkConfig::ClassicCan { bitrate: 1_000_000 };
        let err = check(&link, 10_000.0, DEFAULT_LOAD_LIMIT).expect_err("must be refused");
        let text = err.to_string();
        assert!(text.contains("270."), "{text}");
        assert!(text.contains("70.0 %"), "{text}");
        // About 9,000 worst-case 8-byte frames per second fit.
        let l = bus_load(&link, 1.0).expect("load");
        assert!((1.0 / (l.cycle_time_s / 2.0) - 7407.4).abs() < 1.0);
        assert!(check(&link, 2_000.0, DEFAULT_LOAD_LIMIT).is_ok());
    }

    #[test]
    fn invalid_inputs() {
        let link = LinkConfig::Serial { baud: 0 };
        assert!(matches!(bus_load(&link, 1.0), Err(BusLoadError::Invalid(_))));
        let link = LinkConfig::Serial { baud: 3_000_000 };
        assert!(bus_load(&link, f64::NAN).is_err());
        assert!(bus_load(&link, -1.0).is_err());
        assert!(check(&link, 1.0, 0.0).is_err());
    }
}
