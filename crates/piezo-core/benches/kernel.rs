//! Cost of one kernel step and of one simulated control period (kernel + plant
//! at the default sub-steps), with a baseline in the same run (one step of the
//! nominal 2x2 model) so that results can be quoted as ratios.
//! `cargo bench -p piezo-core`

#![allow(missing_docs)]

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use piezo_core::config::Config;
use piezo_core::discrete::Mechanics;
use piezo_core::reference::Signal;
use piezo_core::{Kernel, Measurement, Mode, Setpoint, Simulation};

fn benches(c: &mut Criterion) {
    let cfg = Config::default_config().expect("default config");
    let mech = Mechanics::zoh(&cfg.nominal, cfg.loop_.sample_time_s);
    let mut s = nalgebra::Vector2::new(1e-6, 0.0);
    c.bench_function("baseline_nominal_model_update", |b| {
        b.iter(|| {
            s = mech.phi * s + mech.gamma * black_box(1.0);
            black_box(s)
        })
    });

    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
    let mut seq = 0u32;
    c.bench_function("kernel_step_position_compensated", |b| {
        b.iter(|| {
            seq = seq.wrapping_add(1);
            let m = Measurement { sequence: seq, position_m: black_box(24e-6), force_n: 0.0, voltage_v: 50.0 };
            black_box(k.step(&m, &Setpoint { value: 24e-6, rate: 1e-4, accel: 0.0 }))
        })
    });

    // The same with a moving measurement: the cost must not depend on the input
    // (a still one once made filter states subnormal, at 2.6x the cost).
    let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
    let mut i = 0u32;
    c.bench_function("kernel_step_position_compensated_moving", |b| {
        b.iter(|| {
            i = i.wrapping_add(1);
            let x = 24e-6 + 1e-6 * libm::sin(f64::from(i % 10_000) * 6.283e-4);
            let m = Measurement { sequence: i, position_m: black_box(x), force_n: 0.0, voltage_v: 50.0 };
            black_box(k.step(&m, &Setpoint { value: 24e-6, rate: 1e-4, accel: 0.0 }))
        })
    });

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

criterion_group!(kernel, benches);
criterion_main!(kernel);
