//! Work of the simulator's error control per period on a scenario of the default
//! configuration (closed loop): sub-steps taken, redone, reversals.
//! `cargo run --release -p piezo-core --example steps -- [scenario] [substeps] [scheme]`
//! (`scheme`: `exponential`, the default configuration's, `runge_kutta` or `taylor`; `simulator.scheme`)
use piezo_core::config::Config;
use piezo_core::reference::Signal;
use piezo_core::Simulation;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = Config::default_config()?;
    if let Some(name) = std::env::args().nth(3) {
        cfg.simulator.scheme = piezo_core::params::Scheme::from_name(&name)
            .ok_or("scheme: expected `runge_kutta`, `taylor` or `exponential`")?;
    }
    let name = std::env::args().nth(1).unwrap_or_else(|| "e3_closed_loop_compensated".into());
    if let Some(n) = std::env::args().nth(2) {
        cfg.simulator.substeps = n.parse()?;
    }
    let s = cfg.scenario(&name)?.scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s)?;
    let (mut acc, mut rej, mut rev, mut worst) = (0u64, 0u64, 0u64, (0u32, 0.0));
    let n = s.periods(cfg.loop_.sample_time_s);
    for _ in 0..n {
        let t = sim.time_s();
        sim.step(&s.reference.sample(t))?;
        let w = sim.rig.step_count();
        acc += u64::from(w.accepted);
        rej += u64::from(w.rejected);
        rev += u64::from(w.reversals);
        if w.accepted + w.rejected > worst.0 {
            worst = (w.accepted + w.rejected, t);
        }
    }
    let per = |v: u64| v as f64 / n as f64;
    println!(
        "{name}: per period {:.2} sub-steps, {:.3} redone, {:.2} reversals; most {} at t = {:.4} s",
        per(acc),
        per(rej),
        per(rev),
        worst.0,
        worst.1
    );
    Ok(())
}
