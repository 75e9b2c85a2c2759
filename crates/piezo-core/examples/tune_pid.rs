//! The PID-with-notches baseline: a search for the best gains under the same
//! margins as the sliding-mode position loop (docs/gains.md, "The PID baseline").
//!
//! `cargo run --release -p piezo-core --example tune_pid -- [CONFIG] [DRAWS] [SEED]` (`NOTCH=1`: every
//! candidate has a notch)
//!
//! Every candidate must keep, on the rig and on its small-signal plant, a pole
//! radius <= 0.9, a modulus margin >= 0.5 and a phase margin >= 30 deg (what the
//! shipped sliding-mode position loop meets); among those it runs the
//! `e3_pid_baseline` scenario and keeps the lowest rms error. Random draws, log-uniform
//! around the sliding-mode law's equivalent PID, then a local refinement of the best.
use piezo_core::analysis::{Analysis, LoopReport};
use piezo_core::config::Config;
use piezo_core::pid::{NotchParams, PidParams};
use piezo_core::scenario::run;

fn ok(r: &LoopReport) -> bool {
    r.spectral_radius <= 0.9 && r.modulus_margin >= 0.5 && r.phase_margin_deg >= 30.0
}

fn margins(a: &Analysis) -> Option<(f64, f64, f64)> {
    let (r, s) = (a.pid_position?, a.small_signal_pid_position?);
    (ok(&r) && ok(&s)).then(|| {
        (
            r.spectral_radius.max(s.spectral_radius),
            r.modulus_margin.min(s.modulus_margin),
            r.phase_margin_deg.min(s.phase_margin_deg),
        )
    })
}

fn e3_rms(cfg: &Config) -> f64 {
    let Ok(sc) = cfg.scenario("e3_pid_baseline") else { return f64::INFINITY };
    let s = sc.scenario();
    let (mut sum, mut n) = (0.0, 0usize);
    let r = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if r.time_s >= s.metric_from_s {
            sum += (r.reference - r.x_m).powi(2);
            n += 1;
        }
    });
    match r {
        Ok(summary) if summary.first_fault.is_none() && n > 0 => (sum / n as f64).sqrt(),
        _ => f64::INFINITY,
    }
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    fn log(&mut self, lo: f64, hi: f64) -> f64 {
        lo * (hi / lo).powf(self.next())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let text = match args.get(1) {
        Some(p) => std::fs::read_to_string(p)?,
        None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
    };
    let draws: usize = args.get(2).and_then(|v| v.parse().ok()).unwrap_or(400);
    let mut rng = Rng(args.get(3).and_then(|v| v.parse().ok()).unwrap_or(1) | 1);
    let base: Config = toml::from_str(&text)?;
    // NOTCH=1: every candidate has a first notch (the vendor structure).
    let force_notch = std::env::var("NOTCH").is_ok_and(|v| v == "1");
    let smc = base.analysis();
    for (name, r) in [("smc position (rig)", smc.position), ("smc position (small-signal)", smc.small_signal_position)]
    {
        println!(
            "{name}: radius {:.3}, modulus margin {:.3}, phase margin {:.1} deg, gain margin {:.2}",
            r.spectral_radius, r.modulus_margin, r.phase_margin_deg, r.gain_margin
        );
    }
    let mut best: Option<(f64, PidParams)> = None;
    let mut tried = 0;
    let mut feasible = 0;
    let mut consider = |p: PidParams, best: &mut Option<(f64, PidParams)>| {
        let mut cfg = base.clone();
        cfg.pid = Some(p);
        if p.validate(cfg.loop_.sample_time_s).is_err() {
            return;
        }
        let Some(m) = margins(&cfg.analysis()) else { return };
        feasible += 1;
        let rms = e3_rms(&cfg);
        if best.as_ref().map_or(true, |b| rms < b.0) {
            println!("rms {:.3} nm  radius {:.3} modulus {:.3} phase {:.1}  {:?}", rms * 1e9, m.0, m.1, m.2, p);
            *best = Some((rms, p));
        }
    };
    for _ in 0..draws {
        tried += 1;
        let notch = |rng: &mut Rng| NotchParams {
            frequency_hz: rng.log(600.0, 3000.0),
            damping: rng.log(0.1, 1.0),
            depth: if rng.next() < 0.3 { 0.0 } else { rng.log(0.01, 0.5) },
        };
        let n1 = if force_notch || rng.next() < 0.85 { Some(notch(&mut rng)) } else { None };
        let n2 = if rng.next() < 0.4 { Some(notch(&mut rng)) } else { None };
        let p = PidParams {
            kp_v_per_m: rng.log(1e4, 3e6),
            ki_v_per_m_s: rng.log(3e8, 3e10),
            kd_v_s_per_m: if rng.next() < 0.2 { 0.0 } else { rng.log(0.05, 30.0) },
            derivative_cutoff_hz: rng.log(300.0, 4500.0),
            notch_1: n1,
            notch_2: n2,
        };
        consider(p, &mut best);
    }
    // Local refinement around the best.
    for _ in 0..draws {
        let Some((_, b)) = best else { break };
        let f = |rng: &mut Rng, v: f64| v * rng.log(0.85, 1.0 / 0.85);
        let n = |rng: &mut Rng, n: Option<NotchParams>| {
            n.map(|n| NotchParams {
                frequency_hz: f(rng, n.frequency_hz),
                damping: f(rng, n.damping),
                depth: (f(rng, n.depth.max(1e-3))).min(0.9),
            })
        };
        let p = PidParams {
            kp_v_per_m: f(&mut rng, b.kp_v_per_m),
            ki_v_per_m_s: f(&mut rng, b.ki_v_per_m_s),
            kd_v_s_per_m: f(&mut rng, b.kd_v_s_per_m),
            derivative_cutoff_hz: f(&mut rng, b.derivative_cutoff_hz).min(4900.0),
            notch_1: n(&mut rng, b.notch_1),
            notch_2: n(&mut rng, b.notch_2),
        };
        tried += 1;
        consider(p, &mut best);
    }
    println!("{tried} candidates, {feasible} within the margins");
    if let Some((rms, p)) = best {
        println!("best: rms {:.3} nm: {p:#?}", rms * 1e9);
    }
    Ok(())
}
