//! The Duhem ratchet of docs/simulator.md: a 0 -> 100 V ramp with the command updated at 10, 100 and 1000 kHz.
#![allow(clippy::unwrap_used, missing_docs)]
use piezo_core::config::Config;
use piezo_core::plant::{ExternalForce, SimulatedRig};
fn main() {
    let cfg: Config = toml::from_str(piezo_core::config::DEFAULT_CONFIG_TOML).unwrap();
    for div in [1usize, 10, 100] {
        let mut rp = cfg.rig_params();
        rp.sample_time_s = 1e-4 / div as f64;
        rp.simulator.substeps = 8;
        let mut rig = SimulatedRig::new(rp, ExternalForce::None, 1).unwrap();
        for k in 0..(400 * div) {
            rig.advance(((k + 1) as f64 * 0.25 / div as f64).min(100.0)).unwrap();
        }
        println!("div {div}: v {:.3} vh {:.4} x {:.4e}", rig.state().voltage_v, rig.state().v_h_v, rig.state().x_m);
    }
}
