//! The emulated rig behind `piezo-rig-emu`: a [`SimulatedRig`] speaking the
//! wire protocol on a byte stream (TCP or a pseudo-terminal), as an SLCAN
//! adapter with the rig on the bus, or as a serial bridge.
//!
//! **Timing: the protocol's timing contract on the wall clock**
//! (`docs/protocol.md`, "Timing contract"). A received `Command` takes
//! effect at once (its arrival); the rig samples [`EmuOptions::sample_phase`]
//! periods later ([`crate::protocol::SAMPLE_PHASE`], a quarter period, by
//! default), advancing the plant to that instant, and sends the
//! `Measurement` that answers the command (`cmd_seq` = its seq)
//! [`EmuOptions::latency`] plus a random `0..=`[`EmuOptions::jitter`] after
//! the sample. The plant's period runs from one sample to the next, so its
//! command is delayed by `(1 - sample_phase)` periods: the simulated rig's
//! `loop.delay_s`. The plant is advanced to the sampling instant when the
//! command arrives (nothing else can change it before then) and the
//! measurement is held back until its instant (plus the latency): the host's
//! simulation time adds no latency. Plant time is `periods x T`. When commands stop
//! for more than 1.5 periods, the rig runs on its own clock at the loop rate
//! with the last command held (flagging `STALE_COMMAND`, sending no
//! measurement); after [`crate::protocol::COMMAND_WATCHDOG_PERIODS`] such
//! periods its watchdog ramps the output to the safe voltage at the
//! configured slew limit, sets `WATCHDOG` and reports fault 4 in its
//! heartbeat until the next `Hello`.
//!
//! **The rig's seq.** Over the serial framing the emulator grants
//! `Capabilities::RIG_PERIOD_SEQ` when asked: each `Measurement.seq` is then
//! the index of the period it ends among all the periods the plant ran (the
//! row of [`EmuOptions::trace`], mod 2^16), its own periods included;
//! otherwise `seq` counts the measurements it sent (a dropped one included).
//!
//! **A lost peer is a dead link.** When the stream ends (EOF) or is reset
//! while the output is enabled, [`Emulator::run`] first runs the same
//! watchdog path on the rig's clock (no sleeping: plant time only) until the
//! watchdog has fired, the output is at the safe voltage and the amplifier
//! has settled there, and only then returns; [`EmuStats::peer_lost`],
//! [`EmuStats::watchdog`], [`EmuStats::output_v`] and the fault code report it.
//!
//! The sample rate is the one the target asks for in `Hello` (the plant's
//! sub-steps are scaled to keep the configured sub-step length).
//!
//! Fault injection ([`FaultPlan`]): "every N" counts received commands;
//! "after S" is plant time since the session started.

use crate::link::Protocol;
use crate::protocol::{
    classic, negotiate, serial, Capabilities, Channel, Command, FaultCode, Heartbeat, Hello, Measurement, Msg, Origin,
    SensorInfo, Setpoint, State, Status, COMMAND_WATCHDOG_PERIODS, HEARTBEAT_PERIOD, SAMPLE_PHASE,
};
use crate::slcan::{self, SlcanCommand, SlcanEvent};
use crate::transport::{TimeoutStream, TransportError};
use piezo_core::config::Config;
use piezo_core::{ExternalForce, SimulatedRig};
use std::collections::VecDeque;
use std::io;
use std::time::{Duration, Instant};

/// Injected faults.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FaultPlan {
    /// Do not answer every Nth command (the measurement is lost).
    pub drop_every: Option<u64>,
    /// Answer every Nth command `late_us` late.
    pub late_every: Option<u64>,
    /// Delay of the late answers, us.
    pub late_us: u64,
    /// Corrupt every Nth measurement on the wire (a bad SLCAN hex digit,
    /// or a flipped bit that fails the serial CRC).
    pub corrupt_every: Option<u64>,
    /// Position reading frozen after this plant time, s.
    pub stuck_position_after_s: Option<f64>,
    /// Position reads the saturated ADC code with `SENSOR_FAULT` set after this plant time, s.
    pub nan_position_after_s: Option<f64>,
    /// The rig stops answering (bus off) after this plant time, s.
    pub bus_off_after_s: Option<f64>,
    /// The amplifier fault flag is set (output disabled) after this plant time, s.
    pub amplifier_fault_after_s: Option<f64>,
    /// The position reads code 0 (a gauge failed low), no status bit, after this plant time, s.
    pub position_zero_after_s: Option<f64>,
    /// The rig goes to its safe state without a fault code (output disabled,
    /// `SAFE_STATE` status, heartbeat state 3 with fault 0) after this plant time, s.
    pub safe_state_after_s: Option<f64>,
    /// Only the heartbeat says state 3 with fault 0 after this plant time, s
    /// (the measurements stay as they are: an inconsistent rig).
    pub heartbeat_safe_after_s: Option<f64>,
    /// The rig stops sending its heartbeat after this plant time, s (its
    /// measurements go on: a rig whose heartbeat task died).
    pub heartbeat_lost_after_s: Option<f64>,
    /// The SLCAN adapter answers one BEL (error) after this plant time, s.
    pub adapter_error_after_s: Option<f64>,
    /// The rig closes the connection after this plant time, s.
    pub close_after_s: Option<f64>,
    /// Grant at most this sample rate, Hz (a lower rate than asked for).
    pub max_rate_hz: Option<u32>,
}

