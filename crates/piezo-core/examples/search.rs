//! Nelder-Mead over the gains and filters (docs/gains.md, round 3): minimises
//! `(mean over seeds of (e2 / 50 nm)^4 + (e3 / 10 nm)^4)^(1/4)` with e1 <= 190 nm and the
//! force-mode contact check as penalties, every loop within the analysis margins
//! (observer modulus margin >= 0.45, position and small-signal position >= 0.5, every
//! spectral radius <= `RADIUS`, default 0.9247). Prints the best point and its e1-e5 on seeds 1-6.
//! `START=CONFIG RADIUS=0.9 STEP=0.1 cargo run --release -p piezo-core --example search -- [EVALS] [SEEDS]`.
#![allow(clippy::unwrap_used, missing_docs)]
use piezo_core::analysis::Analysis;
use piezo_core::config::Config;
use piezo_core::plant::ExternalForce;
use piezo_core::scenario::{run, Scenario};
use piezo_core::{Mode, Reference};

/// The pole-radius bound of docs/tuning.md on this rig (max(exp(-Ts / 1 ms), rho_N^(1/4))).
fn radius() -> f64 {
    std::env::var("RADIUS").ok().and_then(|v| v.parse().ok()).unwrap_or(0.9247)
}
const P: usize = 16;
const NAMES: [&str; P] = [
    "obs_c",
    "obs_d",
    "obs_ku",
    "ctl_c",
    "ctl_d",
    "ctl_ku",
    "vel_fc",
    "comp_fc",
    "pos_comp_fc",
    "lead_s",
    "lead_fc",
    "model_c",
    "model_d",
    "model_ku",
    "model_den",
    "blend_fc",
];
/// With `[observer_model]` all 16 values are searched, without it the first 11.
fn dims(cfg: &Config) -> usize {
    if cfg.observer_model.is_some() {
        P
    } else {
        11
    }
}

fn get(cfg: &Config) -> [f64; P] {
    let m = cfg.observer_model.unwrap_or(piezo_core::params::ObserverModelParams {
        small_signal_den_f: 1e-5,
        c: 1.0,
        d: 1.0,
        k_u: 1.0,
        blend_cutoff_hz: 1.0,
    });
    [
        cfg.observer.c,
        cfg.observer.d,
        cfg.observer.k_u,
        cfg.controller.c,
        cfg.controller.d,
        cfg.controller.k_u,
        cfg.filter.velocity_cutoff_hz,
        cfg.filter.compensation_cutoff_hz,
        cfg.filter.position_compensation_cutoff_hz,
        cfg.filter.compensation_lead_s,
        cfg.filter.compensation_lead_cutoff_hz,
        m.c,
        m.d,
        m.k_u,
        m.small_signal_den_f,
        m.blend_cutoff_hz,
    ]
}

fn set(cfg: &mut Config, p: &[f64; P]) {
    if let Some(m) = cfg.observer_model.as_mut() {
        m.c = p[11];
        m.d = p[12];
        m.k_u = p[13];
        m.small_signal_den_f = p[14];
        m.blend_cutoff_hz = p[15];
    }
    cfg.observer.c = p[0];
    cfg.observer.d = p[1];
    cfg.observer.k_u = p[2];
    cfg.controller.c = p[3];
    cfg.controller.d = p[4];
    cfg.controller.k_u = p[5];
    cfg.filter.velocity_cutoff_hz = p[6];
    cfg.filter.compensation_cutoff_hz = p[7];
    cfg.filter.position_compensation_cutoff_hz = p[8];
    cfg.filter.compensation_lead_s = p[9];
    cfg.filter.compensation_lead_cutoff_hz = p[10];
}

/// How far the seven loops' spectral radii, and the stiffened observer's where it is
/// configured, exceed `bound`, summed (10 more for each non-finite one).
fn radius_excess(a: &Analysis, bound: f64) -> f64 {
    [
        &a.observer,
        &a.position,
        &a.compensated_open_loop,
        &a.compensated_position,
        &a.small_signal_position,
        &a.small_signal_compensated_open_loop,
        &a.small_signal_compensated_position,
    ]
    .into_iter()
    .chain(&a.stiffened_observer)
    .map(|r| (r.spectral_radius - bound).max(0.0) + if r.spectral_radius.is_finite() { 0.0 } else { 10.0 })
    .sum()
}

