//! Replays e3's closed-loop commands open loop through the simulator, and
//! through the plain RK4 baseline of the benchmark (`benches/baseline/plain_rk4.rs`)
//! at 36 steps per period, for instruction counts with
//! `valgrind --tool=callgrind --toggle-collect='*advance_count*'` (simulator) or
//! `--toggle-collect='*plain_count*'` (baseline): per simulated period, the
//! count divided by the periods printed. The simulator runs with the scheme
//! given (`exponential`, the default configuration's, `runge_kutta` or `taylor`; `simulator.scheme`) on the
//! commands of the default configuration's closed loop.
//! `cargo run --release -p piezo-core --example sim_period_count -- [scenario] [repeats] [scheme]`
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
    let name = std::env::args().nth(1).unwrap_or_else(|| "e3_closed_loop_compensated".into());
    let repeats: usize = std::env::args().nth(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let sc = cfg.scenario(&name)?.scenario();
    let mut rig = cfg.rig_params();
    if let Some(scheme) = std::env::args().nth(3) {
        rig.simulator.scheme =
            Scheme::from_name(&scheme).ok_or("scheme: expected `exponential`, `runge_kutta` or `taylor`")?;
    }
    let scheme = rig.simulator.scheme;
    let mut commands = Vec::new();
    piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))?;
    let (mut x, mut y) = (0.0, 0.0);
    for _ in 0..repeats {
        let mut sim = SimulatedRig::new(rig, sc.external_force, 0)?;
        x += advance_count(&mut sim, &commands)?;
        let mut p = plain_rk4::PlainRk4::new(cfg.rig_params());
        y += plain_count(&mut p, &commands);
    }
    println!("{} periods, {x} {y} ({})", commands.len() * repeats, scheme.name());
    Ok(())
}

#[inline(never)]
fn advance_count(sim: &mut SimulatedRig, commands: &[f64]) -> Result<f64, piezo_core::plant::SimError> {
    for &c in commands {
        sim.advance(c)?;
    }
    Ok(sim.state().x_m)
}

#[inline(never)]
fn plain_count(p: &mut plain_rk4::PlainRk4, commands: &[f64]) -> f64 {
    for &c in commands {
        p.advance(c, PLAIN_RK4_STEPS_1NM);
    }
    p.y[0]
}
