//! MCAP logging off the real-time thread.
//!
//! The loop pushes fixed-size [`Sample`]s and [`Event`]s into two bounded,
//! preallocated, lock-free single-producer single-consumer queues (`rtrb`);
//! a push never allocates, locks, blocks or does I/O — a full queue drops
//! the item and counts it. A logger thread drains the queues and writes an
//! MCAP file (format in `docs/mcap-log.md`):
//!
//! * `/piezo/batch` — every sample, [`BATCH_LEN`] per message, packed
//!   little-endian records of [`SAMPLE_RECORD_LEN`] bytes;
//! * `/piezo/sample` — one JSON message every `decimation` samples;
//! * `/piezo/meta` — one JSON message at the start (config, versions, start time);
//! * `/piezo/events` — JSON: faults, deadline misses, stops, link events.
//!
//! The writer closes a chunk (with the partial batch in it) and flushes the
//! file at least every [`FLUSH_INTERVAL`]; after every flush the file is a
//! complete MCAP file (a footer without a summary follows the last chunk, and
//! is overwritten by the next one), so a run killed with SIGKILL leaves a
//! file that standard MCAP readers open, with everything up to the last flush.

use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions, Writer};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::os::unix::fs::FileExt;
use std::path::Path;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Samples per `/piezo/batch` message.
pub const BATCH_LEN: usize = 100;
/// Bytes of one packed sample record in `/piezo/batch` (112; logs written
/// before `rig_seq` was added have 104-byte records, read with `rig_seq` 0).
pub const SAMPLE_RECORD_LEN: usize = 112;
/// Bytes of a record in logs written before `rig_seq` (the shortest record read).
pub const SAMPLE_RECORD_LEN_V1_0: usize = 104;
/// Bytes of the `/piezo/batch` message header (`first_period` u64, `count` u32, `record_len` u32).
pub const BATCH_HEADER_LEN: usize = 16;
/// Longest time between two chunk flushes.
pub const FLUSH_INTERVAL: Duration = Duration::from_millis(100);
/// Message encoding of `/piezo/batch`.
pub const BATCH_ENCODING: &str = "piezo-sample-batch-v1";

/// The packed record layout of `/piezo/batch`: `(name, type, byte offset)`.
pub const SAMPLE_FIELDS: [(&str, &str, usize); 20] = [
    ("t_s", "f64", 0),
    ("reference", "f64", 8),
    ("position_m", "f64", 16),
    ("force_n", "f64", 24),
    ("voltage_v", "f64", 32),
    ("command_v", "f64", 40),
    ("x_hat_m", "f64", 48),
    ("u_c_v", "f64", 56),
    ("f_ext_hat_n", "f64", 64),
    ("error", "f64", 72),
    ("period", "u32", 80),
    ("rig_status", "u16", 84),
    ("flags", "u8", 86),
    ("state", "u8", 87),
    ("fault_code", "u16", 88),
    ("cmd_seq", "u16", 90),
    ("jitter_us", "f32", 92),
    ("rtt_us", "f32", 96),
    ("compute_us", "f32", 100),
    ("rig_seq", "u16", 104),
];

/// [`Sample::flags`]: a fresh measurement arrived in time this period.
pub const FLAG_FRESH: u8 = 1 << 0;
/// [`Sample::flags`]: the measurement was missing (timeout); the previous one was reused.
pub const FLAG_MISSING: u8 = 1 << 1;
/// [`Sample::flags`]: a late measurement of an earlier period was discarded.
pub const FLAG_LATE_DISCARDED: u8 = 1 << 2;
/// [`Sample::flags`]: the period missed its deadline (overrun).
pub const FLAG_OVERRUN: u8 = 1 << 3;

