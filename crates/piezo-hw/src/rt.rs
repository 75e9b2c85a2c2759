//! The real-time loop behind `piezo-rt`: the kernel of `piezo-core` in
//! closed loop with a rig over a [`Transport`].
//!
//! Per period: send the `Command` computed in the previous period, wait
//! for the rig's `Measurement` until a deadline (`timeout_fraction` of the
//! period after the period's scheduled start), step the kernel, log.
//!
//! **Deadlines are wall-clock deadlines.** Periods start on an absolute
//! schedule (`clock_nanosleep` with `TIMER_ABSTIME` on `CLOCK_MONOTONIC`,
//! [`crate::sys::sleep_until_ns`]); the wait for the measurement is a
//! high-resolution `ppoll` that ends at the deadline (not at the kernel's
//! next tick). A measurement that does not arrive by its deadline is
//! *missing*, whether it never comes or comes late: a late answer (to this
//! or an earlier command) is discarded and counted, never used as fresh. A
//! missing measurement costs its period and nothing more: the next command
//! goes out on schedule, so a rig's command watchdog never sees a gap. In
//! a period without a fresh measurement the kernel holds the last command
//! ([`piezo_core::Kernel::hold`]: nothing estimated or integrated, no
//! wind-up while periods are lost), and after `limits.stale_after_periods`
//! consecutive missing ones it faults: in the period of the last of them, `stale_after_periods`
//! periods of wall time after the last fresh measurement. A loop that falls
//! more than a period behind (the target process was not scheduled) skips
//! the lost periods of the schedule instead of bursting: an overrun of the
//! target, counted in `skipped_periods` (no command goes out in them, so a
//! stall longer than the rig's command watchdog trips that watchdog, which
//! the target then sees as the rig's `WATCHDOG` fault).
//!
//! Accounting: `commands_sent == measurements_received + measurements_missing`,
//! where the safe-state command sent on a fault counts like any other, also
//! when the link fails while a command is outstanding.
//!
//! Exit codes ([`ExitCode`]): 0 clean stop, 1 I/O or internal error, 2 bad
//! configuration or usage, 3 bus load too high, 4 kernel or rig fault,
//! 5 dead link or no session, 6 protocol version mismatch.

use crate::busload::{self, LinkConfig};
use crate::link::{self, LinkAddr, Protocol};
use crate::mcaplog::{self, Event, EventKind, LogProducer, Logger, LoggerConfig, LoggerStats, Sample};
use crate::protocol::{
    check_ack, Capabilities, Channel, Command, FaultCode, Heartbeat, Hello, Msg, Origin, SensorInfo,
    Setpoint as WireSetpoint, State as WireState, Status, VersionError, HEARTBEAT_PERIOD, HEARTBEAT_TIMEOUT,
};
use crate::sys::monotonic_ns;
use crate::transport::{Transport, TransportError};
use piezo_core::config::Config;
use piezo_core::{Fault, Kernel, Measurement, Signal, State};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Exit codes of `piezo-rt`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitCode {
    /// Clean stop (end of run or SIGINT/SIGTERM, ramped to the safe voltage).
    Ok = 0,
    /// I/O error (log file) or internal error.
    Internal = 1,
    /// Bad configuration or usage.
    Usage = 2,
    /// The link cannot carry the loop (bus-load check).
    BusLoad = 3,
    /// A kernel fault or a fault reported by the rig.
    Fault = 4,
    /// Dead link: no session, timeouts for too many periods, or closed.
    DeadLink = 5,
    /// The rig speaks another protocol major version.
    Version = 6,
}

/// Settings of a run.
#[derive(Debug, Clone)]
pub struct RtOptions {
    /// The configuration's TOML text (logged in `/piezo/meta`).
    pub config_text: String,
    /// Scenario name.
    pub scenario: String,
    /// Where the rig is.
    pub link: LinkAddr,
    /// Framing on byte streams.
    pub protocol: Protocol,
    /// Bit rate (CAN) or baud (serial) of the physical link, for the bus-load check.
    pub bitrate: Option<u32>,
    /// CAN node id of the rig.
    pub node: u8,
    /// Run length, s (default: the scenario's).
    pub duration_s: Option<f64>,
    /// Loop rate, Hz (default: 1 / `loop.sample_time_s`).
    pub rate_hz: Option<f64>,
    /// MCAP log file.
    pub log: Option<PathBuf>,
    /// Pin the loop thread to this CPU.
    pub cpu: Option<usize>,
    /// Try `SCHED_FIFO` and `mlockall`.
    pub realtime: bool,
    /// `SCHED_FIFO` priority.
    pub priority: i32,
    /// Bus-load limit (fraction).
    pub load_limit: f64,
    /// Consecutive missing measurements after which the link is dead.
    pub dead_after_periods: u32,
    /// Measurement deadline as a fraction of the period.
    pub timeout_fraction: f64,
    /// Periods the safe voltage is held (link kept alive) after a fault.
    pub hold_periods: u32,
    /// One `/piezo/sample` JSON message every this many samples (0: ~1 kHz).
    pub json_decimation: u32,
    /// Periods of identical position counts, while the command moves by
    /// more than [`STUCK_COMMAND_SPAN_V`], after which the position sensor
    /// is declared stuck (0: off).
    pub stuck_after_periods: u32,
}

/// `Fault::External` code of a stuck position sensor detected by the
/// loop (the protocol's "sensor implausible", 1, plus 0x100 for "target side").
pub const STUCK_SENSOR_CODE: u16 = 0x101;

/// Command span that must be seen during a run of identical position
/// readings before the sensor counts as stuck, V.
pub const STUCK_COMMAND_SPAN_V: f64 = 5.0;

/// `Fault::External` code of a rig that reports its safe state (the `SAFE_STATE`
/// status bit in answer to an enabling command, or heartbeat state 3 or 4)
/// without a fault code: 0x100 + the wire's "no fault", 0.
pub const RIG_SAFE_STATE_CODE: u16 = 0x100;

