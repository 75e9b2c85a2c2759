//! The learned feed-forward on `e3_learned`: the convergence analysis and the
//! rms error of every reference period (docs/gains.md, "The learned feed-forward").
//!
//! `cargo run --release -p piezo-core --example learning -- [CONFIG]`; overrides
//! `GAIN`, `LEAD` (periods), `QFC` (Hz),
//! `CYCLES`, `SEED`, `NOISE` (position noise rms in m), `CTL_KU`, `CTL_C`, `CTL_D`
//! (`[learning.controller]`), `VEL_FC`, `DUMP` (file for the error record).
use piezo_core::analysis::learning_convergence;
use piezo_core::config::Config;
use piezo_core::scenario::run;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let text = match std::env::args().nth(1) {
        Some(path) => std::fs::read_to_string(path)?,
        None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
    };
    let mut cfg: Config = toml::from_str(&text)?;
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    let name = "e3_learned";
    let mut l = cfg.learning.ok_or("no [learning] table")?;
    if let Some(v) = env("GAIN") {
        l.gain = v;
    }
    if let Some(v) = env("LEAD") {
        l.lead_periods = v as u32;
    }
    if let Some(v) = env("QFC") {
        l.q_cutoff_hz = v;
    }
    cfg.learning = Some(l);
    // The position law while learning: `[learning.controller]` (or `[controller]`).
    let mut lc = l.controller.unwrap_or(cfg.controller);
    if let Some(v) = env("CTL_KU") {
        lc.k_u = v;
    }
    if let Some(v) = env("CTL_C") {
        lc.c = v;
    }
    if let Some(v) = env("CTL_D") {
        lc.d = v;
    }
    l.controller = Some(lc);
    if let Some(v) = env("VEL_FC") {
        cfg.filter.velocity_cutoff_hz = v;
    }
    if let Some(v) = env("NOISE") {
        cfg.sensors.position.noise_rms_m = v;
    }
    let sc = cfg.scenario.get_mut(name).ok_or("no scenario e3_learned")?;
    let period = sc.reference.period_s().ok_or("not periodic")?;
    if let Some(v) = env("CYCLES") {
        sc.learning_cycles = v as u32;
        sc.metric_from_s = v * period;
        sc.duration_s = (v + 1.0) * period;
    }
    if let Some(v) = env("SEED") {
        sc.seed = v as u64;
    }
    let s = sc.scenario();
    if let Some(r) = learning_convergence(&cfg.kernel_params(), &cfg.plant, s.mode, s.compensation, s.feedforward) {
        for (plant, r) in ["rig", "small-signal"].iter().zip(r) {
            println!(
                "{plant}: sup |Q (1 - L e^jwl G)| = {:.4} at {:.0} Hz",
                r.convergence_factor, r.worst_frequency_hz
            );
        }
    }
    println!("{l:?}");
    let per = (period / cfg.loop_.sample_time_s).round() as usize;
    let mut sums = vec![0.0; s.learning_cycles as usize + 1];
    let mut maxs = vec![0.0f64; s.learning_cycles as usize + 1];
    let mut k = 0usize;
    let mut dump = Vec::new();
    let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        dump.push(r.reference - r.x_m);
        let c = (k / per).min(sums.len() - 1);
        let e = r.reference - r.x_m;
        sums[c] += e * e;
        maxs[c] = maxs[c].max(e.abs());
        k += 1;
    })?;
    for (c, (s2, m)) in sums.iter().zip(&maxs).enumerate() {
        println!("cycle {c:3}: rms {:8.3} nm  max {:8.3} nm", (s2 / per as f64).sqrt() * 1e9, m * 1e9);
    }
    println!("first fault: {:?}", summary.first_fault);
    if let Ok(path) = std::env::var("DUMP") {
        let text: Vec<String> = dump.iter().map(|e| format!("{e:e}")).collect();
        std::fs::write(path, text.join("\n"))?;
    }
    Ok(())
}
