//! Prints a scenario's signals every N periods: `cargo run --release -p piezo-core --example trace -- NAME N`.
#![allow(clippy::unwrap_used, missing_docs)]
use piezo_core::config::Config;
use piezo_core::reference::Signal;
use piezo_core::scenario::Simulation;
fn main() {
    let cfg: Config = toml::from_str(piezo_core::config::DEFAULT_CONFIG_TOML).unwrap();
    let name = std::env::args().nth(1).unwrap_or("e1_observer_trapezoid".into());
    let every: usize = std::env::args().nth(2).map(|s| s.parse().unwrap()).unwrap_or(10);
    let s = cfg.scenario(&name).unwrap().scenario();
    let mut cfg = cfg;
    if let Ok(v) = std::env::var("OBS_KU") {
        cfg.observer.k_u = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("CTL_KU") {
        cfg.controller.k_u = v.parse().unwrap();
    }
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s).unwrap();
    for k in 0..s.periods(1e-4) {
        let sp = s.reference.sample(sim.time_s());
        match sim.step(&sp) {
            Ok(r) => {
                if k % every == 0 {
                    println!("{:.4} xn {:.4e} lim ref {:.3e} x {:.4e} xhat {:.4e} v {:.3} vcmd {:.3} vh {:.3} vhh {:.3} uc {:.3} fd {:.2} fdh {:.2} q {:.3e}", r.time_s, r.x_nominal_m, r.reference, r.x_m, r.x_hat_m, r.voltage_v, r.voltage_command_v, r.v_h_v, r.v_h_hat_v, r.u_c_v, r.f_d_n, r.f_d_hat_n, sim.rig.charge_c());
                }
            }
            Err(e) => {
                println!("{e}");
                break;
            }
        }
    }
}
