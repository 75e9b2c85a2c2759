//! The instruction sets (`piezo_core::isa`): the kernel's step and the
//! simulator's period give the same results bit for bit on the generic
//! instruction set and on the detected one (AVX where the processor has it).
//! Where the detected set is the generic one there is nothing to compare, and
//! the tests say so on stderr.

#![allow(clippy::panic, clippy::unwrap_used)]

use piezo_core::config::Config;
use piezo_core::isa::Isa;
use piezo_core::params::Scheme;
use piezo_core::{ExternalForce, SimulatedRig, Simulation};

fn detected_or_note() -> Isa {
    let isa = Isa::detected();
    if isa == Isa::GENERIC {
        eprintln!("this processor has no faster instruction set than the generic one: nothing to compare");
    }
    isa
}

/// Every record of every shipped scenario, on the generic and on the detected
/// instruction set (kernel and rig alike), compared by their `Debug` text
/// (Rust's shortest round-trip form: distinct bits give distinct text, `-0.0`
/// and NaN included). Each scheme; the default one over whole scenarios.
#[test]
fn every_shipped_scenario_gives_the_same_bits_on_each_instruction_set() {
    let isa = detected_or_note();
    let cfg = Config::default_config().unwrap();
    for scheme in [Scheme::Exponential, Scheme::RungeKutta, Scheme::Taylor] {
        let mut rig_params = cfg.rig_params();
        rig_params.simulator.scheme = scheme;
        for (name, sc) in &cfg.scenario {
            let sc = sc.scenario();
            let periods = sc.periods(cfg.loop_.sample_time_s);
            let periods = if scheme == Scheme::Exponential { periods } else { periods.min(2_000) };
            let run = |on: Isa| {
                let mut sim = Simulation::new(rig_params, cfg.kernel_params(), &sc).unwrap();
                sim.kernel.set_isa(on);
                sim.rig.set_isa(on);
                assert_eq!((sim.kernel.isa(), sim.rig.isa()), (on, on));
                let mut text = Vec::with_capacity(periods);
                let end = sim.run(&sc.reference, periods, |r| text.push(format!("{r:?}")));
                text.push(format!("{end:?}"));
                text
            };
            let (generic, fast) = (run(Isa::GENERIC), run(isa));
            assert_eq!(generic.len(), fast.len(), "{name} ({scheme:?})");
            for (i, (a, b)) in generic.iter().zip(&fast).enumerate() {
                assert_eq!(a, b, "{name} ({scheme:?}), period {i}: generic then {}", isa.name());
            }
        }
    }
}

/// The simulator alone on inputs beyond the shipped scenarios' (full-range
/// steps in one period, alternating extremes, band-limited noise), where the
/// exponential scheme reverses, shortens and falls back to Runge-Kutta
/// sub-steps: the same states bit for bit, and the same errors.
#[test]
fn hard_inputs_give_the_same_bits_on_each_instruction_set() {
    let isa = detected_or_note();
    let cfg = Config::default_config().unwrap();
    let mut seed = 0x9e37_79b9_7f4a_7c15_u64;
    let mut noise = |mean: f64, spread: f64| {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        mean + spread * ((seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5) * 2.0
    };
    let mut commands: Vec<f64> = [0.0, 150.0, -30.0, 150.0, 0.0, 44.0, 0.0].repeat(8);
    commands.extend((0..400).map(|_| noise(60.0, 90.0)));
    commands.extend((0..60).map(|i| if i % 2 == 0 { 150.0 } else { -30.0 }));
    for scheme in [Scheme::Exponential, Scheme::RungeKutta, Scheme::Taylor] {
        let mut params = cfg.rig_params();
        params.simulator.scheme = scheme;
        for environment in [ExternalForce::None, cfg.scenario["e5_force_estimation"].scenario().external_force] {
            let run = |on: Isa| {
                let mut rig = SimulatedRig::new(params, environment, 3).unwrap();
                rig.set_isa(on);
                commands
                    .iter()
                    .map(|&u| {
                        let r = rig.advance(u);
                        let m = rig.measure();
                        format!("{r:?} {:?} {:?} {m:?}", rig.state(), rig.step_count())
                    })
                    .collect::<Vec<_>>()
            };
            let (generic, fast) = (run(Isa::GENERIC), run(isa));
            for (i, (a, b)) in generic.iter().zip(&fast).enumerate() {
                assert_eq!(a, b, "{scheme:?}, {environment:?}, period {i}: generic then {}", isa.name());
            }
        }
    }
}
