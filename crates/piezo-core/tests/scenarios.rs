//! The default configuration, its scenarios, configuration errors, and the
//! simulator's accuracy against 16x finer sub-steps.

#![allow(clippy::panic, clippy::unwrap_used)]

use piezo_core::config::{Config, ConfigError, DEFAULT_CONFIG_TOML};
use piezo_core::params::Scheme;
use piezo_core::reference::Signal;
use piezo_core::scenario::{replay, run};
use piezo_core::{Kernel, SimulatedRig};

#[test]
fn default_config_is_valid_and_has_the_five_experiments_and_the_identification() {
    let cfg = Config::default_config().expect("valid");
    let names: Vec<&str> = cfg.scenario.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        [
            "e1_observer_trapezoid",
            "e2_compensated_open_loop",
            "e3_closed_loop_compensated",
            "e3_learned",
            "e3_pid_baseline",
            "e4_closed_loop_uncompensated",
            "e5_force_estimation",
            "identification"
        ]
    );
    assert!(cfg.analysis().check().is_ok());
}

#[test]
fn unknown_key_is_rejected_by_name() {
    let text = DEFAULT_CONFIG_TOML.replace("mass_kg = 3.4e-3\ndamping", "mass_kg = 3.4e-3\nmass_g = 3.4\ndamping");
    match Config::from_toml_str(&text) {
        Err(ConfigError::Parse(msg)) => assert!(msg.contains("mass_g"), "{msg}"),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn invalid_value_names_the_field_and_reason() {
    let text = DEFAULT_CONFIG_TOML.replacen("mass_kg = 3.4e-3", "mass_kg = -3.4e-3", 1);
    let err = Config::from_toml_str(&text).expect_err("negative mass");
    let msg = err.to_string();
    assert!(msg.contains("plant.mass_kg") && msg.contains("between 1e-9 and 1e3 kg"), "{msg}");
    let text = DEFAULT_CONFIG_TOML.replace("metric_from_s = 0.02", "metric_from_s = 2.0");
    let msg = Config::from_toml_str(&text).expect_err("metric after end").to_string();
    assert!(msg.contains("e1_observer_trapezoid") && msg.contains("metric_from_s"), "{msg}");
}

#[test]
fn unstable_gains_are_refused() {
    let text = DEFAULT_CONFIG_TOML.replace("k_u = 0.01103 ", "k_u = 0.5 ");
    assert_ne!(text, DEFAULT_CONFIG_TOML);
    let msg = Config::from_toml_str(&text).expect_err("unstable").to_string();
    assert!(msg.contains("unstable"), "{msg}");
}

#[test]
fn every_scenario_runs_to_the_end() {
    let cfg = Config::default_config().expect("valid");
    for (name, sc) in &cfg.scenario {
        let s = sc.scenario();
        let mut n = 0usize;
        let mut all_finite = true;
        let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
            n += 1;
            all_finite &= r.x_m.is_finite() && r.x_hat_m.is_finite() && r.voltage_command_v.is_finite();
        })
        .unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(n, s.periods(1e-4), "{name}");
        assert!(all_finite, "{name}");
        assert!(summary.first_fault.is_none(), "{name}: {:?}", summary.first_fault);
    }
}

/// Largest |x_default - x_fine| over a scenario, in m: the commands of the
/// closed-loop run at the default sub-steps, replayed open-loop at the default
/// and at 16x finer sub-steps (the simulator alone; see
/// `closed_loop_amplifies_a_sub_nanometre_kick` for why not two closed loops).
fn substep_deviation(cfg: &Config, name: &str) -> f64 {
    let s = cfg.scenario(name).expect("exists").scenario();
    let mut commands = Vec::new();
    run(cfg.rig_params(), cfg.kernel_params(), &s, |r| commands.push(r.voltage_command_v)).expect("runs");
    // The Runge-Kutta sub-steps everywhere: under the default `exponential`
    // scheme the sub-steps set only the reversal grid and the fallback, so
    // finer ones barely change the run (its accuracy is `accuracy.rs`'s and
    // `fine_replay`'s, against an independent solution).
    let mut rig = cfg.rig_params();
    rig.simulator.scheme = Scheme::RungeKutta;
    let mut coarse = Vec::new();
    replay(rig, s.external_force, &commands, |st| coarse.push(st.x_m)).expect("replays");
    let mut fine_rig = rig;
    fine_rig.simulator.substeps *= 16;
    let mut worst: f64 = 0.0;
    let mut i = 0;
    replay(fine_rig, s.external_force, &commands, |st| {
        worst = worst.max((st.x_m - coarse[i]).abs());
        i += 1;
    })
    .expect("replays");
    assert_eq!(i, coarse.len());
    worst
}

