//! Median wall time of the e3 scenario run entirely in Rust (the baseline that
//! `benchmarks/bench_simulate.py` compares `piezo_smc.simulate` with).
//! `cargo run --release -p piezo-core --example bench_e3 -- [repeats] [substeps]`
use std::time::Instant;

use piezo_core::config::Config;
use piezo_core::scenario::run;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let repeats: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(21);
    let mut cfg = Config::default_config()?;
    if let Some(n) = std::env::args().nth(2) {
        cfg.simulator.substeps = n.parse()?;
    }
    let s = cfg.scenario("e3_closed_loop_compensated")?.scenario();
    let mut times = Vec::with_capacity(repeats);
    let mut records: Vec<piezo_core::Record> = Vec::with_capacity(s.periods(cfg.loop_.sample_time_s));
    for _ in 0..repeats {
        records.clear();
        let t0 = Instant::now();
        run(cfg.rig_params(), cfg.kernel_params(), &s, |r| records.push(*r))?;
        times.push(t0.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    println!("{}", times[times.len() / 2]);
    Ok(())
}
