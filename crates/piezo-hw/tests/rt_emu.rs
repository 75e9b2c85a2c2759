//! End to end: `piezo-rt` in closed loop with `piezo-rig-emu` over loopback
//! TCP (SLCAN and serial framing) and a pseudo-terminal, with injected
//! faults, the exit codes, the accounting and the MCAP log read back.
//!
//! The loops run at 1 kHz (a config derived from the default one: filters
//! below Nyquist, simulator sub-steps scaled) and one at a time.
#![allow(clippy::unwrap_used, clippy::panic, clippy::expect_used)]

use piezo_hw::mcaplog::{read_log, FLAG_FRESH};
use serde_json::Value;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

const EMU: &str = env!("CARGO_BIN_EXE_piezo-rig-emu");
const RT: &str = env!("CARGO_BIN_EXE_piezo-rt");

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("piezo-rt-test-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// The default config at 1 kHz.
fn config_1khz() -> PathBuf {
    config_at(1000.0)
}

/// The limits of the tests that are not about them, in periods: the stale limit
/// (`limits.stale_after_periods`), `piezo-rt --dead-after` and the emulator's
/// `--watchdog`. A fresh, loaded 2-core CI machine holds a process (even a
/// SCHED_FIFO one) off the CPU for tens of ms now and then; these tests assert
/// counts and orderings, and such a stall must not end them. The tests of the
/// stale fault, the dead link and the watchdog set their limits themselves
/// ([`config_strict`], `--dead-after 10`, `--watchdog N`).
const WIDE_PERIODS: u32 = 1000;
/// [`WIDE_PERIODS`] as an argument.
const WIDE: &str = "1000";

/// The default config at `hz` (<= 2 kHz), without `[pid]` and `[learning]`: filters at most 0.3 x rate, sub-step
/// kept at 12.5 us, the stale limit widened to [`WIDE_PERIODS`].
fn config_at(hz: f64) -> PathBuf {
    config_with(hz, WIDE_PERIODS, "")
}

/// The 1 kHz config with the stale limit at [`STALE`] periods.
fn config_strict() -> PathBuf {
    config_with(1000.0, STALE, "_strict")
}

fn config_with(hz: f64, stale: u32, tag: &str) -> PathBuf {
    let mut out = String::new();
    // Without the 10 kHz baselines (`[pid]`, `[learning]` and their scenarios): their
    // gains hold at that rate only.
    let mut skipping = false;
    for line in piezo_core::config::DEFAULT_CONFIG_TOML.lines() {
        if let Some(table) = line.strip_prefix('[').and_then(|l| l.split(']').next()) {
            let top = table.split('.').next().unwrap_or("");
            skipping = top == "pid"
                || top == "learning"
                || table == "scenario.e3_learned"
                || table == "scenario.e3_pid_baseline";
        }
        if skipping {
            continue;
        }
        let key = line.split('=').next().unwrap_or("").trim();
        let l = match key {
            "sample_time_s" => format!("sample_time_s = {:e}", 1.0 / hz),
            k if k.ends_with("_cutoff_hz") => {
                // Every filter below Nyquist: at most 0.3 x rate.
                let v: f64 = line
                    .split('=')
                    .nth(1)
                    .and_then(|r| r.split('#').next())
                    .and_then(|r| r.trim().parse().ok())
                    .unwrap_or(f64::INFINITY);
                format!("{k} = {:.1}", v.min(0.3 * hz))
            }
            "substeps" => format!("substeps = {}", (80_000.0 / hz) as u32),
            "stale_after_periods" => format!("stale_after_periods = {stale}"),
            _ => line.to_string(),
        };
        out.push_str(&l);
        out.push('\n');
    }
    let p = tmp(&format!("pst150_{hz}hz{tag}.toml"));
    write_atomically(&p, &out);
    p
}

/// Write `text` to `p` so that a concurrent reader sees the old or the new file, never a partial one.
fn write_atomically(p: &std::path::Path, text: &str) {
    static N: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let t = p.with_extension(format!("tmp{n}"));
    std::fs::write(&t, text).unwrap();
    std::fs::rename(&t, p).unwrap();
}

struct Emu {
    child: Child,
    out: BufReader<std::process::ChildStdout>,
    /// `piezo-rt --link` to it.
    link: String,
}

/// `args` with the emulator's command watchdog widened to [`WIDE`] periods
/// unless they set it (the documented 5 periods are 5 ms at 1 kHz, less than
/// a stall of a loaded machine); the tests of the watchdog set it.
fn wide_watchdog<'a>(args: &[&'a str]) -> Vec<&'a str> {
    let mut a = args.to_vec();
    if !a.contains(&"--watchdog") {
        a.extend(["--watchdog", WIDE]);
    }
    a
}

/// An emulator on TCP with the 1 kHz config and `args` (watchdog widened).
fn emu(args: &[&str]) -> Emu {
    spawn_emu_with(&config_1khz(), &wide_watchdog(args), Stdio::inherit())
}

/// An emulator on TCP with the 1 kHz config and exactly `args`.
fn spawn_emu(args: &[&str], stderr: Stdio) -> Emu {
    spawn_emu_with(&config_1khz(), args, stderr)
}

/// An emulator with `cfg` and exactly `args`, on loopback TCP (`addr`: `HOST:PORT`)
/// or, with `--pty` in `args`, on a pseudo-terminal (`addr`: its path).
fn spawn_emu_with(cfg: &std::path::Path, args: &[&str], stderr: Stdio) -> Emu {
    let pty = args.contains(&"--pty");
    let mut cmd = Command::new(EMU);
    if !pty {
        cmd.args(["--listen", "127.0.0.1:0", "--once"]);
    }
    let mut child = cmd.arg("--config").arg(cfg).args(args).stdout(Stdio::piped()).stderr(stderr).spawn().unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let prefix = if pty { "pty " } else { "listening " };
    let addr = line.trim().strip_prefix(prefix).unwrap().to_string();
    let link = if pty { format!("pty:{addr}") } else { format!("tcp://{addr}") };
    Emu { child, out, link }
}

impl Emu {
    /// Kill and reap the emulator (its counters not wanted).
    fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }

    fn stats(mut self) -> Value {
        let mut rest = String::new();
        self.out.read_to_string(&mut rest).unwrap();
        let _ = self.child.wait();
        let line = rest.lines().last().unwrap_or("{}");
        let v: Value = serde_json::from_str(line).unwrap();
        v.get("stats").cloned().unwrap_or(v)
    }

    /// The counters line and the emulator's stderr (spawned with a piped
    /// stderr), waiting at most `limit` for it to exit (killed and reaped
    /// otherwise, then panics).
    fn stats_within(self, limit: Duration) -> (Value, String) {
        let Emu { mut child, mut out, .. } = self;
        let err = child.stderr.take();
        let (tx, rx) = std::sync::mpsc::channel();
        let reader = std::thread::spawn(move || {
            let mut rest = String::new();
            let _ = out.read_to_string(&mut rest);
            let mut e = String::new();
            if let Some(mut err) = err {
                let _ = err.read_to_string(&mut e);
            }
            let _ = tx.send((rest, e));
        });
        let Ok((rest, stderr)) = rx.recv_timeout(limit) else {
            let _ = child.kill();
            let _ = child.wait();
            let _ = reader.join();
            panic!("piezo-rig-emu did not exit within {limit:?}");
        };
        let _ = child.wait();
        let _ = reader.join();
        let line = rest.lines().last().unwrap_or("{}");
        let v: Value = serde_json::from_str(line).unwrap();
        (v.get("stats").cloned().unwrap_or(v), stderr)
    }
}

/// A child process that is killed (SIGKILL, also when stopped) and reaped
/// when dropped, so that a failing test leaves no process behind.
struct Reap(Option<Child>);

impl Reap {
    fn pid(&self) -> i32 {
        self.0.as_ref().unwrap().id() as i32
    }

    fn signal(&self, sig: i32) {
        // SAFETY: kill(2) on the PID of a child we own and have not reaped.
        let r = unsafe { libc::kill(self.pid(), sig) };
        assert_eq!(r, 0, "kill({}, {sig}): {}", self.pid(), std::io::Error::last_os_error());
    }

