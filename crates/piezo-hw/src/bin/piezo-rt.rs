//! `piezo-rt`: the kernel in closed loop with a rig over a link. See
//! `piezo-rt --help` and `docs/piezo-rt.md`.

use clap::error::ErrorKind;
use clap::{CommandFactory, Parser};
use piezo_hw::link::{LinkAddr, Protocol};
use piezo_hw::rt::{self, ExitCode, RtOptions};
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

const AFTER_HELP: &str = "\
exit codes:
  0  clean stop (end of run, or SIGINT/SIGTERM: ramped to the safe voltage at the slew limit)
  1  I/O or internal error (e.g. the log file)
  2  bad configuration or usage
  3  bus load too high for the link (refused before starting)
  4  kernel fault or fault reported by the rig (safe voltage commanded in the same period)
  5  dead link: no session, measurements missing for more than --dead-after periods, closed
  6  protocol version mismatch";

/// piezo-rt: run the piezo-smc kernel in closed loop with a rig
// Every option left out keeps the library default (`RtOptions::new`).
#[derive(Debug, Parser)]
#[command(
    name = "piezo-rt",
    override_usage = "piezo-rt --link LINK [--config FILE] [--scenario NAME] [options]",
    after_help = AFTER_HELP,
    args_override_self = true
)]
struct Cli {
    /// TOML configuration (default: the built-in reference rig)
    #[arg(long, value_name = "FILE", allow_hyphen_values = true)]
    config: Option<String>,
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

fn parse_protocol(s: &str) -> Result<Protocol, String> {
    Protocol::parse(s).ok_or_else(|| "--protocol must be slcan or serial".to_string())
}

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

impl Cli {
    /// The options for `rt::run`; a configuration file that cannot be read is a usage error.
    fn into_options(self) -> RtOptions {
        let config_text = match &self.config {
            Some(p) => std::fs::read_to_string(p)
                .unwrap_or_else(|e| exit_with(&Cli::command().error(ErrorKind::Io, format!("cannot read {p}: {e}")))),
            None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
        };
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

fn main() {
    let o = Cli::try_parse().unwrap_or_else(|e| exit_with(&e)).into_options();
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
