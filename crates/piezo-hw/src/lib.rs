//! # piezo-hw: the wire protocol between the target computer and the rig
//!
//! The rig is a DAC/ADC bridge that drives a piezo amplifier (0..150 V)
//! and samples a strain-gauge position sensor, a load cell and the
//! amplifier voltage. The target computer runs the control loop and talks
//! to the rig over classic CAN, CAN FD, a serial link, or CAN through an
//! SLCAN (Lawicel) adapter.
//!
//! * [`protocol`] — the messages in SI units and their sans-IO encodings
//!   per link ([`protocol::classic`], [`protocol::fd`], [`protocol::serial`]).
//! * [`can`] — CAN frames independent of any driver.
//! * [`slcan`] — the Lawicel ASCII codec and a streaming line decoder.
//! * [`busload`] — the load of the cyclic traffic, and a check that
//!   refuses what a link cannot carry.
//! * [`transport`] — blocking transports with timeouts over the codecs.
//! * [`link`] — a transport from a `--link` address and a protocol name.
//! * [`rt`] — the real-time loop of `piezo-rt` (kernel + transport + log).
//! * [`emu`] — the emulated rig of `piezo-rig-emu`.
//! * [`cli`] — the command lines of `piezo-rt` and `piezo-rig-emu`.
//! * [`mcaplog`] — MCAP logging off the real-time thread.
//! * [`sys`] — pseudo-terminals and the real-time thread set-up (Linux).
//!
//! The wire format is specified in `docs/protocol.md`.
//!
//! ```
//! use piezo_hw::protocol::{classic, Command, Msg, Setpoint};
//!
//! let cmd = Msg::Command(Command {
//!     seq: 7,
//!     setpoint: Setpoint::Voltage(42.5),
//!     enable: true,
//!     safe_state: false,
//!     target_timestamp_us: 1_000,
//! });
//! let mut buf = [0u8; 8];
//! let (id, len) = classic::encode(&cmd, 1, &mut buf).unwrap();
//! assert_eq!((id, len), (0x101, 8));
//! assert_eq!(classic::decode(u32::from(id), &buf[..len]).unwrap(), (1, cmd));
//! ```
#![cfg_attr(test, allow(clippy::unwrap_used, clippy::panic))]

pub mod busload;
pub mod can;
pub mod cli;
pub mod emu;
pub mod link;
pub mod mcaplog;
pub mod protocol;
pub mod rt;
pub mod slcan;
pub mod sys;
pub mod transport;