/// One loop period, as logged.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Sample {
    /// Scheduled time of the period since the loop started, s.
    pub t_s: f64,
    /// Reference (V, m or N by mode).
    pub reference: f64,
    /// Measured position, m.
    pub position_m: f64,
    /// Measured force, N.
    pub force_n: f64,
    /// Measured amplifier voltage, V.
    pub voltage_v: f64,
    /// Command computed this period, V.
    pub command_v: f64,
    /// Observer estimate `x_hat`, m.
    pub x_hat_m: f64,
    /// Observer control `u_c`, V.
    pub u_c_v: f64,
    /// External-force estimate, N.
    pub f_ext_hat_n: f64,
    /// Controller tracking error (m or N; 0 in open loop).
    pub error: f64,
    /// Period index since the loop started.
    pub period: u32,
    /// Status bits of the rig's measurement (docs/protocol.md).
    pub rig_status: u16,
    /// `FLAG_*` bits.
    pub flags: u8,
    /// Kernel state: 0 running, 1 stopping, 2 stopped, 3 faulted.
    pub state: u8,
    /// Kernel fault code (0 none).
    pub fault_code: u16,
    /// Sequence number of the command sent this period.
    pub cmd_seq: u16,
    /// Start of the period minus its scheduled time, us.
    pub jitter_us: f32,
    /// Command sent to measurement received, us (NaN if missing).
    pub rtt_us: f32,
    /// Loop computation without I/O (kernel step, bookkeeping, log push), us.
    pub compute_us: f32,
    /// The rig's `Measurement.seq` of the fresh measurement of this period (0
    /// without one): its period counter when the rig granted
    /// `RIG_PERIOD_SEQ` (`rig_seq_counts_periods` in `/piezo/meta`).
    pub rig_seq: u16,
}

impl Sample {
    /// Append the packed little-endian record ([`SAMPLE_FIELDS`]) to `out`.
    pub fn write_record(&self, out: &mut Vec<u8>) {
        for v in [
            self.t_s,
            self.reference,
            self.position_m,
            self.force_n,
            self.voltage_v,
            self.command_v,
            self.x_hat_m,
            self.u_c_v,
            self.f_ext_hat_n,
            self.error,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.period.to_le_bytes());
        out.extend_from_slice(&self.rig_status.to_le_bytes());
        out.push(self.flags);
        out.push(self.state);
        out.extend_from_slice(&self.fault_code.to_le_bytes());
        out.extend_from_slice(&self.cmd_seq.to_le_bytes());
        for v in [self.jitter_us, self.rtt_us, self.compute_us] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&self.rig_seq.to_le_bytes());
        out.extend_from_slice(&[0u8; SAMPLE_RECORD_LEN - SAMPLE_RECORD_LEN_V1_0 - 2]);
    }

    /// Decode one packed record (the inverse of [`Sample::write_record`]); a
    /// record of an older log, without `rig_seq` ([`SAMPLE_RECORD_LEN_V1_0`]
    /// bytes), reads with `rig_seq` 0. `None` if `b` is shorter than that.
    pub fn read_record(b: &[u8]) -> Option<Sample> {
        if b.len() < SAMPLE_RECORD_LEN_V1_0 {
            return None;
        }
        let f64_at = |o: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[o..o + 8]);
            f64::from_le_bytes(a)
        };
        let f32_at = |o: usize| {
            let mut a = [0u8; 4];
            a.copy_from_slice(&b[o..o + 4]);
            f32::from_le_bytes(a)
        };
        let u16_at = |o: usize| u16::from_le_bytes([b[o], b[o + 1]]);
        Some(Sample {
            t_s: f64_at(0),
            reference: f64_at(8),
            position_m: f64_at(16),
            force_n: f64_at(24),
            voltage_v: f64_at(32),
            command_v: f64_at(40),
            x_hat_m: f64_at(48),
            u_c_v: f64_at(56),
            f_ext_hat_n: f64_at(64),
            error: f64_at(72),
            period: u32::from_le_bytes([b[80], b[81], b[82], b[83]]),
            rig_status: u16_at(84),
            flags: b[86],
            state: b[87],
            fault_code: u16_at(88),
            cmd_seq: u16_at(90),
            jitter_us: f32_at(92),
            rtt_us: f32_at(96),
            compute_us: f32_at(100),
            rig_seq: if b.len() >= 106 { u16_at(104) } else { 0 },
        })
    }

    fn write_json(&self, out: &mut String) {
        out.clear();
        let num = |x: f64| if x.is_finite() { x } else { 0.0 };
        let _ = write!(
            out,
            "{{\"t_s\":{},\"reference\":{:e},\"position_m\":{:e},\"force_n\":{},\"voltage_v\":{},\
             \"command_v\":{},\"x_hat_m\":{:e},\"u_c_v\":{},\"f_ext_hat_n\":{},\"error\":{:e},\
             \"period\":{},\"rig_status\":{},\"flags\":{},\"state\":{},\"fault_code\":{},\
             \"jitter_us\":{},\"rtt_us\":{},\"compute_us\":{},\"rig_seq\":{}}}",
            num(self.t_s),
            num(self.reference),
            num(self.position_m),
            num(self.force_n),
            num(self.voltage_v),
            num(self.command_v),
            num(self.x_hat_m),
            num(self.u_c_v),
            num(self.f_ext_hat_n),
            num(self.error),
            self.period,
            self.rig_status,
            self.flags,
            self.state,
            self.fault_code,
            num(f64::from(self.jitter_us)),
            num(f64::from(self.rtt_us)),
            num(f64::from(self.compute_us)),
            self.rig_seq,
        );
    }
}

