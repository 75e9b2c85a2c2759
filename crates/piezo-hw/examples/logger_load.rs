//! Logger load at 10 kHz: pushes 10 kHz of samples for a few seconds (in
//! 1 ms bursts of 10, like a loop) and reports bytes per sample and the
//! logger thread's CPU time (getrusage RUSAGE_THREAD inside the thread).
//!
//! `cargo run --release -p piezo-hw --example logger_load -- [seconds] [none|lz4|zstd]`
#![allow(clippy::unwrap_used)]

use piezo_hw::mcaplog::{Logger, LoggerConfig, Sample};
use std::time::{Duration, Instant};

fn main() {
    let mut a = std::env::args().skip(1);
    let secs: f64 = a.next().and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let compression = match a.next().as_deref() {
        Some("none") => None,
        Some("lz4") => Some(mcap::Compression::Lz4),
        _ => Some(mcap::Compression::Zstd),
    };
    let path = std::env::temp_dir().join("piezo-logger-load.mcap");
    let cfg =
        LoggerConfig { decimation: 10, compression, meta_json: "{\"bench\":true}".into(), ..LoggerConfig::default() };
    let (mut p, l) = Logger::start(&path, cfg).unwrap();
    let n = (secs * 10_000.0) as u32;
    let t0 = Instant::now();
    let mut push_ns = 0u128;
    for k in 0..n {
        let t = f64::from(k) * 1e-4;
        let s = Sample {
            t_s: t,
            reference: 24e-6 + 24e-6 * (10.0 * std::f64::consts::PI * t).sin(),
            position_m: 24e-6
                + 24e-6 * (10.0 * std::f64::consts::PI * t).sin()
                + 3e-9 * ((k * 7919 % 1000) as f64 / 500.0 - 1.0),
            force_n: 0.1 * ((k * 104729 % 1000) as f64 / 500.0 - 1.0),
            voltage_v: 50.0 + 50.0 * (10.0 * std::f64::consts::PI * t).sin(),
            command_v: 50.0 + 50.0 * (10.0 * std::f64::consts::PI * t).sin(),
            period: k,
            flags: 1,
            jitter_us: 1.0,
            rtt_us: 40.0,
            compute_us: 2.0,
            ..Sample::default()
        };
        let c = Instant::now();
        p.push_sample(s);
        push_ns += c.elapsed().as_nanos();
        if k % 10 == 9 {
            let due = t0 + Duration::from_micros(u64::from(k + 1) * 100);
            if let Some(d) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
        }
    }
    let dropped = p.dropped_samples;
    drop(p);
    let st = l.finish().unwrap();
    println!(
        "{} samples in {:.2} s, compression {:?}: {} bytes = {:.1} bytes/sample; logger CPU {:.3} s = {:.2} % of one core; push {:.0} ns/sample; dropped {}",
        st.samples,
        st.wall_s,
        compression,
        st.bytes,
        st.bytes as f64 / st.samples as f64,
        st.cpu_s,
        100.0 * st.cpu_s / st.wall_s,
        push_ns as f64 / f64::from(n),
        dropped
    );
}