/// Expected motion above the gauge's lower rail after which a gauge still at
/// code 0 has failed low, m (see [`failed_low_rise_m`]).
pub const FAILED_LOW_RISE_M: f64 = 1.0e-6;

/// The least rise of the stack, m, that the nominal model allows between two
/// measurements `(voltage_v, force_n)`: half of `(T (v1 - v0) - (F1 - F0)) / k`
/// (the half covers the hysteresis, which takes at most ~20 % of the drive on
/// the stacks this is for). A gauge that stays at its lower rail (code 0)
/// while this exceeds [`FAILED_LOW_RISE_M`] has failed low.
pub fn failed_low_rise_m(t_n_per_v: f64, k_n_per_m: f64, from: (f64, f64), to: (f64, f64)) -> f64 {
    0.5 * (t_n_per_v * (to.0 - from.0) - (to.1 - from.1)) / k_n_per_m
}

impl RtOptions {
    /// Defaults for a config text and a link.
    pub fn new(config_text: String, link: LinkAddr, protocol: Protocol) -> RtOptions {
        RtOptions {
            config_text,
            scenario: "e3_closed_loop_compensated".to_string(),
            link,
            protocol,
            bitrate: None,
            node: 1,
            duration_s: None,
            rate_hz: None,
            log: None,
            cpu: None,
            realtime: true,
            priority: 80,
            load_limit: busload::DEFAULT_LOAD_LIMIT,
            dead_after_periods: 10,
            timeout_fraction: crate::protocol::DEADLINE_FRACTION,
            hold_periods: 50,
            json_decimation: 0,
            stuck_after_periods: 50,
        }
    }
}

/// Latency statistics of one quantity, us.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Quantiles {
    /// Median.
    pub median: f64,
    /// 99th percentile.
    pub p99: f64,
    /// Maximum.
    pub max: f64,
    /// Number of values.
    pub count: u64,
}

/// A preallocated histogram of microsecond values (0.5 us bins up to 50 ms).
#[derive(Debug, Clone)]
pub struct Histogram {
    bins: Vec<u32>,
    max: f64,
    count: u64,
}

const HIST_BIN_US: f64 = 0.5;
const HIST_BINS: usize = 100_000;

impl Default for Histogram {
    fn default() -> Self {
        Self::new()
    }
}

impl Histogram {
    /// An empty histogram (allocates once, here).
    pub fn new() -> Histogram {
        Histogram { bins: vec![0; HIST_BINS + 1], max: 0.0, count: 0 }
    }

    /// Record a value in us (no allocation).
    #[inline]
    pub fn record(&mut self, us: f64) {
        if !us.is_finite() {
            return;
        }
        let i = ((us.max(0.0) / HIST_BIN_US) as usize).min(HIST_BINS);
        self.bins[i] = self.bins[i].saturating_add(1);
        self.max = self.max.max(us);
        self.count += 1;
    }

    /// Value below which a fraction `q` of the records lie (bin upper edge).
    pub fn quantile(&self, q: f64) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        let target = (q * self.count as f64).ceil().max(1.0) as u64;
        let mut acc = 0u64;
        for (i, &b) in self.bins.iter().enumerate() {
            acc += u64::from(b);
            if acc >= target {
                return ((i + 1) as f64 * HIST_BIN_US).min(self.max);
            }
        }
        self.max
    }

    /// Median, p99, max.
    pub fn summary(&self) -> Quantiles {
        Quantiles { median: self.quantile(0.5), p99: self.quantile(0.99), max: self.max, count: self.count }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunStats {
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// Periods run.
    pub periods: u64,
    /// Commands sent.
    pub commands_sent: u64,
    /// Measurements received in time.
    pub measurements_received: u64,
    /// Measurements missing at their deadline (never came, or came late).
    pub measurements_missing: u64,
    /// Measurements that arrived after their deadline (of this or an earlier
    /// period), discarded.
    pub late_discarded: u64,
    /// Periods that ended after their deadline.
    pub overruns: u64,
    /// Periods of the schedule skipped because the loop fell more than a
    /// period behind (no command sent in them).
    pub skipped_periods: u64,
    /// Loop rate asked of the rig in `Hello`, Hz (`rate_hz` is the granted one).
    pub requested_rate_hz: f64,
    /// Loop delay the kernel models (`loop.delay_s`, at least the timing
    /// contract's), s.
    pub loop_delay_s: f64,
    /// Received frames that did not decode (what the target heartbeat reports).
    pub decode_errors: u64,
    /// Wall time from the start of the first period to the start of the
    /// fault's period, s (with `fault_period`).
    pub fault_wall_s: Option<f64>,
    /// Wall time from the start of the period of the last fresh measurement
    /// before the fault to the start of the fault's period, s.
    pub fault_after_fresh_s: Option<f64>,
    /// Start of period minus schedule, us.
    pub jitter_us: Quantiles,
    /// Command to measurement, us.
    pub rtt_us: Quantiles,
    /// Loop work without I/O, us.
    pub compute_us: Quantiles,
    /// RMS tracking error (controller error, measured) from `metric_from_s`.
    pub rms_error: f64,
    /// Max tracking error from `metric_from_s`.
    pub max_error: f64,
    /// Samples the log queue dropped.
    pub log_dropped: u64,
    /// Logger results, if logging.
    pub logger: Option<LoggerStats>,
    /// Period of the first fault.
    pub fault_period: Option<u64>,
    /// Command after the fault, V.
    pub command_after_fault_v: Option<f64>,
    /// Real-time set-up warnings.
    pub rt_warnings: Vec<String>,
}

impl RunStats {
    /// One JSON object.
    pub fn to_json(&self) -> String {
        let q = |q: &Quantiles| {
            format!(
                "{{\"median\":{},\"p99\":{},\"max\":{},\"count\":{}}}",
                num(q.median),
                num(q.p99),
                num(q.max),
                q.count
            )
        };
        let (lb, lcpu, lsamples) = self.logger.map_or((0, 0.0, 0), |l| (l.bytes, l.cpu_s, l.samples));
        format!(
            "{{\"rate_hz\":{},\"requested_rate_hz\":{},\"loop_delay_s\":{},\"periods\":{},\"commands_sent\":{},\"measurements_received\":{},\"measurements_missing\":{},\"late_discarded\":{},\"overruns\":{},\"skipped_periods\":{},\"decode_errors\":{},\"jitter_us\":{},\"rtt_us\":{},\"compute_us\":{},\"rms_error\":{},\"max_error\":{},\"log_dropped\":{},\"log_bytes\":{},\"log_samples\":{},\"logger_cpu_s\":{},\"fault_period\":{},\"fault_wall_s\":{},\"fault_after_fresh_s\":{},\"command_after_fault_v\":{}}}",
            self.rate_hz,
            num(self.requested_rate_hz),
            num(self.loop_delay_s),
            self.periods,
            self.commands_sent,
            self.measurements_received,
            self.measurements_missing,
            self.late_discarded,
            self.overruns,
            self.skipped_periods,
            self.decode_errors,
            q(&self.jitter_us),
            q(&self.rtt_us),
            q(&self.compute_us),
            num(self.rms_error),
            num(self.max_error),
            self.log_dropped,
            lb,
            lsamples,
            num(lcpu),
            self.fault_period.map_or("null".to_string(), |p| p.to_string()),
            self.fault_wall_s.map_or("null".to_string(), num),
            self.fault_after_fresh_s.map_or("null".to_string(), num),
            self.command_after_fault_v.map_or("null".to_string(), |v| v.to_string()),
        )
    }
}

fn num(x: f64) -> String {
    if x.is_finite() {
        x.to_string()
    } else {
        "null".to_string()
    }
}

/// How a run ended.
#[derive(Debug, Clone)]
pub struct RunReport {
    /// Exit code.
    pub exit: ExitCode,
    /// Why (empty for a clean stop).
    pub message: String,
    /// Counters and timings.
    pub stats: RunStats,
}

impl RunReport {
    fn early(exit: ExitCode, message: String) -> RunReport {
        RunReport { exit, message, stats: RunStats::default() }
    }
}

/// The checked configuration of a run.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// The configuration (loop rate overridden if asked).
    pub config: Config,
    /// Loop rate, Hz.
    pub rate_hz: f64,
    /// The link for the bus-load check.
    pub link: LinkConfig,
    /// Its load at the loop rate.
    pub load: f64,
    /// What `prepare` changed in the configuration, said to the user (the
    /// loop delay raised to the timing contract's).
    pub notes: Vec<String>,
}

