//! The stiffened observer (`[observer_model]`, docs/gains.md round 4): the loop
//! analysis models it, refuses gains that make it unstable, and those gains
//! diverge in simulation while the default's stay bounded.
use piezo_core::config::{Config, DEFAULT_CONFIG_TOML};
use piezo_core::scenario::run;

/// The default configuration with `[observer_model]`'s `k_u` replaced.
fn with_model_k_u(k_u: &str) -> String {
    let text = DEFAULT_CONFIG_TOML.replace("k_u = 0.004492 ", &format!("k_u = {k_u} "));
    assert_ne!(text, DEFAULT_CONFIG_TOML);
    text
}

/// e2 shortened to `duration_s`: the largest `|x - x_nominal|` after 20 ms, and
/// whether it ended in a fault.
fn e2_error(cfg: &Config, duration_s: f64) -> (f64, bool) {
    let mut s = cfg.scenario("e2_compensated_open_loop").expect("e2").scenario();
    s.duration_s = duration_s;
    s.metric_from_s = 0.02; // the shipped 0.2 s lies beyond the shortened run
    let mut worst: f64 = 0.0;
    let summary = run(cfg.rig_params(), cfg.kernel_params(), &s, |r| {
        if r.time_s >= 0.02 {
            worst = worst.max((r.x_m - r.x_nominal_m).abs());
        }
    })
    .expect("runs");
    (if worst.is_finite() { worst } else { f64::INFINITY }, summary.first_fault.is_some())
}

#[test]
fn the_default_runs_the_stiffened_observer_and_analyses_it() {
    let cfg = Config::default_config().expect("valid");
    assert!(cfg.observer_model.is_some());
    let a = cfg.analysis();
    let own = a.stiffened_observer.expect("its own loop is reported");
    assert!(own.is_stable() && own.modulus_margin > 0.4, "{own:?}");
    for r in [&a.compensated_open_loop, &a.compensated_position, &a.small_signal_compensated_open_loop] {
        assert!(r.is_stable() && r.modulus_margin.is_finite() && r.modulus_margin > 0.0, "{r:?}");
    }
    // The same gains and filters without it: the analysis refuses them (the
    // high Q-filter cut-off is usable only with the stiffened observer).
    let mut without = cfg.clone();
    without.observer_model = None;
    let msg = without.validate().expect_err("refused").to_string();
    assert!(msg.contains("unstable"), "{msg}");
}

#[test]
fn unstable_stiffened_gains_are_refused_and_diverge_in_simulation() {
    // k_u = 0.01: accepted (|z| < 1, poorly damped); 0.02: refused.
    Config::from_toml_str(&with_model_k_u("0.01")).expect("stable");
    let text = with_model_k_u("0.02");
    let msg = Config::from_toml_str(&text).expect_err("unstable").to_string();
    assert!(msg.contains("unstable"), "{msg}");
    // What the analysis refuses diverges (or faults) in simulation; the default does not.
    let bad: Config = toml::from_str(&text).expect("parses");
    let (err_bad, fault_bad) = e2_error(&bad, 0.08);
    let good = Config::default_config().expect("valid");
    let (err_good, fault_good) = e2_error(&good, 0.08);
    assert!(!fault_good && err_good < 0.5e-6, "default: {err_good} m");
    assert!(fault_bad || err_bad > 10.0e-6, "refused gains: {err_bad} m, fault {fault_bad}");
}

#[test]
fn observer_model_values_are_checked_by_name() {
    let text = DEFAULT_CONFIG_TOML.replace("small_signal_den_f = 7.479e-6 ", "small_signal_den_f = 3.0e-6 ");
    assert_ne!(text, DEFAULT_CONFIG_TOML);
    let msg = Config::from_toml_str(&text).expect_err("below C").to_string();
    assert!(msg.contains("observer_model.small_signal_den_f"), "{msg}");
    let text = DEFAULT_CONFIG_TOML.replace("blend_cutoff_hz = 599.5 ", "blend_cutoff_hz = -1.0 ");
    let msg = Config::from_toml_str(&text).expect_err("negative").to_string();
    assert!(msg.contains("observer_model.blend_cutoff_hz"), "{msg}");
}
