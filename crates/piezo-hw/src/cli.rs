//! The command lines of `piezo-rt` and `piezo-rig-emu`: one parser (`clap`)
//! for both, the options and the error handling they share, and their
//! `main`s ([`rt_main`], [`emu_main`]: the binaries only call them). A usage
//! error prints clap's message and exits 2 ([`ExitCode::Usage`]); `--help`
//! prints the help and exits 0.

use crate::emu::{EmuOptions, EmuStats, Emulator, FaultPlan};
use crate::link::{LinkAddr, Protocol};
use crate::protocol::FaultCode;
use crate::rt::{self, ExitCode, RtOptions};
use crate::sys::FdStream;
use clap::error::ErrorKind;
use clap::{Args, CommandFactory, Parser};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

const RT_AFTER_HELP: &str = "\
exit codes:
  0  clean stop (end of run, or SIGINT/SIGTERM: ramped to the safe voltage at the slew limit)
  1  I/O or internal error (e.g. the log file)
  2  bad configuration or usage
  3  bus load too high for the link (refused before starting)
  4  kernel fault or fault reported by the rig (safe voltage commanded in the same period)
  5  dead link: no session, measurements missing for more than --dead-after periods, closed
  6  protocol version mismatch";

const EMU_AFTER_HELP: &str = "\
Timing (docs/protocol.md, \"Timing contract\"), on the wall clock: a command takes
effect when it arrives; the rig samples --sample-phase periods later (0.25), the
plant advanced to that instant, and answers that command --latency-us (+ up to
--jitter-us) after the sample. Without commands the rig free-runs at the loop
rate with the last command held, and its watchdog ramps to the safe voltage
after N periods. A peer that closes or resets the
connection while the output is enabled is a dead link: the watchdog path runs
(output ramped to the safe voltage, fault 4 printed on stderr) before the
connection's counters are printed. Prints `listening HOST:PORT` or
`pty PATH` first, then one JSON line of counters per closed connection.

exit codes: 0 done (the pty session ended, or --once), 1 I/O error (listen, openpty,
the pty session), 2 bad configuration or usage";

/// `--config FILE`, the same in both binaries.
#[derive(Debug, Args)]
struct ConfigArg {
    /// TOML configuration (default: the built-in reference rig)
    #[arg(long, value_name = "FILE", allow_hyphen_values = true)]
    config: Option<String>,
}

impl ConfigArg {
    /// The configuration's text: the file's, or the built-in reference rig's. A
    /// file that cannot be read is a usage error of the command `C`.
    fn text<C: CommandFactory>(&self) -> String {
        match &self.config {
            Some(p) => std::fs::read_to_string(p)
                .unwrap_or_else(|e| usage_error::<C>(ErrorKind::Io, format!("cannot read {p}: {e}"))),
            None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
        }
    }
}

/// `--protocol`: `slcan` or `serial`.
fn parse_protocol(s: &str) -> Result<Protocol, String> {
    Protocol::parse(s).ok_or_else(|| "--protocol must be slcan or serial".to_string())
}

/// `--timeout-fraction`: a number in (0, 1].
fn parse_timeout_fraction(s: &str) -> Result<f64, String> {
    let f: f64 = s.parse().map_err(|e| format!("{e}"))?;
    if f > 0.0 && f <= 1.0 {
        Ok(f)
    } else {
        Err("--timeout-fraction must be in (0, 1]".to_string())
    }
}

/// Print a clap error (or the help text) and exit: 0 for `--help`, else the usage code.
fn exit_with(e: &clap::Error) -> ! {
    let _ = e.print();
    std::process::exit(if e.use_stderr() { ExitCode::Usage as i32 } else { ExitCode::Ok as i32 })
}

/// A usage error of the command `C` found after parsing (configuration,
/// scenario, missing endpoint): printed, exit 2.
fn usage_error<C: CommandFactory>(kind: ErrorKind, msg: String) -> ! {
    exit_with(&C::command().error(kind, msg))
}

