//! Faults: what makes the kernel leave normal operation, each with its reason.
//! A fault latches; the output goes to the configured safe voltage in the same
//! period and stays there until [`crate::kernel::Kernel::reset`].

use crate::duhem::DuhemError;

/// A measured channel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channel {
    /// Position sensor.
    Position,
    /// Force sensor.
    Force,
    /// Amplifier voltage monitor.
    Voltage,
}

impl Channel {
    /// Lower-case name, as in logs.
    pub const fn name(self) -> &'static str {
        match self {
            Channel::Position => "position",
            Channel::Force => "force",
            Channel::Voltage => "voltage",
        }
    }
}

impl core::fmt::Display for Channel {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(self.name())
    }
}

/// Why the kernel went to its safe state.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum Fault {
    /// A measurement was NaN or infinite.
    #[error("{channel} measurement is not finite")]
    NonFiniteMeasurement {
        /// The channel.
        channel: Channel,
    },
    /// A measurement lay outside its sensor's range.
    #[error("{channel} measurement {value:e} outside [{min:e}, {max:e}]")]
    OutOfRange {
        /// The channel.
        channel: Channel,
        /// The reading.
        value: f64,
        /// Lower bound.
        min: f64,
        /// Upper bound.
        max: f64,
    },
    /// The measurement's sequence number did not advance.
    #[error("measurement stale for {periods} periods")]
    StaleMeasurement {
        /// How many periods without a new measurement.
        periods: u32,
    },
    /// `|x_ref - x|` exceeded `limits.following_error_max_m`.
    #[error("following error {error_m:e} m exceeds {limit_m:e} m")]
    FollowingError {
        /// The error in m.
        error_m: f64,
        /// The limit in m.
        limit_m: f64,
    },
    /// `|F_ref - F_ext_hat|` exceeded `limits.force_error_max_n`.
    #[error("force error {error_n:e} N exceeds {limit_n:e} N")]
    ForceError {
        /// The error in N.
        error_n: f64,
        /// The limit in N.
        limit_n: f64,
    },
    /// The hysteresis estimator met an ill-posed state (paper-notes item 6).
    #[error("hysteresis model: {0}")]
    Model(DuhemError),
    /// The computed command was not finite (a setpoint or estimate went bad).
    #[error("computed command is not finite")]
    NonFiniteCommand,
    /// The setpoint was NaN or infinite.
    #[error("setpoint is not finite")]
    NonFiniteSetpoint,
    /// Reported by the transport or the rig, not detected in the kernel.
    #[error("external fault code {code}")]
    External {
        /// The code from the link (see docs/protocol.md).
        code: u16,
    },
}

impl Fault {
    /// A stable numeric code for logs, exit codes and the wire protocol.
    pub const fn code(&self) -> u16 {
        match self {
            Fault::NonFiniteMeasurement { .. } => 1,
            Fault::OutOfRange { .. } => 2,
            Fault::StaleMeasurement { .. } => 3,
            Fault::FollowingError { .. } => 4,
            Fault::ForceError { .. } => 5,
            Fault::Model(_) => 6,
            Fault::NonFiniteCommand => 7,
            Fault::NonFiniteSetpoint => 8,
            Fault::External { .. } => 9,
        }
    }

    /// A short stable name for logs.
    pub const fn name(&self) -> &'static str {
        match self {
            Fault::NonFiniteMeasurement { .. } => "non_finite_measurement",
            Fault::OutOfRange { .. } => "out_of_range",
            Fault::StaleMeasurement { .. } => "stale_measurement",
            Fault::FollowingError { .. } => "following_error",
            Fault::ForceError { .. } => "force_error",
            Fault::Model(_) => "model_ill_posed",
            Fault::NonFiniteCommand => "non_finite_command",
            Fault::NonFiniteSetpoint => "non_finite_setpoint",
            Fault::External { .. } => "external",
        }
    }
}