/// What an [`Event`] reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EventKind {
    /// The kernel latched a fault; the safe voltage was commanded.
    Fault(piezo_core::Fault),
    /// A period missed its deadline by `late_us`.
    Overrun {
        /// How late the period ended, us.
        late_us: f32,
    },
    /// A measurement did not arrive in time.
    MissingMeasurement,
    /// A clean stop was requested (signal or end of run).
    StopRequested {
        /// True for SIGINT/SIGTERM, false for the end of the run.
        signal: bool,
    },
    /// The kernel reached the safe voltage after a stop.
    Stopped,
    /// The rig reported a fault in its status or heartbeat.
    RigFault {
        /// Protocol fault code (docs/protocol.md).
        code: u8,
        /// Fault reason field.
        reason: u16,
    },
    /// The position readings stopped changing while the command moved.
    SensorStuck {
        /// Periods of identical readings.
        periods: u32,
    },
    /// The position gauge sat at its lower rail (code 0) while the drive
    /// rose enough to lift the stack off it.
    SensorFailedLow {
        /// The least rise the nominal model allows, m.
        expected_rise_m: f64,
    },
    /// The rig reported its safe state without a fault code (status bit
    /// `SAFE_STATE` in answer to an enabling command: `heartbeat_state` 0;
    /// else its heartbeat's state, 3 or 4).
    RigSafeState {
        /// The heartbeat state (3 safe state, 4 fault), or 0 for the status bit.
        heartbeat_state: u8,
    },
    /// The link died (timeouts or closed).
    LinkDead {
        /// Consecutive periods without a measurement.
        periods: u32,
    },
}

/// One event of the loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Event {
    /// Period index.
    pub period: u32,
    /// Time since the loop started, s.
    pub t_s: f64,
    /// What happened.
    pub kind: EventKind,
}