/// The command line of `piezo-rt` (its `--help`). Every option left out
/// keeps the library default ([`RtOptions::new`]).
#[derive(Debug, Parser)]
#[command(
    name = "piezo-rt",
    about = "piezo-rt: run the piezo-smc kernel in closed loop with a rig",
    long_about = None,
    override_usage = "piezo-rt --link LINK [--config FILE] [--scenario NAME] [options]",
    after_help = RT_AFTER_HELP,
    args_override_self = true
)]
pub struct RtArgs {
    #[command(flatten)]
    config: ConfigArg,
    /// scenario to run (default: e3_closed_loop_compensated)
    #[arg(long, value_name = "NAME", allow_hyphen_values = true)]
    scenario: Option<String>,
    /// tcp://HOST:PORT | pty:/dev/pts/N | serial:/dev/ttyX | socketcan:IFNAME
    #[arg(long, value_name = "LINK", required = true, allow_hyphen_values = true, value_parser = LinkAddr::parse)]
    link: LinkAddr,
    /// slcan (classic CAN frames) | serial (COBS+CRC) (default: slcan)
    #[arg(long, value_name = "P", allow_hyphen_values = true, value_parser = parse_protocol)]
    protocol: Option<Protocol>,
    /// CAN bit rate or serial baud of the physical link (default 1000000 / 4000000)
    #[arg(long, value_name = "B", allow_hyphen_values = true)]
    bitrate: Option<u32>,
    /// CAN node id of the rig (default 1)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    node: Option<u8>,
    /// run length in s (default: the scenario's)
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    duration: Option<f64>,
    /// loop rate (default: 1 / loop.sample_time_s)
    #[arg(long, value_name = "R", allow_hyphen_values = true)]
    rate_hz: Option<f64>,
    /// MCAP log (docs/mcap-log.md)
    #[arg(long, value_name = "FILE.mcap", allow_hyphen_values = true)]
    log: Option<PathBuf>,
    /// pin the loop thread to CPU N
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    cpu: Option<usize>,
    /// SCHED_FIFO priority (default 80)
    #[arg(long, value_name = "P", allow_hyphen_values = true)]
    priority: Option<i32>,
    /// do not try SCHED_FIFO / mlockall
    #[arg(long)]
    no_rt: bool,
    /// bus-load limit as a fraction (default 0.70)
    #[arg(long, value_name = "F", allow_hyphen_values = true)]
    load_limit: Option<f64>,
    /// periods without a measurement before the link is dead (default 10)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    dead_after: Option<u32>,
    /// measurement deadline as a fraction of the period, in (0, 1] (default 0.8)
    #[arg(long, value_name = "F", allow_hyphen_values = true, value_parser = parse_timeout_fraction)]
    timeout_fraction: Option<f64>,
    /// periods the safe voltage is held after a fault (default 50)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    hold: Option<u32>,
    /// identical position readings while the command moves > 5 V: stuck sensor (default 50, 0 off)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    stuck_after: Option<u32>,
}

impl RtArgs {
    /// The options for [`rt::run`]; a configuration file that cannot be read is a
    /// usage error (printed, exit 2).
    pub fn into_options(self) -> RtOptions {
        let config_text = self.config.text::<Self>();
        let mut o = RtOptions::new(config_text, self.link, self.protocol.unwrap_or(Protocol::Slcan));
        if let Some(v) = self.scenario {
            o.scenario = v;
        }
        o.bitrate = self.bitrate.or(o.bitrate);
        o.node = self.node.unwrap_or(o.node);
        o.duration_s = self.duration.or(o.duration_s);
        o.rate_hz = self.rate_hz.or(o.rate_hz);
        o.log = self.log.or(o.log);
        o.cpu = self.cpu.or(o.cpu);
        o.priority = self.priority.unwrap_or(o.priority);
        o.realtime = o.realtime && !self.no_rt;
        o.load_limit = self.load_limit.unwrap_or(o.load_limit);
        o.dead_after_periods = self.dead_after.unwrap_or(o.dead_after_periods);
        o.timeout_fraction = self.timeout_fraction.unwrap_or(o.timeout_fraction);
        o.hold_periods = self.hold.unwrap_or(o.hold_periods);
        o.stuck_after_periods = self.stuck_after.unwrap_or(o.stuck_after_periods);
        o
    }
}