/// Settings of the emulator.
#[derive(Debug, Clone)]
pub struct EmuOptions {
    /// The rig's configuration (plant, amplifier, sensors, limits).
    pub config: Config,
    /// External force and seed (default: none, seed 1).
    pub external_force: ExternalForce,
    /// Sensor noise seed.
    pub seed: u64,
    /// Framing.
    pub protocol: Protocol,
    /// CAN node id of the rig.
    pub node: u8,
    /// Injected faults.
    pub faults: FaultPlan,
    /// Command watchdog, periods.
    pub watchdog_periods: u32,
    /// Sampling instant after a command took effect, in periods (the
    /// contract's [`SAMPLE_PHASE`]; 0 to 1: other values emulate a rig that
    /// does not keep the contract).
    pub sample_phase: f64,
    /// Time from the sampling instant to sending the measurement (the rig's
    /// conversion and transmit latency).
    pub latency: Duration,
    /// Largest random extra latency of an answer (uniform, seeded by `seed`).
    pub jitter: Duration,
    /// Write the plant's timeline of each connection to this CSV file at its
    /// end ([`TRACE_HEADER`]; one row per period the plant ran): what the
    /// emulated plant did, to compare with what a log says.
    pub trace: Option<std::path::PathBuf>,
}

impl EmuOptions {
    /// Defaults for `config`: no external force, seed 1, SLCAN, node 1, no
    /// faults, the contract's sampling instant, no added latency or jitter.
    pub fn new(config: Config) -> EmuOptions {
        EmuOptions {
            config,
            external_force: ExternalForce::default(),
            seed: 1,
            protocol: Protocol::Slcan,
            node: 1,
            faults: FaultPlan::default(),
            watchdog_periods: COMMAND_WATCHDOG_PERIODS,
            sample_phase: SAMPLE_PHASE,
            latency: Duration::ZERO,
            jitter: Duration::ZERO,
            trace: None,
        }
    }
}

/// Counters of one connection.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EmuStats {
    /// Commands received.
    pub commands: u64,
    /// Measurements sent (on time or late).
    pub measurements: u64,
    /// Measurements dropped on purpose.
    pub dropped: u64,
    /// Measurements sent late on purpose.
    pub late: u64,
    /// Measurements corrupted on purpose.
    pub corrupted: u64,
    /// Periods the rig ran on its own clock (no command).
    pub free_periods: u64,
    /// Frames or lines that did not decode.
    pub bad_frames: u64,
    /// Whether the watchdog fired.
    pub watchdog: bool,
    /// Plant time reached, s.
    pub plant_time_s: f64,
    /// Last voltage applied to the plant, V.
    pub last_command_v: f64,
    /// Whether the last command carried the safe-state request.
    pub last_safe_request: bool,
    /// Amplifier output voltage of the plant (true state, not the noisy
    /// monitor reading) when the counters were taken, V.
    pub output_v: f64,
    /// Whether the peer closed or reset the stream while the output was
    /// enabled (handled like a dead link: watchdog path, then exit).
    pub peer_lost: bool,
    /// Fault code of the rig's heartbeat when the counters were taken (4: watchdog).
    pub fault: u8,
    /// Fault reason of that heartbeat (watchdog: periods without a command).
    pub fault_reason: u16,
    /// Decode errors reported in the target's last heartbeat.
    pub peer_decode_errors: u16,
    /// Target heartbeats received.
    pub peer_heartbeats: u64,
    /// The rig closed the connection (`FaultPlan::close_after_s`).
    pub closed_by_rig: bool,
}