impl Event {
    fn write_json(&self, out: &mut String) {
        out.clear();
        let _ = write!(out, "{{\"period\":{},\"t_s\":{},", self.period, self.t_s);
        let _ = match self.kind {
            EventKind::Fault(f) => write!(
                out,
                "\"kind\":\"fault\",\"code\":{},\"name\":\"{}\",\"reason\":{}}}",
                f.code(),
                f.name(),
                json_str(&f.to_string())
            ),
            EventKind::Overrun { late_us } => {
                write!(out, "\"kind\":\"overrun\",\"late_us\":{late_us}}}")
            }
            EventKind::MissingMeasurement => write!(out, "\"kind\":\"missing_measurement\"}}"),
            EventKind::StopRequested { signal } => {
                write!(out, "\"kind\":\"stop_requested\",\"signal\":{signal}}}")
            }
            EventKind::Stopped => write!(out, "\"kind\":\"stopped\"}}"),
            EventKind::RigFault { code, reason } => write!(
                out,
                "\"kind\":\"rig_fault\",\"code\":{code},\"name\":\"{}\",\"reason\":{reason}}}",
                piezo_hw_fault_name(code)
            ),
            EventKind::SensorStuck { periods } => {
                write!(out, "\"kind\":\"sensor_stuck\",\"channel\":\"position\",\"periods\":{periods}}}")
            }
            EventKind::SensorFailedLow { expected_rise_m } => write!(
                out,
                "\"kind\":\"sensor_failed_low\",\"channel\":\"position\",\"expected_rise_m\":{expected_rise_m:e}}}"
            ),
            EventKind::RigSafeState { heartbeat_state } => {
                write!(out, "\"kind\":\"rig_safe_state\",\"heartbeat_state\":{heartbeat_state}}}")
            }
            EventKind::LinkDead { periods } => {
                write!(out, "\"kind\":\"link_dead\",\"periods\":{periods}}}")
            }
        };
    }
}

fn piezo_hw_fault_name(code: u8) -> &'static str {
    crate::protocol::FaultCode(code).name()
}

/// A JSON string literal for `s` (quotes, backslashes and control characters escaped).
pub fn json_str(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Settings of the logger.
#[derive(Debug, Clone)]
pub struct LoggerConfig {
    /// Capacity of the sample queue (samples); at 10 kHz, 65536 is 6.5 s.
    pub sample_queue: usize,
    /// Capacity of the event queue.
    pub event_queue: usize,
    /// One `/piezo/sample` JSON message every `decimation` samples (>= 1).
    pub decimation: u32,
    /// Chunk compression.
    pub compression: Option<Compression>,
    /// The `/piezo/meta` JSON object (written first, then flushed).
    pub meta_json: String,
    /// Wall-clock time of `t_s = 0`, ns since the Unix epoch: message log
    /// times are `start_unix_ns + t_s * 1e9` (default: when the logger starts).
    pub start_unix_ns: Option<u64>,
}

impl Default for LoggerConfig {
    fn default() -> Self {
        LoggerConfig {
            sample_queue: 1 << 16,
            event_queue: 1024,
            decimation: 10,
            compression: Some(Compression::Zstd),
            meta_json: "{}".to_string(),
            start_unix_ns: None,
        }
    }
}

/// Errors of the logger.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The file could not be created or written.
    #[error("log file: {0}")]
    Io(#[from] std::io::Error),
    /// The MCAP writer failed.
    #[error("MCAP writer: {0}")]
    Mcap(#[from] mcap::McapError),
    /// The logger thread panicked.
    #[error("logger thread panicked")]
    Panicked,
}

/// What the logger thread did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoggerStats {
    /// Samples written.
    pub samples: u64,
    /// Events written.
    pub events: u64,
    /// Bytes in the file at the end.
    pub bytes: u64,
    /// CPU time of the logger thread (user + system), s.
    pub cpu_s: f64,
    /// Wall time the logger thread ran, s.
    pub wall_s: f64,
    /// Chunks flushed.
    pub flushes: u64,
}

/// The real-time side of the logger: push samples and events. Never blocks.
pub struct LogProducer {
    samples: rtrb::Producer<Sample>,
    events: rtrb::Producer<Event>,
    /// Samples dropped because the queue was full.
    pub dropped_samples: u64,
    /// Events dropped because the queue was full.
    pub dropped_events: u64,
}

impl std::fmt::Debug for LogProducer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LogProducer")
            .field("dropped_samples", &self.dropped_samples)
            .field("dropped_events", &self.dropped_events)
            .finish()
    }
}

