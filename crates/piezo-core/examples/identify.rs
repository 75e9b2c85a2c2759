//! Identification of the hysteresis estimator's parameters from a no-load sweep
//! (paper section II.B): fit alpha, a, b of the sampled Duhem estimator so that
//! its v_h follows the observer's u_c (= v_h without external force).
use piezo_core::config::Config;
use piezo_core::duhem::{Duhem, HysteresisEstimator};
use piezo_core::filter::LowPass;
use piezo_core::plant::ExternalForce;
use piezo_core::reference::Signal;
use piezo_core::scenario::Simulation;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let mut s = cfg.scenario("e5_force_estimation")?.scenario();
    s.external_force = ExternalForce::None;
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s)?;
    let mut rec = Vec::new();
    for _ in 0..s.periods(1e-4) {
        let sp = s.reference.sample(sim.time_s());
        rec.push(sim.step(&sp)?);
    }
    let n = cfg.nominal;
    let score_full = |alpha: f64, a: f64, b: f64, use_uc: bool, print: bool| -> f64 {
        let mut est = HysteresisEstimator::new(Duhem {
            params: piezo_core::params::HysteresisParams { alpha_per_v: alpha, a_f: a, b_f: b },
            capacitance_f: n.capacitance_f,
            transformer_ratio_n_per_v: n.transformer_ratio_n_per_v,
        });
        let mut lp = LowPass::new(cfg.filter.hysteresis_input_cutoff_hz, 1e-4);
        let (mut ss, mut cnt) = (0.0, 0usize);
        for r in &rec {
            let x = lp.update(r.x_measured_m);
            let (vh, est_held) = match est.update(r.voltage_measured_v, x) {
                Ok(v) => (v, false),
                Err(_) => (est.hold(r.voltage_measured_v, x), true),
            };
            if r.time_s >= 0.2 {
                let target = if use_uc { r.u_c_v } else { r.v_h_v };
                ss += (vh - target).powi(2);
                if print && cnt % 200 == 0 {
                    println!(
                        "{:.3} v {:.2} vh_true {:.3} u_c {:.3} est {:.3} held {}",
                        r.time_s, r.voltage_measured_v, r.v_h_v, r.u_c_v, vh, est_held
                    );
                }
                cnt += 1;
            }
        }
        (ss / cnt as f64).sqrt()
    };
    let score = |alpha: f64, a: f64, b: f64, use_uc: bool| -> f64 { score_full(alpha, a, b, use_uc, false) };
    let h = n.hysteresis;
    println!("nominal parameters: rms {:.3} V", score(h.alpha_per_v, h.a_f, h.b_f, false));
    let mut best = (f64::MAX, 0.0, 0.0, 0.0);
    for ia in 0..12 {
        for iaa in 0..12 {
            for ib in 0..12 {
                let alpha = h.alpha_per_v * 1.5f64.powi(ia - 8);
                let a = h.a_f * 1.5f64.powi(iaa - 8);
                let b = h.b_f * 1.5f64.powi(ib - 6);
                let sc = score(alpha, a, b, true);
                if sc < best.0 {
                    best = (sc, alpha, a, b);
                }
            }
        }
    }
    // Coordinate descent in log-space with shrinking steps.
    let mut p = [best.1.ln(), best.2.ln(), best.3.ln()];
    let mut f = best.0;
    let mut step = 0.4f64;
    while step > 0.005 {
        let mut improved = false;
        for i in 0..3 {
            for dir in [-1.0, 1.0] {
                let mut q = p;
                q[i] += dir * step;
                let sc = score(q[0].exp(), q[1].exp(), q[2].exp(), true);
                if sc < f {
                    f = sc;
                    p = q;
                    improved = true;
                }
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    best = (f, p[0].exp(), p[1].exp(), p[2].exp());
    println!(
        "fit to u_c: rms {:.3} V at alpha {:.4e} a {:.4e} b {:.4e}; against true v_h: {:.3} V",
        best.0,
        best.1,
        best.2,
        best.3,
        score(best.1, best.2, best.3, false)
    );
    score_full(best.1, best.2, best.3, false, true);
    Ok(())
}
