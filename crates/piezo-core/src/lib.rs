//! # piezo-core
//!
//! The real-time kernel of piezo-smc: sliding-mode control of piezoelectric stack
//! actuators after Sabanovic & Abidi, "Sliding Mode Based Piezoelectric Actuator
//! Control".
//!
//! * [`plant`]: the stack model (1)-(7) with Duhem hysteresis, amplifier, sensors: the simulated rig;
//! * [`duhem`]: the hysteresis law (7), in the plant and as the `v_h` estimator;
//! * [`observer`]: the sliding-mode disturbance observer (9)-(14);
//! * [`controller`]: sliding-mode position (14)/(17) and force controllers;
//! * [`pid`]: the PID-with-notches baseline (mode `position_pid`);
//! * [`learning`]: the learned feed-forward for periodic references;
//! * [`kernel`]: one `step` per control period: checks, filters, observer,
//!   force estimate (16), controller, compensation (15), limits;
//! * [`mod@reference`]: allocation-free reference generators;
//! * [`isa`]: the instruction set the kernel step runs on (AVX where detected);
//! * [`analysis`]: discrete-time closed-loop poles and margins;
//! * [`scenario`]: kernel and rig in closed loop;
//! * `config` (feature `std`): the TOML configuration.
//!
//! `no_std` without the default `std` feature. SI units throughout.
#![doc = include_str!("../README.md")]
#![cfg_attr(not(feature = "std"), no_std)]
// `unsafe` only in `isa` (the call into the AVX copy of the kernel step).
#![deny(unsafe_code)]

#[cfg(feature = "serde")]
extern crate alloc;

pub mod analysis;
mod closed_form;
#[cfg(feature = "std")]
pub mod config;
pub mod controller;
pub mod defaults;
pub mod discrete;
pub mod duhem;
pub mod filter;
pub mod isa;
pub mod kernel;
pub mod learning;
pub mod observer;
pub mod params;
pub mod pid;
pub mod plant;
pub mod reference;
pub mod safety;
pub mod scenario;
pub mod smc;

pub use kernel::{Kernel, Measurement, Mode, Output, State, Telemetry};
pub use params::{KernelParams, ParamError, RigParams};
pub use plant::{ExternalForce, SimulatedRig};
pub use reference::{Reference, SampledReference, Setpoint, Signal};
pub use safety::Fault;
pub use scenario::{Record, Scenario, Simulation};
