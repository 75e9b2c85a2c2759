//! Simulator convergence: the largest position difference between `n` and `16 n`
//! sub-steps per period on each scenario (the kernel in the loop).
//! `cargo run --release -p piezo-core --example convergence -- [n ...]`
use piezo_core::config::Config;
use piezo_core::scenario::run;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let ns: Vec<u32> = std::env::args().skip(1).map(|s| s.parse()).collect::<Result<_, _>>()?;
    for n in if ns.is_empty() { vec![cfg.simulator.substeps] } else { ns } {
        for (name, sc) in &cfg.scenario {
            let s = sc.scenario();
            let mut rig = cfg.rig_params();
            rig.simulator.substeps = n;
            let mut coarse = Vec::new();
            run(rig, cfg.kernel_params(), &s, |r| coarse.push(r.x_m))?;
            rig.simulator.substeps = 16 * n;
            let (mut worst, mut i) = (0.0f64, 0usize);
            run(rig, cfg.kernel_params(), &s, |r| {
                worst = worst.max((r.x_m - coarse[i]).abs());
                i += 1;
            })?;
            println!("substeps {n:4} vs {:5}: {name:32} {:10.3} nm", 16 * n, worst * 1e9);
        }
    }
    Ok(())
}
