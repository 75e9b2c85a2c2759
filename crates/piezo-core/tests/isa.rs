//! The instruction sets (`piezo_core::isa`): the kernel's step gives the same
//! results bit for bit on the generic instruction set and on the detected one
//! (AVX where the processor has it). Where the detected set is the generic
//! one there is nothing to compare, and the tests say so on stderr.

#![allow(clippy::panic, clippy::unwrap_used)]

use piezo_core::config::Config;
use piezo_core::isa::Isa;
use piezo_core::{Kernel, Measurement, Mode, Setpoint, Simulation};

fn detected_or_note() -> Isa {
    let isa = Isa::detected();
    if isa == Isa::GENERIC {
        eprintln!("this processor has no faster instruction set than the generic one: nothing to compare");
    }
    isa
}

/// Every record of every shipped scenario (every mode: open loop, position
/// with and without compensation, the PID, learning, force), with the kernel
/// on the generic and on the detected instruction set, compared by their
/// `Debug` text (Rust's shortest round-trip form: distinct bits give distinct
/// text, `-0.0` and NaN included).
#[test]
fn every_shipped_scenario_gives_the_same_bits_on_each_instruction_set() {
    let isa = detected_or_note();
    let cfg = Config::default_config().unwrap();
    for (name, sc) in &cfg.scenario {
        let sc = sc.scenario();
        let periods = sc.periods(cfg.loop_.sample_time_s);
        let run = |on: Isa| {
            let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &sc).unwrap();
            sim.kernel.set_isa(on);
            assert_eq!(sim.kernel.isa(), on);
            let mut text = Vec::with_capacity(periods + 1);
            let end = sim.run(&sc.reference, periods, |r| text.push(format!("{r:?}")));
            text.push(format!("{end:?} {:?}", sim.kernel.state()));
            text
        };
        let (generic, fast) = (run(Isa::GENERIC), run(isa));
        assert_eq!(generic.len(), fast.len(), "{name}");
        for (i, (a, b)) in generic.iter().zip(&fast).enumerate() {
            assert_eq!(a, b, "{name}, period {i}: generic then {}", isa.name());
        }
    }
}

/// The kernel alone on inputs no scenario gives: a moving setpoint with noisy
/// measurements around it, and every 500 steps a disturbance (a jump across
/// the position range, a repeated sequence number, a NaN or out-of-range
/// channel, a NaN setpoint), in each mode; every output the same bits, the
/// kernel reset after each fault. Most steps run the primed step (checked).
#[test]
fn hard_inputs_give_the_same_bits_on_each_instruction_set() {
    let isa = detected_or_note();
    let cfg = Config::default_config().unwrap();
    let mut seed = 0x9e37_79b9_7f4a_7c15_u64;
    let mut noise = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    };
    let params = cfg.kernel_params();
    // (mode, compensation, setpoint's centre and amplitude in the mode's unit)
    for (mode, compensation, centre, amplitude) in [
        (Mode::Position, true, 24e-6, 10e-6),
        (Mode::Position, false, 24e-6, 10e-6),
        (Mode::OpenLoop, true, 50.0, 20.0),
        (Mode::Force, true, 0.5, 0.2),
    ] {
        let inputs: Vec<(Measurement, Setpoint)> = (0..20_000u32)
            .map(|i| {
                let t = f64::from(i) * 1e-4;
                let w = 2.0 * core::f64::consts::PI * 20.0;
                let value = centre + amplitude * libm::sin(w * t);
                let x = 24e-6 + 10e-6 * libm::sin(w * t) + 50e-9 * noise();
                let mut m = Measurement {
                    sequence: i,
                    position_m: x,
                    force_n: 0.5 + 0.01 * noise(),
                    voltage_v: 50.0 + 20.0 * libm::sin(w * t) + 0.1 * noise(),
                };
                let mut s = Setpoint { value, rate: amplitude * w * libm::cos(w * t), accel: 0.0 };
                match (i % 500, i / 500 % 5) {
                    (499, 0) => m.position_m = 95e-6,
                    (499, 1) => m.sequence = i - 1,
                    (499, 2) => m.position_m = f64::NAN,
                    (499, 3) => m.voltage_v = 1e6,
                    (499, 4) => s.value = f64::NAN,
                    _ => {}
                }
                (m, s)
            })
            .collect();
        let run = |on: Isa| {
            let mut k = Kernel::new(params, mode, compensation).unwrap();
            k.set_isa(on);
            let mut faults = 0;
            let text = inputs
                .iter()
                .map(|(m, s)| {
                    let out = k.step(m, s);
                    if k.state().fault().is_some() {
                        faults += 1;
                        k.reset();
                    }
                    format!("{out:?}")
                })
                .collect::<Vec<_>>();
            (text, faults)
        };
        let ((generic, faults), (fast, _)) = (run(Isa::GENERIC), run(isa));
        assert!(faults < inputs.len() / 10, "{mode:?}: {faults} faults: the inputs should mostly run");
        for (i, (a, b)) in generic.iter().zip(&fast).enumerate() {
            assert_eq!(a, b, "{mode:?} (compensation {compensation}), step {i}: generic then {}", isa.name());
        }
    }
}