    fn take(mut self) -> Child {
        self.0.take().unwrap()
    }
}

impl Drop for Reap {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Held open-loop voltage of the `hold_100v` scenario, V.
const HOLD_V: f64 = 100.0;

/// The 1 kHz config plus an open-loop scenario that ramps the output to
/// [`HOLD_V`] in 40 ms and holds it there (far from the safe voltage, 0 V).
fn config_hold() -> PathBuf {
    let mut text = std::fs::read_to_string(config_1khz()).unwrap();
    text.push_str(
        "\n[scenario.hold_100v]\nmode = \"open_loop\"\nduration_s = 1.0\nmetric_from_s = 0.02\n\
         reference = { kind = \"trapezoid\", low = 0.0, high = 100.0, delay_s = 0.01, rise_s = 0.04, \
         hold_s = 1000.0, fall_s = 0.04, period_s = 2000.0 }\n",
    );
    let p = tmp("pst150_hold.toml");
    write_atomically(&p, &text);
    p
}

/// `piezo-rt` on the emulator `e`, open loop at [`HOLD_V`], logging to `log`.
fn spawn_rt(e: &Emu, duration_s: &str, log: &std::path::Path) -> Reap {
    let args = ["--duration", duration_s, "--log", log.to_str().unwrap(), "--scenario", "hold_100v"];
    Reap(Some(rt_command(&config_hold(), &e.link, &args)))
}

fn f(v: &Value, k: &str) -> f64 {
    v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"))
}

struct RtResult {
    code: i32,
    stdout: String,
    stderr: String,
    summary: Value,
}

fn wait_output(mut child: Child, limit: Duration) -> RtResult {
    let t0 = Instant::now();
    loop {
        if let Some(_st) = child.try_wait().unwrap() {
            break;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("piezo-rt did not finish in {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let o = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    let summary = stdout
        .lines()
        .find_map(|l| l.strip_prefix("piezo-rt summary "))
        .map(|j| serde_json::from_str(j).unwrap())
        .unwrap_or(Value::Null);
    RtResult {
        code: o.status.code().unwrap_or(-1),
        stdout,
        stderr: String::from_utf8_lossy(&o.stderr).into_owned(),
        summary,
    }
}

/// The dead-link limit for the tests not about it: [`WIDE`] periods (a loaded
/// machine holds the emulator off the CPU for more than the default 10). The
/// tests of the dead link pass `--dead-after 10` (the default) themselves.
fn dead_after(args: &[&str]) -> &'static [&'static str] {
    if args.contains(&"--dead-after") {
        &[]
    } else {
        &["--dead-after", WIDE]
    }
}

/// `piezo-rt --config cfg --link link args` (the dead-link limit widened unless
/// `args` set it), stdout and stderr piped.
fn rt_command(cfg: &std::path::Path, link: &str, args: &[&str]) -> Child {
    Command::new(RT)
        .arg("--config")
        .arg(cfg)
        .args(["--link", link])
        .args(args)
        .args(dead_after(args))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// [`rt_command`] run to its end (at most 60 s).
fn run_rt(cfg: &std::path::Path, link: &str, args: &[&str]) -> RtResult {
    wait_output(rt_command(cfg, link, args), Duration::from_secs(60))
}

/// [`run_rt`] with the 1 kHz config.
fn rt(link: &str, extra: &[&str]) -> RtResult {
    run_rt(&config_1khz(), link, extra)
}

fn u(v: &Value, k: &str) -> u64 {
    v[k].as_u64().unwrap_or_else(|| panic!("no {k} in {v}"))
}

/// Periods strictly increasing, each sample at its period's scheduled time.
fn in_order(samples: &[piezo_hw::mcaplog::Sample]) {
    for w in samples.windows(2) {
        assert!(w[1].period > w[0].period, "periods in order: {} then {}", w[0].period, w[1].period);
    }
    for smp in samples {
        assert!((smp.t_s - f64::from(smp.period) * 1e-3).abs() < 1e-9, "t_s is the scheduled time");
    }
}

fn accounted(s: &Value) {
    assert_eq!(
        u(s, "commands_sent"),
        u(s, "measurements_received") + u(s, "measurements_missing"),
        "every command is answered or counted missing: {s}"
    );
}

/// The longest run of periods without a fresh measurement (missing, late or
/// skipped: the periods the loop held its command through).
fn longest_lost_run(samples: &[piezo_hw::mcaplog::Sample]) -> u32 {
    let (mut run, mut longest) = (0u32, 0u32);
    let mut prev: Option<u32> = None;
    for s in samples {
        run += prev.map_or(0, |p| s.period.saturating_sub(p + 1));
        longest = longest.max(run);
        run = if s.flags & FLAG_FRESH != 0 { 0 } else { run + 1 };
        longest = longest.max(run);
        prev = Some(s.period);
    }
    longest
}

/// The steepest slope of e3's reference (24 um at 5 Hz), m per period at 1 kHz.
const E3_SLOPE_M_PER_PERIOD: f64 = 2.0 * std::f64::consts::PI * 5.0 * 24e-6 * 1e-3;

/// e3's tracking through lost periods: the loop holds its command through them (it
/// winds nothing up), so the error grows by at most the reference's motion over the
/// longest run of them, and the loop recovers from it (50 % margin for the
/// recovery), on top of the 1 kHz loop's own ~2.4 um max.
fn assert_tracks_through_lost_periods(s: &Value, samples: &[piezo_hw::mcaplog::Sample]) {
    let rms = s["rms_error"].as_f64().unwrap();
    let max = s["max_error"].as_f64().unwrap();
    let run = longest_lost_run(samples);
    let bound = 3e-6 + 1.5 * E3_SLOPE_M_PER_PERIOD * f64::from(run + 1);
    assert!(rms < 3e-6 && max < bound, "rms {rms:e} max {max:e}, bound {bound:e} (longest lost run {run})");
}

#[test]
fn e3_closed_loop_over_tcp_slcan_with_log() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let e = emu(&[]);
    let log = tmp("e3.mcap");
    // This test is about the loop and its log: the limits widened (the stale
    // fault, the dead link and the watchdog have their own tests).
    let r = rt(&e.link, &["--duration", "2", "--log", log.to_str().unwrap()]);
    let es = e.stats();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let s = &r.summary;
    accounted(s);
    assert_eq!(u(&es, "commands"), u(s, "commands_sent"), "{es}");
    assert_eq!(u(&es, "measurements"), u(s, "measurements_received") + u(s, "measurements_missing"));
    assert!(u(s, "periods") >= 2000);
    let c = read_log(&log).unwrap();
    assert!(!c.truncated);
    assert_eq!(c.samples.len() as u64 + u(s, "skipped_periods"), u(s, "periods"));
    in_order(&c.samples);
    // Tracking: the 1 kHz simulation of e3 reaches ~0.7 um rms, 2.4 um max. A period
    // that is late on this shared machine is counted, held, never used as fresh.
    assert_tracks_through_lost_periods(s, &c.samples);
    let fresh = c.samples.iter().filter(|s| s.flags & FLAG_FRESH != 0).count() as u64;
    assert!(fresh + 2 >= u(s, "measurements_received"));
    assert_eq!(c.meta.len(), 1);
    let meta: Value = serde_json::from_str(&c.meta[0]).unwrap();
    assert!(meta["config_toml"].as_str().unwrap().contains("[scenario.e3_closed_loop_compensated]"));
    assert_eq!(meta["rate_hz"].as_f64(), Some(1000.0));
    assert_eq!(meta["kernel_isa"].as_str(), Some(piezo_core::isa::Isa::detected().name()), "{meta}");
    // Classic CAN has no room for the rig's seq: not asked for, not granted.
    assert_eq!(meta["rig_seq_counts_periods"], Value::Bool(false), "{meta}");
    assert!(c.events.iter().any(|e| e.contains("\"stop_requested\"")));
    assert!(c.events.iter().any(|e| e.contains("\"stopped\"")));
    let last = c.samples.last().unwrap();
    assert_eq!(last.command_v, 0.0);
    assert_eq!(last.state, 2);
    // At 1 kHz the JSON channel carries every sample (decimation 1).
    assert_eq!(c.sample_json.len(), c.samples.len(), "1 kHz JSON channel");
    let j: Value = serde_json::from_str(&c.sample_json[100]).unwrap();
    assert!(j["position_m"].is_number());
}

#[test]
fn a_stalled_rig_costs_its_periods_and_winds_nothing_up() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The rig stopped (SIGSTOP) for 8 ms, 6 times during e3: its answers come late or
    // not at all, the loop holds its command through those periods. (Stepping the
    // kernel on the held measurement instead wound the observer and the law up:
    // 23 um after 6 ms stalls, a following-error fault after 12 ms ones.)
    let (e, child, log) = running("e3_rig_stall.mcap", &["--duration", "2"], 300);
    let pid = e.child.id() as i32;
    // SAFETY: kill(2) on the PID of a child we own and have not reaped.
    let kill = |sig| assert_eq!(unsafe { libc::kill(pid, sig) }, 0, "kill({pid}, {sig})");
    for _ in 0..6 {
        kill(libc::SIGSTOP);
        std::thread::sleep(Duration::from_millis(8));
        kill(libc::SIGCONT);
        std::thread::sleep(Duration::from_millis(200));
    }
    let r = wait_output(child, Duration::from_secs(60));
    let es = e.stats();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let s = &r.summary;
    accounted(s);
    assert_eq!(u(&es, "commands"), u(s, "commands_sent"), "{es}");
    let c = read_log(&log).unwrap();
    let run = longest_lost_run(&c.samples);
    assert!(run >= 5, "an 8 ms stall of the rig loses at least 5 periods: longest run {run}");
    // Lost as missing answers, or skipped if this loaded machine held the loop off too.
    assert!(u(s, "measurements_missing") + u(s, "skipped_periods") >= 6 * 5, "{s}");
    // Every lost period held the command it followed.
    for w in c.samples.windows(2) {
        if w[1].flags & FLAG_FRESH == 0 && w[1].state == 0 && w[0].state == 0 {
            assert_eq!(w[1].command_v, w[0].command_v, "period {} held", w[1].period);
        }
    }
    assert_tracks_through_lost_periods(s, &c.samples);
}

#[test]
fn serial_framing_with_dropped_and_corrupted_measurements() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let e = emu(&["--protocol", "serial", "--drop-every", "50", "--corrupt-every", "77"]);
    let log = tmp("serial_dropped.mcap");
    let r = rt(&e.link, &["--protocol", "serial", "--duration", "1", "--log", log.to_str().unwrap()]);
    let es = e.stats();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let s = &r.summary;
    accounted(s);
    // The serial framing carries the rig's seq: granted as its period counter
    // (RIG_PERIOD_SEQ) and logged with each fresh sample. Between two fresh samples
    // the rig ran one period per command (a dropped or corrupted answer's too) and
    // its own periods besides, never fewer; those add up to at most its free periods.
    let c = read_log(&log).unwrap();
    let meta: Value = serde_json::from_str(&c.meta[0]).unwrap();
    assert_eq!(meta["rig_seq_counts_periods"], Value::Bool(true), "{meta}");
    let fresh: Vec<_> = c.samples.iter().filter(|s| s.flags & FLAG_FRESH != 0).collect();
    let mut own = 0u64;
    for w in fresh.windows(2) {
        let d_rig = w[1].rig_seq.wrapping_sub(w[0].rig_seq);
        let d_cmd = w[1].cmd_seq.wrapping_sub(w[0].cmd_seq);
        assert!(d_rig >= d_cmd, "periods {} -> {}: rig seq +{d_rig}, commands +{d_cmd}", w[0].period, w[1].period);
        own += u64::from(d_rig - d_cmd);
    }
    assert!(own <= u(&es, "free_periods"), "{own} own periods between fresh samples, {es}");
    assert!(u(&es, "dropped") >= 15 && u(&es, "corrupted") >= 10, "{es}");
    // Every dropped or corrupted answer is a missing measurement, except for
    // answers to commands sent after the last counted period (the stop).
    let after_last = u(s, "commands_sent").saturating_sub(u(s, "periods"));
    assert!(u(s, "measurements_missing") + after_last >= u(&es, "dropped") + u(&es, "corrupted"), "{s} vs {es}");
}

#[test]
fn late_measurements_are_discarded_and_counted() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The rig's command watchdog, the stale limit and the dead link are not what
    // this test is about: widened (a late answer plus a stall of a loaded machine).
    let e = emu(&["--late-every", "40", "--late-us", "1500"]);
    let r = rt(&e.link, &["--duration", "1"]);
    let es = e.stats();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let s = &r.summary;
    accounted(s);
    // Every 40th command the rig received was answered late (25 in a second
    // at 1 kHz; fewer when a loaded machine skipped periods of the target,
    // which sends no command in them): the target discards each.
    let late = u(&es, "late");
    assert!(late >= 5 && late + 1 >= u(&es, "commands") / 40, "{es}");
    assert!(u(s, "late_discarded") >= u(&es, "late") - 1, "{s} vs {es}");
    assert!(u(s, "measurements_missing") >= u(&es, "late"));
}