impl EmuStats {
    /// One JSON line.
    pub fn to_json(&self) -> String {
        format!(
            "{{\"commands\":{},\"measurements\":{},\"dropped\":{},\"late\":{},\"corrupted\":{},\"free_periods\":{},\"bad_frames\":{},\"watchdog\":{},\"plant_time_s\":{},\"last_command_v\":{},\"last_safe_request\":{},\"output_v\":{},\"peer_lost\":{},\"fault\":{},\"fault_reason\":{},\"peer_decode_errors\":{},\"peer_heartbeats\":{},\"closed_by_rig\":{}}}",
            self.commands,
            self.measurements,
            self.dropped,
            self.late,
            self.corrupted,
            self.free_periods,
            self.bad_frames,
            self.watchdog,
            self.plant_time_s,
            self.last_command_v,
            self.last_safe_request,
            self.output_v,
            self.peer_lost,
            self.fault,
            self.fault_reason,
            self.peer_decode_errors,
            self.peer_heartbeats,
            self.closed_by_rig
        )
    }
}

const SUPPORTED: u16 = Capabilities::VOLTAGE_SETPOINT
    | Capabilities::DAC_SETPOINT
    | Capabilities::FORCE_SENSOR
    | Capabilities::VOLTAGE_MONITOR
    | Capabilities::RIG_TIMESTAMPS
    | Capabilities::WATCHDOG;

/// Header of the plant-timeline CSV ([`EmuOptions::trace`]): `period` the
/// plant's period (0, 1, ...; plant time `(period + 1) x T` at its end), `kind`
/// `command` (a command took effect: the period that its sample ends) or
/// `free` (a period on the rig's own clock, the last command held, no
/// sample sent), `cmd_seq` the command's seq (-1 for a free period),
/// `command_v` the voltage held over the period, `wall_s` the rig's clock
/// since the session started when the period was run (a command's arrival),
/// `x_m` the true position and `force_n` the true external force at the
/// period's end (the sampling instant of a command period).
pub const TRACE_HEADER: &str = "period,kind,cmd_seq,command_v,wall_s,x_m,force_n";

/// One period the plant ran.
#[derive(Debug, Clone, Copy)]
struct TraceRow {
    free: bool,
    cmd_seq: i32,
    command_v: f64,
    wall_s: f64,
    x_m: f64,
    force_n: f64,
}

impl TraceRow {
    /// The period the plant of `s` just ran: a command's (`cmd_seq`) or one on
    /// the rig's own clock (`None`); wall time since `started`.
    fn of(s: &Session, started: Instant, cmd_seq: Option<u16>) -> TraceRow {
        TraceRow {
            free: cmd_seq.is_none(),
            cmd_seq: cmd_seq.map_or(-1, i32::from),
            command_v: s.held_v,
            wall_s: started.elapsed().as_secs_f64(),
            x_m: s.rig.state().x_m,
            force_n: s.rig.external_force_n(),
        }
    }
}

/// Highest sample rate the emulator grants, Hz.
pub const MAX_RATE_HZ: u32 = 100_000;

struct Session {
    rig: SimulatedRig,
    period: Duration,
    ts: f64,
    infos: [SensorInfo; 3],
    meas_seq: u16,
    /// The rig's period counter: every period run, on a command or on the
    /// rig's own clock (the `Measurement.seq` under `RIG_PERIOD_SEQ`).
    periods: u16,
    /// `Capabilities::RIG_PERIOD_SEQ` granted: `seq` is `periods`, else `meas_seq`.
    period_seq: bool,
    held_v: f64,
    enabled: bool,
    watchdog: bool,
    amp_fault: bool,
    internal_fault: bool,
    stuck_counts: Option<u16>,
    /// Safe state without a fault code (`FaultPlan::safe_state_after_s`).
    safe_no_fault: bool,
    last_command: Instant,
    free_periods: u32,
    commanded: bool,
}

/// A command that took effect, to be answered by the sample at `due`.
#[derive(Debug, Clone, Copy)]
struct PendingSample {
    /// The sampling instant.
    due: Instant,
    /// The command's seq (echoed in `cmd_seq`).
    cmd_seq: u16,
    /// Its number among the received commands (for the "every N" faults).
    n: u64,
    /// Status bits decided when it took effect (`CLIPPED`).
    status: u16,
}

impl Session {
    /// One period on the rig's own clock without a command: the last
    /// command held; after `wd` such periods (while enabled) the watchdog
    /// fires; after the watchdog or an amplifier fault the output ramps to
    /// `safe` at `slew` V/s.
    fn free_period(&mut self, wd: u32, slew: f64, safe: f64) {
        self.free_periods += 1;
        self.periods = self.periods.wrapping_add(1);
        if self.enabled && self.free_periods >= wd {
            self.watchdog = true;
        }
        if self.watchdog || self.amp_fault {
            let step = slew * self.ts;
            self.held_v = safe.clamp(self.held_v - step, self.held_v + step);
            if self.held_v == safe {
                self.enabled = false;
            }
        }
        if self.rig.advance(self.held_v).is_err() {
            self.internal_fault = true;
            self.held_v = safe;
        }
    }
}