/// Parse and check the configuration, the scenario and the bus load.
///
/// # Errors
/// A report with exit code 2 (configuration) or 3 (bus load).
#[allow(clippy::result_large_err)]
pub fn prepare(opts: &RtOptions) -> Result<Prepared, RunReport> {
    let mut config = Config::from_toml_str(&opts.config_text)
        .map_err(|e| RunReport::early(ExitCode::Usage, format!("bad configuration: {e}")))?;
    if let Some(r) = opts.rate_hz {
        if !(r.is_finite() && r > 0.0) {
            return Err(RunReport::early(ExitCode::Usage, format!("bad --rate-hz {r}")));
        }
        config.loop_.sample_time_s = 1.0 / r;
        config
            .validate()
            .map_err(|e| RunReport::early(ExitCode::Usage, format!("configuration invalid at --rate-hz {r}: {e}")))?;
    }
    config.scenario(&opts.scenario).map_err(|e| RunReport::early(ExitCode::Usage, e.to_string()))?;
    let rate_hz = 1.0 / config.loop_.sample_time_s;
    // A rig that keeps the timing contract applies a command 3/4 of a period
    // after the sample it answers: the kernel models at least that delay.
    let mut notes = Vec::new();
    let contract = crate::protocol::contract_delay_s(rate_hz);
    if config.loop_.delay_s < contract {
        notes.push(format!(
            "note: loop.delay_s {} s raised to {contract:e} s, the timing contract's (a command takes effect {} of a period after the sample it answers, docs/protocol.md)",
            config.loop_.delay_s,
            1.0 - crate::protocol::SAMPLE_PHASE
        ));
        config.loop_.delay_s = contract;
        config.validate().map_err(|e| {
            RunReport::early(
                ExitCode::Usage,
                format!("configuration invalid with the timing contract's loop delay {contract:e} s: {e}"),
            )
        })?;
    }
    let lc = link::link_config(&opts.link, opts.protocol, opts.bitrate);
    let load = busload::check(&lc, rate_hz, opts.load_limit)
        .map_err(|e| RunReport::early(ExitCode::BusLoad, format!("refused: {e}")))?;
    Ok(Prepared { config, rate_hz, link: lc, load: load.load, notes })
}

enum Got {
    Fresh(crate::protocol::Measurement),
    Missing,
}

/// What the rig reported that ends the run: the kernel's `Fault::External`
/// code, and what the rig said.
#[derive(Debug, Clone, Copy)]
struct RigReport {
    /// Code for `Fault::External` (the wire code, or [`RIG_SAFE_STATE_CODE`]).
    code: u16,
    /// Wire fault code (0 for a safe state without a fault code).
    wire_code: u8,
    /// Wire fault reason, or the heartbeat state of a safe state without a code.
    reason: u16,
    /// Where the safe state without a fault code was seen, if that is what it is.
    safe_state: Option<&'static str>,
}

struct Link {
    t: Box<dyn Transport + Send>,
    seq: u16,
    seq_mask: u16,
    sent: u64,
    received: u64,
    missing: u64,
    late: u64,
    /// An enabling command went out: from now on a rig in its safe state is a fault.
    enabled_sent: bool,
    rig_fault: Option<RigReport>,
    t0: Instant,
    next_heartbeat_ns: u64,
    /// When the rig's last heartbeat was received (monotonic ns; the session's
    /// end before the first): none for [`HEARTBEAT_TIMEOUT`] is a lost link.
    last_rig_heartbeat_ns: u64,
}

