//! Experiment: an intra-period model of the stack (noise-free twin of the rig,
//! driven by the kernel's own commands and the previous force estimate) as the
//! v_h estimator, against the sampled Duhem estimator, on e5.
use piezo_core::config::Config;
use piezo_core::plant::{ExternalForce, SimulatedRig};
use piezo_core::reference::Signal;
use piezo_core::scenario::Simulation;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let name = std::env::args().nth(1).unwrap_or("e5_force_estimation".into());
    let s = cfg.scenario(&name)?.scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s)?;
    let mut twin_params = cfg.rig_params();
    twin_params.plant = cfg.nominal;
    twin_params.plant.hysteresis.step_relaxation_per_v = 0.0;
    let mut twin = SimulatedRig::new(twin_params, ExternalForce::None, 0)?;
    let t_n = cfg.nominal.transformer_ratio_n_per_v;
    let (mut f_prev, mut ss_s, mut ss_t, mut n) = (0.0, 0.0, 0.0, 0usize);
    let (mut ss_vh, mut ss_uc) = (0.0, 0.0);
    for k in 0..s.periods(1e-4) {
        let sp = s.reference.sample(sim.time_s());
        let r = sim.step(&sp)?;
        let vh_twin = twin.state().v_h_v;
        let f_twin = r.f_d_hat_n - t_n * vh_twin;
        if r.time_s >= s.metric_from_s {
            ss_s += (r.f_ext_hat_n - r.f_ext_n).powi(2);
            ss_t += (f_twin - r.f_ext_n).powi(2);
            ss_vh += (r.v_h_hat_v - r.v_h_v).powi(2);
            ss_uc += (r.u_c_v - (r.v_h_v + r.f_ext_n / t_n)).powi(2);
            n += 1;
        }
        if k % 250 == 0 {
            println!(
                "{:.3} v {:.2} vh {:.3} vh_hat {:.3} | u_c {:.3} vh+F/T {:.3} | F {:.2} F_hat {:.2} | x {:.3} um",
                r.time_s,
                r.voltage_v,
                r.v_h_v,
                r.v_h_hat_v,
                r.u_c_v,
                r.v_h_v + r.f_ext_n / t_n,
                r.f_ext_n,
                r.f_ext_hat_n,
                r.x_m * 1e6
            );
        }
        twin.advance_with_force(r.voltage_command_v, f_prev)?;
        f_prev = f_twin;
    }
    println!(
        "rms v_h_hat - v_h {:.3} V, rms u_c - (v_h + F/T) {:.3} V",
        (ss_vh / n as f64).sqrt(),
        (ss_uc / n as f64).sqrt()
    );
    println!("rms F error: sampled {:.3} N, twin {:.3} N", (ss_s / n as f64).sqrt(), (ss_t / n as f64).sqrt());
    Ok(())
}