/// Whether an I/O error means that the peer is gone (reset, aborted, broken pipe).
fn peer_gone(kind: io::ErrorKind) -> bool {
    matches!(
        kind,
        io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::NotConnected
            | io::ErrorKind::UnexpectedEof
    )
}

/// Output within this of the safe voltage counts as settled, V.
const SETTLED_V: f64 = 1e-3;

/// The emulator on one connection.
pub struct Emulator<S: TimeoutStream> {
    stream: S,
    opts: EmuOptions,
    slcan_rx: slcan::StreamDecoder,
    serial_rx: serial::StreamDecoder,
    session: Option<Session>,
    pending: VecDeque<(Instant, Vec<u8>)>,
    next_heartbeat: Instant,
    started: Instant,
    stats: EmuStats,
    bus_off: bool,
    adapter_error_sent: bool,
    closed: bool,
    /// State of the answer-jitter generator (xorshift64*).
    rng: u64,
    /// The plant's timeline, when [`EmuOptions::trace`] is set.
    trace: Vec<TraceRow>,
}

fn counts(value: f64, info: &SensorInfo) -> u16 {
    let full = f64::from((1u32 << info.bits) - 1);
    let span = info.max_si() - info.min_si();
    if span.is_nan() || span <= 0.0 || !value.is_finite() {
        return 0;
    }
    ((value - info.min_si()) / span * full).round().clamp(0.0, full) as u16
}

impl<S: TimeoutStream> Emulator<S> {
    /// An emulator on `stream`.
    pub fn new(stream: S, opts: EmuOptions) -> Emulator<S> {
        let now = Instant::now();
        let rng = opts.seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Emulator {
            stream,
            opts,
            slcan_rx: slcan::StreamDecoder::new(),
            serial_rx: serial::StreamDecoder::new(),
            session: None,
            pending: VecDeque::new(),
            next_heartbeat: now + HEARTBEAT_PERIOD,
            started: now,
            stats: EmuStats::default(),
            bus_off: false,
            adapter_error_sent: false,
            closed: false,
            rng,
            trace: Vec::new(),
        }
    }

    /// Counters so far.
    pub fn stats(&self) -> EmuStats {
        self.stats
    }

    /// Serve until the peer closes or resets the stream (`Ok`) or another
    /// I/O error. A peer lost while the output is enabled is a dead link: the
    /// watchdog path runs first (see the module docs).
    ///
    /// # Errors
    /// An I/O error of the stream other than a timeout or a lost peer.
    pub fn run(&mut self) -> Result<EmuStats, TransportError> {
        let r = match self.serve() {
            Ok(()) => Ok(()),
            Err(TransportError::Io(e)) if peer_gone(e.kind()) => Ok(()),
            Err(e) => Err(e),
        };
        if r.is_ok() {
            self.on_peer_lost();
        }
        self.snapshot();
        let w = self.write_trace();
        r.and_then(|()| w.map_err(TransportError::Io)).map(|()| self.stats)
    }

    /// Write the plant's timeline ([`TRACE_HEADER`]).
    fn write_trace(&mut self) -> io::Result<()> {
        use std::io::Write;
        let Some(path) = self.opts.trace.as_ref() else { return Ok(()) };
        let mut w = io::BufWriter::new(std::fs::File::create(path)?);
        writeln!(w, "{TRACE_HEADER}")?;
        for (i, r) in self.trace.iter().enumerate() {
            let kind = if r.free { "free" } else { "command" };
            writeln!(w, "{i},{kind},{},{},{},{:e},{}", r.cmd_seq, r.command_v, r.wall_s, r.x_m, r.force_n)?;
        }
        w.flush()
    }

    /// The peer is gone: while enabled, run the watchdog path on the rig's
    /// clock until the output has settled at the safe voltage.
    fn on_peer_lost(&mut self) {
        let wd = self.opts.watchdog_periods.max(1);
        let slew = self.opts.config.limits.slew_rate_v_per_s;
        let safe = self.opts.config.limits.safe_voltage_v;
        let Some(s) = self.session.as_mut() else { return };
        if !(s.commanded && s.enabled) {
            return;
        }
        self.stats.peer_lost = true;
        let amp = s.rig.params().amplifier;
        let span = (amp.voltage_max_v - amp.voltage_min_v).abs();
        let ramp = if slew > 0.0 { (span / (slew * s.ts)).ceil() } else { 0.0 };
        // Bound: watchdog + ramp + 1 s of settling (a slew of 0 never ramps).
        let limit = u64::from(wd) + ramp.min(1e7) as u64 + (1.0 / s.ts).ceil().min(1e7) as u64;
        for _ in 0..limit {
            let settled = (s.rig.state().voltage_v - safe).abs() <= SETTLED_V;
            if s.watchdog && s.held_v == safe && settled {
                break;
            }
            s.free_period(wd, slew, safe);
            self.stats.free_periods += 1;
            if self.opts.trace.is_some() {
                self.trace.push(TraceRow::of(s, self.started, None));
            }
        }
        self.stats.watchdog |= s.watchdog;
        self.stats.plant_time_s = s.rig.time_s();
        self.stats.last_command_v = s.held_v;
    }

