//! Wall time per simulated e3 period of the simulator (its three schemes) and the plain RK4 baseline,
//! interleaved in one process (medians of rounds), for same-run ratios.
//! `cargo run --release -p piezo-core --example sim_period_time -- [rounds]`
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
    let rounds: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(15);
    let sc = cfg.scenario("e3_closed_loop_compensated")?.scenario();
    let mut commands = Vec::new();
    piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))?;
    let n = commands.len() as f64;
    let (mut rk, mut ty, mut ex, mut pl) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut sink = 0.0;
    for _ in 0..rounds {
        for scheme in [Scheme::RungeKutta, Scheme::Taylor, Scheme::Exponential] {
            let mut rig = cfg.rig_params();
            rig.simulator.scheme = scheme;
            let mut sim = SimulatedRig::new(rig, sc.external_force, 0)?;
            let t0 = Instant::now();
            for &c in &commands {
                sim.advance(c)?;
            }
            let dt = t0.elapsed().as_secs_f64() / n * 1e9;
            sink += sim.state().x_m;
            match scheme {
                Scheme::Taylor => ty.push(dt),
                Scheme::Exponential => ex.push(dt),
                Scheme::RungeKutta => rk.push(dt),
            }
        }
        let mut p = plain_rk4::PlainRk4::new(cfg.rig_params());
        let t0 = Instant::now();
        for &c in &commands {
            p.advance(c, PLAIN_RK4_STEPS_1NM);
        }
        pl.push(t0.elapsed().as_secs_f64() / n * 1e9);
        sink += p.y[0];
    }
    let med = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (a, b, e, c) = (med(&mut rk), med(&mut ty), med(&mut ex), med(&mut pl));
    println!(
        "ns/period: runge_kutta {a:.0} taylor {b:.0} exponential {e:.0} plain_rk4 {c:.0}; ratios rk {:.3} taylor {:.3} exponential {:.3} ({sink:.3e})",
        a / c,
        b / c,
        e / c
    );
    Ok(())
}