impl LogProducer {
    /// Queue a sample (wait-free; counts a drop if the queue is full).
    #[inline]
    pub fn push_sample(&mut self, s: Sample) {
        if self.samples.push(s).is_err() {
            self.dropped_samples += 1;
        }
    }

    /// Queue an event (wait-free; counts a drop if the queue is full).
    #[inline]
    pub fn push_event(&mut self, e: Event) {
        if self.events.push(e).is_err() {
            self.dropped_events += 1;
        }
    }
}

/// The logger thread; [`Logger::finish`] closes the file.
#[derive(Debug)]
pub struct Logger {
    thread: Option<JoinHandle<Result<LoggerStats, LogError>>>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl Logger {
    /// Create `path` and start the logger thread. Returns the producer for
    /// the loop and the logger handle.
    ///
    /// # Errors
    /// The file cannot be created or the MCAP header cannot be written.
    pub fn start(path: &Path, config: LoggerConfig) -> Result<(LogProducer, Logger), LogError> {
        let file = File::create(path)?;
        let mut writer = WriteOptions::new()
            .compression(config.compression)
            .chunk_size(None)
            // Chunks are built in memory and written whole (no seek back to
            // patch a chunk's length): a killed run leaves complete records.
            .disable_seeking(true)
            .compression_threads(0)
            .profile("")
            .library(format!("piezo-hw {}", env!("CARGO_PKG_VERSION")))
            .create(ValidFile::new(file))?;
        let channels = Channels::add(&mut writer)?;
        let (sp, sc) = rtrb::RingBuffer::new(config.sample_queue.max(BATCH_LEN));
        let (ep, ec) = rtrb::RingBuffer::new(config.event_queue.max(16));
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let stop2 = stop.clone();
        let thread = std::thread::Builder::new()
            .name("piezo-logger".to_string())
            .spawn(move || logger_main(writer, channels, sc, ec, config, stop2))?;
        Ok((
            LogProducer { samples: sp, events: ep, dropped_samples: 0, dropped_events: 0 },
            Logger { thread: Some(thread), stop },
        ))
    }

    /// Drain the queues, write the summary and close the file.
    ///
    /// # Errors
    /// Any I/O or MCAP error of the logger thread.
    pub fn finish(mut self) -> Result<LoggerStats, LogError> {
        self.stop.store(true, std::sync::atomic::Ordering::Release);
        match self.thread.take() {
            Some(t) => t.join().map_err(|_| LogError::Panicked)?,
            None => Err(LogError::Panicked),
        }
    }
}

struct Channels {
    batch: u16,
    sample: u16,
    meta: u16,
    events: u16,
}

const SAMPLE_JSON_SCHEMA: &str = r#"{"type":"object","title":"piezo.Sample","properties":{"t_s":{"type":"number"},"reference":{"type":"number"},"position_m":{"type":"number"},"force_n":{"type":"number"},"voltage_v":{"type":"number"},"command_v":{"type":"number"},"x_hat_m":{"type":"number"},"u_c_v":{"type":"number"},"f_ext_hat_n":{"type":"number"},"error":{"type":"number"},"period":{"type":"integer"},"rig_status":{"type":"integer"},"flags":{"type":"integer"},"state":{"type":"integer"},"fault_code":{"type":"integer"},"jitter_us":{"type":"number"},"rtt_us":{"type":"number"},"compute_us":{"type":"number"},"rig_seq":{"type":"integer"}}}"#;
const EVENT_JSON_SCHEMA: &str = r#"{"type":"object","title":"piezo.Event","properties":{"period":{"type":"integer"},"t_s":{"type":"number"},"kind":{"type":"string"},"code":{"type":"integer"},"name":{"type":"string"},"reason":{}}}"#;
const META_JSON_SCHEMA: &str = r#"{"type":"object","title":"piezo.Meta"}"#;

impl Channels {
    fn add<W: std::io::Write + std::io::Seek>(w: &mut Writer<W>) -> Result<Self, LogError> {
        let mut layout = String::new();
        for (i, (name, ty, off)) in SAMPLE_FIELDS.iter().enumerate() {
            if i > 0 {
                layout.push(',');
            }
            let _ = write!(layout, "{name}:{ty}:{off}");
        }
        let mut md = BTreeMap::new();
        md.insert("record_len".to_string(), SAMPLE_RECORD_LEN.to_string());
        md.insert("header_len".to_string(), BATCH_HEADER_LEN.to_string());
        md.insert("fields".to_string(), layout);
        md.insert("byte_order".to_string(), "little".to_string());
        let batch = w.add_channel(0, "/piezo/batch", BATCH_ENCODING, &md)?;
        let s_schema = w.add_schema("piezo.Sample", "jsonschema", SAMPLE_JSON_SCHEMA.as_bytes())?;
        let sample = w.add_channel(s_schema, "/piezo/sample", "json", &BTreeMap::new())?;
        let m_schema = w.add_schema("piezo.Meta", "jsonschema", META_JSON_SCHEMA.as_bytes())?;
        let meta = w.add_channel(m_schema, "/piezo/meta", "json", &BTreeMap::new())?;
        let e_schema = w.add_schema("piezo.Event", "jsonschema", EVENT_JSON_SCHEMA.as_bytes())?;
        let events = w.add_channel(e_schema, "/piezo/events", "json", &BTreeMap::new())?;
        Ok(Channels { batch, sample, meta, events })
    }
}

/// The MCAP file as the writer sees it, kept a complete MCAP file after
/// every flush: the bytes written since the last flush are held in memory,
/// and a flush writes them, followed by a `DataEnd` and a `Footer` without
/// a summary and the closing magic, in one positioned write at the end of
/// the records so far; the next flush overwrites that trailer with the next
/// records. A run killed at any moment leaves the file as of its last flush
/// (a valid MCAP file: standard readers open it), unless the kill lands
/// inside that one write (then `piezo log recover` keeps the complete records).
struct ValidFile {
    file: File,
    /// End of the records written so far (where the trailer starts).
    committed: u64,
    pending: Vec<u8>,
    buf: Vec<u8>,
}

/// `DataEnd` (crc 0: not computed), `Footer` (no summary), magic.
const MCAP_TRAILER: [u8; 13 + 29 + 8] = {
    let mut t = [0u8; 50];
    t[0] = 0x0F; // DataEnd
    t[1] = 4; // length u64 = 4, data_section_crc u32 = 0
    t[13] = 0x02; // Footer
    t[14] = 20; // length u64 = 20: summary_start, summary_offset_start (u64), summary_crc (u32), all 0
    let magic = *b"\x89MCAP0\r\n";
    let mut i = 0;
    while i < 8 {
        t[42 + i] = magic[i];
        i += 1;
    }
    t
};

impl ValidFile {
    fn new(file: File) -> ValidFile {
        ValidFile { file, committed: 0, pending: Vec::with_capacity(1 << 16), buf: Vec::with_capacity(1 << 16) }
    }