// Measured 2026-12-13 at the default 13 sub-steps: e1 0.29 nm, e2 0.25 nm,
// e3 0.30 nm, e4 0.33 nm, e5 0.46 nm (docs/simulator.md).
#[test]
fn runge_kutta_at_default_substeps_agrees_with_16x_finer() {
    let cfg = Config::default_config().expect("valid");
    let mut report = String::new();
    let mut worst: f64 = 0.0;
    for name in cfg.scenario.keys() {
        let d = substep_deviation(&cfg, name);
        report.push_str(&format!("{name}: {:.3} nm\n", d * 1e9));
        worst = worst.max(d);
    }
    println!("{report}");
    assert!(worst <= 1.0e-9, "deviation from 16x finer sub-steps above 1 nm:\n{report}");
}

/// Why the accuracy is measured on replayed commands: closing the loop again
/// turns a 0.1 nm difference of the plant into tens of nanometres (the
/// measurement's 1.5 nm ADC code flips once, the loop answers, the hysteresis
/// keeps the difference), whatever the integrator.
#[test]
fn closed_loop_amplifies_a_sub_nanometre_kick() {
    let cfg = Config::default_config().expect("valid");
    let s = cfg.scenario("e3_closed_loop_compensated").expect("exists").scenario();
    let run_with_kick = |kick_n: f64, at: usize| -> Vec<f64> {
        let mut rig = SimulatedRig::new(cfg.rig_params(), s.external_force, s.seed).expect("valid");
        let mut kernel = Kernel::new(cfg.kernel_params(), s.mode, s.compensation).expect("valid");
        kernel.set_feedforward(s.feedforward);
        let mut xs = Vec::new();
        for i in 0..s.periods(cfg.loop_.sample_time_s) {
            let sp = s.reference.sample(i as f64 * cfg.loop_.sample_time_s);
            let m = rig.measure();
            let out = kernel.step(&m, &sp);
            xs.push(rig.state().x_m);
            if i == at {
                // 1 mN for one period (no external force in e3): a ~0.1 nm kick.
                rig.advance_with_force(out.voltage_v, kick_n).expect("runs");
            } else {
                rig.advance(out.voltage_v).expect("runs");
            }
        }
        xs
    };
    // Whether one kick flips an ADC code is chance: the largest of three.
    let plain = run_with_kick(0.0, 0);
    let mut later: f64 = 0.0;
    for at in [3000, 4000, 5000] {
        let b = run_with_kick(1.0e-3, at);
        let kick = (plain[at + 1] - b[at + 1]).abs();
        assert!(kick < 0.2e-9, "the kick itself is sub-nanometre: {kick:e}");
        later = later.max(plain.iter().zip(&b).skip(at + 1).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max));
    }
    assert!(later > 10.0e-9, "and grows in closed loop: {later:e} m");
}

/// The default configuration with the reference rig's first revision: a 0 V
/// amplifier floor and a position gauge that reads 0..100 um (the reference rig
/// before 2026-12-16, README "Status"). Built here, not shipped: it is kept only
/// to show, in the two tests below, why the rig was corrected.
fn first_revision_rig(cfg: &Config) -> Config {
    let mut old = cfg.clone();
    old.amplifier.voltage_min_v = 0.0;
    old.sensors.position.range_m = [0.0, 100.0e-6];
    old.validate().expect("the first revision is a valid configuration");
    old
}

