//! Runs `n` kernel steps (position mode, compensated, moving measurement), for
//! instruction counts with `valgrind --tool=callgrind` (per step: the total
//! over the run divided by `n`, less a run with `n = 0`).
//! `cargo run --release -p piezo-core --example kernel_step_count -- [n]`
use piezo_core::config::Config;
use piezo_core::{Kernel, Measurement, Mode};

#[path = "../benches/inputs/moving.rs"]
mod moving;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u32 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(100_000);
    let cfg = Config::default_config()?;
    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true)?;
    // The positions before the run (a run with n = 0 computes them too), as in
    // `benches/kernel.rs`: only the steps differ between the two runs.
    let positions = moving::positions(false);
    let mut acc = 0.0;
    for i in 0..n {
        acc += step(&mut k, &moving::measurement(&positions, i));
    }
    println!("{acc}");
    Ok(())
}

#[inline(never)]
fn step(k: &mut Kernel, m: &Measurement) -> f64 {
    k.step(m, &moving::SETPOINT).voltage_v
}
