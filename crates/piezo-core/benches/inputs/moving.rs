//! The kernel step's timed input in `benches/kernel.rs`, shared with the
//! examples that time or count the same step (`#[path]`-included): position
//! mode with compensation, a constant setpoint and voltage, and positions
//! tabulated before the timing (one period of a 1 um sine, or a still stage).

use piezo_core::{Measurement, Setpoint};

/// The setpoint of every timed step.
pub const SETPOINT: Setpoint = Setpoint { value: 24e-6, rate: 1e-4, accel: 0.0 };

/// The positions, in m: one period of a 1 um sine about 24 um in 10 000
/// samples, or 24 um throughout with `still`.
pub fn positions(still: bool) -> Vec<f64> {
    (0..10_000u32).map(|i| if still { 24e-6 } else { 24e-6 + 1e-6 * libm::sin(f64::from(i) * 6.283e-4) }).collect()
}

/// The measurement of step `i`: the position `positions[i mod 10 000]`
/// (black-boxed, so that the step cannot be specialised on it) at 50 V.
#[inline(always)]
pub fn measurement(positions: &[f64], i: u32) -> Measurement {
    let x = positions[(i % 10_000) as usize];
    Measurement { sequence: i, position_m: std::hint::black_box(x), force_n: 0.0, voltage_v: 50.0 }
}
