//! The kernel step's time at each place a kernel can have in a cache line:
//! four kernels (position mode, compensated, moving measurement, as
//! `benches/kernel.rs`) at addresses 0, 16, 32 and 48 bytes past a 64-byte
//! boundary, the same inputs in alternating chunks of 20 000 steps. A kernel
//! is 16-byte aligned (its observers' state, `observer::AlignedState`), so
//! these are all its placements; the medians should agree. Before that
//! alignment, a kernel 24 bytes past a boundary took about 10 % longer than at
//! any other place (docs/benchmarks.md, "eighth pass").
//! `cargo run --release -p piezo-core --example align_time -- [rounds]`
use std::hint::black_box;
use std::time::Instant;

use piezo_core::config::Config;
use piezo_core::{Kernel, Mode};

#[path = "../benches/inputs/moving.rs"]
mod moving;

/// A kernel `PAD` bytes (rounded up to its alignment) past a 64-byte boundary.
#[repr(C, align(64))]
struct Placed<const PAD: usize> {
    pad: [u8; PAD],
    kernel: Kernel,
}

/// Steps `kernel` `n` times from step `start`; the time a step in ns.
fn chunk(kernel: &mut Kernel, positions: &[f64], start: u32, n: u32) -> f64 {
    let t = Instant::now();
    for i in start..start + n {
        let out = kernel.step(&moving::measurement(positions, i), &moving::SETPOINT);
        black_box(&out);
    }
    t.elapsed().as_secs_f64() * 1e9 / f64::from(n)
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let rounds: u32 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(200).max(1);
    let cfg = Config::default_config()?;
    let positions = moving::positions(false);
    let new = || Kernel::new(cfg.kernel_params(), Mode::Position, true);
    let mut p0 = Box::new(Placed::<0> { pad: [], kernel: new()? });
    let mut p16 = Box::new(Placed::<16> { pad: [0; 16], kernel: new()? });
    let mut p32 = Box::new(Placed::<32> { pad: [0; 32], kernel: new()? });
    let mut p48 = Box::new(Placed::<48> { pad: [0; 48], kernel: new()? });
    black_box((&p0.pad, &p16.pad, &p32.pad, &p48.pad));
    let mut kernels: [&mut Kernel; 4] = [&mut p0.kernel, &mut p16.kernel, &mut p32.kernel, &mut p48.kernel];
    let n = 20_000;
    let mut times: [Vec<f64>; 4] = Default::default();
    for r in 0..rounds {
        // Each round starts at another kernel, so that no placement always
        // follows the same one.
        for j in 0..4 {
            let which = (j + r as usize) % 4;
            times[which].push(chunk(kernels[which], &positions, r * n, n));
        }
    }
    for (kernel, t) in kernels.iter_mut().zip(times.iter_mut()) {
        t.sort_by(f64::total_cmp);
        let at = std::ptr::from_ref::<Kernel>(kernel) as usize % 64;
        println!(
            "kernel at {at:2} mod 64: median {:.2} ns, first quartile {:.2} ns, min {:.2} ns",
            t[t.len() / 2],
            t[t.len() / 4],
            t[0]
        );
    }
    Ok(())
}