const HEARTBEAT_PERIOD_NS: u64 = HEARTBEAT_PERIOD.as_nanos() as u64;
const HEARTBEAT_TIMEOUT_NS: u64 = HEARTBEAT_TIMEOUT.as_nanos() as u64;

impl Link {
    fn send_command(&mut self, v: f64, safe: bool) -> Result<u16, TransportError> {
        self.seq = self.seq.wrapping_add(1);
        let v = (v as f32).clamp(crate::protocol::VOLTAGE_MIN_V, crate::protocol::VOLTAGE_MAX_V);
        self.t.send(&Msg::Command(Command {
            seq: self.seq,
            setpoint: WireSetpoint::Voltage(v),
            enable: !safe,
            safe_state: safe,
            target_timestamp_us: self.t0.elapsed().as_micros() as u32,
        }))?;
        self.sent += 1;
        self.enabled_sent |= !safe;
        Ok(self.seq)
    }

    /// A heartbeat if one is due (or `now`).
    fn heartbeat(&mut self, state: WireState, fault: u8, now: bool) -> Result<(), TransportError> {
        let t = monotonic_ns();
        if now || t >= self.next_heartbeat_ns {
            self.next_heartbeat_ns = t + HEARTBEAT_PERIOD_NS;
            let sat = |v: u64| v.min(u64::from(u16::MAX)) as u16;
            self.t.send(&Msg::Heartbeat(Heartbeat {
                origin: Origin::Target,
                state,
                fault: FaultCode(fault),
                fault_reason: 0,
                frames_dropped: sat(self.missing),
                crc_errors: sat(self.t.decode_errors()),
            }))?;
        }
        Ok(())
    }

    fn on_rig_heartbeat(&mut self, h: &Heartbeat) {
        self.last_rig_heartbeat_ns = monotonic_ns();
        if self.rig_fault.is_some() {
            return;
        }
        if h.fault != FaultCode::NONE {
            self.rig_fault = Some(RigReport {
                code: u16::from(h.fault.0),
                wire_code: h.fault.0,
                reason: h.fault_reason,
                safe_state: None,
            });
        } else if self.enabled_sent && matches!(h.state, WireState::SafeState | WireState::Fault) {
            let what = if h.state == WireState::SafeState {
                "heartbeat state 3 (safe state)"
            } else {
                "heartbeat state 4 (fault)"
            };
            self.rig_fault = Some(RigReport {
                code: RIG_SAFE_STATE_CODE,
                wire_code: 0,
                reason: h.state as u16,
                safe_state: Some(what),
            });
        }
    }

    /// Wait for the answer to command `seq` until `deadline_ns` (monotonic).
    /// Returns whether a late measurement was discarded meanwhile. A missing
    /// answer is counted, also when the link fails.
    fn await_measurement(&mut self, seq: u16, deadline_ns: u64) -> Result<(Got, bool), TransportError> {
        let mut late = false;
        loop {
            let now = monotonic_ns();
            if now >= deadline_ns {
                self.missing += 1;
                return Ok((Got::Missing, late));
            }
            match self.t.recv(Duration::from_nanos(deadline_ns - now)) {
                Ok(Msg::Measurement(m)) => {
                    let ours = (m.cmd_seq & self.seq_mask) == (seq & self.seq_mask);
                    if ours && monotonic_ns() <= deadline_ns {
                        self.received += 1;
                        return Ok((Got::Fresh(m), late));
                    }
                    // Late: of an earlier period, or this one's after its deadline.
                    self.late += 1;
                    late = true;
                    if ours {
                        self.missing += 1;
                        return Ok((Got::Missing, late));
                    }
                }
                Ok(Msg::Heartbeat(h)) if h.origin == Origin::Rig => self.on_rig_heartbeat(&h),
                Ok(_) => {}
                Err(TransportError::Timeout(_)) => {
                    self.missing += 1;
                    return Ok((Got::Missing, late));
                }
                Err(e) => {
                    self.missing += 1;
                    return Err(e);
                }
            }
        }
    }
}

/// What the rig granted in its `HelloAck`.
#[derive(Debug, Clone, Copy)]
struct Granted {
    /// The sample rate, Hz.
    rate_hz: u32,
    /// The capabilities (the intersection with those asked for).
    capabilities: Capabilities,
}

/// Open the session: the sensors and what the rig granted. `period_seq`: ask
/// for [`Capabilities::RIG_PERIOD_SEQ`] (links whose measurement carries the
/// rig's seq). A failure is the run's exit code and why.
fn session(link: &mut Link, rate_hz: f64, period_seq: bool) -> Result<([SensorInfo; 3], Granted), (ExitCode, String)> {
    let caps = Capabilities(
        Capabilities::VOLTAGE_SETPOINT
            | Capabilities::FORCE_SENSOR
            | Capabilities::VOLTAGE_MONITOR
            | Capabilities::WATCHDOG
            | if period_seq { Capabilities::RIG_PERIOD_SEQ } else { 0 },
    );
    let dead = |m: String| (ExitCode::DeadLink, m);
    link.t
        .send(&Msg::Hello(Hello::new(caps, rate_hz.round() as u32)))
        .map_err(|e| dead(format!("cannot send Hello: {e}")))?;
    let deadline = Instant::now() + Duration::from_secs(2);
    let mut infos: [Option<SensorInfo>; 3] = [None; 3];
    let mut granted = None;
    while !(granted.is_some() && infos.iter().all(Option::is_some)) {
        let left = deadline.saturating_duration_since(Instant::now());
        match link.t.recv(left.max(Duration::from_millis(1))) {
            Ok(Msg::HelloAck(a)) => {
                check_ack(&a)
                    .map_err(|e: VersionError| (ExitCode::Version, format!("rig refused the session: {e}")))?;
                if a.sample_rate_hz == 0 {
                    return Err(dead(format!("rig refused the loop rate {rate_hz} Hz")));
                }
                granted = Some(Granted { rate_hz: a.sample_rate_hz, capabilities: a.capabilities });
            }
            Ok(Msg::SensorInfo(i)) => {
                let k = match i.channel {
                    Channel::Position => 0,
                    Channel::Force => 1,
                    Channel::Voltage => 2,
                };
                infos[k] = Some(i);
            }
            Ok(_) => {}
            Err(TransportError::Timeout(_)) => {
                return Err(dead("no HelloAck / SensorInfo from the rig within 2 s".to_string()))
            }
            Err(e) => return Err(dead(format!("link failed during the session set-up: {e}"))),
        }
    }
    match (infos, granted) {
        ([Some(p), Some(f), Some(v)], Some(g)) => Ok(([p, f, v], g)),
        _ => Err(dead("incomplete SensorInfo".to_string())),
    }
}

