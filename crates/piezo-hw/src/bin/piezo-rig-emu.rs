//! `piezo-rig-emu`: the simulated rig on TCP or a pseudo-terminal. See
//! `piezo-rig-emu --help` and the `piezo_hw::emu` docs.

use clap::error::ErrorKind;
use clap::{CommandFactory, Parser};
use piezo_hw::emu::{EmuOptions, EmuStats, Emulator, FaultPlan};
use piezo_hw::link::Protocol;
use piezo_hw::protocol::FaultCode;
use piezo_hw::rt::ExitCode;
use piezo_hw::sys::FdStream;

const AFTER_HELP: &str = "\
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

/// piezo-rig-emu: the simulated rig (piezo-core SimulatedRig) speaking the wire protocol
#[derive(Debug, Parser)]
#[command(
    name = "piezo-rig-emu",
    override_usage = "piezo-rig-emu (--listen HOST:PORT | --pty) [options]",
    after_help = AFTER_HELP,
    args_override_self = true
)]
struct Cli {
    /// TOML configuration (default: the built-in reference rig)
    #[arg(long, value_name = "FILE", allow_hyphen_values = true)]
    config: Option<String>,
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

fn parse_protocol(s: &str) -> Result<Protocol, String> {
    Protocol::parse(s).ok_or_else(|| "--protocol must be slcan or serial".to_string())
}

/// Print a clap error (or the help text) and exit: 0 for `--help`, else the usage code.
fn exit_with(e: &clap::Error) -> ! {
    let _ = e.print();
    std::process::exit(if e.use_stderr() { ExitCode::Usage as i32 } else { ExitCode::Ok as i32 })
}

/// A usage error found after parsing (configuration, scenario, missing endpoint): exit 2.
fn usage_error(kind: ErrorKind, msg: String) -> ! {
    exit_with(&Cli::command().error(kind, msg))
}

impl Cli {
    /// The emulator's options; an unreadable or bad configuration or an unknown scenario is a usage error.
    fn to_options(&self) -> EmuOptions {
        let text = match &self.config {
            Some(p) => std::fs::read_to_string(p)
                .unwrap_or_else(|e| usage_error(ErrorKind::Io, format!("cannot read {p}: {e}"))),
            None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
        };
        let config = piezo_core::config::Config::from_toml_str(&text)
            .unwrap_or_else(|e| usage_error(ErrorKind::ValueValidation, format!("bad configuration: {e}")));
        let mut opts = EmuOptions::new(config);
        if let Some(name) = &self.scenario {
            let s = opts
                .config
                .scenario(name)
                .unwrap_or_else(|e| usage_error(ErrorKind::ValueValidation, e.to_string()))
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
            adapter_error_after_s: self.adapter_error_after,
            close_after_s: self.close_after,
            max_rate_hz: self.max_rate_hz,
        };
        opts.protocol = self.protocol.unwrap_or(Protocol::Slcan);
        opts.node = self.node.unwrap_or(1);
        opts.watchdog_periods = self.watchdog.unwrap_or(piezo_hw::protocol::COMMAND_WATCHDOG_PERIODS);
        let phase = self.sample_phase.unwrap_or(piezo_hw::protocol::SAMPLE_PHASE);
        if !(0.0..=1.0).contains(&phase) {
            usage_error(ErrorKind::ValueValidation, format!("--sample-phase must be between 0 and 1 (got {phase})"));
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

fn main() {
    let cli = Cli::try_parse().unwrap_or_else(|e| exit_with(&e));
    let opts = cli.to_options();
    let once = cli.once;
    if !cli.no_rt {
        // Like a rig's firmware, the emulator runs real-time when it may.
        for w in piezo_hw::sys::realtime_setup(cli.priority.unwrap_or(70), None).warnings() {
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
        usage_error(ErrorKind::MissingRequiredArgument, "--listen HOST:PORT or --pty is required".to_string())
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
                piezo_hw::mcaplog::json_str(&e.to_string()),
                emu.stats().to_json()
            ),
        }
        if once {
            break;
        }
    }
}
