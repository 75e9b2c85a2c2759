//! Property tests: random parameters within bounds and random inputs (NaN,
//! infinities, extremes) never make the kernel panic or command a non-finite or
//! out-of-range voltage.

#![allow(clippy::panic, clippy::unwrap_used)]

use piezo_core::config::Config;
use piezo_core::{Kernel, Measurement, Mode, Setpoint};
use proptest::prelude::*;

fn any_value() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => -1.0e3..1.0e3f64,
        2 => -1.0e-4..1.0e-4f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(f64::MAX),
        1 => Just(0.0),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn kernel_never_panics_and_commands_stay_in_range(
        scale_m in 0.5..2.0f64, scale_k in 0.5..2.0f64, scale_t in 0.5..2.0f64,
        obs_ku in 1e-4..0.02f64, ctl_ku in 1e-4..0.002f64,
        mode in 0usize..4, compensation in any::<bool>(), learn in any::<bool>(),
        inputs in proptest::collection::vec((any_value(), any_value(), any_value(), any_value(), 0u32..3), 1..200),
    ) {
        let cfg = Config::default_config().expect("default");
        let mut p = cfg.kernel_params();
        p.nominal.mass_kg *= scale_m;
        p.nominal.stiffness_n_per_m *= scale_k;
        p.nominal.transformer_ratio_n_per_v *= scale_t;
        p.observer.k_u = obs_ku;
        p.controller.k_u = ctl_ku;
        let mode = [Mode::OpenLoop, Mode::Position, Mode::Force, Mode::PositionPid][mode];
        // The PID baseline runs without compensation (refused otherwise, by name).
        let compensation = compensation && mode != Mode::PositionPid;
        let mut k = Kernel::new(p, mode, compensation).expect("valid parameters");
        if learn && matches!(mode, Mode::Position | Mode::PositionPid) {
            k.learn_reference(0.005).expect("50 periods fit the table");
        }
        let mut seq = 0u32;
        for (x, f, v, sp, advance) in inputs {
            seq = seq.wrapping_add(advance);
            let m = Measurement { sequence: seq, position_m: x * 1e-7, force_n: f, voltage_v: v };
            let out = k.step(&m, &Setpoint { value: sp, rate: 0.0, accel: 0.0 });
            prop_assert!(out.voltage_v.is_finite());
            prop_assert!(out.voltage_v >= p.amplifier.voltage_min_v && out.voltage_v <= p.amplifier.voltage_max_v);
            if let Some(_f) = out.state.fault() {
                prop_assert_eq!(out.voltage_v, p.limits.safe_voltage_v);
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    /// The simulator under random plant and hysteresis parameters within bounds
    /// and random commands (NaN, infinities, extremes, steps across the whole
    /// range): never a panic, and either a finite state or an error that says why
    /// (an ill-posed hysteresis state, a non-finite command), after which the
    /// state is still finite.
    #[test]
    fn simulator_never_panics_and_stays_finite(
        scale_m in 0.5..2.0f64, scale_k in 0.5..2.0f64, scale_t in 0.5..2.0f64,
        scale_alpha in 0.0..3.0f64, scale_a in 0.5..2.0f64, scale_b in 0.5..2.0f64,
        substeps in 1u32..40,
        scheme in 0usize..3,
        commands in proptest::collection::vec(any_value(), 1..300),
    ) {
        use piezo_core::params::Scheme;
        use piezo_core::plant::{ExternalForce, SimError};
        let cfg = Config::default_config().expect("default");
        let mut rig = cfg.rig_params();
        rig.plant.mass_kg *= scale_m;
        rig.plant.stiffness_n_per_m *= scale_k;
        rig.plant.transformer_ratio_n_per_v *= scale_t;
        rig.plant.hysteresis.alpha_per_v *= scale_alpha;
        rig.plant.hysteresis.a_f *= scale_a;
        rig.plant.hysteresis.b_f *= scale_b;
        rig.simulator.substeps = substeps;
        rig.simulator.scheme = [Scheme::RungeKutta, Scheme::Taylor, Scheme::Exponential][scheme];
        let mut sim = match piezo_core::SimulatedRig::new(rig, ExternalForce::None, 7) {
            Ok(sim) => sim,
            Err(_) => return Ok(()), // a combination the validation refuses, by name
        };
        for u in commands {
            let before = *sim.state();
            match sim.advance(u) {
                Ok(()) => {}
                Err(SimError::NonFiniteCommand) => prop_assert!(!u.is_finite()),
                Err(SimError::Model(_) | SimError::OutsideDomain { .. }) => prop_assert_eq!(*sim.state(), before),
                Err(e) => prop_assert!(false, "unexpected {e}"),
            }
            let s = sim.state();
            prop_assert!(s.x_m.is_finite() && s.v_m_per_s.is_finite() && s.voltage_v.is_finite() && s.v_h_v.is_finite());
        }
    }
}
