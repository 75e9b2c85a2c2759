//! The learned feed-forward and the PID baseline on the simulated rig: the loop
//! analysis accepts gains that converge and refuses gains that diverge (both
//! shown in simulation), a changed or stopped reference restarts the table, and
//! the PID meets the margins its gains were chosen under.

#![allow(clippy::panic, clippy::unwrap_used)]

use piezo_core::analysis::learning_convergence;
use piezo_core::config::{Config, ConfigError};
use piezo_core::reference::{Reference, Signal};
use piezo_core::Simulation;

/// The default configuration on a rig that reaches every reference (a
/// semi-bipolar amplifier and a gauge that reads below zero), whatever the
/// default's amplifier floor.
fn rig() -> Config {
    let mut cfg = Config::default_config().expect("default");
    cfg.amplifier.voltage_min_v = cfg.amplifier.voltage_min_v.min(-30.0);
    cfg.sensors.position.range_m[0] = cfg.sensors.position.range_m[0].min(-20e-6);
    cfg
}

/// The rms error `x_ref - x` of every reference period of `e3_learned` run for
/// `cycles + 1` periods.
fn per_cycle_rms(cfg: &Config, cycles: u32) -> Vec<f64> {
    let mut sc = cfg.scenario("e3_learned").expect("exists").clone();
    let period = sc.reference.period_s().expect("periodic");
    sc.learning_cycles = cycles;
    sc.metric_from_s = f64::from(cycles) * period;
    sc.duration_s = f64::from(cycles + 1) * period;
    let s = sc.scenario();
    let per = (period / cfg.loop_.sample_time_s).round() as usize;
    let mut sums = vec![0.0; cycles as usize + 1];
    let mut k = 0usize;
    let summary = piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if let Some(s) = sums.get_mut(k / per) {
            *s += (r.reference - r.x_m).powi(2);
        }
        k += 1;
    })
    .expect("runs");
    assert!(summary.first_fault.is_none() || sums.iter().any(|s| !s.is_finite()), "{:?}", summary.first_fault);
    sums.iter().map(|s| (s / per as f64).sqrt()).collect()
}

#[test]
fn accepted_learning_converges_and_refused_learning_diverges() {
    let cfg = rig();
    let sc = cfg.scenario("e3_learned").expect("exists").scenario();
    let reports = learning_convergence(&cfg.kernel_params(), &cfg.plant, sc.mode, sc.compensation, sc.feedforward)
        .expect("learning configured");
    assert!(reports.iter().all(|r| r.converges()), "{reports:?}");
    let accepted = per_cycle_rms(&cfg, 10);
    let (first, last) = (accepted[1], accepted[10]);
    assert!(last < first / 3.0, "accepted gains converge: {accepted:?}");

    // Too much lead and too little filtering: the analysis refuses it, by key...
    let mut bad = cfg.clone();
    let l = bad.learning.as_mut().expect("learning");
    l.lead_periods = 12;
    l.q_cutoff_hz = 1000.0;
    // With [controller]'s fast law while learning (the divergence is then quick to show).
    l.controller = None;
    let reports = learning_convergence(&bad.kernel_params(), &bad.plant, sc.mode, sc.compensation, sc.feedforward)
        .expect("learning configured");
    assert!(reports.iter().any(|r| !r.converges()), "{reports:?}");
    match bad.validate() {
        Err(e @ ConfigError::Learning { .. }) => {
            let msg = e.to_string();
            assert!(msg.contains("e3_learned") && msg.contains("learning.gain"), "{msg}");
        }
        other => panic!("expected the learning to be refused, got {other:?}"),
    }
    // ...and in simulation the error grows from period to period (after the start from
    // rest): the last period's is 5 times the smallest and 10 times the accepted gains' last.
    let refused = per_cycle_rms(&bad, 10);
    let smallest = refused[1..].iter().copied().fold(f64::INFINITY, f64::min);
    assert!(refused[10] > 5.0 * smallest && refused[10] > 10.0 * last, "refused gains diverge: {refused:?}");
}