/// Run a fault case; returns the result and the log.
fn fault_case(emu_args: &[&str], expect_code: i32, expect_msg: &str) -> (RtResult, piezo_hw::mcaplog::LogContents) {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let e = emu(emu_args);
    let name = format!("fault{}.mcap", emu_args.join("_").replace('-', ""));
    let log = tmp(&name);
    // The bus-off test keeps the default 10 periods of missing measurements
    // (the dead link it tests); the others widen it, so that a target or rig
    // held off the CPU for a few periods on a loaded machine does not end their
    // run for another reason first (the lost heartbeat's measurements go on:
    // its dead link is the heartbeat's timeout).
    let dead_after = if emu_args.contains(&"--bus-off-after") { "10" } else { WIDE };
    let r = rt(&e.link, &["--duration", "2", "--log", log.to_str().unwrap(), "--dead-after", dead_after]);
    let _ = e.stats();
    assert_eq!(r.code, expect_code, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains(expect_msg), "stderr: {}", r.stderr);
    assert!(!r.stderr.contains("panicked"));
    accounted(&r.summary);
    let c = read_log(&log).unwrap();
    assert!(c.events.iter().any(|e| e.contains("\"kind\":\"fault\"")), "{:?}", c.events);
    // Within one period: the sample of the fault period already carries the
    // safe voltage, and so does every later one.
    let k = r.summary["fault_period"].as_u64().unwrap() as u32;
    assert_eq!(r.summary["command_after_fault_v"].as_f64(), Some(0.0));
    let first = c.samples.iter().position(|s| s.state == 3).unwrap();
    assert_eq!(c.samples[first].period, k);
    assert!(c.samples[first..].iter().all(|s| s.command_v == 0.0 && s.state == 3));
    (r, c)
}

#[test]
fn nan_position_faults_to_safe_state() {
    let (_, c) = fault_case(&["--nan-position-after", "0.3"], 4, "non_finite_measurement");
    assert!(c.events.iter().any(|e| e.contains("position measurement is not finite")));
}

#[test]
fn amplifier_fault_is_reported_by_name() {
    let (_, c) = fault_case(&["--amplifier-fault-after", "0.3"], 4, "amplifier fault");
    assert!(c.events.iter().any(|e| e.contains("rig_fault")));
}

#[test]
fn stuck_position_trips_the_following_error() {
    let (_, c) = fault_case(&["--stuck-position-after", "0.3"], 4, "position sensor stuck");
    assert!(c.events.iter().any(|e| e.contains("sensor_stuck")));
}

#[test]
fn bus_off_is_a_dead_link() {
    let (r, c) = fault_case(&["--bus-off-after", "0.3"], 5, "dead link");
    assert!(r.stderr.contains("dead link"));
    assert!(c.events.iter().any(|e| e.contains("link_dead")));
}