/// `piezo-rt`'s `main`: parse the command line, run the loop, print the
/// summary, exit with the run's [`ExitCode`].
pub fn rt_main() -> ! {
    let o = RtArgs::try_parse().unwrap_or_else(|e| exit_with(&e)).into_options();
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        if let Err(e) = signal_hook::flag::register(sig, stop.clone()) {
            eprintln!("piezo-rt: warning: cannot install the handler for signal {sig}: {e}");
        }
    }
    let report = rt::run(&o, &stop);
    for w in &report.stats.rt_warnings {
        eprintln!("piezo-rt: {w}");
    }
    let s = &report.stats;
    if s.periods > 0 {
        println!(
            "piezo-rt: {} periods at {} Hz; sent {} received {} missing {} late {}; overruns {}",
            s.periods,
            s.rate_hz,
            s.commands_sent,
            s.measurements_received,
            s.measurements_missing,
            s.late_discarded,
            s.overruns
        );
        println!(
            "piezo-rt: jitter median {:.1} us p99 {:.1} us max {:.1} us; rtt median {:.1} us p99 {:.1} us; compute median {:.2} us p99 {:.2} us",
            s.jitter_us.median, s.jitter_us.p99, s.jitter_us.max, s.rtt_us.median, s.rtt_us.p99, s.compute_us.median, s.compute_us.p99
        );
        println!("piezo-rt: tracking error rms {:e} max {:e}", s.rms_error, s.max_error);
    }
    println!("piezo-rt summary {}", s.to_json());
    if report.exit != ExitCode::Ok {
        eprintln!("piezo-rt: {}", report.message);
    }
    std::process::exit(report.exit as i32);
}