fn margins(cfg: &Config) -> Result<String, f64> {
    if cfg.validate().is_err() {
        return Err(100.0);
    }
    let a = cfg.analysis();
    let mut v = 0.0f64;
    v += (0.45 - a.observer.modulus_margin).max(0.0);
    v += (0.5 - a.position.modulus_margin).max(0.0);
    v += (0.5 - a.small_signal_position.modulus_margin).max(0.0);
    if let Some(r) = &a.stiffened_observer {
        v += (0.45 - r.modulus_margin).max(0.0);
    }
    v += radius_excess(&a, radius());
    // DELAY_CHECK=1: the same gains must stay stable at loop delays Ts/2 and Ts.
    if std::env::var("DELAY_CHECK").is_ok() {
        for frac in [0.5, 1.0] {
            let mut d = cfg.clone();
            d.loop_.delay_s = frac * d.loop_.sample_time_s;
            v += radius_excess(&d.analysis(), 0.97);
        }
    }
    if v > 0.0 {
        return Err(v);
    }
    Ok(format!(
        "obs mm {:.3} pos mm {:.3} ss-pos mm {:.3} radii {:.3} {:.3} {:.3} {:.3} {:.3} {:.3} {:.3}",
        a.observer.modulus_margin,
        a.position.modulus_margin,
        a.small_signal_position.modulus_margin,
        a.observer.spectral_radius,
        a.position.spectral_radius,
        a.compensated_open_loop.spectral_radius,
        a.compensated_position.spectral_radius,
        a.small_signal_position.spectral_radius,
        a.small_signal_compensated_open_loop.spectral_radius,
        a.small_signal_compensated_position.spectral_radius
    ))
}

/// (name, seed) -> metric in nm (or N for e5); the force-contact check as "fc".
fn metric(cfg: &Config, name: &str, seed: u64, short: bool) -> f64 {
    if name == "fc" {
        let s = Scenario {
            mode: Mode::Force,
            compensation: false,
            feedforward: true,
            duration_s: 0.6,
            metric_from_s: 0.3,
            seed: 3,
            reference: Reference::Step { initial: 20.0, final_: 80.0, time_s: 0.3 },
            external_force: ExternalForce::Contact { stiffness_n_per_m: 10.0e6, position_m: 5.0e-6 },
            learning_cycles: 0,
        };
        let mut last = piezo_core::Record::default();
        let Ok(sum) = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| last = *r) else { return 1e9 };
        if sum.first_fault.is_some() || !(last.f_ext_n > 50.0 && last.f_ext_n < 95.0) {
            return 1e9;
        }
        return (last.f_ext_hat_n - 80.0).abs();
    }
    let full = match name {
        "e1" => "e1_observer_trapezoid",
        "e2" => "e2_compensated_open_loop",
        "e3" => "e3_closed_loop_compensated",
        "e4" => "e4_closed_loop_uncompensated",
        _ => "e5_force_estimation",
    };
    let mut s = cfg.scenario(full).unwrap().scenario();
    s.seed = seed;
    if short && name == "e3" {
        s.duration_s = 0.6;
    }
    let (mut mx, mut ss, mut n) = (0.0f64, 0.0, 0usize);
    let res = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if r.time_s >= s.metric_from_s {
            let e = match name {
                "e1" => r.x_m - r.x_hat_m,
                "e2" => r.x_m - r.x_nominal_m,
                "e5" => r.f_ext_hat_n - r.f_ext_n,
                _ => r.reference - r.x_m,
            };
            mx = mx.max(e.abs());
            ss += e * e;
            n += 1;
        }
    });
    match res {
        Ok(sum) if sum.first_fault.is_none() => match name {
            "e1" | "e2" => mx * 1e9,
            "e5" => (ss / n as f64).sqrt(),
            _ => (ss / n as f64).sqrt() * 1e9,
        },
        _ => 1e9,
    }
}

