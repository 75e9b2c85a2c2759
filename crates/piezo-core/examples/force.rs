//! Force control against a spring contact: F_ref steps, the true contact force
//! and the estimate. `cargo run --release -p piezo-core --example force`
use piezo_core::config::Config;
use piezo_core::plant::ExternalForce;
use piezo_core::scenario::{run, Scenario};
use piezo_core::{Mode, Reference};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut cfg = Config::default_config()?;
    let env = |k: &str| std::env::var(k).ok().and_then(|v| v.parse::<f64>().ok());
    if let Some(v) = env("F_C") {
        cfg.force_controller.c = v;
    }
    if let Some(v) = env("F_D") {
        cfg.force_controller.d = v;
    }
    if let Some(v) = env("F_KU") {
        cfg.force_controller.k_u = v;
    }
    let s = Scenario {
        mode: Mode::Force,
        compensation: false,
        feedforward: true,
        duration_s: 0.6,
        metric_from_s: 0.3,
        seed: 3,
        reference: Reference::Step { initial: 20.0, final_: 80.0, time_s: 0.3 },
        external_force: ExternalForce::Contact { stiffness_n_per_m: 10.0e6, position_m: 5.0e-6 },
    };
    let mut k = 0usize;
    let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if k % 300 == 0 {
            println!(
                "{:.3} F_ref {:.1} F {:.2} F_hat {:.2} F_meas {:.2} v {:.2} x {:.3} um",
                r.time_s,
                r.reference,
                r.f_ext_n,
                r.f_ext_hat_n,
                r.f_measured_n,
                r.voltage_v,
                r.x_m * 1e6
            );
        }
        k += 1;
    })?;
    println!("{summary:?}");
    let mut sim = piezo_core::Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s)?;
    for i in 0..5 {
        let r = sim.step(&piezo_core::Setpoint::constant(20.0))?;
        println!("{i} cmd {:.3} vctr {:.3} fhat {:.3}", r.voltage_command_v, r.v_ctr_v, r.f_ext_hat_n);
    }
    Ok(())
}

#[allow(dead_code)]
fn debug() {}
