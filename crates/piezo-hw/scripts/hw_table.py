"""Measure piezo-rt against piezo-rig-emu on this machine: the deadline table, the
deadline behaviour on a lost frame, a late frame and a silent rig, and the log's loss
on SIGKILL, at several rates (the tables in docs/protocol.md and docs/mcap-log.md).

    cargo build --release -p piezo-hw
    python crates/piezo-hw/scripts/hw_table.py [--seconds 3] [--only deadlines|faults|loss]

Needs the release binaries and, for the log rows, the `mcap` package (piezo_smc's
dependency). Prints Markdown tables; every row is one run of the binaries with the
configuration `configs/pst150.toml` at the row's rate (filters at most 0.3 x rate, the
simulator's sub-step kept, 20 stale periods allowed unless the row says otherwise).
Timing figures are this machine's, whatever else runs on it: say what ran beside.
"""

import argparse
import importlib.util
import json
import pathlib
import subprocess
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[3]
BIN = ROOT / "target" / "release"


def config_at(hz, tmp, stale=20):
    out = []
    for line in (ROOT / "configs" / "pst150.toml").read_text().splitlines():
        key = line.split("=")[0].strip()
        repl = {
            "sample_time_s": f"sample_time_s = {1.0 / hz:e}",
            "substeps": f"substeps = {max(1, int(80_000 / hz))}",
            "stale_after_periods": f"stale_after_periods = {stale}",
        }
        if key.endswith("_cutoff_hz"):
            value = float(line.split("=")[1].split("#")[0])
            line = f"{key} = {min(value, 0.3 * hz):.1f}"
        out.append(repl.get(key, line))
    p = pathlib.Path(tmp) / f"cfg_{hz:g}_{stale}.toml"
    p.write_text("\n".join(out) + "\n")
    return p


def start_emu(cfg, link, proto, extra=()):
    args = [str(BIN / "piezo-rig-emu"), "--config", str(cfg), "--protocol", proto, *extra]
    args += ["--pty"] if link == "pty" else ["--listen", "127.0.0.1:0", "--once"]
    emu = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    first = emu.stdout.readline().strip().split(" ", 1)[1]
    return emu, (f"pty:{first}" if link == "pty" else f"tcp://{first}")


def rt_args(cfg, addr, proto, seconds, log=None, extra=()):
    a = [str(BIN / "piezo-rt"), "--config", str(cfg), "--link", addr, "--protocol", proto]
    a += ["--duration", str(seconds), *extra]
    return a + (["--log", str(log)] if log else [])


def summary_of(stdout):
    return json.loads(stdout.split("piezo-rt summary ", 1)[1].splitlines()[0])


def run(cfg, link, proto, seconds, emu_extra=(), rt_extra=(), log=None):
    """One run: exit code, piezo-rt's summary, its stderr and the emulator's counters
    (TCP: its line at the end of the connection; a pty: none)."""
    emu, addr = start_emu(cfg, link, proto, emu_extra)
    stats = {}
    try:
        r = subprocess.run(rt_args(cfg, addr, proto, seconds, log, rt_extra), capture_output=True, text=True)
        if link == "tcp":
            out, _ = emu.communicate(timeout=30)
            stats = json.loads(out.strip().splitlines()[-1])
    finally:
        emu.kill()
        emu.wait()
    return r.returncode, summary_of(r.stdout), r.stderr, stats