#[test]
fn a_changed_or_stopped_reference_restarts_the_table() {
    let cfg = rig();
    let s = cfg.scenario("e3_learned").expect("exists").scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s).expect("valid");
    let period = 2000; // 5 Hz at 10 kHz
    for _ in 0..4 * period {
        let sp = s.reference.sample(sim.time_s());
        sim.step(&sp).expect("runs");
    }
    let learning = sim.kernel.learning().expect("configured");
    assert_eq!(learning.period_samples(), Some(period));
    assert_eq!(learning.cycles(), 4);
    assert_eq!(learning.restarts(), 0);

    // Another reference of the same period (half the amplitude), switched mid-cycle.
    let other = Reference::Sine { offset: 24.0e-6, amplitude: 12.0e-6, frequency_hz: 5.0, phase_rad: 0.0 };
    let mut corrections = Vec::new();
    for _ in 0..period / 2 {
        sim.step(&s.reference.sample(sim.time_s())).expect("runs");
    }
    let before = corrections_of(&mut sim, &s.reference, 1, &mut corrections)[0];
    corrections.clear();
    // The first sample that differs by more than the tolerance restarts the table.
    corrections_of(&mut sim, &other, period, &mut corrections);
    let learning = sim.kernel.learning().expect("configured");
    assert_eq!(learning.restarts(), 1, "the table restarted once");
    // Never replayed: the correction only fades from its last value (no jump, no
    // table value of the old reference), and is negligible within a few ms.
    assert!(corrections[0].abs() <= before.abs() + 1e-15, "{} vs {before}", corrections[0]);
    for w in corrections.windows(2).take(40) {
        assert!(w[1].abs() <= w[0].abs() + 1e-15 || w[1].abs() < 1e-12, "fades monotonically: {w:?}");
    }
    assert!(corrections[50].abs() < 1e-3 * before.abs().max(1e-9), "faded: {}", corrections[50]);

    // Stopping the reference (a constant) restarts it again.
    corrections.clear();
    let hold = Reference::Constant { value: 24.0e-6 };
    corrections_of(&mut sim, &hold, 10, &mut corrections);
    assert_eq!(sim.kernel.learning().expect("configured").restarts(), 2);

    // A stop request ends learning: the correction fades out, the table is forgotten.
    sim.kernel.request_stop();
    corrections.clear();
    corrections_of(&mut sim, &hold, 100, &mut corrections);
    assert_eq!(sim.kernel.learning().expect("configured").period_samples(), None);
    assert!(corrections[99].abs() < 1e-15, "{}", corrections[99]);
}

/// The default configuration's learning on the `[controller]` law instead of its
/// `[learning.controller]` (the settings shipped before `piezo tune` designed that law:
/// gain 1, lead 3 periods, Q at 350 Hz; docs/gains.md).
fn without_learning_law() -> Config {
    let mut cfg = rig();
    let l = cfg.learning.as_mut().expect("learning");
    l.controller = None;
    l.gain = 1.0;
    l.lead_periods = 3;
    l.q_cutoff_hz = 350.0;
    cfg.validate().expect("analysed and accepted");
    cfg
}

