//! The loop delay (`loop.delay_s`): the simulated rig against the kernel's
//! discrete model of it, and the loop analysis against simulated closed loops.
//!
//! With `alpha` -> 0 (its smallest valid value, 1e-9 1/V) the rig's Duhem law is linear (`v_h` moves by
//! `(C dv + T dx) / (b + C)`), so the rig is exactly the linear plant
//! [`small_signal_plant`] (with `b` large, its nominal model): the zero-order
//! hold with a fractional input delay must reproduce its samples, the observer
//! must predict it, and the analysis must predict its closed loops.

#![allow(clippy::panic, clippy::unwrap_used)]

use nalgebra::Vector3;
use piezo_core::analysis::{small_signal_plant, Analysis};
use piezo_core::config::Config;
use piezo_core::discrete::AmplifiedMechanics;
use piezo_core::params::{KernelParams, PlantParams, RigParams};
use piezo_core::plant::ExternalForce;
use piezo_core::reference::Setpoint;
use piezo_core::{Kernel, Mode, SimulatedRig};

/// The default rig made linear (alpha -> 0), noiseless, with fine converters
/// and no slew limit, at loop delay `delay_s`.
fn linear(delay_s: f64) -> (RigParams, KernelParams) {
    let mut cfg = Config::default_config().expect("valid");
    cfg.loop_.delay_s = delay_s;
    // v_h = (C v + T x) / (b + C) -> 0: the rig is its nominal model.
    cfg.plant.hysteresis.alpha_per_v = 1e-9; // the smallest valid value
    cfg.plant.hysteresis.a_f = 1.0;
    cfg.plant.hysteresis.b_f = 1.0;
    cfg.sensors.position.noise_rms_m = 0.0;
    cfg.sensors.force.noise_rms_n = 0.0;
    cfg.sensors.position.adc_bits = 32;
    cfg.sensors.voltage.adc_bits = 32;
    cfg.amplifier.dac_bits = 32;
    cfg.limits.slew_rate_v_per_s = 1e12;
    cfg.limits.following_error_max_m = 1.0;
    (cfg.rig_params(), cfg.kernel_params())
}

/// The rig's sampled positions under `commands`, and the discrete model's.
fn rig_and_model(delay_s: f64, commands: &[f64]) -> (Vec<f64>, Vec<f64>) {
    let (rig_params, _) = linear(delay_s);
    let mut rig = SimulatedRig::new(rig_params, ExternalForce::None, 1).expect("valid");
    let lin = small_signal_plant(&rig_params.plant);
    let am =
        AmplifiedMechanics::zoh_delayed(&lin, rig_params.amplifier.time_constant_s, rig_params.sample_time_s, delay_s);
    let (mut s, mut previous) = (Vector3::zeros(), 0.0);
    let (mut xs, mut model) = (Vec::new(), Vec::new());
    for &u in commands {
        let u = rig.dac(u);
        rig.advance(u).expect("runs");
        s = am.phi * s + am.gamma * u + am.gamma_delayed * previous;
        previous = u;
        xs.push(rig.state().x_m);
        model.push(s[0]);
    }
    (xs, model)
}

#[test]
fn delayed_zoh_model_matches_the_simulated_rig() {
    let ts = Config::default_config().expect("valid").loop_.sample_time_s;
    // Steps of either sign and a ramp (moving the stack by a few um).
    let commands: Vec<f64> = (0..300)
        .map(|k| match k {
            0..=49 => 10.0,
            50..=99 => 4.0,
            100..=199 => 4.0 + 0.1 * f64::from(k - 100),
            _ => 14.0 - 0.05 * f64::from(k - 200),
        })
        .collect();
    let (undelayed, _) = rig_and_model(0.0, &commands);
    for delay in [0.0, 0.3 * ts, 0.5 * ts, ts] {
        let (xs, model) = rig_and_model(delay, &commands);
        let worst = xs.iter().zip(&model).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        let effect = xs.iter().zip(&undelayed).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        println!("delay {:.0} us: model vs rig {:.2e} m, delay's effect {:.2e} m", delay * 1e6, worst, effect);
        // The commands move the stack by up to 5 um; the rig's integrator is
        // accurate to about 1e-4 of that on this plant.
        assert!(worst < 0.5e-9, "delay {delay}: the model misses the rig by {worst:e} m");
        if delay > 0.0 {
            assert!(effect > 100.0 * worst, "the delay changes the response: {effect:e} m");
        }
    }
}

#[test]
fn a_zero_delay_is_the_plain_zero_order_hold() {
    let cfg = Config::default_config().expect("valid");
    let p = cfg.plant;
    let (tau, ts) = (cfg.amplifier.time_constant_s, cfg.loop_.sample_time_s);
    assert_eq!(AmplifiedMechanics::zoh_delayed(&p, tau, ts, 0.0), AmplifiedMechanics::zoh(&p, tau, ts));
    // A full period of delay: the new command does nothing within the period.
    let full = AmplifiedMechanics::zoh_delayed(&p, tau, ts, ts);
    assert!(full.gamma.iter().all(|g| g.abs() < 1e-15), "{:?}", full.gamma);
    let plain = AmplifiedMechanics::zoh(&p, tau, ts);
    for i in 0..3 {
        assert!((full.gamma_delayed[i] - plain.gamma[i]).abs() <= 1e-12 * plain.gamma[i].abs().max(1e-30));
    }
}

