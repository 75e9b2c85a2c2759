//! Identification of the hysteresis estimator's parameters from a no-load sweep
//! (the paper's section II.B, without a charge measurement): with no external
//! force the observer's `u_c` is `v_h`, so fit `alpha`, `a`, `b` and the step
//! relaxation of the sampled estimator (`HysteresisEstimator`, the kernel's own)
//! until its `v_h` follows `u_c`. Prints the `[nominal.hysteresis]` table.
//! `cargo run --release -p piezo-core --example identify`
use piezo_core::config::Config;
use piezo_core::duhem::{Duhem, HysteresisEstimator};
use piezo_core::filter::LowPass;
use piezo_core::params::HysteresisParams;
use piezo_core::plant::ExternalForce;
use piezo_core::reference::Signal;
use piezo_core::scenario::{Record, Simulation};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    // The identification run: e5's voltage, no load.
    let mut s = cfg.scenario("e5_force_estimation")?.scenario();
    s.external_force = ExternalForce::None;
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s)?;
    let mut rec: Vec<Record> = Vec::new();
    for _ in 0..s.periods(cfg.loop_.sample_time_s) {
        let sp = s.reference.sample(sim.time_s());
        rec.push(sim.step(&sp)?);
    }
    let n = cfg.nominal;
    // rms of v_h_hat - u_c (or - the true v_h) on t >= 0.2 s, for parameters in log space.
    let rms = |p: &[f64; 4], against_true: bool| -> f64 {
        let params = HysteresisParams {
            alpha_per_v: p[0].exp(),
            a_f: p[1].exp(),
            b_f: p[2].exp(),
            step_relaxation_per_v: p[3].exp(),
        };
        let model =
            Duhem { params, capacitance_f: n.capacitance_f, transformer_ratio_n_per_v: n.transformer_ratio_n_per_v };
        let mut est = HysteresisEstimator::new(model);
        let mut lp = LowPass::new(cfg.filter.hysteresis_input_cutoff_hz, cfg.loop_.sample_time_s);
        let (mut ss, mut count) = (0.0, 0usize);
        for r in &rec {
            let x = lp.update(r.x_measured_m);
            let v_h = est.update(r.voltage_measured_v, x).unwrap_or_else(|_| est.hold(r.voltage_measured_v, x));
            if r.time_s >= 0.2 {
                ss += (v_h - if against_true { r.v_h_v } else { r.u_c_v }).powi(2);
                count += 1;
            }
        }
        (ss / count as f64).sqrt()
    };
    let h = cfg.plant.hysteresis; // start from the rig's own Duhem values
    let mut p = [h.alpha_per_v.ln(), h.a_f.ln(), h.b_f.ln(), 0.02f64.ln()];
    let mut best = rms(&p, false);
    println!("start: rms(v_h_hat - u_c) = {best:.3} V");
    // Coordinate descent in log space with shrinking steps.
    let mut step = 1.0;
    while step > 0.01 {
        let mut improved = false;
        for i in 0..4 {
            for dir in [-1.0, 1.0] {
                let mut q = p;
                q[i] += dir * step;
                let v = rms(&q, false);
                if v < best {
                    best = v;
                    p = q;
                    improved = true;
                }
            }
        }
        if !improved {
            step *= 0.5;
        }
    }
    println!("fit: rms(v_h_hat - u_c) = {best:.3} V, against the true v_h {:.3} V", rms(&p, true));
    println!("[nominal.hysteresis]");
    println!(
        "alpha_per_v = {:.4e}\na_f = {:.4e}\nb_f = {:.4e}\nstep_relaxation_per_v = {:.4e}",
        p[0].exp(),
        p[1].exp(),
        p[2].exp(),
        p[3].exp()
    );
    Ok(())
}
