//! `piezo-rig-emu`'s emulator keeps the timing contract of docs/protocol.md:
//! a command is answered once, by a measurement that echoes its seq in
//! `cmd_seq`, sampled `SAMPLE_PHASE` periods after the command arrived (never
//! earlier: the lower bound is what the code guarantees; how late it comes on
//! a loaded machine is not asserted), with the plant's command delayed by
//! `(1 - SAMPLE_PHASE) T` (the simulated rig's `loop.delay_s`).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic, missing_docs)]

use piezo_core::config::Config;
use piezo_core::SimulatedRig;
use piezo_hw::emu::{EmuOptions, EmuStats, Emulator};
use piezo_hw::link::Protocol;
use piezo_hw::protocol::{
    contract_delay_s, serial, Capabilities, Command, FaultCode, Hello, Msg, SensorInfo, Setpoint, Status,
    COMMAND_WATCHDOG_PERIODS, SAMPLE_PHASE,
};
use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::time::{Duration, Instant};

const HZ: u32 = 1000;

fn send(s: &mut UnixStream, m: &Msg) {
    let mut buf = [0u8; serial::MAX_SENT_FRAME_LEN];
    let n = serial::encode(m, &mut buf).unwrap();
    s.write_all(&buf[..n]).unwrap();
}

/// The next message that is not a heartbeat, within 2 s.
fn next(s: &mut UnixStream, rx: &mut serial::StreamDecoder) -> Msg {
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut b = [0u8; 1];
    loop {
        assert_eq!(s.read(&mut b).unwrap(), 1, "the emulator closed the stream");
        if let Some(r) = rx.push(b[0]) {
            match r.unwrap() {
                Msg::Heartbeat(_) => {}
                m => return m,
            }
        }
    }
}

/// The emulator's thread: its counters at the end of the session.
type EmuThread = std::thread::JoinHandle<Option<EmuStats>>;

/// The target's clean stop: a safe-state command (output disabled), answered;
/// then the stream closes and the emulator ends (no dead-link path). Its counters.
fn stop(mut s: UnixStream, mut rx: serial::StreamDecoder, seq: u16, emu: EmuThread) -> EmuStats {
    send(
        &mut s,
        &Msg::Command(Command {
            seq,
            setpoint: Setpoint::Voltage(0.0),
            enable: false,
            safe_state: true,
            target_timestamp_us: 0,
        }),
    );
    assert!(matches!(next(&mut s, &mut rx), Msg::Measurement(m) if m.cmd_seq == seq));
    drop(s);
    emu.join().unwrap().expect("the emulator's session failed")
}

fn command(seq: u16, v: f32) -> Msg {
    Msg::Command(Command {
        seq,
        setpoint: Setpoint::Voltage(v),
        enable: true,
        safe_state: false,
        target_timestamp_us: 0,
    })
}

/// Not the watchdog's tests: this test thread is not real-time, and a loaded
/// machine holds it off the CPU for more than the default 5 periods.
const WIDE_WATCHDOG: u32 = 2000;

/// What a test varies of a session: the rate asked for and the emulator's
/// options. [`Session::default`] is the 1 kHz rig at [`SAMPLE_PHASE`], answering
/// at once, with the wide watchdog, a voltage setpoint, force sensor and
/// voltage monitor asked for, and no trace.
struct Session {
    hz: u32,
    phase: f64,
    latency: Duration,
    jitter: Duration,
    watchdog_periods: u32,
    caps: u16,
    trace: Option<std::path::PathBuf>,
}

impl Default for Session {
    fn default() -> Self {
        Self {
            hz: HZ,
            phase: SAMPLE_PHASE,
            latency: Duration::ZERO,
            jitter: Duration::ZERO,
            watchdog_periods: WIDE_WATCHDOG,
            caps: Capabilities::VOLTAGE_SETPOINT | Capabilities::FORCE_SENSOR | Capabilities::VOLTAGE_MONITOR,
            trace: None,
        }
    }
}

/// Run an emulator with `phase` on one end of a socket pair; open the session.
fn session(phase: f64) -> (UnixStream, serial::StreamDecoder, EmuThread, Config, [SensorInfo; 3]) {
    let (s, rx, emu, config, infos, _granted) = open(Session { phase, ..Session::default() });
    (s, rx, emu, config, infos)
}

