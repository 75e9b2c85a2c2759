//! `piezo-rt`: the kernel in closed loop with a rig over a link. See
//! `piezo-rt --help` and `docs/piezo-rt.md`.

use piezo_hw::link::{LinkAddr, Protocol};
use piezo_hw::rt::{self, ExitCode, RtOptions};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

const HELP: &str = "\
piezo-rt: run the piezo-smc kernel in closed loop with a rig

usage: piezo-rt --link LINK [--config FILE] [--scenario NAME] [options]

  --config FILE        TOML configuration (default: the built-in reference rig)
  --scenario NAME      scenario to run (default: e3_closed_loop_compensated)
  --link LINK          tcp://HOST:PORT | pty:/dev/pts/N | serial:/dev/ttyX | socketcan:IFNAME
  --protocol P         slcan (classic CAN frames) | serial (COBS+CRC) (default: slcan)
  --bitrate B          CAN bit rate or serial baud of the physical link (default 1000000 / 4000000)
  --node N             CAN node id of the rig (default 1)
  --duration S         run length in s (default: the scenario's)
  --rate-hz R          loop rate (default: 1 / loop.sample_time_s)
  --log FILE.mcap      MCAP log (docs/mcap-log.md)
  --cpu N              pin the loop thread to CPU N
  --priority P         SCHED_FIFO priority (default 80)
  --no-rt              do not try SCHED_FIFO / mlockall
  --load-limit F       bus-load limit as a fraction (default 0.70)
  --dead-after N       periods without a measurement before the link is dead (default 10)
  --timeout-fraction F measurement deadline as a fraction of the period (default 0.8)
  --hold N             periods the safe voltage is held after a fault (default 50)
  --stuck-after N      identical position readings while the command moves > 5 V: stuck sensor (default 50, 0 off)
  -h, --help           this text

exit codes:
  0  clean stop (end of run, or SIGINT/SIGTERM: ramped to the safe voltage at the slew limit)
  1  I/O or internal error (e.g. the log file)
  2  bad configuration or usage
  3  bus load too high for the link (refused before starting)
  4  kernel fault or fault reported by the rig (safe voltage commanded in the same period)
  5  dead link: no session, measurements missing for more than --dead-after periods, closed
  6  protocol version mismatch
";

fn usage(msg: &str) -> ! {
    eprintln!("piezo-rt: {msg}\n(try --help)");
    std::process::exit(ExitCode::Usage as i32)
}

fn value<T: std::str::FromStr>(args: &mut impl Iterator<Item = String>, name: &str) -> T {
    let Some(v) = args.next() else { usage(&format!("{name} needs a value")) };
    v.parse().unwrap_or_else(|_| usage(&format!("bad value `{v}` for {name}")))
}

fn main() {
    let mut args = std::env::args().skip(1);
    let mut config_path: Option<String> = None;
    let mut link: Option<String> = None;
    let mut protocol = Protocol::Slcan;
    let mut o = RtOptions::new(String::new(), LinkAddr::Tcp(String::new()), protocol);
    while let Some(a) = args.next() {
        match a.as_str() {
            "-h" | "--help" => {
                print!("{HELP}");
                return;
            }
            "--config" => config_path = Some(value(&mut args, &a)),
            "--scenario" => o.scenario = value(&mut args, &a),
            "--link" => link = Some(value(&mut args, &a)),
            "--protocol" => {
                let p: String = value(&mut args, &a);
                protocol = Protocol::parse(&p).unwrap_or_else(|| usage("--protocol must be slcan or serial"));
            }
            "--bitrate" => o.bitrate = Some(value(&mut args, &a)),
            "--node" => o.node = value(&mut args, &a),
            "--duration" => o.duration_s = Some(value(&mut args, &a)),
            "--rate-hz" => o.rate_hz = Some(value(&mut args, &a)),
            "--log" => o.log = Some(std::path::PathBuf::from(value::<String>(&mut args, &a))),
            "--cpu" => o.cpu = Some(value(&mut args, &a)),
            "--priority" => o.priority = value(&mut args, &a),
            "--no-rt" => o.realtime = false,
            "--load-limit" => o.load_limit = value(&mut args, &a),
            "--dead-after" => o.dead_after_periods = value(&mut args, &a),
            "--timeout-fraction" => o.timeout_fraction = value(&mut args, &a),
            "--hold" => o.hold_periods = value(&mut args, &a),
            "--stuck-after" => o.stuck_after_periods = value(&mut args, &a),
            other => usage(&format!("unknown argument `{other}`")),
        }
    }
    let Some(link) = link else { usage("--link is required") };
    o.link = LinkAddr::parse(&link).unwrap_or_else(|e| usage(&e));
    o.protocol = protocol;
    o.config_text = match &config_path {
        Some(p) => std::fs::read_to_string(p).unwrap_or_else(|e| usage(&format!("cannot read {p}: {e}"))),
        None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
    };
    if !(o.timeout_fraction > 0.0 && o.timeout_fraction <= 1.0) {
        usage("--timeout-fraction must be in (0, 1]");
    }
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
