use piezo_core::config::Config;
use piezo_core::duhem::{Duhem, HysteresisEstimator};
use piezo_core::plant::{ExternalForce, SimulatedRig};
fn main() {
    let cfg: Config = toml::from_str(piezo_core::config::DEFAULT_CONFIG_TOML).unwrap();
    let mut rp = cfg.rig_params();
    rp.simulator.substeps = std::env::args()
        .nth(1)
        .map(|s| s.parse().unwrap())
        .unwrap_or(8);
    let mut rig = SimulatedRig::new(rp, ExternalForce::None, 1).unwrap();
    let p = rp.plant;
    let mut est = HysteresisEstimator::new(Duhem {
        params: p.hysteresis,
        capacitance_f: p.capacitance_f,
        transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
    });
    for k in 0..600 {
        let v = (k as f64 * 0.25).min(100.0);
        let s = *rig.state();
        let vh = est.update(s.voltage_v, s.x_m).unwrap();
        if k % 50 == 0 {
            println!(
                "{k} v {:.3} vh_true {:.4} vh_est {:.4}",
                s.voltage_v, s.v_h_v, vh
            );
        }
        rig.advance(v).unwrap();
    }
}