/// Position loop (no compensation) on the linear rig with controller gain
/// `k_u`: the growth or decay per period of the error, measured from the
/// envelope of `|x_ref - x|` over `[from, to)` periods.
fn simulated_rate(delay_s: f64, k_u: f64, from: usize, to: usize) -> f64 {
    let (rig_params, mut kernel_params) = linear(delay_s);
    kernel_params.controller.k_u = k_u;
    let mut rig = SimulatedRig::new(rig_params, ExternalForce::None, 1).expect("valid");
    let mut kernel = Kernel::new(kernel_params, Mode::Position, false).expect("valid");
    // At rest at 0 V (an equilibrium of rig and kernel), then a 1 nm step.
    let mut envelope = Vec::new();
    let window = 20;
    let mut peak: f64 = 0.0;
    for k in 0..to {
        let sp = Setpoint::constant(if k < 20 { 0.0 } else { 1e-9 });
        let out = kernel.step(&rig.measure(), &sp);
        assert!(out.state.fault().is_none(), "{:?}", out.state);
        rig.advance(out.voltage_v).expect("runs");
        if k >= from {
            peak = peak.max((sp.value - rig.state().x_m).abs());
            if (k - from + 1) % window == 0 {
                envelope.push(peak);
                peak = 0.0;
            }
        }
    }
    let (first, last) = (envelope[0], envelope[envelope.len() - 1]);
    (last / first).powf(1.0 / ((envelope.len() - 1) * window) as f64)
}

/// The position loop's spectral radius that the analysis predicts on the linear rig.
fn predicted_radius(delay_s: f64, k_u: f64) -> f64 {
    let (rig_params, mut kernel_params) = linear(delay_s);
    kernel_params.controller.k_u = k_u;
    Analysis::new(&kernel_params, &small_signal_plant(&rig_params.plant)).position.spectral_radius
}

/// The controller gain at which the predicted radius reaches `radius` (bisection).
fn gain_for_radius(delay_s: f64, radius: f64) -> f64 {
    // From the default gain (well damped) upwards: the radius grows with k_u there.
    let (mut lo, mut hi) = (crate_default_k_u(), 1e-2);
    let (r_lo, r_hi) = (predicted_radius(delay_s, lo), predicted_radius(delay_s, hi));
    assert!(r_lo < radius && r_hi > radius, "{r_lo} {r_hi}");
    for _ in 0..30 {
        let mid = (lo * hi).sqrt();
        if predicted_radius(delay_s, mid) < radius {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    (lo * hi).sqrt()
}

#[test]
fn analysis_predicts_the_delayed_closed_loop() {
    let ts = Config::default_config().expect("valid").loop_.sample_time_s;
    for (delay, radius) in [(0.5 * ts, 0.97), (ts, 0.97), (ts, 1.01)] {
        let k_u = gain_for_radius(delay, radius);
        let measured = simulated_rate(delay, k_u, 60, 260);
        let undelayed = predicted_radius(0.0, k_u);
        println!(
            "delay {:.0} us, k_u {k_u:.3e}: predicted {radius:.4} per period, simulated {measured:.4}; without the delay the analysis would say {undelayed:.4}",
            delay * 1e6
        );
        assert!((measured - radius).abs() < 0.004, "predicted {radius}, simulated {measured}");
        assert!(undelayed < radius - 0.005, "the delay matters here: {undelayed} vs {radius}");
    }
}

fn crate_default_k_u() -> f64 {
    Config::default_config().expect("valid").controller.k_u
}

/// The observer's prediction with the delay: on the linear rig with the exact
/// nominal model there is no disturbance, so `u_c` stays at 0 and `x_hat` on `x`
/// when the kernel models the rig's delay, and not when it ignores it.
#[test]
fn observer_predicts_through_the_delay() {
    let ts = Config::default_config().expect("valid").loop_.sample_time_s;
    let delay = 0.5 * ts;
    let worst_u_c = |kernel_delay_s: f64| -> (f64, f64) {
        let (rig_params, mut kernel_params) = linear(delay);
        kernel_params.delay_s = kernel_delay_s;
        kernel_params.nominal =
            PlantParams { hysteresis: kernel_params.nominal.hysteresis, ..small_signal_plant(&rig_params.plant) };
        // The observer (9)-(14) alone: the stiffened one ([observer_model]) runs another
        // model than this linear rig and has a disturbance to report here.
        kernel_params.observer_model = None;
        let mut rig = SimulatedRig::new(rig_params, ExternalForce::None, 1).expect("valid");
        let mut kernel = Kernel::new(kernel_params, Mode::OpenLoop, false).expect("valid");
        let (mut u_c, mut x_err) = (0.0f64, 0.0f64);
        for k in 0..2000 {
            // A 100 V, 5 Hz sine from 0 V.
            let v = 50.0 - 50.0 * (2.0 * core::f64::consts::PI * 5.0 * k as f64 * ts).cos();
            let out = kernel.step(&rig.measure(), &Setpoint::constant(v));
            u_c = u_c.max(out.telemetry.observer.u_c_v.abs());
            x_err = x_err.max((out.telemetry.observer.x_hat_m - rig.state().x_m).abs());
            rig.advance(out.voltage_v).expect("runs");
        }
        (u_c, x_err)
    };
    let (modelled_u_c, modelled_x) = worst_u_c(delay);
    let (ignored_u_c, ignored_x) = worst_u_c(0.0);
    println!(
        "delay modelled: max |u_c| {modelled_u_c:.2e} V, max |x_hat - x| {modelled_x:.2e} m; ignored: {ignored_u_c:.2e} V, {ignored_x:.2e} m"
    );
    assert!(modelled_u_c < 1e-3 && modelled_x < 1e-10, "{modelled_u_c} {modelled_x}");
    assert!(ignored_u_c > 30.0 * modelled_u_c, "{ignored_u_c}");
}
