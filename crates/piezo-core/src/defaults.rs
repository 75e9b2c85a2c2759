//! Default gains and filter settings for the reference rig, chosen with the
//! discrete-time loop analysis of [`crate::analysis`] (see `docs/gains.md`).

use crate::params::{FilterParams, SmcGains};

/// Disturbance observer gains.
pub const OBSERVER: SmcGains = SmcGains { c: 10_500.0, d: 20_800.0, k_u: 0.0103 };
/// Position controller gains.
pub const CONTROLLER: SmcGains = SmcGains { c: 296_000.0, d: 200_000.0, k_u: 2.15e-5 };
/// Force controller gains.
pub const FORCE_CONTROLLER: SmcGains = SmcGains { c: 10_000.0, d: 10_000.0, k_u: 1.0e-10 };
/// Filters: the value of each `[filter]` key a configuration leaves out (docs/config.md);
/// `configs/pst150.toml` sets its own (docs/gains.md).
pub const FILTER: FilterParams = FilterParams {
    velocity_cutoff_hz: 2000.0,
    hysteresis_input_cutoff_hz: 1000.0,
    compensation_cutoff_hz: 470.0,
    position_compensation_cutoff_hz: 230.0,
    compensation_lead_s: 1.1e-4,
    compensation_lead_cutoff_hz: 260.0,
};