fn eval_all(cfg: &Config, jobs: &[(&'static str, u64)], short: bool) -> Vec<f64> {
    let mut out = vec![0.0; jobs.len()];
    std::thread::scope(|sc| {
        let chunks: Vec<_> = out.chunks_mut(jobs.len().div_ceil(2)).zip(jobs.chunks(jobs.len().div_ceil(2))).collect();
        for (o, j) in chunks {
            sc.spawn(move || {
                for (slot, (name, seed)) in o.iter_mut().zip(j) {
                    *slot = metric(cfg, name, *seed, short);
                }
            });
        }
    });
    out
}

fn objective(base: &Config, x: &[f64; P], seeds: &[u64], short: bool) -> (f64, String) {
    let n = P;
    let mut p = [0.0; P];
    for i in 0..n {
        p[i] = if i == 9 { x[i] * 1e-4 } else { x[i].exp() };
    }
    let mut cfg = base.clone();
    set(&mut cfg, &p);
    if let Err(v) = margins(&cfg) {
        return (10.0 + v, String::new());
    }
    let mut jobs: Vec<(&'static str, u64)> = vec![("fc", 0)];
    for &s in seeds {
        jobs.push(("e2", s));
        jobs.push(("e3", s));
        jobs.push(("e1", s));
    }
    let m = eval_all(&cfg, &jobs, short);
    let fc = m[0];
    let (mut f, mut e1m, mut e2m, mut e3m) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for k in 0..seeds.len() {
        let (e2, e3, e1) = (m[1 + 3 * k], m[2 + 3 * k], m[3 + 3 * k]);
        f += ((e2 / 50.0).powi(4) + (e3 / 10.0).powi(4)) / seeds.len() as f64;
        e1m = e1m.max(e1);
        e2m = e2m.max(e2);
        e3m = e3m.max(e3);
    }
    f = f.powf(0.25);
    f += 10.0 * (e1m / 190.0 - 1.0).max(0.0) + 10.0 * (fc - 0.9).max(0.0);
    (f, format!("e1 {e1m:.1} e2 {e2m:.1} e3 {e3m:.2} fc {fc:.2}"))
}

fn main() {
    let mut base: Config = toml::from_str(piezo_core::config::DEFAULT_CONFIG_TOML).unwrap();
    if let Ok(path) = std::env::var("START") {
        base = toml::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    }
    let evals: usize = std::env::args().nth(1).map(|s| s.parse().unwrap()).unwrap_or(200);
    let nseeds: u64 = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(3);
    let seeds: Vec<u64> = (1..=nseeds).collect();
    let n = dims(&base);
    let p0 = get(&base);
    let mut x0 = [0.0; P];
    for i in 0..n {
        x0[i] = if i == 9 { p0[i] * 1e4 } else { p0[i].ln() };
    }
    let step = std::env::var("STEP").ok().and_then(|v| v.parse().ok()).unwrap_or(0.15);
    // Simplex.
    let mut simplex: Vec<([f64; P], f64, String)> = Vec::new();
    let (f0, s0) = objective(&base, &x0, &seeds, true);
    println!("start f {f0:.4} {s0}");
    simplex.push((x0, f0, s0));
    for i in 0..n {
        let mut x = x0;
        x[i] += if i == 9 { step * 3.0 } else { step };
        let (f, s) = objective(&base, &x, &seeds, true);
        simplex.push((x, f, s));
    }
    let mut n_eval = n + 1;
    let print_best = |simplex: &Vec<([f64; P], f64, String)>, count: usize| {
        let b = &simplex[0];
        let vals: Vec<String> =
            (0..n).map(|i| format!("{}={:.4e}", NAMES[i], if i == 9 { b.0[i] * 1e-4 } else { b.0[i].exp() })).collect();
        println!("[{count}] f {:.4} {} | {}", b.1, b.2, vals.join(" "));
    };
    while n_eval < evals {
        simplex.sort_by(|a, b| a.1.partial_cmp(&b.1).unwrap());
        print_best(&simplex, n_eval);
        let nn = simplex.len() - 1;
        let mut c = [0.0; P];
        for s in &simplex[..nn] {
            for (ci, si) in c.iter_mut().zip(&s.0).take(n) {
                *ci += si / nn as f64;
            }
        }
        let worst = simplex[nn].clone();
        let pt = |t: f64| {
            let mut x = [0.0; P];
            for i in 0..n {
                x[i] = c[i] + t * (worst.0[i] - c[i]);
            }
            x
        };
        let xr = pt(-1.0);
        let (fr, sr) = objective(&base, &xr, &seeds, true);
        n_eval += 1;
        if fr < simplex[0].1 {
            let xe = pt(-2.0);
            let (fe, se) = objective(&base, &xe, &seeds, true);
            n_eval += 1;
            simplex[nn] = if fe < fr { (xe, fe, se) } else { (xr, fr, sr) };
        } else if fr < simplex[nn - 1].1 {
            simplex[nn] = (xr, fr, sr);
        } else {
            let xc = if fr < worst.1 { pt(-0.5) } else { pt(0.5) };
            let (fc, sc) = objective(&base, &xc, &seeds, true);
            n_eval += 1;
            if fc < worst.1.min(fr) {
                simplex[nn] = (xc, fc, sc);
            } else {
                // Shrink towards the best.
                let best = simplex[0].0;
                for s in simplex.iter_mut().skip(1) {
                    for (si, bi) in s.0.iter_mut().zip(&best).take(n) {
                        *si = bi + 0.5 * (*si - bi);
                    }
                    let (f, st) = objective(&base, &s.0, &seeds, true);
                    s.1 = f;
                    s.2 = st;
                    n_eval += 1;
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.partial_cmp(&b.1).unwrap());
    print_best(&simplex, n_eval);
    let b = simplex[0].0;
    let mut p = [0.0; P];
    for i in 0..n {
        p[i] = if i == 9 { b[i] * 1e-4 } else { b[i].exp() };
    }
    let mut cfg = base.clone();
    set(&mut cfg, &p);
    println!("{}", margins(&cfg).unwrap_or_default());
    let all: Vec<u64> = (1..=6).collect();
    for name in ["e1", "e2", "e3", "e4", "e5"] {
        let m: Vec<f64> = all.iter().map(|&s| metric(&cfg, name, s, false)).collect();
        println!("{name} seeds 1-6: {:?}", m.iter().map(|v| format!("{v:.2}")).collect::<Vec<_>>());
    }
    println!("fc {:.3}", metric(&cfg, "fc", 0, false));
}