/// The command line of `piezo-rig-emu` (its `--help`).
#[derive(Debug, Parser)]
#[command(
    name = "piezo-rig-emu",
    about = "piezo-rig-emu: the simulated rig (piezo-core SimulatedRig) speaking the wire protocol",
    long_about = None,
    override_usage = "piezo-rig-emu (--listen HOST:PORT | --pty) [options]",
    after_help = EMU_AFTER_HELP,
    args_override_self = true
)]
pub struct EmuArgs {
    #[command(flatten)]
    config: ConfigArg,
    /// take the external force and noise seed of this scenario
    #[arg(long, value_name = "NAME", allow_hyphen_values = true)]
    scenario: Option<String>,
    /// serve TCP connections one after the other (port 0: any; printed)
    #[arg(long, value_name = "HOST:PORT", allow_hyphen_values = true)]
    listen: Option<String>,
    /// serve on a new pseudo-terminal (its slave path is printed; wins over --listen)
    #[arg(long)]
    pty: bool,
    /// slcan (adapter + rig on node --node) | serial (default slcan)
    #[arg(long, value_name = "P", allow_hyphen_values = true, value_parser = parse_protocol)]
    protocol: Option<Protocol>,
    /// CAN node id (default 1)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    node: Option<u8>,
    /// exit after the first connection closes
    #[arg(long)]
    once: bool,
    /// command watchdog in periods (default 5)
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    watchdog: Option<u32>,
    /// do not answer every Nth command
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    drop_every: Option<u64>,
    /// answer every Nth command --late-us U late
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    late_every: Option<u64>,
    /// delay of the late answers, us (with --late-every; default 0)
    #[arg(long, value_name = "U", allow_hyphen_values = true)]
    late_us: Option<u64>,
    /// corrupt every Nth measurement on the wire
    #[arg(long, value_name = "N", allow_hyphen_values = true)]
    corrupt_every: Option<u64>,
    /// freeze the position reading after S s of plant time
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    stuck_position_after: Option<f64>,
    /// saturated position code + sensor-fault flag after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    nan_position_after: Option<f64>,
    /// stop answering after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    bus_off_after: Option<f64>,
    /// set the amplifier fault flag after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    amplifier_fault_after: Option<f64>,
    /// the position gauge fails low (reads code 0, no status bit) after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    position_zero_after: Option<f64>,
    /// go to the safe state without a fault code (SAFE_STATE, heartbeat state 3, fault 0) after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    safe_state_after: Option<f64>,
    /// only the heartbeat reports state 3 with fault 0 after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    heartbeat_safe_after: Option<f64>,
    /// stop sending the heartbeat (measurements go on) after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    heartbeat_lost_after: Option<f64>,
    /// SLCAN: answer one BEL (adapter error) after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    adapter_error_after: Option<f64>,
    /// close the connection after S s
    #[arg(long, value_name = "S", allow_hyphen_values = true)]
    close_after: Option<f64>,
    /// sampling instant after a command took effect, in periods (default 0.25, the
    /// protocol's; 0..1, other values emulate a rig that does not keep the contract)
    #[arg(long, value_name = "F", allow_hyphen_values = true)]
    sample_phase: Option<f64>,
    /// time from the sample to sending its measurement, us (default 0)
    #[arg(long, value_name = "U", allow_hyphen_values = true)]
    latency_us: Option<u64>,
    /// random extra latency of each answer, uniform 0..=U us (seeded; default 0)
    #[arg(long, value_name = "U", allow_hyphen_values = true)]
    jitter_us: Option<u64>,
    /// grant at most R Hz (default: any rate up to 100000 Hz)
    #[arg(long, value_name = "R", allow_hyphen_values = true)]
    max_rate_hz: Option<u32>,
    /// SCHED_FIFO priority of the rig thread (default 70; a rig is real-time)
    #[arg(long, value_name = "P", allow_hyphen_values = true)]
    priority: Option<i32>,
    /// do not try SCHED_FIFO / mlockall
    #[arg(long)]
    no_rt: bool,
    /// write the plant's timeline (one CSV row per period the plant ran: command or
    /// free-running, the voltage held, the true position and force) to FILE when a
    /// connection ends
    #[arg(long, value_name = "FILE", allow_hyphen_values = true)]
    trace: Option<std::path::PathBuf>,
}

impl EmuArgs {
    /// The emulator's options; an unreadable or bad configuration or an unknown
    /// scenario is a usage error (printed, exit 2).
    pub fn to_options(&self) -> EmuOptions {
        let text = self.config.text::<Self>();
        let config = piezo_core::config::Config::from_toml_str(&text)
            .unwrap_or_else(|e| usage_error::<Self>(ErrorKind::ValueValidation, format!("bad configuration: {e}")));
        let mut opts = EmuOptions::new(config);
        if let Some(name) = &self.scenario {
            let s = opts
                .config
                .scenario(name)
                .unwrap_or_else(|e| usage_error::<Self>(ErrorKind::ValueValidation, e.to_string()))
                .scenario();
            opts.external_force = s.external_force;
            opts.seed = s.seed;
        }
        let d = FaultPlan::default();
        opts.faults = FaultPlan {
            drop_every: self.drop_every,
            late_every: self.late_every,
            late_us: self.late_us.unwrap_or(d.late_us),
            corrupt_every: self.corrupt_every,
            stuck_position_after_s: self.stuck_position_after,
            nan_position_after_s: self.nan_position_after,
            bus_off_after_s: self.bus_off_after,
            amplifier_fault_after_s: self.amplifier_fault_after,
            position_zero_after_s: self.position_zero_after,
            safe_state_after_s: self.safe_state_after,
            heartbeat_safe_after_s: self.heartbeat_safe_after,
            heartbeat_lost_after_s: self.heartbeat_lost_after,
            adapter_error_after_s: self.adapter_error_after,
            close_after_s: self.close_after,
            max_rate_hz: self.max_rate_hz,
        };
        opts.protocol = self.protocol.unwrap_or(Protocol::Slcan);
        opts.node = self.node.unwrap_or(1);
        opts.watchdog_periods = self.watchdog.unwrap_or(crate::protocol::COMMAND_WATCHDOG_PERIODS);
        let phase = self.sample_phase.unwrap_or(crate::protocol::SAMPLE_PHASE);
        if !(0.0..=1.0).contains(&phase) {
            usage_error::<Self>(
                ErrorKind::ValueValidation,
                format!("--sample-phase must be between 0 and 1 (got {phase})"),
            );
        }
        opts.sample_phase = phase;
        opts.latency = std::time::Duration::from_micros(self.latency_us.unwrap_or(0));
        opts.jitter = std::time::Duration::from_micros(self.jitter_us.unwrap_or(0));
        opts.trace = self.trace.clone();
        opts
    }
}

