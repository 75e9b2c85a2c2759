//! Is a run that stops as "ill-posed" ill-posed in the model, or only in the
//! simulator? Runs a scenario of the default configuration closed loop with
//! the rig changed (plant mass and stiffness scaled, the slew limit set),
//! records the commands up to and including the period where the simulator
//! stops, and replays them through the independent fine solution
//! (`tests/fine/mod.rs`) at `n` steps per period: where the fine solution
//! stops too, the model has no solution there (docs/simulator.md, "Where the
//! model is well-posed").
//! `cargo run --release -p piezo-core --example domain_check -- SCENARIO MASS_FACTOR STIFFNESS_FACTOR [SLEW_V_PER_S] [n...]`
use piezo_core::config::Config;
use piezo_core::reference::Signal;
use piezo_core::Simulation;

#[allow(missing_docs)]
#[path = "../tests/fine/mod.rs"]
mod fine;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "e5_force_estimation".into());
    let mass: f64 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(1.0);
    let stiffness: f64 = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1.0);
    let mut cfg = Config::default_config()?;
    if let Some(slew) = args.get(4) {
        cfg.limits.slew_rate_v_per_s = slew.parse()?;
    }
    let ns: Vec<usize> =
        if args.len() > 5 { args[5..].iter().map(|s| s.parse()).collect::<Result<_, _>>()? } else { vec![1280, 5120] };
    cfg.plant.mass_kg *= mass;
    cfg.plant.stiffness_n_per_m *= stiffness;
    let s = cfg.scenario(&name)?.scenario();
    let rig = cfg.rig_params();
    let mut sim = Simulation::new(rig, cfg.kernel_params(), &s)?;
    let mut commands = Vec::new();
    let n = s.periods(cfg.loop_.sample_time_s);
    let mut stopped = None;
    for _ in 0..n {
        let before = sim.clone();
        let t = sim.time_s();
        let sp = s.reference.sample(t);
        match sim.step(&sp) {
            Ok(r) => commands.push(r.voltage_command_v),
            Err(e) => {
                // The command of the failing period, from the state before it.
                let mut again = before;
                let m = again.rig.measure();
                commands.push(again.kernel.step(&m, &sp).voltage_v);
                stopped = Some((t, e));
                break;
            }
        }
    }
    match &stopped {
        Some((t, e)) => println!("{name} (mass x{mass}, stiffness x{stiffness}): simulator stops at t = {t:.5} s: {e}"),
        None => println!("{name} (mass x{mass}, stiffness x{stiffness}): simulator runs all {n} periods"),
    }
    for &steps in &ns {
        let mut f = fine::Fine::new(rig, s.external_force);
        let mut outcome = None;
        for &u in &commands {
            if let Err(e) = f.advance(u, steps) {
                outcome = Some(e.time_s);
                break;
            }
        }
        match outcome {
            Some(t) => println!("  fine solution at {steps} steps per period: ill-posed at t = {t:.6} s"),
            None => println!("  fine solution at {steps} steps per period: runs all {} periods", commands.len()),
        }
    }
    Ok(())
}
