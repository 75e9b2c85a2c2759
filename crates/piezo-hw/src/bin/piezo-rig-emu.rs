//! `piezo-rig-emu`: the simulated rig on TCP or a pseudo-terminal. See
//! `piezo-rig-emu --help` and the `piezo_hw::emu` docs.

use piezo_hw::emu::{EmuOptions, EmuStats, Emulator, FaultPlan};
use piezo_hw::link::Protocol;
use piezo_hw::protocol::FaultCode;
use piezo_hw::sys::FdStream;

const HELP: &str = "\
piezo-rig-emu: the simulated rig (piezo-core SimulatedRig) speaking the wire protocol

usage: piezo-rig-emu (--listen HOST:PORT | --pty) [options]

  --config FILE               TOML configuration (default: the built-in reference rig)
  --scenario NAME             take the external force and noise seed of this scenario
  --listen HOST:PORT          serve TCP connections one after the other (port 0: any; printed)
  --pty                       serve on a new pseudo-terminal (its slave path is printed)
  --protocol P                slcan (adapter + rig on node --node) | serial (default slcan)
  --node N                    CAN node id (default 1)
  --once                      exit after the first connection closes
  --watchdog N                command watchdog in periods (default 5)
  --drop-every N              do not answer every Nth command
  --late-every N --late-us U  answer every Nth command U us late
  --corrupt-every N           corrupt every Nth measurement on the wire
  --stuck-position-after S    freeze the position reading after S s of plant time
  --nan-position-after S      saturated position code + sensor-fault flag after S s
  --bus-off-after S           stop answering after S s
  --amplifier-fault-after S   set the amplifier fault flag after S s

Timing: one plant period per received command (lockstep); without commands the
rig free-runs at the loop rate with the last command held, and its watchdog
ramps to the safe voltage after N periods. A peer that closes or resets the
connection while the output is enabled is a dead link: the watchdog path runs
(output ramped to the safe voltage, fault 4 printed on stderr) before the
connection's counters are printed. Prints `listening HOST:PORT` or
`pty PATH` first, then one JSON line of counters per closed connection.
";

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

fn usage(msg: &str) -> ! {
    eprintln!("piezo-rig-emu: {msg}\n(try --help)");
    std::process::exit(2)
}

fn value<T: std::str::FromStr>(args: &mut impl Iterator<Item = String>, name: &str) -> T {
    let Some(v) = args.next() else { usage(&format!("{name} needs a value")) };
    v.parse().unwrap_or_else(|_| usage(&format!("bad value `{v}` for {name}")))
}

fn main() {
    let mut args = std::env::args().skip(1);
    let mut config_path: Option<String> = None;
    let mut scenario: Option<String> = None;
    let mut listen: Option<String> = None;
    let mut pty = false;
    let mut once = false;
    let mut protocol = Protocol::Slcan;
    let mut node = 1u8;
    let mut watchdog = piezo_hw::protocol::COMMAND_WATCHDOG_PERIODS;
    let mut f = FaultPlan::default();
    while let Some(a) = args.next() {
        match a.as_str() {
            "-h" | "--help" => {
                print!("{HELP}");
                return;
            }
            "--config" => config_path = Some(value(&mut args, &a)),
            "--scenario" => scenario = Some(value(&mut args, &a)),
            "--listen" => listen = Some(value(&mut args, &a)),
            "--pty" => pty = true,
            "--once" => once = true,
            "--protocol" => {
                let p: String = value(&mut args, &a);
                protocol = Protocol::parse(&p).unwrap_or_else(|| usage("--protocol must be slcan or serial"));
            }
            "--node" => node = value(&mut args, &a),
            "--watchdog" => watchdog = value(&mut args, &a),
            "--drop-every" => f.drop_every = Some(value(&mut args, &a)),
            "--late-every" => f.late_every = Some(value(&mut args, &a)),
            "--late-us" => f.late_us = value(&mut args, &a),
            "--corrupt-every" => f.corrupt_every = Some(value(&mut args, &a)),
            "--stuck-position-after" => f.stuck_position_after_s = Some(value(&mut args, &a)),
            "--nan-position-after" => f.nan_position_after_s = Some(value(&mut args, &a)),
            "--bus-off-after" => f.bus_off_after_s = Some(value(&mut args, &a)),
            "--amplifier-fault-after" => f.amplifier_fault_after_s = Some(value(&mut args, &a)),
            other => usage(&format!("unknown argument `{other}`")),
        }
    }
    let text = match &config_path {
        Some(p) => std::fs::read_to_string(p).unwrap_or_else(|e| usage(&format!("cannot read {p}: {e}"))),
        None => piezo_core::config::DEFAULT_CONFIG_TOML.to_string(),
    };
    let config =
        piezo_core::config::Config::from_toml_str(&text).unwrap_or_else(|e| usage(&format!("bad configuration: {e}")));
    let mut opts = EmuOptions::new(config);
    if let Some(name) = &scenario {
        let s = opts.config.scenario(name).unwrap_or_else(|e| usage(&e.to_string())).scenario();
        opts.external_force = s.external_force;
        opts.seed = s.seed;
    }
    opts.protocol = protocol;
    opts.node = node;
    opts.faults = f;
    opts.watchdog_periods = watchdog;
    if pty {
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
    let Some(addr) = listen else { usage("--listen HOST:PORT or --pty is required") };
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