/// Shows why e2-e4 could not reach the paper's bounds on the first revision of
/// the reference rig (amplifier floor 0 V): on the way down the Duhem state leaves
/// `v_h < 0` at 0 V, so the stack sits at `x = -T v_h / k > 0` with the command
/// at the floor while the reference asks for less. The default rig's -30 V floor
/// reaches it.
#[test]
fn e3_bottom_is_unreachable_with_a_0_v_floor() {
    let cfg = Config::default_config().expect("valid");
    let old = first_revision_rig(&cfg);
    let s = old.scenario("e3_closed_loop_compensated").expect("exists").scenario();
    let (t, k) = (old.plant.transformer_ratio_n_per_v, old.plant.stiffness_n_per_m);
    let mut worst_gap: f64 = 0.0;
    run(old.rig_params(), old.kernel_params(), &s, |r| {
        if r.time_s > 0.2 && r.voltage_command_v == old.amplifier.voltage_min_v && r.reference < 0.5e-6 {
            // At the floor, settled: the position is what the hysteresis leaves.
            let remanent = -t * r.v_h_v / k;
            assert!((r.x_m - remanent).abs() < 0.2e-6, "x {} vs -T v_h / k {}", r.x_m, remanent);
            worst_gap = worst_gap.max(r.x_m - r.reference);
        }
    })
    .expect("runs");
    assert!(worst_gap > 1.0e-6, "the floor leaves the stack above the reference: {worst_gap}");
    // With the default rig's -30 V floor (a semi-bipolar amplifier) it is reachable.
    assert!(cfg.amplifier.voltage_min_v <= -30.0);
    let (mut ss, mut n) = (0.0, 0usize);
    run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if r.time_s >= s.metric_from_s {
            ss += (r.reference - r.x_m).powi(2);
            n += 1;
        }
    })
    .expect("runs");
    let rms = (ss / n as f64).sqrt();
    println!(
        "e3 rms error with a -30 V floor: {:.1} nm, largest gap at a 0 V floor: {:.0} nm",
        rms * 1e9,
        worst_gap * 1e9
    );
    assert!(rms < 0.1e-6, "{rms}");
}

/// Shows why e5 could not reach the paper's bound on the first revision of the
/// reference rig (position gauge 0..100 um): its 200 N load pushes the stack below
/// the gauge's range for a large part of the run, where the measurement sits at
/// the range's end and the observer cannot see the motion the force causes. The
/// default rig's gauge reads to -20 um and sees it all.
#[test]
fn e5_load_pushes_the_stack_below_the_gauge_range() {
    let cfg = Config::default_config().expect("valid");
    let old = first_revision_rig(&cfg);
    let s = old.scenario("e5_force_estimation").expect("exists").scenario();
    let floor = old.sensors.position.range_m[0];
    let (mut below, mut n, mut lowest) = (0usize, 0usize, f64::INFINITY);
    let (mut sq_below, mut sq_inside) = (0.0, 0.0);
    run(old.rig_params(), old.kernel_params(), &s, |r| {
        if r.time_s >= s.metric_from_s {
            n += 1;
            lowest = lowest.min(r.x_m);
            let e2 = (r.f_ext_hat_n - r.f_ext_n).powi(2);
            if r.x_m < floor - 10e-9 {
                below += 1;
                sq_below += e2;
                assert_eq!(r.x_measured_m, floor, "the gauge saturates at its range");
            } else {
                sq_inside += e2;
            }
        }
    })
    .expect("runs");
    let fraction = below as f64 / n as f64;
    let share = sq_below / (sq_below + sq_inside);
    println!(
        "e5 with a 0..100 um gauge: {:.0} % of the metric window below the gauge (lowest x {:.2} um), {:.0} % of the squared force error there",
        100.0 * fraction,
        lowest * 1e6,
        100.0 * share
    );
    assert!(fraction > 0.1 && lowest < -5e-6, "{fraction} {lowest}");
    assert!(share > 0.5, "most of the error is where the gauge is blind: {share}");
    // The default gauge covers the whole motion.
    let mut inside = true;
    run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        inside &= r.x_m > cfg.sensors.position.range_m[0] && r.x_m < cfg.sensors.position.range_m[1];
    })
    .expect("runs");
    assert!(inside, "the default gauge reads e5's whole motion");
}

