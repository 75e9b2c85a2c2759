//! The kernel's step on the detected instruction set against the generic one
//! (`piezo_core::isa`), by the clock on a shared machine: two kernels, one on
//! each set, run the same inputs in alternating chunks of 1 000 steps (about
//! 50 us), so that each pair of chunks meets the same load; the median over
//! the pairs of their ratio is printed with each set's median time a step.
//! Position mode with compensation, the moving measurement of
//! `benches/kernel.rs` (or with `still`, its still one).
//! `cargo run --release -p piezo-core --example isa_time -- [pairs] [still]`
use std::hint::black_box;
use std::time::Instant;

use piezo_core::config::Config;
use piezo_core::isa::Isa;
use piezo_core::{Kernel, Mode};

#[path = "../benches/inputs/moving.rs"]
mod moving;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let pairs: usize = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(2_000).max(1);
    let cfg = Config::default_config()?;
    let fast = Isa::detected();
    println!("detected: {}", fast.name());

    let still = std::env::args().nth(2).as_deref() == Some("still");
    let positions = moving::positions(still);
    let mut kernels = [Isa::GENERIC, fast].map(|isa| {
        let mut k = Kernel::new(cfg.kernel_params(), Mode::Position, true).expect("valid");
        k.set_isa(isa);
        (k, 0u32)
    });
    let chunk = 1_000;
    let mut times = [Vec::new(), Vec::new()];
    for _ in 0..pairs {
        for (j, (k, i)) in kernels.iter_mut().enumerate() {
            let t0 = Instant::now();
            for _ in 0..chunk {
                *i = i.wrapping_add(1);
                let out = k.step(&moving::measurement(&positions, *i), &moving::SETPOINT);
                black_box(&out);
            }
            times[j].push(t0.elapsed().as_secs_f64() / f64::from(chunk) * 1e9);
        }
    }
    report(if still { "kernel step, still" } else { "kernel step, moving" }, &times);
    Ok(())
}

fn report(what: &str, times: &[Vec<f64>; 2]) {
    let ratios: Vec<f64> = times[0].iter().zip(&times[1]).map(|(g, f)| f / g).collect();
    println!(
        "{what}: generic {:.1} ns, detected {:.1} ns (medians of {} chunks); detected/generic, median of the pairs' ratios {:.3}",
        median(times[0].clone()),
        median(times[1].clone()),
        times[0].len(),
        median(ratios),
    );
}