def mcaplog():
    spec = importlib.util.spec_from_file_location("_mcaplog", ROOT / "python" / "piezo_smc" / "mcaplog.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


def longest_missing_run(flags):
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f & 1 == 0 else 0
        best = max(best, cur)
    return best


def q(s, k):
    d = s[k]
    return " / ".join("-" if d[x] is None else f"{d[x]:.0f}" for x in ("median", "p99", "max"))


def deadlines(tmp, seconds):
    m = mcaplog()
    print(
        "| link | rate | periods | missing | longest run missing | skipped | start jitter p50 / p99 / max (us) "
        "| round trip p50 / p99 / max (us) | exit |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = [("tcp", "slcan", hz) for hz in (500, 1000, 2000)]
    rows += [("tcp", "serial", hz) for hz in (1000, 2000, 5000, 10000)]
    rows += [("pty", "serial", hz) for hz in (500, 1000, 2000)]
    for link, proto, hz in rows:
        cfg = config_at(hz, tmp)
        log = pathlib.Path(tmp) / f"d_{link}_{proto}_{hz}.mcap"
        code, s, _err, _es = run(cfg, link, proto, seconds, ("--watchdog", "50"), ("--dead-after", "100000"), log)
        d = m.load(log)
        miss = s["measurements_missing"]
        print(
            f"| {link} {proto} | {hz} Hz | {s['periods']} | {miss} ({100.0 * miss / max(1, s['commands_sent']):.2f} %) "
            f"| {longest_missing_run(d['flags'])} | {s['skipped_periods']} | {q(s, 'jitter_us')} | {q(s, 'rtt_us')} "
            f"| {code} |",
            flush=True,
        )


def faults(tmp, seconds):
    m = mcaplog()
    cfg = config_at(1000, tmp, stale=5)
    print("| case (1 kHz, TCP, SLCAN, 5 stale periods) | emulator flags | what happened | exit |")
    print("| --- | --- | --- | --- |")
    log = pathlib.Path(tmp) / "f_lost.mcap"
    code, s, _, es = run(cfg, "tcp", "slcan", seconds, ("--drop-every", "10"), (), log)
    d = m.load(log)
    fresh = d["flags"] & 1 != 0
    lost = [i for i in range(len(fresh) - 1) if not fresh[i]]
    next_ok = sum(1 for i in lost if fresh[i + 1] and d["period"][i + 1] == d["period"][i] + 1)
    print(
        f"| lost frame | `--drop-every 10` | {s['measurements_missing']} missing of {s['commands_sent']}; "
        f"{next_ok} of {len(lost)} followed by a fresh measurement in the next period; longest run missing "
        f"{longest_missing_run(d['flags'])}; start jitter max {s['jitter_us']['max']:.0f} us; rig watchdog "
        f"{'tripped' if es['watchdog'] else 'not tripped'} | {code} |",
        flush=True,
    )
    log = pathlib.Path(tmp) / "f_late.mcap"
    code, s, _, _ = run(cfg, "tcp", "slcan", seconds, ("--late-every", "10", "--late-us", "1500"), (), log)
    print(
        f"| late frame (1.5 periods late) | `--late-every 10 --late-us 1500` | {s['late_discarded']} late discarded, "
        f"{s['measurements_missing']} missing, {s['measurements_received']} fresh of {s['commands_sent']}; "
        f"{'no fault' if s['fault_period'] is None else 'fault in period ' + str(s['fault_period'])} | {code} |",
        flush=True,
    )
    log = pathlib.Path(tmp) / "f_silent.mcap"
    code, s, _, _ = run(cfg, "tcp", "slcan", seconds, ("--bus-off-after", "0.3"), (), log)
    print(
        f"| silent rig | `--bus-off-after 0.3` | stale fault {1e3 * s['fault_after_fresh_s']:.2f} ms after the last "
        f"fresh measurement (5 periods: 5 ms), in period {s['fault_period']}; dead link after 10 | {code} |",
        flush=True,
    )


def loss(tmp, _seconds):
    m = mcaplog()
    print("| rate | link | samples in the log at the kill | periods the rig answered | lost | lost (ms) |")
    print("| --- | --- | --- | --- | --- | --- |")
    # The rig answers at once (--sample-phase 0) and the loop tolerates any number of
    # missing measurements: what is measured is the logger at the loop's rate, not
    # whether this machine holds the loop's deadlines at 5 and 10 kHz (it does not);
    # open loop (e1), so that missing measurements cannot make a following error.
    # (At 10 kHz every measurement misses its deadline here, and the log is mostly
    # the JSON events of the missing ones: not a figure of the logger.)
    for hz in (500, 1000, 2000, 5000):
        cfg = config_at(hz, tmp, stale=1_000_000)
        emu, addr = start_emu(cfg, "tcp", "serial", ("--watchdog", "100000", "--sample-phase", "0"))
        log = pathlib.Path(tmp) / f"k_{hz}.mcap"
        p = subprocess.Popen(
            rt_args(cfg, addr, "serial", 60, log, ("--dead-after", "100000", "--scenario", "e1_observer_trapezoid")),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            t0 = time.monotonic()
            last_error = None
            while True:
                try:
                    n = len(m.load(log)["t_s"])
                except Exception as e:  # not written yet, or caught in a write
                    last_error = e
                    n = 0
                if n >= hz or p.poll() is not None or time.monotonic() - t0 > 30:
                    break
                time.sleep(0.013)
            ended = p.poll()
            p.kill()
            p.wait()
            out, _ = emu.communicate(timeout=30)
            received = json.loads(out.strip().splitlines()[-1])["commands"]
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
            emu.kill()
            emu.wait()
        d = m.load(log)
        last = int(d["period"][-1]) + 1
        lost = max(0, received - last)
        how = "" if ended is None else f" (piezo-rt ended itself first, exit {ended}; last read: {last_error!r})"
        print(
            f"| {hz} Hz | TCP, serial{how} | {len(d['t_s'])} | {received} | {lost} | {1e3 * lost / hz:.1f} |",
            flush=True,
        )


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--only", choices=("deadlines", "faults", "loss"))
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for name, f in (("deadlines", deadlines), ("faults", faults), ("loss", loss)):
            if a.only in (None, name):
                print(f"\n{name}:\n")
                f(tmp, a.seconds)


if __name__ == "__main__":
    main()
