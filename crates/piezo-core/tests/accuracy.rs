//! The simulator against an independent, finely resolved solution of the model
//! (eqs. (1)-(7) behind the amplifier), on the inputs that the shipped scenarios
//! never give: full-range steps within one period, a 1e6 V/s slew, noise up to
//! the Nyquist frequency, force steps. The independent solution is a classical
//! Runge-Kutta method on all four states (`v_h'` from the implicit law solved
//! for its direction) at 1280 steps per period, every reversal of the drive
//! located by bisection, every jump of the force stepped to. Required: within
//! 1 nm of position at every period, and "ill-posed" only where the fine
//! solution is ill-posed too (docs/simulator.md). Every scheme of the
//! simulator (`simulator.scheme`: "exponential", the default, "runge_kutta"
//! and "taylor") is checked.

#![allow(clippy::panic, clippy::unwrap_used, clippy::expect_used)]

mod fine;

use fine::{Fine, IllPosed};
use piezo_core::config::{Config, DEFAULT_CONFIG_TOML};
use piezo_core::params::{RigParams, Scheme};
use piezo_core::plant::{ExternalForce, SimError, SimulatedRig};
use piezo_core::reference::{Reference, Signal};

/// How a run of commands ended: positions at the start of every period, and
/// the period in which the model was found ill-posed, if it was.
struct Outcome {
    x: Vec<f64>,
    ill_posed_at: Option<usize>,
}

fn simulate(rig: RigParams, env: ExternalForce, commands: &[f64]) -> Outcome {
    let mut sim = SimulatedRig::new(rig, env, 0).expect("valid");
    let mut x = Vec::with_capacity(commands.len());
    for (i, &u) in commands.iter().enumerate() {
        x.push(sim.state().x_m);
        match sim.advance(u) {
            Ok(()) => {}
            Err(SimError::Model(_) | SimError::OutsideDomain { .. }) => return Outcome { x, ill_posed_at: Some(i) },
            Err(e) => panic!("period {i}: {e}"),
        }
    }
    Outcome { x, ill_posed_at: None }
}

fn fine(rig: RigParams, env: ExternalForce, commands: &[f64], n: usize) -> Outcome {
    let mut f = Fine::new(rig, env);
    let mut x = Vec::with_capacity(commands.len());
    for (i, &u) in commands.iter().enumerate() {
        x.push(f.y[0]);
        if let Err(IllPosed { time_s }) = f.advance(u, n) {
            assert!(time_s >= rig.sample_time_s * i as f64 - 1e-12);
            return Outcome { x, ill_posed_at: Some(i) };
        }
    }
    Outcome { x, ill_posed_at: None }
}

/// The schemes of the simulator.
const SCHEMES: [Scheme; 3] = [Scheme::RungeKutta, Scheme::Taylor, Scheme::Exponential];

/// `rig` with the simulator's scheme `scheme`.
fn with_scheme(mut rig: RigParams, scheme: Scheme) -> RigParams {
    rig.simulator.scheme = scheme;
    rig
}

/// Largest position difference over the periods both ran, and both outcomes
/// (the simulator's with the scheme of `rig`, the fine solution `b`).
fn compare(name: &str, rig: RigParams, env: ExternalForce, commands: &[f64], b: Outcome) -> (f64, Outcome, Outcome) {
    let a = simulate(rig, env, commands);
    let worst = a.x.iter().zip(&b.x).map(|(p, q)| (p - q).abs()).fold(0.0, f64::max);
    println!(
        "{name:40} {:11} max |x - x_fine| = {:8.4} nm over {} periods; ill-posed: simulator {:?}, fine {:?}",
        rig.simulator.scheme.name(),
        worst * 1e9,
        a.x.len().min(b.x.len()),
        a.ill_posed_at,
        b.ill_posed_at
    );
    (worst, a, b)
}

fn rigs() -> (RigParams, RigParams) {
    let cfg = Config::default_config().expect("default");
    let bipolar = DEFAULT_CONFIG_TOML.replace("voltage_min_v = 0.0", "voltage_min_v = -30.0");
    let bip = Config::from_toml_str(&bipolar).expect("bipolar");
    (cfg.rig_params(), bip.rig_params())
}

/// `hold` periods at `from`, then `to` for `after` periods.
fn step(from: f64, to: f64, hold: usize, after: usize) -> Vec<f64> {
    let mut c = vec![from; hold];
    c.extend(std::iter::repeat(to).take(after));
    c
}

/// Band-limited noise: a random level each period (white up to the Nyquist
/// frequency of the loop), seeded.
fn noise(mean: f64, spread: f64, n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            mean + spread * ((s >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0
        })
        .collect()
}

