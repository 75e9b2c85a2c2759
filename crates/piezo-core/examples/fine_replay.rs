//! The simulator against the independent fine solution of the model
//! (`tests/fine/mod.rs`: classical RK4 at `n` steps per period with every
//! reversal located) on every scenario of the default configuration: the
//! commands of each closed-loop run are replayed open-loop through both, and
//! the largest position difference at the period starts is printed, with the
//! simulator's wall time per period (docs/simulator.md, "Accuracy").
//! `cargo run --release -p piezo-core --example fine_replay -- [n] [substeps] [scheme]`
//! (`scheme`: `exponential`, the default configuration's, `runge_kutta` or `taylor`; `simulator.scheme`)
use std::time::Instant;

use piezo_core::config::Config;
use piezo_core::scenario::{replay, run};

#[allow(missing_docs)]
#[path = "../tests/fine/mod.rs"]
mod fine;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = Config::default_config()?;
    if let Some(name) = std::env::args().nth(3) {
        cfg.simulator.scheme = piezo_core::params::Scheme::from_name(&name)
            .ok_or("scheme: expected `runge_kutta`, `taylor` or `exponential`")?;
    }
    if let Some(k) = std::env::args().nth(2) {
        cfg.simulator.substeps = k.parse()?;
    }
    let n: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(1280);
    for (name, sc) in &cfg.scenario {
        let s = sc.scenario();
        let rig = cfg.rig_params();
        let mut commands = Vec::new();
        run(rig, cfg.kernel_params(), &s, |r| commands.push(r.voltage_command_v))?;
        let mut xs = Vec::with_capacity(commands.len());
        let t0 = Instant::now();
        replay(rig, s.external_force, &commands, |st| xs.push(st.x_m))?;
        let per_period = t0.elapsed().as_secs_f64() / commands.len() as f64;
        let mut f = fine::Fine::new(rig, s.external_force);
        let mut worst = 0.0f64;
        for (i, &u) in commands.iter().enumerate() {
            worst = worst.max((f.y[0] - xs[i]).abs());
            if let Err(e) = f.advance(u, n) {
                println!("{name}: the fine solution is ill-posed at t = {} s", e.time_s);
                break;
            }
        }
        println!(
            "{name:32} max |x - x_fine| = {:8.4} nm over {} periods (fine: {n} steps per period); simulator {:.2} us per period",
            worst * 1e9,
            commands.len(),
            per_period * 1e6
        );
    }
    Ok(())
}