#[test]
fn a_lost_rig_heartbeat_is_a_dead_link() {
    // The measurements go on; only the heartbeat stops (docs/protocol.md,
    // "Heartbeat and watchdog": none for 350 ms is a lost peer).
    let (r, c) = fault_case(&["--heartbeat-lost-after", "0.3"], 5, "dead link");
    assert!(r.stderr.contains("no heartbeat from the rig"), "{}", r.stderr);
    assert!(c.events.iter().any(|e| e.contains("link_dead")));
}

#[test]
fn refuses_a_loop_the_link_cannot_carry() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The default config is a 10 kHz loop: too much for classic CAN at 1 Mbit/s.
    let child = Command::new(RT)
        .args(["--link", "tcp://127.0.0.1:9", "--protocol", "slcan"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let r = wait_output(child, Duration::from_secs(10));
    assert_eq!(r.code, 3, "{}", r.stderr);
    assert!(r.stderr.contains("bus load") && r.stderr.contains("exceeds the limit"), "{}", r.stderr);
}

#[test]
fn bad_config_and_usage_exit_2() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let bad = tmp("bad.toml");
    std::fs::write(&bad, "[plant]\nmass_kg = -1\n").unwrap();
    for args in [
        vec!["--link", "tcp://127.0.0.1:9", "--config", bad.to_str().unwrap()],
        vec!["--link", "nowhere"],
        vec!["--link", "tcp://127.0.0.1:9", "--scenario", "nope"],
        vec!["--bogus"],
    ] {
        let child = Command::new(RT).args(&args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
        let r = wait_output(child, Duration::from_secs(10));
        assert_eq!(r.code, 2, "{args:?}: {}", r.stderr);
    }
    let h = Command::new(RT).arg("--help").output().unwrap();
    let h = String::from_utf8_lossy(&h.stdout);
    for code in ["0  clean stop", "3  bus load", "4  kernel fault", "5  dead link"] {
        assert!(h.contains(code), "{h}");
    }
}

#[test]
fn no_rig_is_a_dead_link() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let (done, wait) = std::sync::mpsc::channel::<()>();
    let t = std::thread::spawn(move || {
        // Accept and say nothing, until piezo-rt has given up (however late a
        // loaded machine starts it).
        let s = l.accept().unwrap();
        let _ = wait.recv_timeout(Duration::from_secs(60));
        drop(s);
    });
    let r = rt(&format!("tcp://{addr}"), &["--duration", "1", "--dead-after", "10"]);
    drop(done);
    assert_eq!(r.code, 5, "{}", r.stderr);
    assert!(r.stderr.contains("HelloAck"), "{}", r.stderr);
    t.join().unwrap();
}

#[test]
fn sigterm_ramps_to_safe_and_exits_0() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Open loop: the ramp does not depend on the position gains.
    let (e, child, log) = running("sigterm.mcap", &["--duration", "30", "--scenario", "e1_observer_trapezoid"], 500);
    // SAFETY: kill on a child we own.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let r = wait_output(child, Duration::from_secs(10));
    let _ = e.stats();
    assert_eq!(r.code, 0, "{}", r.stderr);
    accounted(&r.summary);
    let c = read_log(&log).unwrap();
    assert!(c.events.iter().any(|e| e.contains("\"signal\":true")));
    let last = c.samples.last().unwrap();
    assert_eq!((last.command_v, last.state), (0.0, 2));
    // The ramp respects the slew limit (1e4 V/s = 10 V per period at 1 kHz):
    // between two logged samples, 10 V per period between them (the kernel
    // steps once per period it runs; a loaded machine's skipped periods and
    // samples the logger dropped, counted in `log_dropped`, leave gaps).
    for w in c.samples.windows(2) {
        let periods = f64::from(w[1].period - w[0].period);
        let step = (w[1].command_v - w[0].command_v).abs();
        assert!(
            step <= 10.0 * periods + 1e-9,
            "{step} V from period {} to {} ({} V to {} V), log_dropped {}",
            w[0].period,
            w[1].period,
            w[0].command_v,
            w[1].command_v,
            r.summary["log_dropped"]
        );
    }
}

/// `piezo-rt` (1 kHz config, `args`, logging to `log_name`) on an emulator (the
/// limits widened), returned once at least `n` samples are in the log: the
/// loop under way (its signal handlers installed), however late a loaded
/// machine started it, not after a fixed sleep. (After 30 s without them it
/// is returned anyway, and the test's assertions tell.)
fn running(log_name: &str, args: &[&str], n: usize) -> (Emu, Child, PathBuf) {
    let e = emu(&[]);
    let log = tmp(log_name);
    let child = rt_command(&config_1khz(), &e.link, &[&["--log", log.to_str().unwrap()], args].concat());
    wait_for_samples(&log, n);
    (e, child, log)
}

/// Wait (at most 30 s) until the log at `path` holds at least `n` samples; the count seen.
fn wait_for_samples(path: &std::path::Path, n: usize) -> usize {
    let t0 = Instant::now();
    loop {
        let seen = read_log(path).map_or(0, |c| c.samples.len());
        if seen >= n || t0.elapsed() > Duration::from_secs(30) {
            return seen;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn sigkill_keeps_the_log_up_to_the_last_chunk() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // Kill once 1 s of the run is in the log.
    let (e, mut child, log) = running("sigkill.mcap", &["--duration", "30"], 1000);
    let seen = read_log(&log).unwrap().samples.len();
    child.kill().unwrap();
    let _ = child.wait();
    let es = e.stats();
    let c = read_log(&log).unwrap();
    // The file is a complete MCAP file as of the last flush (no summary).
    assert!(!c.truncated, "a killed run's log is valid up to its last flush");
    assert_eq!(c.meta.len(), 1);
    // Nothing flushed is lost; the loss is bounded by what the rig was sent.
    assert!(c.samples.len() >= seen, "{} samples, {seen} seen before the kill", c.samples.len());
    assert!(u(&es, "commands") >= c.samples.len() as u64, "{es}");
    in_order(&c.samples);
}

#[test]
fn closed_loop_over_a_pty() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // 500 Hz: a pty adds a tty work-queue hop each way, which a loaded machine
    // now and then does not run for milliseconds: the limits widened, as in the
    // other tests that are not about them.
    let cfg = config_at(500.0);
    let e = spawn_emu_with(&cfg, &wide_watchdog(&["--pty"]), Stdio::inherit());
    let r = run_rt(&cfg, &e.link, &["--duration", "1"]);
    e.kill();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    accounted(&r.summary);
    // The loop tracks (rms far below the 24 um amplitude); how well it
    // tracks depends on this machine's scheduling of the pty hops, not asserted.
    let rms = r.summary["rms_error"].as_f64().unwrap();
    assert!(rms < 5e-6, "rms {rms:e}\n{}", r.stderr);
}

/// An emulator with a `wd`-period command watchdog (stderr piped) and
/// `piezo-rt` holding [`HOLD_V`] on it for `duration_s`, logging to `log_name`:
/// returned once the hold is well under way (300 samples in the log, the hold
/// from 50 ms on), however late a loaded machine started it.
fn holding_with_watchdog(wd: u64, duration_s: &str, log_name: &str) -> (Emu, Reap, PathBuf) {
    let e = spawn_emu(&["--watchdog", &wd.to_string()], Stdio::piped());
    let log = tmp(log_name);
    let rt = spawn_rt(&e, duration_s, &log);
    wait_for_samples(&log, 300);
    (e, rt, log)
}

/// The emulator's counters `es` (and stderr) say its watchdog fired (fault 4)
/// and ramped the output to the safe voltage (0 V) on the rig's own clock: at
/// least the watchdog's `wd` periods plus the ramp from 100 V at 10 V per period.
fn the_watchdog_ramped_to_safe(es: &Value, emu_err: &str, wd: u64) {
    eprintln!("emu stats: {es}\nemu stderr: {emu_err}");
    assert!(es["watchdog"].as_bool().unwrap(), "{es}\n{emu_err}");
    assert_eq!(u(es, "fault"), 4, "{es}");
    assert!(u(es, "free_periods") >= wd + 9, "{es}");
    assert!(f(es, "output_v").abs() < 0.01, "{es}");
    assert_eq!(f(es, "last_command_v"), 0.0, "{es}");
}

#[test]
fn sigstop_of_the_target_trips_the_rig_watchdog() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // A command watchdog of WD periods (100 ms at 1 kHz, more than a stall of a
    // loaded machine, which must not trip it before the stop); the target is
    // stopped for at least 5 times that. Stopped only once its loop runs (300
    // samples in the log): on a loaded machine the start alone can take longer
    // than a fixed sleep, and a target stopped before it enables the rig trips
    // no watchdog.
    const WD: u64 = 100;
    let (e, rt, log) = holding_with_watchdog(WD, "10", "sigstop.mcap");
    rt.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(5 * WD));
    rt.signal(libc::SIGCONT);
    // Resumed, the target finds the rig's WATCHDOG status and faults.
    let r = wait_output(rt.take(), Duration::from_secs(60));
    let (es, emu_err) = e.stats_within(Duration::from_secs(30));
    // While the target was stopped (on the rig's own clock).
    the_watchdog_ramped_to_safe(&es, &emu_err, WD);
    // It fired during the stop, not when the connection closed: every
    // command after it was held at the safe voltage, so the output was
    // already disabled at the close.
    assert!(!es["peer_lost"].as_bool().unwrap(), "{es}\n{emu_err}");
    assert_eq!(r.code, 4, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("watchdog"), "{}", r.stderr);
    accounted(&r.summary);
    // The output was held at 100 V up to the stop.
    let c = read_log(&log).unwrap();
    let k = r.summary["fault_period"].as_u64().unwrap() as u32;
    assert!(k > 100, "fault at period {k}");
    let before = c.samples.iter().rev().find(|s| s.period < k).unwrap();
    assert_eq!(before.command_v, HOLD_V);
}

