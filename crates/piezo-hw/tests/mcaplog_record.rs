//! The `/piezo/batch` record (docs/mcap-log.md): written and read back, and a
//! record of a log written before `rig_seq` (104 bytes) still reads, with
//! `rig_seq` 0; the layout table covers every byte written.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use piezo_hw::mcaplog::{
    read_log, Logger, LoggerConfig, Sample, SAMPLE_FIELDS, SAMPLE_RECORD_LEN, SAMPLE_RECORD_LEN_V1_0,
};

fn sample(k: u32) -> Sample {
    Sample {
        t_s: f64::from(k) * 1e-3,
        position_m: 1e-6 * f64::from(k),
        command_v: 2.0 * f64::from(k),
        period: k,
        flags: 1,
        cmd_seq: (k + 1) as u16,
        jitter_us: 3.5,
        rtt_us: 300.0,
        compute_us: 2.0,
        rig_seq: (k * 3 + 65530) as u16,
        ..Sample::default()
    }
}

#[test]
fn a_record_round_trips_with_the_rigs_seq() {
    let s = sample(7);
    let mut b = Vec::new();
    s.write_record(&mut b);
    assert_eq!(b.len(), SAMPLE_RECORD_LEN);
    assert_eq!(Sample::read_record(&b), Some(s));
    let (name, ty, off) = SAMPLE_FIELDS[SAMPLE_FIELDS.len() - 1];
    assert_eq!((name, ty), ("rig_seq", "u16"));
    assert_eq!(u16::from_le_bytes([b[off], b[off + 1]]), s.rig_seq);
}

#[test]
fn a_record_of_an_older_log_reads_with_rig_seq_zero() {
    let s = sample(9);
    let mut b = Vec::new();
    s.write_record(&mut b);
    let old = &b[..SAMPLE_RECORD_LEN_V1_0];
    let r = Sample::read_record(old).unwrap();
    assert_eq!(r, Sample { rig_seq: 0, ..s });
    assert_eq!(Sample::read_record(&b[..SAMPLE_RECORD_LEN_V1_0 - 1]), None);
}

#[test]
fn the_logger_writes_rig_seq_and_read_log_reads_it() {
    let path = std::env::temp_dir().join(format!("piezo-mcaplog-record-{}.mcap", std::process::id()));
    let (mut p, l) = Logger::start(&path, LoggerConfig::default()).unwrap();
    for k in 0..250 {
        p.push_sample(sample(k));
    }
    drop(p);
    l.finish().unwrap();
    let c = read_log(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    assert_eq!(c.samples.len(), 250);
    for (k, s) in c.samples.iter().enumerate() {
        assert_eq!(*s, sample(k as u32));
    }
}