    /// Write what is pending at the end of the records, with or without the trailer.
    fn commit(&mut self, trailer: bool) -> std::io::Result<()> {
        self.buf.clear();
        self.buf.extend_from_slice(&self.pending);
        if trailer {
            self.buf.extend_from_slice(&MCAP_TRAILER);
        }
        if !self.buf.is_empty() {
            self.file.write_all_at(&self.buf, self.committed)?;
        }
        self.committed += self.pending.len() as u64;
        self.pending.clear();
        Ok(())
    }

    /// The writer has finished (its own summary and footer are pending):
    /// write them, cut off any trailer, sync. Returns the file's length.
    fn close(mut self) -> std::io::Result<u64> {
        self.commit(false)?;
        self.file.set_len(self.committed)?;
        self.file.sync_data()?;
        Ok(self.committed)
    }
}

impl Write for ValidFile {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.pending.extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.commit(true)
    }
}

impl Seek for ValidFile {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        // The writer only asks where it is (seeking is disabled in its options).
        let here = self.committed + self.pending.len() as u64;
        match pos {
            SeekFrom::Current(0) => Ok(here),
            SeekFrom::Start(p) if p == here => Ok(here),
            _ => Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "the MCAP log is written sequentially")),
        }
    }
}

fn now_ns() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64)
}