#[test]
fn sigkill_of_the_target_puts_the_rig_in_its_safe_state() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // A WD-period watchdog (200 ms at 1 kHz), so that a stall of a loaded
    // machine does not trip it before the kill: what is tested is that the
    // lost peer (EOF / reset) itself runs the watchdog path.
    const WD: u64 = 200;
    let (e, rt, log) = holding_with_watchdog(WD, "30", "sigkill-safe.mcap");
    rt.signal(libc::SIGKILL);
    let mut child = rt.take();
    let st = child.wait().unwrap();
    assert_eq!(std::os::unix::process::ExitStatusExt::signal(&st), Some(libc::SIGKILL));
    let (es, emu_err) = e.stats_within(Duration::from_secs(30));
    assert!(es["peer_lost"].as_bool().unwrap(), "{es}\n{emu_err}");
    assert!(u(&es, "fault_reason") >= WD, "{es}");
    the_watchdog_ramped_to_safe(&es, &emu_err, WD);
    assert!(emu_err.contains("peer lost") && emu_err.contains("fault 4 watchdog"), "{emu_err}");
    // The output was held at 100 V when the target died (the log is flushed
    // every 100 ms: its last sample is from the hold).
    let c = read_log(&log).unwrap();
    assert!(c.samples.len() >= 300, "{} samples", c.samples.len());
    assert_eq!(c.samples.last().unwrap().command_v, HOLD_V);
}

// ---- Deadlines and fault injection (issue: the hardware path keeps its promises) ----

/// Stale limit of the test configs, periods.
const STALE: u32 = 5;

/// `piezo-rt` (`rt_args`, the 1 kHz config, logging) against an emulator
/// with `emu_args`: the result, the emulator's counters and the log.
fn case(
    emu_args: &[&str],
    rt_args: &[&str],
    cfg: &std::path::Path,
) -> (RtResult, Value, piezo_hw::mcaplog::LogContents) {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let e = emu(emu_args);
    let name = format!("case{}{}.mcap", emu_args.join("_"), rt_args.join("_")).replace(['-', '/', ':', '.'], "");
    let log = tmp(&name);
    let r = run_rt(cfg, &e.link, &[&["--log", log.to_str().unwrap()], rt_args].concat());
    let es = e.stats();
    assert!(!r.stderr.contains("panicked"), "{}", r.stderr);
    let c = if log.exists() { read_log(&log).unwrap() } else { piezo_hw::mcaplog::LogContents::default() };
    (r, es, c)
}

/// The sample of the fault's period carries the safe voltage, and every later one.
fn safe_in_the_fault_period(r: &RtResult, c: &piezo_hw::mcaplog::LogContents) -> u32 {
    let k = r.summary["fault_period"].as_u64().unwrap_or_else(|| panic!("no fault: {}", r.stdout)) as u32;
    assert_eq!(r.summary["command_after_fault_v"].as_f64(), Some(0.0));
    let first = c.samples.iter().position(|s| s.state == 3).unwrap();
    assert_eq!(c.samples[first].period, k, "the first faulted sample is the fault's period");
    assert!(c.samples[first..].iter().all(|s| s.command_v == 0.0 && s.state == 3));
    k
}

fn max_jitter_s(r: &RtResult) -> f64 {
    f(&r.summary["jitter_us"], "max") * 1e-6
}

#[test]
fn a_lost_frame_costs_one_period_and_never_trips_the_rig_watchdog() {
    // Every 10th answer lost.
    let (r, es, c) = case(&["--drop-every", "10"], &["--duration", "1"], &config_1khz());
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    let s = &r.summary;
    accounted(s);
    // One answer in 10 dropped (of the commands the loop sent: a loaded machine
    // may skip periods of its schedule).
    assert!(u(&es, "dropped") > 0 && u(&es, "dropped") + 1 >= u(&es, "commands") / 10, "{es}");
    // (The emulator's watchdog is widened: a stall of this loaded machine must
    // not trip it. That a lost frame leaves no gap in the commands, which is what
    // keeps the documented 5-period watchdog quiet, is asserted below.)
    assert!(!es["watchdog"].as_bool().unwrap(), "{es}");
    assert_eq!(u(&es, "commands"), u(s, "commands_sent"), "{es}");
    // Each lost answer is one missing period; the next period starts on
    // schedule (its command goes out at most half a period late: the rig's
    // watchdog sees no gap) and has its measurement.
    let missing: Vec<usize> =
        (0..c.samples.len()).filter(|&i| c.samples[i].flags & piezo_hw::mcaplog::FLAG_MISSING != 0).collect();
    assert!(missing.len() as u64 >= u(&es, "dropped").saturating_sub(2), "{} vs {es}", missing.len());
    let followed_by_fresh = missing
        .iter()
        .filter(|&&i| {
            c.samples.get(i + 1).is_some_and(|n| {
                n.period == c.samples[i].period + 1 && n.flags & FLAG_FRESH != 0 && n.jitter_us < 500.0
            })
        })
        .count();
    // A loaded machine adds late answers and stalls of its own; each lost frame that is
    // not followed by a fresh, on-time period must be one of those, counted.
    let stalls = c.samples.iter().filter(|n| n.jitter_us >= 500.0).count() as u64;
    let explained = u(s, "late_discarded") + u(s, "skipped_periods") + stalls + 2;
    assert!(
        (missing.len() - followed_by_fresh) as u64 <= explained,
        "{followed_by_fresh} of {} lost frames followed by a fresh period; late, skipped and stalled: {explained}",
        missing.len()
    );
    assert_eq!(s["fault_period"], Value::Null);
}

#[test]
fn late_answers_are_counted_late_never_fresh_and_go_stale_in_wall_time() {
    // Every answer 1.5 periods late: none may be used; the stale fault comes
    // after the documented number of periods of wall time (+ at most 1).
    let (r, _es, c) =
        case(&["--late-every", "1", "--late-us", "1500"], &["--duration", "1", "--dead-after", "10"], &config_strict());
    // The stale fault (5 periods), then the dead link (no measurement for more than 10).
    assert_eq!(r.code, 5, "{}\n{}", r.stdout, r.stderr);
    let faulted = c.samples.iter().find(|x| x.state == 3).unwrap();
    assert_eq!(faulted.fault_code, piezo_core::Fault::StaleMeasurement { periods: 0 }.code());
    let s = &r.summary;
    accounted(s);
    assert_eq!(u(s, "measurements_received"), 0, "a late answer is never fresh: {s}");
    assert!(c.samples.iter().all(|x| x.flags & FLAG_FRESH == 0));
    assert!(u(s, "late_discarded") >= 1, "{s}");
    safe_in_the_fault_period(&r, &c);
    // Periods 0..=k without a fresh measurement: STALE of them (that ran).
    let i_fault = c.samples.iter().position(|x| x.state == 3).unwrap();
    // (A period without a fresh measurement, the first one included, holds the
    // command and counts toward the limit: the fault is in the STALE-th.)
    assert_eq!(i_fault as u32 + 1, STALE, "stale fault in the {}-th period, limit {STALE}", i_fault + 1);
    let wall = f(s, "fault_wall_s");
    let periods = f64::from(c.samples[i_fault].period + 1);
    assert!(wall <= periods * 1e-3 + max_jitter_s(&r), "fault after {wall} s");
}

