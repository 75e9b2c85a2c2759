//! Cost of one kernel step and of one simulated control period (kernel + plant
//! at the default sub-steps), with baselines in the same run so that results
//! can be quoted as ratios: one step of the nominal 2x2 model, and for the
//! plant alone a plain classical RK4 of the same plant (`baseline/plain_rk4.rs`)
//! at the steps per period it needs for 1 nm on e3's commands
//! (`cargo run --release -p piezo-core --example plain_rk4`), beside the
//! simulator replaying the same commands with each `simulator.scheme`:
//! `runge_kutta` (`simulator_period_e3_open_loop`), `taylor` (`..._taylor`)
//! and `exponential`, the default (`..._exponential`).
//!
//! The kernel runs on the detected instruction set (`piezo_core::isa`, AVX
//! where the processor has it), as a user's kernel does, and its baseline too
//! (`Isa::run`); `kernel_step_position_compensated_moving_generic` runs the
//! kernel on the generic instruction set (SSE2 on x86-64), for the
//! detection's gain (more robustly by `examples/isa_time.rs`). The simulator
//! and its baseline run on the generic set.
//! `cargo bench -p piezo-core`

#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use piezo_core::config::Config;
use piezo_core::discrete::Mechanics;
use piezo_core::isa::Isa;
use piezo_core::params::Scheme;
use piezo_core::plant::SimulatedRig;
use piezo_core::reference::Signal;
use piezo_core::{Kernel, Measurement, Mode, Setpoint, Simulation};

#[path = "baseline/plain_rk4.rs"]
mod plain_rk4;

mod inputs {
    pub mod moving;
}

/// Steps per period the plain RK4 needs for 1 nm (max over the run) on e3's
/// commands against the fine solution (`examples/plain_rk4.rs`).
const PLAIN_RK4_STEPS_1NM: u32 = 36;

// The results are black-boxed by reference (`black_box(&out)`), in the
// baseline as in the kernel's steps: the step writes its 144-byte `Output`
// into the caller's slot either way, and `black_box(out)` by value added a
// `memcpy` call of it per iteration (about 5-10 ns, docs/benchmarks.md,
// "fifth pass"), which is the harness's cost, not the step's.
fn benches(c: &mut Criterion) {
    let cfg = Config::default_config().expect("default config");
    let mech = Mechanics::zoh(&cfg.nominal, cfg.loop_.sample_time_s);
    let mut s = nalgebra::Vector2::new(1e-6, 0.0);
    let isa = Isa::detected();
    c.bench_function("baseline_nominal_model_update", |b| {
        b.iter(|| {
            isa.run(
                #[inline(always)]
                || s = mech.phi * s + mech.gamma * black_box(1.0),
            );
            black_box(&s);
        })
    });

    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
    let mut seq = 0u32;
    c.bench_function("kernel_step_position_compensated", |b| {
        b.iter(|| {
            seq = seq.wrapping_add(1);
            let m = Measurement { sequence: seq, position_m: black_box(24e-6), force_n: 0.0, voltage_v: 50.0 };
            let out = k.step(&m, &Setpoint { value: 24e-6, rate: 1e-4, accel: 0.0 });
            black_box(&out);
        })
    });

    // The same with a moving measurement: the cost must not depend on the input
    // (a still one once made filter states subnormal, at 2.6x the cost). The
    // positions (one period of a 1 um sine) are computed before the timing, so
    // that only the step is timed.
    let positions = inputs::moving::positions(false);
    for (name, on) in [
        ("kernel_step_position_compensated_moving", isa),
        ("kernel_step_position_compensated_moving_generic", Isa::GENERIC),
    ] {
        let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
        k.set_isa(on);
        let mut i = 0u32;
        c.bench_function(name, |b| {
            b.iter(|| {
                i = i.wrapping_add(1);
                let out = k.step(&inputs::moving::measurement(&positions, i), &inputs::moving::SETPOINT);
                black_box(&out);
            })
        });
    }

    let sc = cfg.scenario("e3_closed_loop_compensated").expect("exists").scenario();
    let mut sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &sc).expect("valid");
    c.bench_function("simulated_period_e3", |b| {
        b.iter(|| {
            if sim.time_s() > 0.9 {
                sim = Simulation::new(cfg.rig_params(), cfg.kernel_params(), &sc).expect("valid");
            }
            let sp = sc.reference.sample(sim.time_s());
            black_box(sim.step(&sp).expect("runs"))
        })
    });
}

fn plant(c: &mut Criterion) {
    let cfg = Config::default_config().expect("default config");
    let sc = cfg.scenario("e3_closed_loop_compensated").expect("exists").scenario();
    let mut commands = Vec::new();
    piezo_core::scenario::run(cfg.rig_params(), cfg.kernel_params(), &sc, |r| commands.push(r.voltage_command_v))
        .expect("runs");
    let rig = cfg.rig_params();
    let mut i = 0usize;
    let mut p = plain_rk4::PlainRk4::new(rig);
    c.bench_function("baseline_plain_rk4_period_e3_1nm", |b| {
        b.iter(|| {
            if i == commands.len() {
                (i, p) = (0, plain_rk4::PlainRk4::new(rig));
            }
            p.advance(black_box(commands[i]), PLAIN_RK4_STEPS_1NM);
            i += 1;
            black_box(p.y[0])
        })
    });
    // The simulator with each scheme (`runge_kutta`, the default until 2026-12-25,
    // unsuffixed; `exponential` is the default now).
    for (name, scheme) in [
        ("simulator_period_e3_open_loop", Scheme::RungeKutta),
        ("simulator_period_e3_open_loop_taylor", Scheme::Taylor),
        ("simulator_period_e3_open_loop_exponential", Scheme::Exponential),
    ] {
        let mut rig = rig;
        rig.simulator.scheme = scheme;
        let mut i = 0usize;
        let mut sim = SimulatedRig::new(rig, sc.external_force, 0).expect("valid");
        c.bench_function(name, |b| {
            b.iter(|| {
                if i == commands.len() {
                    (i, sim) = (0, SimulatedRig::new(rig, sc.external_force, 0).expect("valid"));
                }
                sim.advance(black_box(commands[i])).expect("runs");
                i += 1;
                black_box(sim.state().x_m)
            })
        });
    }
}

criterion_group!(kernel, benches, plant);
criterion_main!(kernel);
