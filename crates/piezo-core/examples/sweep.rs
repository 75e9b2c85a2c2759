//! Open-loop 0-150 V, 5 Hz sweep of the rig: stroke, hysteresis and the smallest
//! Duhem coefficient, for the command updated every `Ts / div`.
//! `cargo run --release -p piezo-core --example sweep -- [div]`
use piezo_core::config::Config;
use piezo_core::duhem::Duhem;
use piezo_core::plant::{ExternalForce, SimulatedRig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = Config::default_config()?;
    let div: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let mut rp = cfg.rig_params();
    rp.sample_time_s /= div as f64;
    let p = rp.plant;
    let duhem = Duhem {
        params: p.hysteresis,
        capacitance_f: p.capacitance_f,
        transformer_ratio_n_per_v: p.transformer_ratio_n_per_v,
    };
    let mut rig = SimulatedRig::new(rp, ExternalForce::None, 1)?;
    let n = (0.6 / rp.sample_time_s) as usize;
    let (mut xmin, mut xmax, mut min_den, mut width) = (f64::MAX, f64::MIN, f64::MAX, 0.0f64);
    let mut up = vec![f64::NAN; 151];
    let mut last_v = 0.0;
    for k in 0..n {
        let t = k as f64 * rp.sample_time_s;
        let v = 75.0 - 75.0 * (2.0 * std::f64::consts::PI * 5.0 * t).cos();
        rig.advance(v)?;
        let s = *rig.state();
        let q = rig.charge_c();
        if t >= 0.2 {
            xmin = xmin.min(s.x_m);
            xmax = xmax.max(s.x_m);
            for sign in [1.0, -1.0] {
                min_den = min_den.min(duhem.denominator_f(s.v_h_v, q, sign) / (p.hysteresis.b_f + p.capacitance_f));
            }
            let vi = s.voltage_v.round() as usize;
            if vi <= 150 {
                if v > last_v {
                    up[vi] = s.x_m;
                } else if up[vi].is_finite() {
                    width = width.max((s.x_m - up[vi]).abs());
                }
            }
        }
        last_v = v;
    }
    println!(
        "div {div}: stroke {:.2} um, hysteresis {:.1} % of stroke, min coefficient {:.3} (b + C)",
        (xmax - xmin) * 1e6,
        100.0 * width / (xmax - xmin),
        min_den
    );
    Ok(())
}