#[test]
fn a_silent_rig_goes_stale_after_the_documented_periods_in_wall_time() {
    let (r, _es, c) = case(&["--bus-off-after", "0.3"], &["--duration", "2", "--dead-after", "10"], &config_strict());
    let s = &r.summary;
    accounted(s);
    let k = safe_in_the_fault_period(&r, &c);
    // Stale fault first (5 periods), then the dead link (10): exit 5. A loaded
    // machine that holds the emulator off the CPU for 5 periods before it goes
    // silent makes the same stale fault earlier (what is asserted below holds
    // for it too); the run then ends with the fault (exit 4) unless the silence
    // comes within the hold.
    let silent_from = (0.3 * 1e3) as u32;
    let early = k + 10 < silent_from;
    assert!(r.code == 5 || (early && r.code == 4), "fault at {k}: {}\n{}", r.stdout, r.stderr);
    let i_fresh = c.samples.iter().rposition(|x| x.flags & FLAG_FRESH != 0 && x.period < k).unwrap();
    let i_fault = c.samples.iter().position(|x| x.period == k).unwrap();
    assert_eq!(c.samples[i_fault].fault_code, piezo_core::Fault::StaleMeasurement { periods: 0 }.code());
    // The fault in the STALE-th period after the last fresh measurement ...
    assert_eq!(i_fault - i_fresh, STALE as usize, "fault {k} after the last fresh {}", c.samples[i_fresh].period);
    // ... on the wall clock: STALE periods, plus the periods the loop itself skipped if
    // it was not scheduled (an overrun of the target, counted as such), plus jitter.
    let periods = f64::from(k - c.samples[i_fresh].period);
    let after = f(s, "fault_after_fresh_s");
    assert!(after <= periods * 1e-3 + max_jitter_s(&r), "{after} s after the last fresh measurement");
    // Never early: at least STALE periods of wall time after the start of the last
    // fresh period (which itself may have started late, by its logged jitter).
    let fresh_late_s = f64::from(c.samples[i_fresh].jitter_us) * 1e-6;
    assert!(after >= f64::from(STALE) * 1e-3 - fresh_late_s - 1e-6, "{after} s (last fresh {fresh_late_s} s late)");
}

#[test]
fn a_gauge_failed_low_faults_within_a_period_of_leaving_the_rail() {
    // Open loop (no following error to catch it): the gauge reads code 0 from
    // 5 ms of the rig's clock on; the command follows the trapezoid of
    // `hold_100v`, 100 V in 40 ms from 10 ms of the loop's clock (2.5 V per
    // period at 1 kHz, inside the 10 V per period slew limit).
    let cfg = config_hold();
    let (r, _es, c) = case(&["--position-zero-after", "0.005"], &["--duration", "1", "--scenario", "hold_100v"], &cfg);
    assert_eq!(r.code, 4, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("failed low"), "{}", r.stderr);
    accounted(&r.summary);
    let k = safe_in_the_fault_period(&r, &c);
    assert!(c.events.iter().any(|e| e.contains("sensor_failed_low")), "{:?}", c.events);
    let nominal = piezo_core::config::Config::from_toml_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap().nominal;
    let (t_n, k_n) = (nominal.transformer_ratio_n_per_v, nominal.stiffness_n_per_m);
    let fresh: Vec<_> = c.samples.iter().filter(|x| x.flags & FLAG_FRESH != 0).collect();
    let around = |p: u32| -> String {
        fresh
            .iter()
            .filter(|x| x.period + 8 >= p && x.period <= p + 2)
            .map(|x| {
                format!(
                    "\n  period {} position {:e} m voltage {:.4} V force {:.4} N",
                    x.period, x.position_m, x.voltage_v, x.force_n
                )
            })
            .collect()
    };
    // The rule, from what the loop measured: the fault comes with the first
    // fresh measurement at the rail whose drive (T_N v - F) has risen enough
    // over the least drive of the rail readings before it to lift the stack
    // FAILED_LOW_RISE_M off the rail (`failed_low_rise_m`), and never before.
    let mut least: Option<(f64, f64)> = None;
    let mut due = None;
    // The rail: code 0, the least reading of the gauge's range.
    let rail = fresh.iter().map(|x| x.position_m).fold(f64::INFINITY, f64::min);
    for x in &fresh {
        if x.position_m != rail {
            least = None;
            continue;
        }
        let m = (x.voltage_v, x.force_n);
        let lo = match least {
            Some(l) if t_n * l.0 - l.1 <= t_n * m.0 - m.1 => l,
            _ => m,
        };
        least = Some(lo);
        if piezo_hw::rt::failed_low_rise_m(t_n, k_n, lo, m) > piezo_hw::rt::FAILED_LOW_RISE_M {
            due = Some(x.period);
            break;
        }
    }
    let due = due.unwrap_or_else(|| panic!("the drive never rose 1 um above the rail:{}", around(k)));
    assert_eq!(k, due, "fault at {k}, due at the fresh measurement of period {due}:{}", around(due.max(k)));
    // And the physics: the rail reading starts before the ramp (unless a loaded
    // machine held the loop off before its first command: the rig's clock starts
    // at that command), so the stack left the rail by 1 um at about 3.8 V of
    // measured drive above the first rail reading (2 x 1 um x k_N / T_N, the 2
    // for the hysteresis). The measurement that shows it comes a period of ramp
    // (2.5 V) later at most, plus a period of ramp for each period without a
    // fresh measurement before it, plus a period of ramp if the rig's measured
    // voltage lagged its command by a period (a loaded emulator that took the
    // measurement before the command of the period). A CI run detected at
    // 7.55 V, the command of period 14, with a fresh measurement at period 13
    // that had not tripped (5.05 V there on an unloaded run).
    let first_rail = fresh.iter().find(|x| x.position_m == rail).unwrap();
    let v0 = first_rail.voltage_v;
    let rise_v = 2.0 * piezo_hw::rt::FAILED_LOW_RISE_M * k_n / t_n;
    let prev_fresh = fresh.iter().rev().find(|x| x.period < k).unwrap().period;
    let at = fresh.iter().find(|x| x.period == k).unwrap();
    assert!(
        at.voltage_v < v0 + rise_v + 2.5 * f64::from(1 + k - prev_fresh) + 0.5,
        "detected at {} V, {v0} V at the first rail reading (period {}), last fresh before at {prev_fresh}:{}",
        at.voltage_v,
        first_rail.period,
        around(k)
    );
}

#[test]
fn a_rig_in_its_safe_state_without_a_fault_code_is_a_fault() {
    let (r, _es, c) = case(&["--safe-state-after", "0.3"], &["--duration", "2"], &config_1khz());
    assert_eq!(r.code, 4, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("safe state without a fault code"), "{}", r.stderr);
    accounted(&r.summary);
    let k = safe_in_the_fault_period(&r, &c);
    let first_safe =
        c.samples.iter().find(|x| x.rig_status & piezo_hw::protocol::Status::SAFE_STATE != 0).unwrap().period;
    assert_eq!(k, first_safe, "the fault is in the period of the first SAFE_STATE answer");
}