    /// Fill in the end-of-connection counters (output voltage, fault).
    fn snapshot(&mut self) {
        if let Some(s) = &self.session {
            self.stats.output_v = s.rig.state().voltage_v;
        }
        let hb = self.heartbeat();
        self.stats.fault = hb.fault.0;
        self.stats.fault_reason = hb.fault_reason;
    }

    fn serve(&mut self) -> Result<(), TransportError> {
        let mut buf = [0u8; 512];
        loop {
            let now = Instant::now();
            let mut wake = self.next_heartbeat;
            if let Some((due, _)) = self.pending.front() {
                wake = wake.min(*due);
            }
            if let Some(s) = self.session.as_ref().filter(|s| s.commanded) {
                wake = wake.min(s.last_command + s.period.mul_f64(1.5));
            }
            let wait = wake.saturating_duration_since(now);
            let mut idle = false;
            match self.stream.read_within(&mut buf, wait) {
                Ok(0) => return Ok(()),
                Ok(n) => {
                    for &b in &buf[..n] {
                        self.on_byte(b)?;
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                    ) =>
                {
                    idle = true;
                }
                Err(e) => return Err(TransportError::Io(e)),
            }
            if idle {
                // A read that timed out long ago (the process was preempted)
                // may have commands queued behind it: look once more.
                if let Ok(n) = self.stream.read_within(&mut buf, Duration::ZERO) {
                    if n == 0 {
                        return Ok(());
                    }
                    idle = false;
                    for &b in &buf[..n] {
                        self.on_byte(b)?;
                    }
                }
            }
            self.on_timers(idle)?;
            if self.closed {
                return Ok(());
            }
        }
    }

    fn on_byte(&mut self, b: u8) -> Result<(), TransportError> {
        match self.opts.protocol {
            Protocol::Slcan => match self.slcan_rx.push(b) {
                Some(Ok(SlcanEvent::Frame(frame, _))) => {
                    if frame.extended || frame.remote {
                        return Ok(());
                    }
                    match classic::decode_frame(&frame) {
                        Ok((node, msg)) if node == self.opts.node => self.on_msg(msg),
                        Ok(_) => Ok(()),
                        Err(_) => {
                            self.stats.bad_frames += 1;
                            Ok(())
                        }
                    }
                }
                Some(Ok(SlcanEvent::Command(c))) => self.on_adapter_command(c),
                Some(Ok(_)) => Ok(()),
                Some(Err(_)) => {
                    self.stats.bad_frames += 1;
                    Ok(())
                }
                None => Ok(()),
            },
            Protocol::Serial => match self.serial_rx.push(b) {
                Some(Ok(msg)) => self.on_msg(msg),
                Some(Err(_)) => {
                    self.stats.bad_frames += 1;
                    Ok(())
                }
                None => Ok(()),
            },
        }
    }

    fn on_adapter_command(&mut self, c: SlcanCommand) -> Result<(), TransportError> {
        if self.bus_off {
            return Ok(());
        }
        let answer: &[u8] = match c {
            SlcanCommand::Version => b"V1013\r",
            SlcanCommand::SerialNumber => b"NPZ01\r",
            SlcanCommand::StatusFlags => b"F00\r",
            _ => b"\r",
        };
        self.write_now(answer)
    }

    fn write_now(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.stream.write_all(bytes)?;
        self.stream.flush()?;
        Ok(())
    }

    fn encode(&self, msg: &Msg) -> Result<Vec<u8>, TransportError> {
        match self.opts.protocol {
            Protocol::Slcan => {
                let frame = classic::encode_frame(msg, self.opts.node)?;
                let mut line = [0u8; slcan::MAX_LINE_LEN];
                let n = slcan::encode_frame(&frame, &mut line)?;
                Ok(line[..n].to_vec())
            }
            Protocol::Serial => {
                let mut buf = [0u8; serial::MAX_SENT_FRAME_LEN];
                let n = serial::encode(msg, &mut buf)?;
                Ok(buf[..n].to_vec())
            }
        }
    }

    fn send(&mut self, msg: &Msg) -> Result<(), TransportError> {
        let bytes = self.encode(msg)?;
        self.write_now(&bytes)
    }

    fn plant_time(&self) -> f64 {
        self.session.as_ref().map_or(0.0, |s| s.rig.time_s())
    }

    fn after(&self, t: Option<f64>) -> bool {
        t.is_some_and(|t| self.plant_time() >= t)
    }

    fn on_msg(&mut self, msg: Msg) -> Result<(), TransportError> {
        if !self.bus_off && self.after(self.opts.faults.bus_off_after_s) {
            self.bus_off = true;
        }
        if self.bus_off {
            if let Msg::Command(_) = msg {
                self.stats.commands += 1;
            }
            return Ok(());
        }
        match msg {
            Msg::Hello(h) => self.on_hello(&h),
            Msg::Command(c) => self.on_command(&c),
            Msg::Heartbeat(h) if h.origin == Origin::Target => {
                self.stats.peer_heartbeats += 1;
                self.stats.peer_decode_errors = h.crc_errors;
                Ok(())
            }
            _ => Ok(()),
        }
    }

    fn on_hello(&mut self, h: &Hello) -> Result<(), TransportError> {
        let max = self.opts.faults.max_rate_hz.unwrap_or(MAX_RATE_HZ).min(MAX_RATE_HZ);
        let rate = if (1..=MAX_RATE_HZ).contains(&h.sample_rate_hz) { h.sample_rate_hz.min(max) } else { 0 };
        // The rig's seq is its period counter where the measurement carries it
        // (the serial framing; classic CAN over SLCAN has no room for it).
        let supported = match self.opts.protocol {
            Protocol::Serial => SUPPORTED | Capabilities::RIG_PERIOD_SEQ,
            Protocol::Slcan => SUPPORTED,
        };
        let ack = negotiate(h, Capabilities(supported), rate);
        self.send(&Msg::HelloAck(ack))?;
        if ack.sample_rate_hz == 0 {
            self.session = None;
            return Ok(());
        }
        let cfg = self.opts.config.clone();
        let mut rp = cfg.rig_params();
        let h0 = rp.sample_time_s / f64::from(rp.simulator.substeps.max(1));
        rp.sample_time_s = 1.0 / f64::from(ack.sample_rate_hz);
        rp.simulator.substeps = ((rp.sample_time_s / h0).ceil() as u32).max(1);
        // The plant's period runs from one sample to the next: its command
        // takes effect (1 - sample_phase) periods into it.
        rp.delay_s = (1.0 - self.opts.sample_phase.clamp(0.0, 1.0)) * rp.sample_time_s;
        let rig = SimulatedRig::new(rp, self.opts.external_force, self.opts.seed)
            .map_err(|_| TransportError::Config("rig parameters invalid at the granted rate"))?;
        let s = &cfg.sensors;
        let a = &cfg.amplifier;
        let infos = [
            SensorInfo::from_si(Channel::Position, s.position.adc_bits, s.position.range_m[0], s.position.range_m[1])?,
            SensorInfo::from_si(Channel::Force, s.force.adc_bits, s.force.range_n[0], s.force.range_n[1])?,
            SensorInfo::from_si(Channel::Voltage, s.voltage.adc_bits, a.voltage_min_v, a.voltage_max_v)?,
        ];
        for i in infos {
            self.send(&Msg::SensorInfo(i))?;
        }
        let safe = cfg.limits.safe_voltage_v;
        self.session = Some(Session {
            rig,
            period: Duration::from_secs_f64(rp.sample_time_s),
            ts: rp.sample_time_s,
            infos,
            meas_seq: 0,
            periods: 0,
            period_seq: ack.capabilities.contains(Capabilities::RIG_PERIOD_SEQ),
            held_v: safe,
            enabled: false,
            watchdog: false,
            amp_fault: false,
            internal_fault: false,
            stuck_counts: None,
            safe_no_fault: false,
            last_command: Instant::now(),
            free_periods: 0,
            commanded: false,
        });
        self.started = Instant::now();
        Ok(())
    }

    /// A command arrives: it takes effect now and is answered by the sample
    /// `sample_phase` periods later.
    fn on_command(&mut self, c: &Command) -> Result<(), TransportError> {
        self.stats.commands += 1;
        let n = self.stats.commands;
        let faults = self.opts.faults;
        let amp_fault_now = self.after(faults.amplifier_fault_after_s);
        let safe_now = self.after(faults.safe_state_after_s);
        if self.opts.protocol == Protocol::Slcan && !self.adapter_error_sent && self.after(faults.adapter_error_after_s)
        {
            self.adapter_error_sent = true;
            self.write_now(b"\x07")?;
        }
        if !self.closed && self.after(faults.close_after_s) {
            self.closed = true;
            self.stats.closed_by_rig = true;
            return Ok(());
        }
        let safe = self.opts.config.limits.safe_voltage_v;
        let phase = self.opts.sample_phase;
        let Some(s) = self.session.as_mut() else {
            return Ok(());
        };
        let amp = s.rig.params().amplifier;
        if amp_fault_now {
            s.amp_fault = true;
        }
        let mut status = 0u16;
        let wanted = match c.setpoint {
            Setpoint::Voltage(v) => f64::from(v),
            Setpoint::DacCode(code) => {
                amp.voltage_min_v + (amp.voltage_max_v - amp.voltage_min_v) * f64::from(code) / 65535.0
            }
        };
        if safe_now {
            s.safe_no_fault = true;
        }
        let latched = s.watchdog || s.amp_fault || s.internal_fault || s.safe_no_fault;
        if c.safe_state || !c.enable || latched {
            s.held_v = safe;
            s.enabled = false;
        } else {
            if wanted < amp.voltage_min_v || wanted > amp.voltage_max_v {
                status |= Status::CLIPPED;
            }
            s.held_v = wanted.clamp(amp.voltage_min_v, amp.voltage_max_v);
            s.enabled = true;
        }
        let now = Instant::now();
        s.last_command = now;
        s.free_periods = 0;
        s.commanded = true;
        let due = now + s.period.mul_f64(phase);
        self.stats.last_command_v = s.held_v;
        self.stats.last_safe_request = c.safe_state;
        self.answer(PendingSample { due, cmd_seq: c.seq, n, status })
    }

    /// The sample that answers a command: the plant advances to the sampling
    /// instant `p.due` under the held command (computed now: nothing else can
    /// change the plant before then), the sensors are read, and the
    /// measurement is queued to go out `latency` (+ jitter) after `p.due`.
    fn answer(&mut self, p: PendingSample) -> Result<(), TransportError> {
        let faults = self.opts.faults;
        let stuck_now = self.after(faults.stuck_position_after_s);
        let nan_now = self.after(faults.nan_position_after_s);
        let zero_now = self.after(faults.position_zero_after_s);
        let safe = self.opts.config.limits.safe_voltage_v;
        let Some(s) = self.session.as_mut() else {
            return Ok(());
        };
        let sampled_at = p.due;
        if s.rig.advance(s.held_v).is_err() {
            s.internal_fault = true;
            s.held_v = safe;
        }
        self.stats.plant_time_s = s.rig.time_s();
        let m = s.rig.measure();
        if self.opts.trace.is_some() {
            self.trace.push(TraceRow::of(s, self.started, Some(p.cmd_seq)));
        }
        let mut status = p.status;
        let mut pos = counts(m.position_m, &s.infos[0]);
        if stuck_now {
            pos = *s.stuck_counts.get_or_insert(pos);
        }
        if zero_now {
            pos = 0;
        }
        if nan_now {
            pos = u16::MAX >> (16 - u32::from(s.infos[0].bits));
            status |= Status::SENSOR_FAULT;
        }
        if s.enabled {
            status |= Status::ENABLED;
        } else {
            status |= Status::SAFE_STATE;
        }
        if s.amp_fault {
            status |= Status::AMP_FAULT;
        }
        if s.watchdog {
            status |= Status::WATCHDOG;
        }
        let meas = Measurement {
            seq: if s.period_seq { s.periods } else { s.meas_seq },
            cmd_seq: p.cmd_seq,
            rig_timestamp_us: sampled_at.saturating_duration_since(self.started).as_micros() as u32,
            position: pos,
            force: counts(m.force_n, &s.infos[1]),
            voltage: counts(m.voltage_v, &s.infos[2]),
            status: Status(status),
        };
        s.meas_seq = s.meas_seq.wrapping_add(1);
        s.periods = s.periods.wrapping_add(1);
        let n = p.n;
        if faults.drop_every.is_some_and(|k| k > 0 && n % k == 0) {
            self.stats.dropped += 1;
            return Ok(());
        }
        let mut bytes = self.encode(&Msg::Measurement(meas))?;
        if faults.corrupt_every.is_some_and(|k| k > 0 && n % k == 0) {
            self.stats.corrupted += 1;
            corrupt(&mut bytes, self.opts.protocol);
        }
        self.stats.measurements += 1;
        let mut delay = self.opts.latency + self.jitter();
        if faults.late_every.is_some_and(|k| k > 0 && n % k == 0) {
            self.stats.late += 1;
            delay += Duration::from_micros(faults.late_us);
        }
        // In order: never before an answer queued earlier.
        let mut due = sampled_at + delay;
        if let Some((last, _)) = self.pending.back() {
            due = due.max(*last);
        }
        self.pending.push_back((due, bytes));
        Ok(())
    }

    /// A random extra latency, uniform in `0..=jitter`.
    fn jitter(&mut self) -> Duration {
        let j = self.opts.jitter.as_nanos() as u64;
        if j == 0 {
            return Duration::ZERO;
        }
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        let r = self.rng.wrapping_mul(0x2545_F491_4F6C_DD1D);
        Duration::from_nanos(r % (j + 1))
    }

    /// Timers. `idle`: the last read timed out, so no command is waiting
    /// in the stream (only then may the rig free-run: a rig thread that was
    /// preempted must first read the commands that queued up meanwhile).
    fn on_timers(&mut self, idle: bool) -> Result<(), TransportError> {
        let now = Instant::now();
        while self.pending.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, b)) = self.pending.pop_front() {
                if !self.bus_off {
                    self.write_now(&b)?;
                }
            }
        }
        let wd = self.opts.watchdog_periods.max(1);
        let slew = self.opts.config.limits.slew_rate_v_per_s;
        let safe = self.opts.config.limits.safe_voltage_v;
        if let Some(s) = self.session.as_mut() {
            // Free-running: advance on the rig's clock while no command comes.
            while idle && s.commanded && now >= s.last_command + s.period.mul_f64(1.5) {
                s.last_command += s.period;
                s.free_period(wd, slew, safe);
                self.stats.free_periods += 1;
                if self.opts.trace.is_some() {
                    self.trace.push(TraceRow::of(s, self.started, None));
                }
                if std::env::var_os("PIEZO_EMU_DEBUG").is_some() {
                    eprintln!("free period {} at {:?} after {:?}", s.free_periods, now, now - s.last_command);
                }
                self.stats.watchdog |= s.watchdog;
                self.stats.plant_time_s = s.rig.time_s();
                self.stats.last_command_v = s.held_v;
            }
        }
        if now >= self.next_heartbeat {
            self.next_heartbeat = now + HEARTBEAT_PERIOD;
            let lost = self.after(self.opts.faults.heartbeat_lost_after_s);
            if !self.bus_off && !self.after(self.opts.faults.bus_off_after_s) && !lost {
                let hb = self.heartbeat();
                self.send(&Msg::Heartbeat(hb))?;
            }
        }
        Ok(())
    }

    fn heartbeat(&self) -> Heartbeat {
        let sat = |v: u64| v.min(u64::from(u16::MAX)) as u16;
        let (state, fault, reason) = match &self.session {
            None => (State::Init, FaultCode::NONE, 0),
            Some(s) if s.amp_fault => (State::Fault, FaultCode::AMPLIFIER, 1),
            Some(s) if s.internal_fault => (State::Fault, FaultCode::INTERNAL, 1),
            Some(s) if s.watchdog => (State::SafeState, FaultCode::WATCHDOG, sat(u64::from(s.free_periods))),
            Some(s) if s.safe_no_fault => (State::SafeState, FaultCode::NONE, 0),
            Some(_) if self.after(self.opts.faults.heartbeat_safe_after_s) => (State::SafeState, FaultCode::NONE, 0),
            Some(s) if s.stuck_counts.is_some() => (State::Running, FaultCode::NONE, 0),
            Some(s) if s.enabled => (State::Running, FaultCode::NONE, 0),
            Some(_) => (State::Idle, FaultCode::NONE, 0),
        };
        Heartbeat {
            origin: Origin::Rig,
            state,
            fault,
            fault_reason: reason,
            frames_dropped: sat(self.stats.dropped),
            crc_errors: sat(self.stats.bad_frames),
        }
    }
}

/// Damage an encoded frame so that the receiver must drop it: an SLCAN
/// line gets a non-hex digit in its data; a serial frame gets one bit
/// flipped before its delimiter (caught by the CRC).
fn corrupt(bytes: &mut [u8], protocol: Protocol) {
    let n = bytes.len();
    match protocol {
        Protocol::Slcan if n > 6 => bytes[6] = b'G',
        Protocol::Serial if n > 3 => {
            // One flipped bit, never to a zero byte (that would end the frame
            // early and make two bad frames of one).
            let b = bytes[n / 2];
            bytes[n / 2] = if b ^ 0x10 == 0 { b ^ 0x20 } else { b ^ 0x10 };
        }
        _ => {}
    }
}