/// A peer lost while the output was enabled: say why the rig went to its safe state.
fn report_peer_lost(s: &EmuStats) {
    if s.peer_lost {
        eprintln!(
            "piezo-rig-emu: peer lost while enabled (dead link): fault {} {} (reason {}), output ramped to {:.3} V",
            s.fault,
            FaultCode(s.fault).name(),
            s.fault_reason,
            s.output_v
        );
    }
}

/// `piezo-rig-emu`'s `main`: parse the command line, serve the connections,
/// print their counters; exit 0, 1 (I/O) or 2 (usage).
pub fn emu_main() {
    let cli = EmuArgs::try_parse().unwrap_or_else(|e| exit_with(&e));
    let opts = cli.to_options();
    let once = cli.once;
    if !cli.no_rt {
        // Like a rig's firmware, the emulator runs real-time when it may.
        for w in crate::sys::realtime_setup(cli.priority.unwrap_or(70), None).warnings() {
            eprintln!("piezo-rig-emu: {w}");
        }
    }
    if cli.pty {
        let (master, _slave, path) = FdStream::openpty().unwrap_or_else(|e| {
            eprintln!("piezo-rig-emu: openpty failed: {e}");
            std::process::exit(1)
        });
        println!("pty {path}");
        let mut emu = Emulator::new(master, opts);
        match emu.run() {
            Ok(s) => {
                report_peer_lost(&s);
                println!("{}", s.to_json());
            }
            Err(e) => {
                eprintln!("piezo-rig-emu: {e}");
                std::process::exit(1)
            }
        }
        return;
    }
    let Some(addr) = cli.listen else {
        usage_error::<EmuArgs>(
            ErrorKind::MissingRequiredArgument,
            "--listen HOST:PORT or --pty is required".to_string(),
        )
    };
    let l = std::net::TcpListener::bind(&addr).unwrap_or_else(|e| {
        eprintln!("piezo-rig-emu: cannot listen on {addr}: {e}");
        std::process::exit(1)
    });
    match l.local_addr() {
        Ok(a) => println!("listening {a}"),
        Err(_) => println!("listening {addr}"),
    }
    for conn in l.incoming() {
        let Ok(s) = conn else { continue };
        let _ = s.set_nodelay(true);
        let mut emu = Emulator::new(s, opts.clone());
        match emu.run() {
            Ok(st) => {
                report_peer_lost(&st);
                println!("{}", st.to_json());
            }
            Err(e) => println!(
                "{{\"error\":{},\"stats\":{}}}",
                crate::mcaplog::json_str(&e.to_string()),
                emu.stats().to_json()
            ),
        }
        if once {
            break;
        }
    }
}
