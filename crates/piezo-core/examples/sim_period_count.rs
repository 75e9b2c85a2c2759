//! Replays e3's closed-loop commands open loop through the simulator, for
//! instruction counts with `valgrind --tool=callgrind --toggle-collect='*advance_count*'`
//! (per simulated period: the count divided by the periods printed).
//! `cargo run --release -p piezo-core --example sim_period_count -- [scenario] [repeats]`
use piezo_core::config::Config;
use piezo_core::plant::SimulatedRig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let name = std::env::args().nth(1).unwrap_or_else(|| "e3_closed_loop_compensated".into());
    let repeats: usize = std::env::args().nth(2).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let sc = cfg.scenario(&name)?.scenario();
    let mut commands = Vec::new();
    piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))?;
    let mut x = 0.0;
    for _ in 0..repeats {
        let mut sim = SimulatedRig::new(cfg.rig_params(), sc.external_force, 0)?;
        x += advance_count(&mut sim, &commands)?;
    }
    println!("{} periods, {x}", commands.len() * repeats);
    Ok(())
}

#[inline(never)]
fn advance_count(sim: &mut SimulatedRig, commands: &[f64]) -> Result<f64, piezo_core::plant::SimError> {
    for &c in commands {
        sim.advance(c)?;
    }
    Ok(sim.state().x_m)
}
