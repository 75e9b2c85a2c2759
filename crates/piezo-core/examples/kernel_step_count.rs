//! Runs `n` kernel steps (position mode, compensated, moving measurement), for
//! instruction counts with `valgrind --tool=callgrind` (per step: the total
//! over the run divided by `n`, less a run with `n = 0`).
//! `cargo run --release -p piezo-core --example kernel_step_count -- [n]`
use std::hint::black_box;

use piezo_core::config::Config;
use piezo_core::reference::Setpoint;
use piezo_core::{Kernel, Measurement, Mode};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u32 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(100_000);
    let cfg = Config::default_config()?;
    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true)?;
    // The positions before the run (a run with n = 0 computes them too), as in
    // `benches/kernel.rs`: only the steps differ between the two runs.
    let positions: Vec<f64> = (0..10_000u32).map(|i| 24e-6 + 1e-6 * libm::sin(f64::from(i) * 6.283e-4)).collect();
    let mut acc = 0.0;
    for i in 0..n {
        let x = positions[(i % 10_000) as usize];
        let m = Measurement { sequence: i, position_m: black_box(x), force_n: 0.0, voltage_v: 50.0 };
        acc += step(&mut k, &m);
    }
    println!("{acc}");
    Ok(())
}

#[inline(never)]
fn step(k: &mut Kernel, m: &Measurement) -> f64 {
    k.step(m, &Setpoint { value: 24e-6, rate: 1e-4, accel: 0.0 }).voltage_v
}
