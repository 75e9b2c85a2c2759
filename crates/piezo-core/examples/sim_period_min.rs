//! Wall time per simulated e3 period on a shared machine: e3's commands replayed
//! open loop in chunks of 100 periods through `scheme = "exponential"` (the default),
//! `runge_kutta` and the plain RK4 baseline (36 steps a period), one after another
//! in each of `passes` passes; each chunk's fastest pass is kept and the minima
//! summed. A chunk takes about 0.1-0.2 ms, so most are timed at least once without
//! preemption, and the ratio holds at a load average above the cores (the
//! medians of `sim_period_time` move with the load).
//! `cargo run --release -p piezo-core --example sim_period_min -- [passes]`
use std::time::Instant;

use piezo_core::config::Config;
use piezo_core::params::Scheme;
use piezo_core::plant::SimulatedRig;

#[allow(missing_docs)]
#[path = "../benches/baseline/plain_rk4.rs"]
mod plain_rk4;

/// As in `benches/kernel.rs`: the steps per period the plain RK4 needs for 1 nm on e3.
const PLAIN_RK4_STEPS_1NM: u32 = 36;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let passes: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(20);
    let chunk = 100;
    let sc = cfg.scenario("e3_closed_loop_compensated")?.scenario();
    let mut commands = Vec::new();
    piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))?;
    let nch = commands.len() / chunk;
    let mut best = vec![[f64::INFINITY; 3]; nch];
    let mut sink = 0.0;
    for _ in 0..passes {
        // The simulator with each scheme, then the baseline (`None`).
        for (k, scheme) in [Some(Scheme::Exponential), Some(Scheme::RungeKutta), None].into_iter().enumerate() {
            let mut rig = cfg.rig_params();
            rig.simulator.scheme = scheme.unwrap_or(Scheme::RungeKutta);
            let mut sim = SimulatedRig::new(rig, sc.external_force, 0)?;
            let mut p = plain_rk4::PlainRk4::new(cfg.rig_params());
            for j in 0..nch {
                let cs = &commands[j * chunk..(j + 1) * chunk];
                let t0 = Instant::now();
                if scheme.is_none() {
                    for &c in cs {
                        p.advance(c, PLAIN_RK4_STEPS_1NM);
                    }
                } else {
                    for &c in cs {
                        sim.advance(c)?;
                    }
                }
                let dt = t0.elapsed().as_secs_f64();
                best[j][k] = best[j][k].min(dt);
            }
            sink += sim.state().x_m + p.y[0];
        }
    }
    let n = (nch * chunk) as f64;
    let s: Vec<f64> = (0..3).map(|k| best.iter().map(|b| b[k]).sum::<f64>() / n * 1e9).collect();
    println!("ns/period (sum of chunk minima): exponential {:.0} runge_kutta {:.0} plain_rk4 {:.0}; exp/plain {:.3} ({sink:.3e})", s[0], s[1], s[2], s[0] / s[2]);
    Ok(())
}