fn to_si(m: &crate::protocol::Measurement, infos: &[SensorInfo; 3], sequence: u32) -> Measurement {
    let full = |i: &SensorInfo| ((1u32 << i.bits) - 1) as u16;
    let mut x = infos[0].to_si(m.position);
    if m.status.contains(Status::SENSOR_FAULT) {
        x = f64::NAN;
    } else if m.position >= full(&infos[0]) {
        // A saturated ADC: read as one LSB beyond full scale (out of range).
        x = infos[0].max_si() + (infos[0].max_si() - infos[0].min_si()) / f64::from(full(&infos[0]));
    }
    Measurement { sequence, position_m: x, force_n: infos[1].to_si(m.force), voltage_v: infos[2].to_si(m.voltage) }
}

fn state_code(s: State) -> u8 {
    match s {
        State::Running => 0,
        State::Stopping => 1,
        State::Stopped => 2,
        State::Faulted(_) => 3,
    }
}

fn meta_json(
    opts: &RtOptions,
    p: &Prepared,
    rt: &crate::sys::RtSetup,
    start_unix_ns: u64,
    asked_hz: f64,
    rig_caps: Capabilities,
    kernel_isa: piezo_core::isa::Isa,
) -> String {
    format!(
        "{{\"program\":\"piezo-rt\",\"piezo_hw_version\":\"{}\",\"protocol_version\":\"{}.{}\",\"start_unix_ns\":{},\"scenario\":{},\"rate_hz\":{},\"requested_rate_hz\":{},\"loop_delay_s\":{},\"link\":{},\"protocol\":\"{}\",\"link_config\":{},\"bus_load\":{},\"realtime\":{{\"sched_fifo\":{},\"mlockall\":{}}},\"kernel_isa\":\"{}\",\"batch_len\":{},\"record_len\":{},\"rig_capabilities\":{},\"rig_seq_counts_periods\":{},\"config_toml\":{}}}",
        env!("CARGO_PKG_VERSION"),
        crate::protocol::PROTOCOL_MAJOR,
        crate::protocol::PROTOCOL_MINOR,
        start_unix_ns,
        mcaplog::json_str(&opts.scenario),
        p.rate_hz,
        asked_hz,
        num(p.config.loop_.delay_s),
        mcaplog::json_str(&format!("{:?}", opts.link)),
        opts.protocol.name(),
        mcaplog::json_str(&p.link.to_string()),
        p.load,
        rt.fifo.is_ok(),
        rt.mlock.is_ok(),
        kernel_isa.name(),
        mcaplog::BATCH_LEN,
        mcaplog::SAMPLE_RECORD_LEN,
        rig_caps.0,
        rig_caps.contains(Capabilities::RIG_PERIOD_SEQ),
        mcaplog::json_str(&opts.config_text),
    )
}

/// Time from the session to the first period, ns (the logger starts meanwhile).
const START_DELAY_NS: u64 = 20_000_000;

/// Why a position-sensor fault (`STUCK_SENSOR_CODE`) was declared.
#[derive(Debug, Clone, Copy)]
enum SensorWhy {
    Stuck,
    FailedLow { rise_m: f64 },
}