/// Run an emulator as `o` says on one end of a socket pair and open the
/// session; also returns the capabilities the rig granted.
#[allow(clippy::type_complexity)]
fn open(o: Session) -> (UnixStream, serial::StreamDecoder, EmuThread, Config, [SensorInfo; 3], Capabilities) {
    let Session { hz, phase, latency, jitter, watchdog_periods, caps, trace } = o;
    let config = Config::default_config().unwrap();
    let (mut ours, theirs) = UnixStream::pair().unwrap();
    let mut opts = EmuOptions::new(config.clone());
    opts.protocol = Protocol::Serial;
    opts.sample_phase = phase;
    opts.latency = latency;
    opts.jitter = jitter;
    opts.watchdog_periods = watchdog_periods;
    opts.trace = trace;
    let emu = std::thread::spawn(move || Emulator::new(theirs, opts).run().ok());
    let mut rx = serial::StreamDecoder::new();
    send(&mut ours, &Msg::Hello(Hello::new(Capabilities(caps), hz)));
    let mut infos = Vec::new();
    let mut granted = Capabilities(0);
    while infos.len() < 3 {
        match next(&mut ours, &mut rx) {
            Msg::HelloAck(a) => {
                assert_eq!(a.sample_rate_hz, hz);
                granted = a.capabilities;
            }
            Msg::SensorInfo(i) => infos.push(i),
            m => panic!("unexpected {m:?}"),
        }
    }
    (ours, rx, emu, config, [infos[0], infos[1], infos[2]], granted)
}

/// The rig's seq of measurements answering commands 1..=`n` sent `gaps[i]`
/// periods apart (`gaps` cycles), at `hz`; and the plant timeline's rows.
fn seqs_and_trace(hz: u32, caps: u16, n: u16, gaps: &[f64]) -> (Vec<u16>, Vec<String>, Capabilities) {
    let trace = std::env::temp_dir().join(format!("piezo-emu-seq-{}-{caps}.csv", std::process::id()));
    let (mut s, mut rx, emu, _cfg, _infos, granted) =
        open(Session { hz, caps, trace: Some(trace.clone()), ..Session::default() });
    let t = 1.0 / f64::from(hz);
    let mut seqs = Vec::new();
    for seq in 1..=n {
        send(&mut s, &command(seq, 10.0));
        match next(&mut s, &mut rx) {
            Msg::Measurement(m) => {
                assert_eq!(m.cmd_seq, seq);
                seqs.push(m.seq);
            }
            m => panic!("unexpected {m:?}"),
        }
        std::thread::sleep(Duration::from_secs_f64(gaps[usize::from(seq) % gaps.len()] * t));
    }
    let _ = stop(s, rx, n + 1, emu);
    let text = std::fs::read_to_string(&trace).unwrap();
    let _ = std::fs::remove_file(&trace);
    (seqs, text.lines().skip(1).map(str::to_string).collect(), granted)
}

#[test]
fn the_rigs_seq_counts_every_period_it_ran_under_rig_period_seq() {
    // Commands a period apart and, every third, 3.2 periods after the last (the rig
    // runs periods on its own clock after 1.5 T): with RIG_PERIOD_SEQ granted each
    // measurement's seq is the index of its period among all the plant ran (its
    // trace row), free ones included, whatever the scheduling of this loaded machine
    // made of the gaps.
    let caps = Capabilities::VOLTAGE_SETPOINT | Capabilities::RIG_PERIOD_SEQ;
    let (seqs, rows, granted) = seqs_and_trace(100, caps, 12, &[1.0, 1.0, 3.2]);
    assert!(granted.contains(Capabilities::RIG_PERIOD_SEQ), "{granted:?}");
    let commanded: Vec<u16> = rows
        .iter()
        .enumerate()
        .filter(|(_, r)| r.split(',').nth(1) == Some("command"))
        .map(|(i, _)| i as u16)
        .collect();
    let free = rows.iter().filter(|r| r.split(',').nth(1) == Some("free")).count();
    assert!(free >= 4 * 2, "{free} free periods: the 3.2 T gaps run two each at least");
    assert_eq!(seqs, commanded[..seqs.len()].to_vec(), "seq = the period's row in the plant's timeline");
}

#[test]
fn without_rig_period_seq_the_rigs_seq_counts_its_measurements() {
    // A target that does not ask for RIG_PERIOD_SEQ (protocol 1.0 without it) gets
    // the seq of 1.0: one per measurement sent, free periods not counted.
    let caps = Capabilities::VOLTAGE_SETPOINT;
    let (seqs, rows, granted) = seqs_and_trace(100, caps, 6, &[1.0, 3.2]);
    assert!(!granted.contains(Capabilities::RIG_PERIOD_SEQ));
    assert!(rows.iter().any(|r| r.split(',').nth(1) == Some("free")));
    assert_eq!(seqs, (0..6).collect::<Vec<u16>>());
}