/// CPU time (user + system) of the calling thread in s.
pub fn thread_cpu_s() -> f64 {
    // SAFETY: getrusage only writes into the zeroed struct we pass.
    unsafe {
        let mut ru: libc::rusage = std::mem::zeroed();
        if libc::getrusage(libc::RUSAGE_THREAD, &mut ru) != 0 {
            return f64::NAN;
        }
        let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
        tv(ru.ru_utime) + tv(ru.ru_stime)
    }
}

fn logger_main(
    mut w: Writer<ValidFile>,
    ch: Channels,
    mut samples: rtrb::Consumer<Sample>,
    mut events: rtrb::Consumer<Event>,
    config: LoggerConfig,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> Result<LoggerStats, LogError> {
    // The loop thread may be SCHED_FIFO: the logger must not inherit that.
    // SAFETY: sched_param is plain data; 0 = the calling thread.
    unsafe {
        let p = libc::sched_param { sched_priority: 0 };
        let _ = libc::sched_setscheduler(0, libc::SCHED_OTHER, &p);
    }
    let t0 = Instant::now();
    let cpu0 = thread_cpu_s();
    let start_ns = config.start_unix_ns.unwrap_or_else(now_ns);
    let mut stats = LoggerStats::default();
    let mut seq = 0u32;
    let mut write = |w: &mut Writer<ValidFile>, channel_id: u16, log_time: u64, data: &[u8]| {
        seq = seq.wrapping_add(1);
        w.write_to_known_channel(&MessageHeader { channel_id, sequence: seq, log_time, publish_time: log_time }, data)
    };
    write(&mut w, ch.meta, start_ns, config.meta_json.as_bytes())?;
    w.flush()?;
    stats.flushes += 1;
    let decimation = config.decimation.max(1);
    let mut batch: Vec<u8> = Vec::with_capacity(BATCH_HEADER_LEN + BATCH_LEN * SAMPLE_RECORD_LEN);
    let mut batch_first: Option<(u32, f64)> = None;
    let mut batch_count = 0u32;
    let mut json = String::with_capacity(1024);
    let mut last_flush = Instant::now();
    let mut dirty = false;
    let time_ns = |t_s: f64| start_ns.saturating_add((t_s.max(0.0) * 1e9) as u64);
    loop {
        let stopping = stop.load(std::sync::atomic::Ordering::Acquire);
        let mut worked = false;
        while let Ok(e) = events.pop() {
            e.write_json(&mut json);
            write(&mut w, ch.events, time_ns(e.t_s), json.as_bytes())?;
            stats.events += 1;
            worked = true;
            dirty = true;
        }
        while let Ok(s) = samples.pop() {
            worked = true;
            dirty = true;
            if batch_first.is_none() {
                batch.clear();
                batch.extend_from_slice(&[0u8; BATCH_HEADER_LEN]);
                batch_first = Some((s.period, s.t_s));
            }
            s.write_record(&mut batch);
            batch_count += 1;
            stats.samples += 1;
            if s.period % decimation == 0 {
                s.write_json(&mut json);
                write(&mut w, ch.sample, time_ns(s.t_s), json.as_bytes())?;
            }
            if batch_count as usize == BATCH_LEN {
                flush_batch(&mut w, &mut write, ch.batch, &mut batch, &mut batch_first, &mut batch_count, &time_ns)?;
            }
        }
        if stopping && !worked {
            flush_batch(&mut w, &mut write, ch.batch, &mut batch, &mut batch_first, &mut batch_count, &time_ns)?;
            break;
        }
        if dirty && last_flush.elapsed() >= FLUSH_INTERVAL {
            // Chunks close on time, with the partial batch in them: what a
            // crash loses is bounded by FLUSH_INTERVAL at every loop rate.
            flush_batch(&mut w, &mut write, ch.batch, &mut batch, &mut batch_first, &mut batch_count, &time_ns)?;
            w.flush()?;
            stats.flushes += 1;
            last_flush = Instant::now();
            dirty = false;
        }
        if !worked {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
    w.finish()?;
    stats.bytes = w.into_inner().close()?;
    stats.cpu_s = thread_cpu_s() - cpu0;
    stats.wall_s = t0.elapsed().as_secs_f64();
    Ok(stats)
}

#[allow(clippy::too_many_arguments)]
fn flush_batch<W, F>(
    w: &mut Writer<W>,
    write: &mut F,
    channel: u16,
    batch: &mut [u8],
    first: &mut Option<(u32, f64)>,
    count: &mut u32,
    time_ns: &dyn Fn(f64) -> u64,
) -> Result<(), LogError>
where
    W: std::io::Write + std::io::Seek,
    F: FnMut(&mut Writer<W>, u16, u64, &[u8]) -> Result<(), mcap::McapError>,
{
    let Some((p0, t0)) = first.take() else {
        return Ok(());
    };
    batch[0..8].copy_from_slice(&u64::from(p0).to_le_bytes());
    batch[8..12].copy_from_slice(&count.to_le_bytes());
    batch[12..16].copy_from_slice(&(SAMPLE_RECORD_LEN as u32).to_le_bytes());
    write(w, channel, time_ns(t0), batch)?;
    *count = 0;
    Ok(())
}

/// Messages read back from a log (possibly truncated by a crash).
#[derive(Debug, Clone, Default)]
pub struct LogContents {
    /// Every sample of `/piezo/batch`, in order.
    pub samples: Vec<Sample>,
    /// `/piezo/sample` JSON texts.
    pub sample_json: Vec<String>,
    /// `/piezo/meta` JSON texts.
    pub meta: Vec<String>,
    /// `/piezo/events` JSON texts.
    pub events: Vec<String>,
    /// Whether reading stopped at a damaged or truncated record.
    pub truncated: bool,
}

/// Read a log written by [`Logger`]; a truncated file yields what was
/// complete, with `truncated` set.
///
/// # Errors
/// The file cannot be read.
pub fn read_log(path: &Path) -> Result<LogContents, LogError> {
    let bytes = std::fs::read(path)?;
    let mut out = LogContents::default();
    let stream = match mcap::MessageStream::new(&bytes) {
        Ok(s) => s,
        Err(_) => {
            out.truncated = true;
            return Ok(out);
        }
    };
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(_) => {
                out.truncated = true;
                break;
            }
        };
        match m.channel.topic.as_str() {
            "/piezo/batch" => {
                if m.data.len() < BATCH_HEADER_LEN {
                    continue;
                }
                let n = u32::from_le_bytes([m.data[8], m.data[9], m.data[10], m.data[11]]) as usize;
                let len = u32::from_le_bytes([m.data[12], m.data[13], m.data[14], m.data[15]]) as usize;
                let body = &m.data[BATCH_HEADER_LEN..];
                for i in 0..n {
                    if let Some(s) = body.get(i * len..(i + 1) * len).and_then(Sample::read_record) {
                        out.samples.push(s);
                    }
                }
            }
            "/piezo/sample" => out.sample_json.push(String::from_utf8_lossy(&m.data).into_owned()),
            "/piezo/meta" => out.meta.push(String::from_utf8_lossy(&m.data).into_owned()),
            "/piezo/events" => out.events.push(String::from_utf8_lossy(&m.data).into_owned()),
            _ => {}
        }
    }
    Ok(out)
}