/// Run the loop until the end of the run, a stop request (`stop` set by a
/// signal handler), a fault or a dead link.
pub fn run(opts: &RtOptions, stop: &Arc<AtomicBool>) -> RunReport {
    let mut p = match prepare(opts) {
        Ok(p) => p,
        Err(r) => return r,
    };
    let asked_hz = p.rate_hz;
    let rt = if opts.realtime {
        crate::sys::realtime_setup(opts.priority, opts.cpu)
    } else {
        crate::sys::RtSetup {
            fifo: Err("disabled by --no-rt".to_string()),
            mlock: Err("disabled by --no-rt".to_string()),
            affinity: None,
        }
    };
    let mut stats = RunStats {
        rate_hz: p.rate_hz,
        requested_rate_hz: asked_hz,
        rt_warnings: if opts.realtime { rt.warnings() } else { Vec::new() },
        ..RunStats::default()
    };

    let t = match link::open(&opts.link, opts.protocol, opts.node, opts.bitrate) {
        Ok(t) => t,
        Err(e) => return RunReport::early(ExitCode::DeadLink, format!("cannot open the link: {e}")),
    };
    let mut link = Link {
        t,
        seq: 0,
        seq_mask: if opts.protocol == Protocol::Slcan || matches!(opts.link, LinkAddr::SocketCan(_)) {
            0xFF
        } else {
            0xFFFF
        },
        sent: 0,
        received: 0,
        missing: 0,
        late: 0,
        enabled_sent: false,
        rig_fault: None,
        t0: Instant::now(),
        next_heartbeat_ns: 0,
        last_rig_heartbeat_ns: 0,
    };
    // Only a full (16-bit) measurement carries the rig's own seq: ask for
    // it as the rig's period counter there.
    let period_seq = link.seq_mask == 0xFFFF;
    let (infos, granted) = match session(&mut link, p.rate_hz, period_seq) {
        Ok((i, g)) => (i, g),
        Err((exit, message)) => return RunReport { exit, message, stats },
    };
    link.last_rig_heartbeat_ns = monotonic_ns();
    let rig_caps = granted.capabilities;
    let granted = granted.rate_hz;
    // The rig samples at the rate it granted: run at that rate, or refuse.
    if f64::from(granted) != p.rate_hz.round() {
        let mut at = opts.clone();
        at.rate_hz = Some(f64::from(granted));
        match prepare(&at) {
            Ok(q) => {
                stats.rt_warnings.push(format!(
                    "warning: the rig granted {granted} Hz instead of the {asked_hz} Hz asked for: running at {granted} Hz"
                ));
                p = q;
                stats.rate_hz = p.rate_hz;
            }
            Err(mut r) => {
                r.message = format!(
                    "refused: the rig granted {granted} Hz instead of the {asked_hz} Hz asked for, and the loop cannot run at {granted} Hz: {}",
                    r.message
                );
                r.stats = stats;
                return r;
            }
        }
    }
    let cfg = &p.config;
    stats.rt_warnings.extend(p.notes.iter().cloned());
    stats.loop_delay_s = cfg.loop_.delay_s;
    let sc = match cfg.scenario(&opts.scenario) {
        Ok(s) => s.scenario(),
        Err(e) => return RunReport::early(ExitCode::Usage, e.to_string()),
    };
    let mut kernel = match Kernel::new(cfg.kernel_params(), sc.mode, sc.compensation) {
        Ok(k) => k,
        Err(e) => return RunReport::early(ExitCode::Usage, format!("kernel parameters: {e}")),
    };
    kernel.set_feedforward(sc.feedforward);
    let ts = cfg.loop_.sample_time_s;
    let period_ns = (ts * 1e9).round().max(1.0) as u64;
    let wait_ns = (period_ns as f64 * opts.timeout_fraction) as u64;
    let duration = opts.duration_s.unwrap_or(sc.duration_s);
    let n_periods = (duration / ts).round().max(1.0) as u64;
    let safe_v = cfg.limits.safe_voltage_v;
    let (t_n, k_n) = (cfg.nominal.transformer_ratio_n_per_v, cfg.nominal.stiffness_n_per_m);

    // The schedule: period k starts at t0_ns + k T (CLOCK_MONOTONIC); the log's
    // times are start_unix_ns + k T, the same instants on the wall clock.
    let mono_now = monotonic_ns();
    let unix_now =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
    let t0_ns = mono_now + START_DELAY_NS;
    let start_unix_ns = unix_now + START_DELAY_NS;

    let mut logger: Option<(LogProducer, Logger)> = None;
    if let Some(path) = &opts.log {
        let dec =
            if opts.json_decimation > 0 { opts.json_decimation } else { ((p.rate_hz / 1000.0).round() as u32).max(1) };
        let lc = LoggerConfig {
            decimation: dec,
            meta_json: meta_json(opts, &p, &rt, start_unix_ns, asked_hz, rig_caps, kernel.isa()),
            start_unix_ns: Some(start_unix_ns),
            ..LoggerConfig::default()
        };
        match Logger::start(path, lc) {
            Ok(l) => logger = Some(l),
            Err(e) => return RunReport::early(ExitCode::Internal, format!("cannot start the log: {e}")),
        }
    }

    let mut jitter = Histogram::new();
    let mut rtt = Histogram::new();
    let mut compute = Histogram::new();
    let mut err_sq = 0.0;
    let mut err_n = 0u64;
    let mut err_max = 0.0f64;
    let mut last_m = Measurement::default();
    let mut last_tel = piezo_core::Telemetry::default();
    let mut kseq: u32 = 0;
    let mut u = safe_v;
    let mut consecutive_missing = 0u32;
    let mut stop_requested = false;
    let mut fault: Option<(Fault, u64)> = None;
    let mut rig_fault_reported = false;
    let mut stuck = (u16::MAX, 0u32, f64::INFINITY, f64::NEG_INFINITY);
    let mut sensor_why: Option<SensorWhy> = None;
    // The measurement `(voltage_v, force_n)` of least drive T v - F seen while
    // the gauge sat at code 0.
    let mut rail_least: Option<(f64, f64)> = None;
    let mut last_fresh: Option<(u64, u64)> = None;
    let mut exit: Option<(ExitCode, String)> = None;
    let mut k: u64 = 0;

    let push_event = |lg: &mut Option<(LogProducer, Logger)>, k: u64, kind: EventKind| {
        if let Some((prod, _)) = lg.as_mut() {
            prod.push_event(Event { period: k as u32, t_s: k as f64 * ts, kind });
        }
    };
    // A link declared dead in a running loop: the event, the safe voltage from
    // this period on (unless a fault already holds it), and the exit (5) with why.
    let link_lost = |lg: &mut Option<(LogProducer, Logger)>,
                     kernel: &mut Kernel,
                     faulted: bool,
                     k: u64,
                     periods: u32,
                     why: String| {
        push_event(lg, k, EventKind::LinkDead { periods });
        if !faulted {
            kernel.inject_fault(Fault::External { code: u16::from(FaultCode::LINK_LOST.0) });
        }
        Some((ExitCode::DeadLink, why))
    };

    while exit.is_none() {
        let sched = t0_ns + k * period_ns;
        crate::sys::sleep_until_ns(sched);
        let start = monotonic_ns();
        let jit = start.saturating_sub(sched) as f64 * 1e-3;
        if start.saturating_sub(sched) > HEARTBEAT_PERIOD_NS {
            link.last_rig_heartbeat_ns = link.last_rig_heartbeat_ns.max(start);
        }
        jitter.record(jit);
        let t_s = k as f64 * ts;
        let mut flags = 0u8;

        if !stop_requested && fault.is_none() {
            let sig = stop.load(Ordering::Relaxed);
            if sig || k >= n_periods {
                kernel.request_stop();
                stop_requested = true;
                push_event(&mut logger, k, EventKind::StopRequested { signal: sig });
            }
        }
        let wire_state = match kernel.state() {
            State::Faulted(_) => WireState::Fault,
            State::Stopping | State::Stopped => WireState::SafeState,
            State::Running => WireState::Running,
        };
        let enabling = fault.is_none();
        let io = link
            .heartbeat(wire_state, u8::from(fault.is_some()) * FaultCode::INTERNAL.0, false)
            .and_then(|()| link.send_command(u, !enabling));
        let seq = match io {
            Ok(s) => s,
            Err(e) => {
                exit = Some((ExitCode::DeadLink, format!("link failed: {e}")));
                push_event(&mut logger, k, EventKind::LinkDead { periods: consecutive_missing });
                break;
            }
        };
        let sent_at = monotonic_ns();
        let got = link.await_measurement(seq, sched + wait_ns);
        let (got, late) = match got {
            Ok(g) => g,
            Err(e) => {
                exit = Some((ExitCode::DeadLink, format!("link failed: {e}")));
                push_event(&mut logger, k, EventKind::LinkDead { periods: consecutive_missing });
                break;
            }
        };
        let c0 = monotonic_ns();
        if late {
            flags |= mcaplog::FLAG_LATE_DISCARDED;
        }
        let mut rig_status = 0u16;
        let mut rig_seq = 0u16;
        let mut rtt_us = f32::NAN;
        match got {
            Got::Fresh(m) => {
                rtt_us = (c0.saturating_sub(sent_at) as f64 * 1e-3) as f32;
                rtt.record(f64::from(rtt_us));
                consecutive_missing = 0;
                last_fresh = Some((k, start));
                flags |= mcaplog::FLAG_FRESH;
                kseq = kseq.wrapping_add(1);
                last_m = to_si(&m, &infos, kseq);
                rig_status = m.status.0;
                rig_seq = m.seq;
                if m.position == stuck.0 {
                    stuck.1 += 1;
                    stuck.2 = stuck.2.min(u);
                    stuck.3 = stuck.3.max(u);
                } else {
                    stuck = (m.position, 0, u, u);
                }
                // A gauge at its lower rail while the drive rose enough to lift
                // the stack off it has failed low.
                if m.position == 0 {
                    let now = (last_m.voltage_v, last_m.force_n);
                    let lo = match rail_least {
                        Some(l) if t_n * l.0 - l.1 <= t_n * now.0 - now.1 => l,
                        _ => now,
                    };
                    rail_least = Some(lo);
                    let rise = failed_low_rise_m(t_n, k_n, lo, now);
                    if sensor_why.is_none() && fault.is_none() && rise > FAILED_LOW_RISE_M {
                        sensor_why = Some(SensorWhy::FailedLow { rise_m: rise });
                        push_event(&mut logger, k, EventKind::SensorFailedLow { expected_rise_m: rise });
                        kernel.inject_fault(Fault::External { code: STUCK_SENSOR_CODE });
                    }
                } else {
                    rail_least = None;
                }
                if link.rig_fault.is_none() {
                    if m.status.contains(Status::AMP_FAULT) {
                        link.rig_fault =
                            Some(RigReport { code: 2, wire_code: FaultCode::AMPLIFIER.0, reason: 0, safe_state: None });
                    } else if m.status.contains(Status::WATCHDOG) {
                        link.rig_fault =
                            Some(RigReport { code: 4, wire_code: FaultCode::WATCHDOG.0, reason: 0, safe_state: None });
                    } else if enabling && m.status.contains(Status::SAFE_STATE) {
                        link.rig_fault = Some(RigReport {
                            code: RIG_SAFE_STATE_CODE,
                            wire_code: 0,
                            reason: 0,
                            safe_state: Some("measurement status SAFE_STATE"),
                        });
                    }
                }
            }
            Got::Missing => {
                consecutive_missing += 1;
                flags |= mcaplog::FLAG_MISSING;
                push_event(&mut logger, k, EventKind::MissingMeasurement);
            }
        }
        if let (Some(r), false, true) = (link.rig_fault, rig_fault_reported, fault.is_none()) {
            rig_fault_reported = true;
            match r.safe_state {
                Some(_) => push_event(&mut logger, k, EventKind::RigSafeState { heartbeat_state: r.reason as u8 }),
                None => push_event(&mut logger, k, EventKind::RigFault { code: r.wire_code, reason: r.reason }),
            }
            kernel.inject_fault(Fault::External { code: r.code });
        }
        if opts.stuck_after_periods > 0
            && sensor_why.is_none()
            && fault.is_none()
            && stuck.1 >= opts.stuck_after_periods
            && stuck.3 - stuck.2 > STUCK_COMMAND_SPAN_V
        {
            sensor_why = Some(SensorWhy::Stuck);
            push_event(&mut logger, k, EventKind::SensorStuck { periods: stuck.1 });
            kernel.inject_fault(Fault::External { code: STUCK_SENSOR_CODE });
        }
        if consecutive_missing > opts.dead_after_periods {
            let why = format!("dead link: no measurement for {consecutive_missing} periods");
            exit = link_lost(&mut logger, &mut kernel, fault.is_some(), k, consecutive_missing, why);
        }
        // The rig's heartbeat lost (none for HEARTBEAT_TIMEOUT, 350 ms) is a lost
        // link too, also while its measurements still come (docs/protocol.md,
        // "Heartbeat and watchdog"): the safe voltage in this period, exit 5.
        // Judged at the period's start, after this period's reads: a target that
        // was itself held off the CPU (a period that started more than a heartbeat
        // period late, e.g. SIGSTOP) has not listened meanwhile, and what the rig
        // sent then is still in its receive buffer: it gives the rig a fresh timeout
        // from that start (below) rather than calling it lost.
        let heartbeat_age_ns = start.saturating_sub(link.last_rig_heartbeat_ns);
        if exit.is_none() && heartbeat_age_ns > HEARTBEAT_TIMEOUT_NS {
            let why = format!("dead link: no heartbeat from the rig for {} ms", heartbeat_age_ns / 1_000_000);
            exit = link_lost(&mut logger, &mut kernel, fault.is_some(), k, consecutive_missing, why);
        }

        let sp = sc.reference.sample(t_s);
        // A period without a fresh measurement holds the last command and
        // estimates nothing (no wind-up on data that did not come); it counts
        // toward the stale fault.
        let fresh = flags & mcaplog::FLAG_FRESH != 0;
        let out = if fresh { kernel.step(&last_m, &sp) } else { kernel.hold() };
        u = out.voltage_v;
        if fresh {
            last_tel = out.telemetry;
        }
        let tel = last_tel;
        if fault.is_none() {
            if let State::Faulted(f) = out.state {
                fault = Some((f, k));
                stats.fault_period = Some(k);
                stats.command_after_fault_v = Some(u);
                stats.fault_wall_s = Some(start.saturating_sub(t0_ns) as f64 * 1e-9);
                stats.fault_after_fresh_s = last_fresh.map(|(_, t)| start.saturating_sub(t) as f64 * 1e-9);
                push_event(&mut logger, k, EventKind::Fault(f));
                // The safe voltage goes out in this period, not the next.
                let r = link.send_command(u, true).and_then(|s| {
                    let d = (monotonic_ns() + wait_ns).min(sched + period_ns);
                    link.await_measurement(s, d)
                });
                if let Err(e) = r {
                    exit.get_or_insert((ExitCode::DeadLink, format!("link failed after fault {}: {e}", f.name())));
                }
            }
        }
        if out.state == State::Running && flags & mcaplog::FLAG_FRESH != 0 && t_s >= sc.metric_from_s {
            let e = tel.error.abs();
            err_sq += e * e;
            err_n += 1;
            err_max = err_max.max(e);
        }
        let end = monotonic_ns();
        let compute_us = end.saturating_sub(c0) as f64 * 1e-3;
        compute.record(compute_us);
        let next_sched = sched + period_ns;
        if end > next_sched {
            flags |= mcaplog::FLAG_OVERRUN;
            stats.overruns += 1;
            push_event(&mut logger, k, EventKind::Overrun { late_us: ((end - next_sched) as f64 * 1e-3) as f32 });
        }
        if let Some((prod, _)) = logger.as_mut() {
            prod.push_sample(Sample {
                t_s,
                reference: sp.value,
                position_m: last_m.position_m,
                force_n: last_m.force_n,
                voltage_v: last_m.voltage_v,
                command_v: u,
                x_hat_m: tel.observer.x_hat_m,
                u_c_v: tel.observer.u_c_v,
                f_ext_hat_n: tel.f_ext_hat_n,
                error: tel.error,
                period: k as u32,
                rig_status,
                flags,
                state: state_code(out.state),
                fault_code: out.state.fault().map_or(0, |f| f.code()),
                cmd_seq: seq,
                jitter_us: jit as f32,
                rtt_us,
                compute_us: compute_us as f32,
                rig_seq,
            });
        }
        k += 1;
        if exit.is_none() {
            if out.state == State::Stopped {
                push_event(&mut logger, k, EventKind::Stopped);
                exit = Some((ExitCode::Ok, String::new()));
            } else if let Some((f, at)) = fault {
                if k >= at + u64::from(opts.hold_periods) {
                    exit = Some((ExitCode::Fault, fault_message(f, sensor_why, link.rig_fault, opts)));
                }
            }
        }
        // More than a period behind: skip the lost periods of the schedule
        // instead of bursting (they count as periods without a measurement).
        let now = monotonic_ns();
        let behind = now.saturating_sub(t0_ns + k * period_ns);
        if exit.is_none() && behind >= period_ns {
            let n = behind / period_ns;
            k += n;
            stats.skipped_periods += n;
        }
    }
    // Leave the rig disabled at the safe voltage (best effort), and say so.
    if link.send_command(safe_v, true).is_ok() {
        let _ = link.await_measurement(link.seq, monotonic_ns() + period_ns);
    }
    let fault_byte = u8::from(fault.is_some()) * FaultCode::INTERNAL.0;
    let _ = link.heartbeat(if fault.is_some() { WireState::Fault } else { WireState::SafeState }, fault_byte, true);

    stats.periods = k;
    stats.commands_sent = link.sent;
    stats.measurements_received = link.received;
    stats.measurements_missing = link.missing;
    stats.late_discarded = link.late;
    stats.decode_errors = link.t.decode_errors();
    stats.jitter_us = jitter.summary();
    stats.rtt_us = rtt.summary();
    stats.compute_us = compute.summary();
    stats.rms_error = if err_n > 0 { (err_sq / err_n as f64).sqrt() } else { f64::NAN };
    stats.max_error = err_max;
    let (mut code, mut message) = exit.unwrap_or((ExitCode::Internal, "loop ended without a reason".to_string()));
    if let Some((prod, lg)) = logger.take() {
        stats.log_dropped = prod.dropped_samples;
        drop(prod);
        match lg.finish() {
            Ok(s) => stats.logger = Some(s),
            Err(e) => {
                if code == ExitCode::Ok {
                    code = ExitCode::Internal;
                }
                message = format!("{message}; log: {e}");
            }
        }
    }
    RunReport { exit: code, message, stats }
}

/// The exit message of a fault.
fn fault_message(f: Fault, why: Option<SensorWhy>, rig: Option<RigReport>, opts: &RtOptions) -> String {
    match f {
        Fault::External { code } if code == STUCK_SENSOR_CODE => match why {
            Some(SensorWhy::FailedLow { rise_m }) => format!(
                "fault external: position sensor failed low (code 0 while the drive rose enough to lift the stack {:.1} um off the rail)",
                rise_m * 1e6
            ),
            _ => format!(
                "fault external: position sensor stuck (identical readings for {} periods while the command moved)",
                opts.stuck_after_periods
            ),
        },
        Fault::External { code } if code == RIG_SAFE_STATE_CODE => format!(
            "fault external: the rig entered its safe state without a fault code ({})",
            rig.and_then(|r| r.safe_state).unwrap_or("safe state")
        ),
        Fault::External { code } => {
            format!("fault external: rig reported {} (code {code})", FaultCode(code as u8).name())
        }
        f => format!("fault {}: {f}", f.name()),
    }
}
