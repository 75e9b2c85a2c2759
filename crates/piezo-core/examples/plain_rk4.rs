//! How many equal steps per period the plain RK4 baseline of the benchmark
//! (`benches/baseline/plain_rk4.rs`) needs for 0.5 and 1 nm on e3's commands, against
//! the independent fine solution (`tests/fine/mod.rs`, 1280 steps per period,
//! reversals located), beside the simulator's own deviation: the commands of
//! the closed-loop e3 run replayed open loop through all three.
//! `cargo run --release -p piezo-core --example plain_rk4 -- [scenario] [n...]`
use piezo_core::config::Config;
use piezo_core::scenario::{replay, run};

#[allow(missing_docs)]
#[path = "../tests/fine/mod.rs"]
mod fine;

#[allow(missing_docs)]
#[path = "../benches/baseline/plain_rk4.rs"]
mod plain_rk4;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).cloned().unwrap_or_else(|| "e3_closed_loop_compensated".into());
    let ns: Vec<u32> = if args.len() > 2 {
        args[2..].iter().map(|s| s.parse()).collect::<Result<_, _>>()?
    } else {
        vec![16, 24, 32, 48, 64, 96, 128]
    };
    let s = cfg.scenario(&name)?.scenario();
    let rig = cfg.rig_params();
    let mut commands = Vec::new();
    run(rig, cfg.kernel_params(), &s, |r| commands.push(r.voltage_command_v))?;
    let mut f = fine::Fine::new(rig, s.external_force);
    let mut x_fine = Vec::with_capacity(commands.len());
    for &u in &commands {
        x_fine.push(f.y[0]);
        if f.advance(u, 1280).is_err() {
            println!("the fine solution is ill-posed");
            return Ok(());
        }
    }
    let mut worst_sim = 0.0f64;
    let mut i = 0;
    replay(rig, s.external_force, &commands, |st| {
        worst_sim = worst_sim.max((st.x_m - x_fine[i]).abs());
        i += 1;
    })?;
    println!("{name}: simulator max |x - x_fine| = {:.4} nm", worst_sim * 1e9);
    for n in ns {
        let mut p = plain_rk4::PlainRk4::new(rig);
        let mut worst = 0.0f64;
        for (i, &u) in commands.iter().enumerate() {
            worst = worst.max((p.y[0] - x_fine[i]).abs());
            p.advance(u, n);
        }
        println!("{name}: plain RK4 at {n:4} steps per period: max |x - x_fine| = {:.4} nm", worst * 1e9);
    }
    Ok(())
}
