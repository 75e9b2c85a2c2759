//! Default gains and filter settings for the reference rig, chosen with the
//! discrete-time loop analysis of [`crate::analysis`] (see `docs/gains.md`).

use crate::params::{FilterParams, SmcGains};

/// Disturbance observer gains.
pub const OBSERVER: SmcGains = SmcGains { c: 10_000.0, d: 30_000.0, k_u: 0.01 };
/// Position controller gains.
pub const CONTROLLER: SmcGains = SmcGains { c: 10_000.0, d: 100_000.0, k_u: 0.0006 };
/// Force controller gains.
pub const FORCE_CONTROLLER: SmcGains = SmcGains { c: 10_000.0, d: 10_000.0, k_u: 1.0e-10 };
/// Filters.
pub const FILTER: FilterParams =
    FilterParams { velocity_cutoff_hz: 1000.0, hysteresis_input_cutoff_hz: 1000.0, compensation_cutoff_hz: 500.0 };