#[test]
fn each_command_is_answered_once_at_its_sampling_instant_echoing_its_seq() {
    let (mut s, mut rx, emu, _cfg, _infos) = session(SAMPLE_PHASE);
    let t = 1.0 / f64::from(HZ);
    let mut last_rig_us = None;
    for seq in 1..=20u16 {
        let sent = Instant::now();
        send(&mut s, &command(seq, 10.0));
        let m = match next(&mut s, &mut rx) {
            Msg::Measurement(m) => m,
            m => panic!("unexpected {m:?}"),
        };
        let after = sent.elapsed().as_secs_f64();
        assert_eq!(m.cmd_seq, seq, "the measurement answers the command that triggered it");
        assert!(after >= SAMPLE_PHASE * t, "answered {after} s after the command, before its sampling instant");
        if let Some(prev) = last_rig_us {
            // The rig's time stamps are the sampling instants: later than the previous one.
            assert!(m.rig_timestamp_us > prev);
        }
        last_rig_us = Some(m.rig_timestamp_us);
        // Next command a period after this one (no extra answer comes meanwhile).
        std::thread::sleep(Duration::from_secs_f64(t));
    }
    let _ = stop(s, rx, 21, emu);
}

#[test]
fn the_plant_acts_on_a_command_one_minus_the_sample_phase_after_the_sample() {
    // A voltage step through the emulator against the simulated rig with
    // `loop.delay_s = (1 - sample_phase) T` (0.75 T under the contract): the same
    // position counts (the same noise seed, the same plant), and not those of a
    // rig without delay. The sample 0.2 ms after the command took effect, while
    // the stack still moves (at the contract's 2.5 ms it has settled).
    // At 100 Hz: this test thread is not real-time, and a command later than
    // 1.5 periods lets the rig run a period on its own clock (its documented
    // free-running, which the simulated rig does not model). A session in which
    // the emulator counted such a period (a stall of a loaded machine) proves
    // nothing either way: it is run again, at most ATTEMPTS times.
    const ATTEMPTS: usize = 5;
    let hz = 100;
    let phase = 0.02;
    for attempt in 1..=ATTEMPTS {
        let (mut s, mut rx, emu, cfg, infos, _) = open(Session { hz, phase, ..Session::default() });
        let mut rp = cfg.rig_params();
        let h0 = rp.sample_time_s / f64::from(rp.simulator.substeps.max(1));
        rp.sample_time_s = 1.0 / f64::from(hz);
        rp.simulator.substeps = ((rp.sample_time_s / h0).ceil() as u32).max(1);
        let mut delayed = rp;
        delayed.delay_s = (1.0 - phase) / f64::from(hz);
        assert_eq!(contract_delay_s(f64::from(hz)), (1.0 - SAMPLE_PHASE) / f64::from(hz));
        let mut undelayed = rp;
        undelayed.delay_s = 0.0;
        let mut with = SimulatedRig::new(delayed, Default::default(), 1).unwrap();
        let mut without = SimulatedRig::new(undelayed, Default::default(), 1).unwrap();
        let counts = |x: f64| ((x - infos[0].min_si()) / (infos[0].max_si() - infos[0].min_si()) * 65535.0).round();
        let (mut mismatches, mut differs) = (Vec::new(), 0);
        for seq in 1..=10u16 {
            let v = if seq <= 2 { 0.0 } else { 5.0 };
            send(&mut s, &command(seq, v));
            let m = match next(&mut s, &mut rx) {
                Msg::Measurement(m) => m,
                m => panic!("unexpected {m:?}"),
            };
            with.advance(f64::from(v)).unwrap();
            without.advance(f64::from(v)).unwrap();
            let a = counts(with.measure().position_m);
            let b = counts(without.measure().position_m);
            let got = f64::from(m.position);
            assert_eq!(m.cmd_seq, seq);
            if (got - a).abs() > 1.0 {
                mismatches.push(format!("period {seq}: emulator {got}, delayed rig {a}, undelayed {b}"));
            }
            if (a - b).abs() > 1.0 {
                differs += 1;
            }
        }
        let stats = stop(s, rx, 11, emu);
        if stats.free_periods > 0 && attempt < ATTEMPTS {
            eprintln!("attempt {attempt}: the emulator free-ran {} periods (a stall): again", stats.free_periods);
            continue;
        }
        assert_eq!(stats.free_periods, 0, "the emulator free-ran in each of {ATTEMPTS} sessions");
        assert!(mismatches.is_empty(), "{mismatches:?}");
        assert!(differs >= 1, "the step must tell the delays apart ({differs} periods did)");
        return;
    }
}