#[test]
fn a_rig_heartbeat_in_state_3_without_a_fault_code_is_a_fault() {
    let (r, _es, c) = case(&["--heartbeat-safe-after", "0.3"], &["--duration", "2"], &config_1khz());
    assert_eq!(r.code, 4, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("heartbeat state 3"), "{}", r.stderr);
    accounted(&r.summary);
    let k = safe_in_the_fault_period(&r, &c);
    let ev: Value = c
        .events
        .iter()
        .map(|e| serde_json::from_str::<Value>(e).unwrap())
        .find(|e| e["kind"] == "rig_safe_state")
        .unwrap();
    assert_eq!(u(&ev, "period"), u64::from(k), "safe voltage in the period the heartbeat was seen");
    // Seen within a heartbeat period (100 ms) and a bit of the rig's time, plus
    // the periods a loaded machine lost (skipped by the loop, or without an
    // answer: the rig's clock did not run for them).
    let lost = u(&r.summary, "skipped_periods") + u(&r.summary, "measurements_missing");
    assert!(u64::from(k) <= 300 + 100 + 20 + lost, "fault at {k}, {lost} periods lost");
}

#[test]
fn the_end_of_the_run_at_the_reference_peak_is_a_clean_stop() {
    // The run ends on a reference held at 50 um (e3's sine replaced by a
    // trapezoid that rises from rest over 0.2 s and holds for 10 s), with the
    // following-error limit at 30 um: the stop ramps the drive to 0 V at the slew
    // limit while the reference stays, so it leaves the reference by about 50 um,
    // more than the limit, and that must not be a fault. A held reference makes
    // this hold on a loaded machine too: on e3's sine the reference fell with
    // the ramp, and periods the loop skipped (the reference moved on, the ramp
    // did not) brought the deviation down to 18 um in a CI run. The slew limit
    // is 1 V a period (1e3 V/s at 1 kHz; the trapezoid's rise needs about a
    // third of it), so that the ramp takes tens of periods: at 10 V a period it
    // took about seven, and a loaded machine's lost periods (the ramp went on,
    // the rig's clock did not) ended it with the stage only 20 um down.
    let text = std::fs::read_to_string(config_1khz()).unwrap();
    let sine = r#"reference = { kind = "sine", offset = 24.0e-6, amplitude = 24.0e-6, frequency_hz = 5.0 }"#;
    let held = r#"reference = { kind = "trapezoid", low = 0.0, high = 50.0e-6, delay_s = 0.05, rise_s = 0.2, hold_s = 10.0, fall_s = 0.2, period_s = 20.0 }"#;
    let slew = "slew_rate_v_per_s = 1.0e4";
    assert!(text.contains("following_error_max_m = 40.0e-6") && text.contains(sine) && text.contains(slew));
    let text = text
        .replace("following_error_max_m = 40.0e-6", "following_error_max_m = 30.0e-6")
        .replacen(sine, held, 1)
        .replacen(slew, "slew_rate_v_per_s = 1.0e3", 1);
    let cfg = tmp("stop_at_peak.toml");
    std::fs::write(&cfg, text).unwrap();
    let (r, _es, c) = case(&[], &["--duration", "1.25", "--scenario", "e3_closed_loop_compensated"], &cfg);
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    accounted(&r.summary);
    assert_eq!(r.summary["fault_period"], Value::Null);
    let last = c.samples.last().unwrap();
    assert_eq!((last.command_v, last.state), (0.0, 2));
    assert!(c.samples.iter().all(|x| x.state != 1 || (x.reference - 50e-6).abs() < 1e-12), "the stop is on the hold");
    let stopping: Vec<_> = c.samples.iter().filter(|x| x.state == 1 || x.state == 2).collect();
    let worst = stopping.iter().map(|x| (x.reference - x.position_m).abs()).fold(0.0, f64::max);
    eprintln!("the stop left the reference by up to {worst:e} m");
    assert!(worst > 30e-6, "the stop left the reference by {worst:e} m: the test must cover that");
}

#[test]
fn sigint_at_the_reference_peak_exits_0() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // 0.44 s of the run in the log (the peak at 0.45 s), then SIGINT (on a loaded
    // machine it may land later: a stop is a clean stop anywhere).
    let (e, child, log) = running("sigint-peak.mcap", &["--duration", "30"], 440);
    // SAFETY: kill on a child we own.
    unsafe {
        libc::kill(child.id() as i32, libc::SIGINT);
    }
    let r = wait_output(child, Duration::from_secs(20));
    let _ = e.stats();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    accounted(&r.summary);
    let c = read_log(&log).unwrap();
    assert!(c.events.iter().any(|e| e.contains("\"signal\":true")));
    assert_eq!(c.samples.last().unwrap().state, 2);
}

#[test]
fn a_lower_granted_rate_is_run_at_and_said() {
    // A configuration valid at 500 Hz, run asking for 1 kHz.
    let (r, es, c) = case(&["--max-rate-hz", "500"], &["--duration", "1", "--rate-hz", "1000"], &config_at(500.0));
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("granted 500 Hz instead of the 1000 Hz"), "{}", r.stderr);
    let s = &r.summary;
    accounted(s);
    assert_eq!(f(s, "rate_hz"), 500.0);
    assert_eq!(f(s, "requested_rate_hz"), 1000.0);
    // One command per 2 ms period for 1 s (and the stop ramp), and the rig ran at
    // 500 Hz (periods a loaded machine made the loop skip are counted in them).
    assert!((500..=510 + u(s, "skipped_periods")).contains(&u(s, "periods")), "{s}");
    let rig_periods = (u(&es, "commands") + u(&es, "free_periods")) as f64;
    assert!((f(&es, "plant_time_s") - rig_periods * 2e-3).abs() < 1e-6, "{es}");
    for smp in &c.samples {
        assert!((smp.t_s - f64::from(smp.period) * 2e-3).abs() < 1e-9);
    }
}

#[test]
fn a_granted_rate_the_loop_cannot_run_at_is_refused() {
    // At 100 Hz the 1 kHz filters (up to 300 Hz) are above Nyquist.
    let (r, _es, c) = case(&["--max-rate-hz", "100"], &["--duration", "1"], &config_1khz());
    assert_eq!(r.code, 2, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("refused: the rig granted 100 Hz"), "{}", r.stderr);
    assert_eq!(u(&r.summary, "commands_sent"), 0);
    assert!(c.samples.is_empty());
}

#[test]
fn accounting_holds_when_the_adapter_answers_bel() {
    // Not a dead-link test: the limits widened (the BEL itself ends the run).
    let (r, es, _c) = case(&["--adapter-error-after", "0.3"], &["--duration", "2"], &config_1khz());
    assert_eq!(r.code, 5, "{}\n{}", r.stdout, r.stderr);
    assert!(r.stderr.contains("BEL"), "{}", r.stderr);
    accounted(&r.summary);
    assert_eq!(u(&es, "commands"), u(&r.summary, "commands_sent"), "{es}");
}

#[test]
fn accounting_holds_when_the_rig_closes_the_link() {
    for proto in ["slcan", "serial"] {
        let (r, es, _c) = case(
            &["--close-after", "0.3", "--protocol", proto],
            &["--duration", "2", "--protocol", proto],
            &config_1khz(),
        );
        assert_eq!(r.code, 5, "{proto}: {}\n{}", r.stdout, r.stderr);
        // The close itself, or the silence before it (the rig ramps down first).
        assert!(["closed", "link failed", "dead link"].iter().any(|w| r.stderr.contains(w)), "{}", r.stderr);
        accounted(&r.summary);
        assert!(es["closed_by_rig"].as_bool().unwrap(), "{es}");
    }
}

#[test]
fn the_target_heartbeat_counts_bad_frames() {
    for proto in ["slcan", "serial"] {
        let (r, es, _c) = case(
            &["--corrupt-every", "20", "--protocol", proto],
            &["--duration", "1", "--protocol", proto],
            &config_1khz(),
        );
        assert_eq!(r.code, 0, "{proto}: {}\n{}", r.stdout, r.stderr);
        let corrupted = u(&es, "corrupted");
        // Every 20th answer (of the commands sent: a loaded machine may skip periods).
        assert!(corrupted >= 20 && corrupted + 1 >= u(&es, "commands") / 20, "{es}");
        // Every corrupted answer was received and failed to decode ...
        assert_eq!(u(&r.summary, "decode_errors"), corrupted, "{proto}: {} vs {es}", r.summary);
        // ... and the target's last heartbeat (sent at the end) says so.
        assert_eq!(u(&es, "peer_decode_errors"), corrupted, "{proto}: {es}");
    }
}

