//! Simulator convergence on every scenario of the default configuration: the
//! commands of each closed-loop run are replayed open-loop with `n` and `16 n`
//! sub-steps, and the largest position difference is printed (docs/simulator.md).
//! The configuration's scheme unless `SCHEME` names another: under the default
//! `exponential` the sub-steps set only the reversal grid and the Runge-Kutta
//! fallback, so `SCHEME=runge_kutta` is the study of the sub-steps themselves.
//! `[SCHEME=name] cargo run --release -p piezo-core --example convergence -- [n ...]`
use piezo_core::config::Config;
use piezo_core::params::Scheme;
use piezo_core::scenario::{replay, run};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let ns: Vec<u32> = std::env::args().skip(1).map(|s| s.parse()).collect::<Result<_, _>>()?;
    for n in if ns.is_empty() { vec![cfg.simulator.substeps] } else { ns } {
        for (name, sc) in &cfg.scenario {
            let s = sc.scenario();
            let mut rig = cfg.rig_params();
            if let Ok(name) = std::env::var("SCHEME") {
                rig.simulator.scheme =
                    Scheme::from_name(&name).ok_or("SCHEME: expected `exponential`, `runge_kutta` or `taylor`")?;
            }
            rig.simulator.substeps = n;
            let mut commands = Vec::new();
            run(rig, cfg.kernel_params(), &s, |r| commands.push(r.voltage_command_v))?;
            let mut coarse = Vec::new();
            replay(rig, s.external_force, &commands, |st| coarse.push(st.x_m))?;
            rig.simulator.substeps = 16 * n;
            let (mut worst, mut i) = (0.0f64, 0usize);
            replay(rig, s.external_force, &commands, |st| {
                worst = worst.max((st.x_m - coarse[i]).abs());
                i += 1;
            })?;
            println!("substeps {n:4} vs {:5}: {name:32} {:10.4} nm", 16 * n, worst * 1e9);
        }
    }
    Ok(())
}