/// Force control against a spring contact: the controller holds the force
/// estimate on the reference; the true force follows within the estimate's error.
#[test]
fn force_mode_tracks_the_estimate_on_a_contact() {
    use piezo_core::plant::ExternalForce;
    use piezo_core::scenario::Scenario;
    use piezo_core::{Mode, Reference};
    let cfg = Config::default_config().expect("valid");
    let s = Scenario {
        mode: Mode::Force,
        compensation: false,
        feedforward: true,
        duration_s: 0.6,
        metric_from_s: 0.3,
        seed: 3,
        reference: Reference::Step { initial: 20.0, final_: 80.0, time_s: 0.3 },
        external_force: ExternalForce::Contact { stiffness_n_per_m: 10.0e6, position_m: 5.0e-6 },
        learning_cycles: 0,
    };
    let mut last = piezo_core::Record::default();
    let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| last = *r).expect("runs");
    assert!(summary.first_fault.is_none(), "{:?}", summary.first_fault);
    assert!((last.f_ext_hat_n - 80.0).abs() < 1.0, "estimate held on the reference: {}", last.f_ext_hat_n);
    assert!(last.f_ext_n > 50.0 && last.f_ext_n < 95.0, "true force near the reference: {}", last.f_ext_n);
}

#[test]
fn sampled_reference_and_force_reproduce_the_scenario() {
    use piezo_core::plant::ExternalForce;
    use piezo_core::scenario::{run_samples, RunError};
    let cfg = Config::default_config().expect("valid");
    let mut sc = cfg.scenario("e5_force_estimation").expect("e5").scenario();
    let ts = cfg.loop_.sample_time_s;
    sc.duration_s = 300.0 * ts;
    sc.metric_from_s = 0.0;
    let n = sc.periods(ts);
    let ExternalForce::Prescribed { force_n } = sc.external_force else { panic!("e5 has a prescribed force") };
    let reference: Vec<f64> = (0..n).map(|k| sc.reference.sample(k as f64 * ts).value).collect();
    // A staircase of loads: the load cell and the record carry each sample.
    let force: Vec<f64> = (0..n).map(|k| 10.0 * (k / 50) as f64).collect();
    let mut own = Vec::new();
    run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, Some(&reference), Some(&force), |r| own.push(*r))
        .expect("runs");
    assert_eq!(own.len(), n);
    for (k, r) in own.iter().enumerate() {
        assert_eq!(r.reference, reference[k]);
        assert_eq!(r.f_ext_n, force[k]);
    }
    // The scenario's own force through the arrays agrees with the environment
    // within the difference of a ramp between samples and the exact signal.
    let sampled: Vec<f64> = (0..n).map(|k| force_n.sample(k as f64 * ts).value).collect();
    let mut env = Vec::new();
    run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| env.push(*r)).expect("runs");
    let mut arr = Vec::new();
    run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, None, Some(&sampled), |r| arr.push(*r)).expect("runs");
    let dx = env.iter().zip(&arr).map(|(a, b)| (a.x_m - b.x_m).abs()).fold(0.0, f64::max);
    assert!(dx < 5e-9, "{dx}");
    // Mismatched, empty and non-finite samples are refused by name.
    let err = run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, Some(&reference), Some(&force[1..]), |_| ());
    assert!(matches!(err, Err(RunError::Param(e)) if e.field == "external_force_n"));
    let err = run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, Some(&[]), None, |_| ());
    assert!(matches!(err, Err(RunError::Param(e)) if e.field == "reference"));
    let err = run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, Some(&[0.0, f64::NAN]), None, |_| ());
    assert!(matches!(err, Err(RunError::Param(e)) if e.field == "reference"));
    // With no arrays: the scenario itself.
    let mut same = Vec::new();
    run_samples(cfg.rig_params(), cfg.kernel_params(), &sc, None, None, |r| same.push(*r)).expect("runs");
    assert_eq!(same, env);
}