#[test]
fn the_learning_gains_switch_in_and_out_and_are_analysed() {
    // The default configuration has a slower law while learning (designed by `piezo tune`).
    let cfg = rig();
    let learning_gains = cfg.learning.and_then(|l| l.controller).expect("[learning.controller] configured");
    assert_ne!(learning_gains, cfg.controller);
    // The position loop with the learning gains meets the margins the [controller] gains
    // were chosen under, on the rig and on its small-signal plant.
    let a = cfg.analysis();
    for r in [a.learning_position, a.small_signal_learning_position] {
        let r = r.expect("analysed");
        assert!(r.spectral_radius <= 0.9 && r.modulus_margin >= 0.5 && r.phase_margin_deg >= 30.0, "{r:?}");
    }
    assert!(a.learning_compensated_position.expect("analysed").is_stable());
    assert!(without_learning_law().analysis().learning_position.is_none());
    // Arming switches to them, stopping, a fault and a reset switch back.
    let s = cfg.scenario("e3_learned").expect("exists").scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s).expect("valid");
    assert_eq!(*sim.kernel.position_gains(), learning_gains, "armed by the scenario");
    for _ in 0..2000 {
        let sp = s.reference.sample(sim.time_s());
        sim.step(&sp).expect("runs");
    }
    sim.kernel.stop_learning();
    assert_eq!(*sim.kernel.position_gains(), cfg.controller);
    sim.kernel.learn_reference(0.2).expect("re-armed");
    assert_eq!(*sim.kernel.position_gains(), learning_gains);
    sim.kernel.inject_fault(piezo_core::safety::Fault::NonFiniteSetpoint);
    assert_eq!(*sim.kernel.position_gains(), cfg.controller);
    sim.kernel.reset();
    sim.kernel.learn_reference(0.2).expect("re-armed");
    sim.kernel.reset();
    assert_eq!(*sim.kernel.position_gains(), cfg.controller);
    // The slower law passes less sensor noise: the learned error after 20 periods is lower
    // (seed 1: 2.65 nm against 3.22 nm, docs/gains.md).
    let slow = per_cycle_rms(&cfg, 20)[20];
    let fast = per_cycle_rms(&without_learning_law(), 20)[20];
    assert!(slow < 0.9 * fast, "{slow:e} vs {fast:e}");
    // Learning gains the analysis finds unstable are refused by name.
    let mut bad = cfg.clone();
    if let Some(c) = bad.learning.as_mut().and_then(|l| l.controller.as_mut()) {
        c.k_u *= 100.0;
    }
    let err = bad.validate().expect_err("unstable").to_string();
    assert!(err.contains("learning position") || err.contains("learning compensated position"), "{err}");
}

/// Runs `n` periods of `r` (on the rig's clock), appending the learned correction of each.
fn corrections_of<'a>(sim: &mut Simulation, r: &Reference, n: usize, out: &'a mut Vec<f64>) -> &'a [f64] {
    for _ in 0..n {
        let sp = r.sample(sim.rig.time_s());
        let m = sim.rig.measure();
        let o = sim.kernel.step(&m, &sp);
        sim.rig.advance(o.voltage_v).expect("runs");
        out.push(o.telemetry.learned_m);
    }
    out
}

#[test]
fn the_pid_baseline_meets_the_margins_of_the_sliding_mode_loop() {
    let cfg = Config::default_config().expect("default");
    let a = cfg.analysis();
    for (name, r) in [("rig", a.pid_position), ("small-signal", a.small_signal_pid_position)] {
        let r = r.expect("[pid] configured");
        assert!(r.spectral_radius <= 0.9, "{name}: radius {}", r.spectral_radius);
        assert!(r.modulus_margin >= 0.5, "{name}: modulus margin {}", r.modulus_margin);
        assert!(r.phase_margin_deg >= 30.0, "{name}: phase margin {}", r.phase_margin_deg);
    }
    // The same margins hold for the sliding-mode position loop they come from.
    for r in [a.position, a.small_signal_position] {
        assert!(r.spectral_radius <= 0.9 && r.modulus_margin >= 0.5 && r.phase_margin_deg >= 30.0, "{r:?}");
    }
    // A PID gain the analysis refuses is unstable in simulation too.
    let mut bad = rig();
    let pid = bad.pid.as_mut().expect("pid");
    pid.ki_v_per_m_s *= 8.0;
    let err = bad.validate().expect_err("unstable").to_string();
    assert!(err.contains("pid position"), "{err}");
    let s = bad.scenario("e3_pid_baseline").expect("exists").scenario();
    let mut worst: f64 = 0.0;
    let summary = piezo_core::scenario::run(bad.rig_params(), bad.kernel_params(), &s, |r| {
        if r.fault_code == 0 {
            worst = worst.max((r.reference - r.x_m).abs());
        }
    })
    .expect("runs");
    assert!(summary.first_fault.is_some() || worst > 1e-6, "diverges: {worst} {:?}", summary.first_fault);
}
