//! Runs every scenario of the default configuration and prints its metrics.
//! `cargo run --release -p piezo-core --example experiments [CONFIG]`; overrides from the
//! environment (docs/gains.md): `SEED`, `DELAY_S`, `NOISE` (position noise rms), the `OBS_*` and
//! `CTL_*` gains, filters, `LEARN_GAIN`; `OBS_DEN` (0: no `[observer_model]`, else its
//! `small_signal_den_f`, with `SOBS_C`, `SOBS_D`, `SOBS_KU`, `BLEND_FC`); `ANALYSIS_ONLY=1` prints the loops' radii;
//! `COMPACT=1` one line of one metric per scenario, with `DIGITS` decimals (default 1; e.g.
//! `DIGITS=12` to compare two builds to rounding).
use piezo_core::config::Config;
use piezo_core::scenario::run;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let text = match std::env::args().nth(1) {
        Some(path) => std::fs::read_to_string(path)?,
        None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
    };
    let mut cfg: Config = toml::from_str(&text)?;
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = env("OBS_KU") {
        cfg.observer.k_u = v;
    }
    if let Some(v) = env("OBS_C") {
        cfg.observer.c = v;
    }
    if let Some(v) = env("OBS_D") {
        cfg.observer.d = v;
    }
    if let Some(v) = env("CTL_KU") {
        cfg.controller.k_u = v;
    }
    if let Some(v) = env("CTL_C") {
        cfg.controller.c = v;
    }
    if let Some(v) = env("CTL_D") {
        cfg.controller.d = v;
    }
    if let Some(v) = env("VEL_FC") {
        cfg.filter.velocity_cutoff_hz = v;
    }
    if let Some(v) = env("NOM_K") {
        cfg.nominal.stiffness_n_per_m = v;
    }
    if let Some(v) = env("NOM_T") {
        cfg.nominal.transformer_ratio_n_per_v = v;
    }
    if let Some(v) = env("AMP_MIN") {
        cfg.amplifier.voltage_min_v = v;
    }
    if let Some(v) = env("SUBSTEPS") {
        cfg.simulator.substeps = v as u32;
    }
    if let Some(v) = env("COMP_FC") {
        cfg.filter.compensation_cutoff_hz = v;
    }
    if let Some(v) = env("NOM_ALPHA") {
        cfg.nominal.hysteresis.alpha_per_v = v;
    }
    if let Some(v) = env("NOM_A") {
        cfg.nominal.hysteresis.a_f = v;
    }
    if let Some(v) = env("NOM_B") {
        cfg.nominal.hysteresis.b_f = v;
    }
    if let Some(v) = env("POS_MIN") {
        cfg.sensors.position.range_m[0] = v;
    }
    if let Some(v) = env("SLEW") {
        cfg.limits.slew_rate_v_per_s = v;
    }
    if let Some(v) = env("POS_COMP_FC") {
        cfg.filter.position_compensation_cutoff_hz = v;
    }
    if let Some(v) = env("LEAD_S") {
        cfg.filter.compensation_lead_s = v;
    }
    if let Some(v) = env("LEAD_FC") {
        cfg.filter.compensation_lead_cutoff_hz = v;
    }
    if let Some(v) = env("NOISE") {
        cfg.sensors.position.noise_rms_m = v;
    }
    if let Some(v) = env("LEARN_GAIN") {
        if let Some(l) = cfg.learning.as_mut() {
            l.gain = v;
        }
    }
    if let Some(v) = env("OBS_DEN") {
        cfg.observer_model = if v > 0.0 {
            Some(piezo_core::params::ObserverModelParams {
                small_signal_den_f: v,
                c: env("SOBS_C").unwrap_or(cfg.observer.c),
                d: env("SOBS_D").unwrap_or(cfg.observer.d),
                k_u: env("SOBS_KU").unwrap_or(0.0045),
                blend_cutoff_hz: env("BLEND_FC").unwrap_or(20.0),
            })
        } else {
            None
        };
    }
    if let Some(v) = env("DELAY_S") {
        cfg.loop_.delay_s = v;
    }
    if let Some(v) = env("SEED") {
        for sc in cfg.scenario.values_mut() {
            sc.seed = v as u64;
        }
    }
    if let Err(e) = cfg.validate() {
        println!("validate: {e}");
    }
    let mut plant_lin = cfg.plant;
    if let Some(v) = env("PLANT_K") {
        plant_lin.stiffness_n_per_m = v;
    }
    if let Some(v) = env("PLANT_T") {
        plant_lin.transformer_ratio_n_per_v = v;
    }
    let a = piezo_core::analysis::Analysis::new(&cfg.kernel_params(), &plant_lin);
    if env("ANALYSIS_ONLY").is_some() {
        let r = |l: &piezo_core::analysis::LoopReport| l.spectral_radius;
        if let Some(r) = &a.stiffened_observer {
            print!("stiff-obs {:.3} mm {:.3} | ", r.spectral_radius, r.modulus_margin);
        }
        println!(
            "comp mm open {:.3} pos {:.3} ss-open {:.3} ss-pos {:.3}",
            a.compensated_open_loop.modulus_margin,
            a.compensated_position.modulus_margin,
            a.small_signal_compensated_open_loop.modulus_margin,
            a.small_signal_compensated_position.modulus_margin
        );
        println!(
            "obs {:.3} pos {:.3} comp-open {:.3} comp-pos {:.3} | small-signal pos {:.3} comp-open {:.3} comp-pos {:.3}",
            r(&a.observer), r(&a.position), r(&a.compensated_open_loop), r(&a.compensated_position),
            r(&a.small_signal_position), r(&a.small_signal_compensated_open_loop), r(&a.small_signal_compensated_position)
        );
        return Ok(());
    }
    println!("spectral radius: observer {:.4} position {:.4} comp-open {:.4} comp-pos {:.4}; margins obs mm {:.3} gm {:.3}, pos mm {:.3} gm {:.3}",
        a.observer.spectral_radius, a.position.spectral_radius, a.compensated_open_loop.spectral_radius, a.compensated_position.spectral_radius,
        a.observer.modulus_margin, a.observer.gain_margin, a.position.modulus_margin, a.position.gain_margin);
    for (name, sc) in &cfg.scenario {
        let s = sc.scenario();
        let mut max_obs: f64 = 0.0;
        let (mut ss_hi, mut n_hi, mut sat) = (0.0f64, 0usize, 0usize);
        let (mut max_nom, mut max_trk, mut ss_trk, mut ss_f, mut n) = (0.0f64, 0.0f64, 0.0, 0.0, 0usize);
        let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
            if r.time_s >= s.metric_from_s {
                max_obs = max_obs.max((r.x_m - r.x_hat_m).abs());
                max_nom = max_nom.max((r.x_m - r.x_nominal_m).abs());
                max_trk = max_trk.max((r.reference - r.x_m).abs());
                ss_trk += (r.reference - r.x_m).powi(2);
                ss_f += (r.f_ext_hat_n - r.f_ext_n).powi(2);
                n += 1;
                if r.reference > 8e-6 && r.reference < 1.0 {
                    ss_hi += (r.reference - r.x_m).powi(2);
                    n_hi += 1;
                }
                if r.voltage_command_v <= 1e-9 {
                    sat += 1;
                }
            }
        })?;
        let n = n as f64;
        if env("COMPACT").is_some() {
            let v = match name.as_str() {
                "e1_observer_trapezoid" => max_obs * 1e9,
                "e2_compensated_open_loop" => max_nom * 1e9,
                "e5_force_estimation" => (ss_f / n).sqrt(),
                _ => (ss_trk / n).sqrt() * 1e9,
            };
            let digits = env("DIGITS").map_or(1, |d| d as usize);
            print!("{} {:.*}  ", &name[..2], digits, v);
            continue;
        }
        println!("{name}: sat {sat} trk rms(ref>8um) {:.2} nm | fault {:?} | max|x-xhat| {:.2} nm | max|x-xnom| {:.2} nm | trk rms {:.2} nm max {:.2} nm | F rms {:.3} N",
            (ss_hi / n_hi.max(1) as f64).sqrt() * 1e9, summary.first_fault, max_obs * 1e9, max_nom * 1e9, (ss_trk / n).sqrt() * 1e9, max_trk * 1e9, (ss_f / n).sqrt());
    }
    println!();
    Ok(())
}
