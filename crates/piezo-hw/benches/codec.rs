//! Encode/decode throughput per link type (messages per second):
//! `cargo bench -p piezo-hw`. Criterion reports `thrpt` in elements (=
//! messages) per second.
#![allow(missing_docs, clippy::unwrap_used)]

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use piezo_hw::protocol::{classic, fd, serial, Command, Measurement, Msg, Setpoint, Status};
use piezo_hw::slcan;
use std::hint::black_box;

fn measurement() -> Msg {
    Msg::Measurement(Measurement {
        seq: 4711,
        cmd_seq: 4710,
        rig_timestamp_us: 123_456_789,
        position: 0x7FA3,
        force: 0x1234,
        voltage: 0xC0DE,
        status: Status(Status::ENABLED),
    })
}

fn command() -> Msg {
    Msg::Command(Command {
        seq: 4711,
        setpoint: Setpoint::Voltage(75.125),
        enable: true,
        safe_state: false,
        target_timestamp_us: 123_456_000,
    })
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("codec");
    g.throughput(Throughput::Elements(1));
    for (name, msg) in [("measurement", measurement()), ("command", command())] {
        g.bench_function(format!("classic/encode/{name}"), |b| {
            let mut buf = [0u8; 8];
            b.iter(|| classic::encode(black_box(&msg), 1, &mut buf).unwrap())
        });
        let mut buf = [0u8; 8];
        let (id, n) = classic::encode(&msg, 1, &mut buf).unwrap();
        g.bench_function(format!("classic/decode/{name}"), |b| {
            b.iter(|| classic::decode(black_box(u32::from(id)), black_box(&buf[..n])).unwrap())
        });

        g.bench_function(format!("fd/encode/{name}"), |b| {
            let mut buf = [0u8; 16];
            b.iter(|| fd::encode(black_box(&msg), 1, &mut buf).unwrap())
        });
        let mut fbuf = [0u8; 16];
        let (fid, fnl) = fd::encode(&msg, 1, &mut fbuf).unwrap();
        g.bench_function(format!("fd/decode/{name}"), |b| {
            b.iter(|| fd::decode(black_box(u32::from(fid)), black_box(&fbuf[..fnl])).unwrap())
        });

        g.bench_function(format!("serial/encode/{name}"), |b| {
            let mut buf = [0u8; serial::MAX_SENT_FRAME_LEN];
            b.iter(|| serial::encode(black_box(&msg), &mut buf).unwrap())
        });
        let mut sbuf = [0u8; serial::MAX_SENT_FRAME_LEN];
        let sn = serial::encode(&msg, &mut sbuf).unwrap();
        g.bench_function(format!("serial/decode/{name}"), |b| {
            b.iter(|| serial::decode(black_box(&sbuf[..sn])).unwrap())
        });
        g.bench_function(format!("serial/stream_decode/{name}"), |b| {
            let mut dec = serial::StreamDecoder::new();
            b.iter(|| {
                let mut out = None;
                for &byte in black_box(&sbuf[..sn]) {
                    if let Some(r) = dec.push(byte) {
                        out = Some(r);
                    }
                }
                out
            })
        });

        let frame = fd::encode_frame(&msg, 1).unwrap();
        g.bench_function(format!("slcan_fd/encode/{name}"), |b| {
            let mut line = [0u8; slcan::MAX_LINE_LEN];
            b.iter(|| {
                let f = fd::encode_frame(black_box(&msg), 1).unwrap();
                slcan::encode_frame(&f, &mut line).unwrap()
            })
        });
        let mut line = [0u8; slcan::MAX_LINE_LEN];
        let ln = slcan::encode_frame(&frame, &mut line).unwrap();
        g.bench_function(format!("slcan_fd/stream_decode/{name}"), |b| {
            let mut dec = slcan::StreamDecoder::new();
            b.iter(|| {
                let mut out = None;
                for &byte in black_box(&line[..ln]) {
                    if let Some(Ok(slcan::SlcanEvent::Frame(f, _))) = dec.push(byte) {
                        out = Some(fd::decode_frame(&f).unwrap());
                    }
                }
                out
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_millis(300))
        .measurement_time(std::time::Duration::from_secs(1));
    targets = bench
}
criterion_main!(benches);