#[test]
fn hard_inputs_agree_with_a_fine_solution() {
    let (rig, bip) = rigs();
    let none = ExternalForce::None;
    let mut cases: Vec<(&str, RigParams, ExternalForce, Vec<f64>)> = vec![
        ("0 -> 44 V in one period", rig, none, step(0.0, 44.0, 5, 60)),
        ("0 -> 30 V -> 0 V", rig, none, [step(0.0, 30.0, 5, 40), vec![0.0; 40]].concat()),
        ("bipolar 20 -> -30 V", bip, none, [step(0.0, 20.0, 2, 40), vec![-30.0; 40]].concat()),
        ("bipolar -30 -> 150 V", bip, none, step(-30.0, 150.0, 5, 40)),
        ("0 -> 150 V", rig, none, step(0.0, 150.0, 5, 40)),
        ("slew 1e6 V/s from rest to 150 V", rig, none, (0..10).map(|i| 100.0 * f64::from(i)).collect()),
        (
            "slew 1e6 V/s, 20 <-> 60 V",
            bip,
            none,
            [vec![20.0; 5], (0..60).map(|i| if i % 2 == 0 { 60.0 } else { 20.0 }).collect()].concat(),
        ),
        ("noise 50 +- 10 V up to Nyquist", rig, none, noise(50.0, 10.0, 300, 7)),
        ("noise 60 +- 25 V up to Nyquist", bip, none, noise(60.0, 25.0, 300, 11)),
    ];
    let force_step =
        ExternalForce::Prescribed { force_n: Reference::Step { initial: 0.0, final_: 200.0, time_s: 12.537e-3 } };
    let ramp: Vec<f64> = (0..160).map(|i| (0.5 * f64::from(i)).min(50.0)).collect();
    cases.push(("force step 0 -> 200 N inside a period at 50 V", bip, force_step, ramp));
    let mut report = String::new();
    for (name, rig, env, commands) in &cases {
        let b = fine(*rig, *env, commands, 1280);
        for scheme in SCHEMES {
            let fine_b = Outcome { x: b.x.clone(), ill_posed_at: b.ill_posed_at };
            let (worst, a, b) = compare(name, with_scheme(*rig, scheme), *env, commands, fine_b);
            let scheme = scheme.name();
            report.push_str(&format!(
                "{name} ({scheme}): {:.3} nm, ill-posed {:?} / {:?}\n",
                worst * 1e9,
                a.ill_posed_at,
                b.ill_posed_at
            ));
            assert!(worst <= 1.0e-9, "{name} ({scheme}): {:.3} nm from the fine solution", worst * 1e9);
            assert_eq!(
                a.ill_posed_at, b.ill_posed_at,
                "{name} ({scheme}): ill-posed where the fine solution is not, or not where it is"
            );
        }
    }
    println!("{report}");
    let _ = Signal::sample(&Reference::Constant { value: 0.0 }, 0.0);
}

/// The commands of a scenario's closed-loop run on `cfg`, up to and including
/// the period where the simulator stops, and that period (if it stops).
fn closed_loop_commands(cfg: &Config, name: &str) -> (Vec<f64>, Option<usize>) {
    use piezo_core::Simulation;
    let s = cfg.scenario(name).expect("exists").scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &s).expect("valid");
    let mut commands = Vec::new();
    for i in 0..s.periods(cfg.loop_.sample_time_s) {
        let before = sim.clone();
        let sp = s.reference.sample(sim.time_s());
        match sim.step(&sp) {
            Ok(r) => commands.push(r.voltage_command_v),
            Err(_) => {
                // The failing period's command, from the state before it.
                let mut again = before;
                let m = again.rig.measure();
                commands.push(again.kernel.step(&m, &sp).voltage_v);
                return (commands, Some(i));
            }
        }
    }
    (commands, None)
}

#[test]
fn plausible_rigs_that_stop_are_ill_posed_in_the_model_too() {
    // Issue 11 item 2: e5 with the plant's mass 12 % lower stops at 0.1686 s,
    // e3 and e4 with a 1e6 V/s slew limit in their first period. The fine
    // solution, on the same commands, is ill-posed in the same period: the
    // model has no solution there (docs/simulator.md), the stops are not the
    // integrator's.
    let base = Config::default_config().expect("default");
    let mut light = base.clone();
    light.plant.mass_kg *= 0.88;
    let mut fast = base.clone();
    fast.limits.slew_rate_v_per_s = 1e6;
    for scheme in SCHEMES {
        for (cfg, name) in [
            (&light, "e5_force_estimation"),
            (&fast, "e3_closed_loop_compensated"),
            (&fast, "e4_closed_loop_uncompensated"),
        ] {
            let mut cfg = cfg.clone();
            cfg.simulator.scheme = scheme;
            let scheme = scheme.name();
            let (commands, stop) = closed_loop_commands(&cfg, name);
            let stop = stop.unwrap_or_else(|| panic!("{name} ({scheme}): the simulator runs through"));
            let s = cfg.scenario(name).expect("exists").scenario();
            let b = fine(cfg.rig_params(), s.external_force, &commands, 1280);
            println!("{name} ({scheme}): simulator stops in period {stop}, fine solution {:?}", b.ill_posed_at);
            assert_eq!(
                b.ill_posed_at,
                Some(stop),
                "{name} ({scheme}): the fine solution is not ill-posed where the simulator stops"
            );
        }
    }
}