#[test]
fn latency_and_jitter_delay_each_answer_past_its_sampling_instant() {
    // --latency-us 300 --jitter-us 200 at 1 kHz: every answer at least 0.25 ms +
    // 0.3 ms after its command (the lower bound is the code's; the upper one is
    // this machine's scheduling and not asserted), still echoing its seq.
    let latency = Duration::from_micros(300);
    let (mut s, mut rx, emu, _cfg, _infos, _) =
        open(Session { latency, jitter: Duration::from_micros(200), ..Session::default() });
    let t = 1.0 / f64::from(HZ);
    for seq in 1..=10u16 {
        let sent = Instant::now();
        send(&mut s, &command(seq, 1.0));
        let m = match next(&mut s, &mut rx) {
            Msg::Measurement(m) => m,
            m => panic!("unexpected {m:?}"),
        };
        let after = sent.elapsed().as_secs_f64();
        assert_eq!(m.cmd_seq, seq);
        assert!(after >= SAMPLE_PHASE * t + latency.as_secs_f64(), "answered after {after} s");
        std::thread::sleep(Duration::from_secs_f64(t));
    }
    let _ = stop(s, rx, 11, emu);
}

#[test]
fn the_default_watchdog_fires_after_its_periods_on_the_rig_clock_never_before() {
    // The documented watchdog: COMMAND_WATCHDOG_PERIODS periods on the rig's own
    // clock, which starts 1.5 T after the last command took effect, so never
    // before (COMMAND_WATCHDOG_PERIODS + 0.5) T of wall time without a command.
    // At 100 Hz (55 ms): a command 2 periods after the last finds no WATCHDOG;
    // with no command after that the rig's heartbeat reports the watchdog fault,
    // never sooner than 55 ms after the last command (however late a stall of a
    // loaded machine makes it). If this test thread was held off the CPU so that
    // the short gap was not short, that attempt proves nothing about "never
    // before" and is run again (at most ATTEMPTS times).
    const ATTEMPTS: usize = 5;
    let hz = 100;
    let t = 1.0 / f64::from(hz);
    let fires_after_s = (f64::from(COMMAND_WATCHDOG_PERIODS) + 0.5) * t;
    let status = |s: &mut UnixStream, rx: &mut serial::StreamDecoder, seq: u16| match next(s, rx) {
        Msg::Measurement(m) => {
            assert_eq!(m.cmd_seq, seq);
            m.status
        }
        m => panic!("unexpected {m:?}"),
    };
    for attempt in 1..=ATTEMPTS {
        let (mut s, mut rx, emu, _cfg, _infos, _) =
            open(Session { hz, watchdog_periods: COMMAND_WATCHDOG_PERIODS, ..Session::default() });
        send(&mut s, &command(1, 10.0));
        let first = Instant::now();
        assert!(!status(&mut s, &mut rx, 1).contains(Status::WATCHDOG));
        std::thread::sleep(Duration::from_secs_f64(2.0 * t));
        // (Taken before the send: the command cannot arrive earlier.)
        let last = Instant::now();
        send(&mut s, &command(2, 10.0));
        let early = status(&mut s, &mut rx, 2);
        // An upper bound of the gap between the two commands' arrivals.
        let gap = first.elapsed().as_secs_f64();
        if gap >= fires_after_s - 0.5 * t {
            assert!(attempt < ATTEMPTS, "the short gap was longer than the watchdog in each of {ATTEMPTS} attempts");
            eprintln!("attempt {attempt}: the short gap took {gap} s (a stall): again");
            let _ = stop(s, rx, 3, emu);
            continue;
        }
        assert!(!early.contains(Status::WATCHDOG), "WATCHDOG {gap} s after a command, before {fires_after_s} s");
        // No command from now on: the rig's heartbeat reports the watchdog.
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let mut b = [0u8; 1];
        let fired = loop {
            assert_eq!(s.read(&mut b).unwrap(), 1, "the emulator closed the stream");
            if let Some(Ok(Msg::Heartbeat(h))) = rx.push(b[0]) {
                if h.fault == FaultCode::WATCHDOG {
                    break last.elapsed().as_secs_f64();
                }
            }
        };
        assert!(fired >= fires_after_s, "watchdog reported {fired} s after the last command, before {fires_after_s} s");
        let stats = stop(s, rx, 3, emu);
        assert!(stats.watchdog, "{}", stats.to_json());
        assert!(stats.free_periods >= u64::from(COMMAND_WATCHDOG_PERIODS), "{}", stats.to_json());
        return;
    }
}