// ---- The timing contract: the emulated rig against the simulation of its delay ----

const E3: &str = "e3_closed_loop_compensated";

/// The repository's 1 kHz configuration (what the README's rig example runs),
/// its stale limit widened to [`WIDE_PERIODS`] (this is not the stale fault's test).
fn repo_config_1khz() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/pst150-1khz.toml");
    let text: String = std::fs::read_to_string(p)
        .unwrap()
        .lines()
        .map(|l| {
            if l.split('=').next().unwrap_or("").trim() == "stale_after_periods" {
                format!("stale_after_periods = {WIDE_PERIODS}\n")
            } else {
                format!("{l}\n")
            }
        })
        .collect();
    assert!(
        text.contains(&format!("stale_after_periods = {WIDE_PERIODS}")),
        "no stale_after_periods in the repo config"
    );
    let out = tmp("pst150-1khz-wide.toml");
    write_atomically(&out, &text);
    out
}

/// Periods left out after a period without a fresh measurement (the observer
/// takes ~10-20 periods to settle after a held measurement).
const SETTLE: usize = 20;

/// RMS of `reference - position` (the measured error, as the loop sees it) over
/// the fresh samples of the running loop from `from_s` on, leaving out
/// [`SETTLE`] periods after every period that had no fresh measurement or was
/// skipped: the loop while the link keeps the contract, not how often this
/// shared machine's scheduler breaks it (that is counted apart). With the count.
fn rms_in_contract(samples: &[piezo_hw::mcaplog::Sample], from_s: f64) -> (f64, usize) {
    let (mut e2, mut n) = (0.0, 0usize);
    let mut since_bad = 0usize;
    for (i, x) in samples.iter().enumerate() {
        let gap = i > 0 && x.period != samples[i - 1].period + 1;
        since_bad = if x.flags & FLAG_FRESH == 0 || gap { 0 } else { since_bad + 1 };
        if x.t_s >= from_s && x.state == 0 && since_bad > SETTLE {
            let e = x.reference - x.position_m;
            e2 += e * e;
            n += 1;
        }
    }
    ((e2 / n.max(1) as f64).sqrt(), n)
}

/// The same RMS of `piezo simulate`'s run (`scenario::run`, the simulated rig)
/// of `cfg` at `hz` with the timing contract's loop delay, over `[metric_from_s, until_s)`, and that `metric_from_s`.
fn simulated_rms(cfg: &std::path::Path, hz: f64, until_s: f64) -> (f64, f64) {
    let mut c = piezo_core::config::Config::from_toml_str(&std::fs::read_to_string(cfg).unwrap()).unwrap();
    c.loop_.delay_s = piezo_hw::protocol::contract_delay_s(hz);
    c.validate().unwrap();
    let sc = c.scenario(E3).unwrap().scenario();
    let mut sim = piezo_core::scenario::Simulation::new(c.rig_params(), c.kernel_params(), &sc).unwrap();
    let (mut e2, mut n) = (0.0, 0usize);
    let periods = (until_s * hz).round() as usize;
    sim.run(&sc.reference, periods, |r| {
        if r.time_s >= sc.metric_from_s {
            let e = r.reference - r.x_measured_m;
            e2 += e * e;
            n += 1;
        }
    })
    .unwrap();
    ((e2 / n as f64).sqrt(), sc.metric_from_s)
}

/// e3 over the emulated rig (keeping the timing contract on the wall clock) with
/// `cfg` and `emu_args` (the watchdog widened), for `duration_s`, against the
/// simulation of the contract's delay. The comparison needs a quarter second of
/// the loop in contract; a run in which a loaded machine broke the contract
/// more often than that is counted and run again, at most [`CONTRACT_ATTEMPTS`] times.
fn e3_against_simulation(cfg: &std::path::Path, hz: f64, emu_args: &[&str], proto: &str, duration_s: f64) {
    for attempt in 1..=CONTRACT_ATTEMPTS {
        let emu = spawn_emu_with(
            cfg,
            &wide_watchdog(&[&["--scenario", E3, "--protocol", proto], emu_args].concat()),
            Stdio::inherit(),
        );
        if e3_run_against_simulation(cfg, hz, proto, duration_s, emu, attempt == CONTRACT_ATTEMPTS) {
            return;
        }
        eprintln!("attempt {attempt}: too few periods in contract (a loaded machine): again");
    }
}

/// Runs of [`e3_against_simulation`] at the most.
const CONTRACT_ATTEMPTS: usize = 3;

/// One run of [`e3_against_simulation`] on `emu`; false if it had too few periods
/// in contract to compare (a failure if `last`).
fn e3_run_against_simulation(
    cfg: &std::path::Path,
    hz: f64,
    proto: &str,
    duration_s: f64,
    emu: Emu,
    last: bool,
) -> bool {
    let link = emu.link.clone();
    let link = link.as_str();
    let log = tmp(&format!("e3-contract-{proto}-{hz}.mcap"));
    // Not a dead-link test: the limit widened (a loaded machine can hold the
    // emulator off for more than the default 10 periods).
    let d = duration_s.to_string();
    let r =
        run_rt(cfg, link, &["--scenario", E3, "--protocol", proto, "--log", log.to_str().unwrap(), "--duration", &d]);
    emu.kill();
    assert_eq!(r.code, 0, "{}\n{}", r.stdout, r.stderr);
    accounted(&r.summary);
    // The kernel ran with the contract's delay (the configuration's, or raised
    // to it with a note).
    assert!((f(&r.summary, "loop_delay_s") - 0.75 / hz).abs() < 1e-12, "{}", r.summary);
    let configured = piezo_core::config::Config::from_toml_str(&std::fs::read_to_string(cfg).unwrap()).unwrap();
    let raised = configured.loop_.delay_s < 0.75 / hz - 1e-12;
    assert_eq!(r.stderr.contains("raised to"), raised, "{}", r.stderr);
    let c = read_log(&log).unwrap();
    let (sim, from) = simulated_rms(cfg, hz, duration_s);
    let (rms, n) = rms_in_contract(&c.samples, from);
    eprintln!(
        "e3 {proto} at {hz} Hz: {rms:.3e} m rms over {n} samples in contract, simulation {sim:.3e} m ({} missing, {} skipped)",
        u(&r.summary, "measurements_missing"),
        u(&r.summary, "skipped_periods")
    );
    // At least a quarter second of the loop in contract, more than one period of
    // e3's reference (under heavy load of this 2-core machine a pty misses up to
    // ~12 % of the periods, and each costs SETTLE more).
    let enough = n as f64 >= 0.25 * hz;
    if !enough && !last {
        return false;
    }
    assert!(enough, "{n} samples in contract of {} in each of {CONTRACT_ATTEMPTS} runs", c.samples.len());
    assert!(rms <= 2.0 * sim && rms >= 0.5 * sim, "e3 over the rig {rms:e} m rms, simulated {sim:e} m");
    true
}

#[test]
fn e3_over_tcp_under_the_timing_contract_agrees_with_the_simulation() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    e3_against_simulation(&repo_config_1khz(), 1000.0, &[], "slcan", 2.0);
}

#[test]
fn e3_over_a_pty_serial_under_the_timing_contract_agrees_with_the_simulation() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // 500 Hz and the limits widened: a pty adds a tty work-queue hop each way,
    // which this loaded 2-core machine now and then does not run for
    // milliseconds (the highest rate it holds is measured in docs/protocol.md).
    e3_against_simulation(&config_at(500.0), 500.0, &["--pty"], "serial", 3.0);
}

#[test]
fn e3_over_tcp_serial_at_2_khz_under_the_timing_contract_agrees_with_the_simulation() {
    let _g = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    // The highest rate this machine holds over the serial framing (docs/protocol.md, "Measured").
    // The limits widened: the periods lost to a loaded machine are left out of the
    // comparison, they must not end the run.
    e3_against_simulation(&config_at(2000.0), 2000.0, &[], "serial", 2.0);
}
