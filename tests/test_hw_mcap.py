"""Read a piezo-rt MCAP log with the ``mcap`` package (piezo_smc.mcaplog).

Runs piezo-rt against piezo-rig-emu at 1 kHz; skips without the ``mcap``
package or the built binaries. What is asserted are counts and orderings, not
how fast this machine is: a killed run is killed after the log holds a given
number of samples, and compared with what the rig received. The log is under
test here, not the timing contract: the rig's command watchdog and the target's
dead-link limit are widened to 1000 periods (1 s), and the staleness limit to 200
(config_at), since a shared 2-core CI machine holds a process off the CPU for
tens of ms now and then (a run failed with "dead link: no measurement for 11
periods"). The tests of those limits are in crates/piezo-hw/tests/rt_emu.rs.
"""

import importlib.util
import json
import pathlib
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("mcap")
from mcap.reader import make_reader  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("_piezo_mcaplog", ROOT / "python" / "piezo_smc" / "mcaplog.py")
mcaplog = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mcaplog)

from test_hw_slcan import _binary, config_at  # noqa: E402


def _emu(cfg):
    emu = subprocess.Popen(
        [str(_binary("piezo-rig-emu")), "--listen", "127.0.0.1:0", "--once", "--config", str(cfg)]
        + ["--watchdog", "1000"],
        stdout=subprocess.PIPE,
        text=True,
    )
    addr = emu.stdout.readline().strip().split(" ", 1)[1]
    return emu, addr


def _rt(cfg, addr, log, duration):
    return [
        str(_binary("piezo-rt")),
        "--config",
        str(cfg),
        "--link",
        f"tcp://{addr}",
        "--duration",
        str(duration),
        "--log",
        str(log),
        "--dead-after",
        "1000",
    ]


def _run(tmp_path):
    cfg = config_at(1000.0, tmp_path)
    emu, addr = _emu(cfg)
    log = tmp_path / "run.mcap"
    try:
        r = subprocess.run(_rt(cfg, addr, log, 1), capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        summary = json.loads(r.stdout.split("piezo-rt summary ", 1)[1].splitlines()[0])
    finally:
        emu.kill()
        emu.wait()
    return log, summary


def _logged(log):
    """(samples, last period) in the log as it is on disk now."""
    try:
        d = mcaplog.load(log)
    except OSError:
        return 0, -1
    n = len(d.get("t_s", []))
    return n, int(d["period"][-1]) if n else -1


def _killed_run(tmp_path, hz, wait_for):
    """A run killed (SIGKILL) once its log holds ``wait_for`` samples: the log, the
    number of commands the rig received (the periods the target ran) and the last
    period the log held on disk when the kill was decided."""
    cfg = config_at(hz, tmp_path)
    emu, addr = _emu(cfg)
    log = tmp_path / f"killed_{hz:g}.mcap"
    err = tmp_path / f"killed_{hz:g}.stderr"
    with open(err, "w") as ef:
        p = subprocess.Popen(_rt(cfg, addr, log, 60), stdout=subprocess.DEVNULL, stderr=ef)
    try:
        t0 = time.monotonic()
        while True:
            n_seen, period_seen = _logged(log)
            if n_seen >= wait_for:
                break
            assert p.poll() is None, f"piezo-rt ended before it was killed: {err.read_text()}"
            assert time.monotonic() - t0 < 60, f"the log did not reach {wait_for} samples"
            time.sleep(0.02)
        p.kill()
        p.wait()
        out, _ = emu.communicate(timeout=30)
        stats = json.loads(out.strip().splitlines()[-1])
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        emu.kill()
        emu.wait()
    return log, stats["commands"], period_seen


def test_load_full_run(tmp_path):
    log, s = _run(tmp_path)
    d = mcaplog.load(log)
    n = len(d["t_s"])
    assert n + s["skipped_periods"] == s["periods"]
    assert np.all(np.diff(d["period"]) >= 1)
    assert np.allclose(d["t_s"], d["period"] * 1e-3)
    assert d["meta"][0]["rate_hz"] == 1000
    assert "[scenario.e3_closed_loop_compensated]" in d["meta"][0]["config_toml"]
    kinds = {e["kind"] for e in d["events"]}
    assert {"stop_requested", "stopped"} <= kinds
    fresh = d["flags"] & 1 != 0
    assert fresh.sum() >= s["measurements_received"] - 2
    # Tracking on the measured position after the start-up (x_ref - x).
    late = (d["t_s"] > 0.2) & fresh & (d["state"] == 0)
    err = d["reference"][late] - d["position_m"][late]
    assert np.sqrt(np.mean(err**2)) < 1.5e-6
    assert d["command_v"][-1] == 0.0 and d["state"][-1] == 2


def test_log_times_follow_the_documented_formula(tmp_path):
    # docs/mcap-log.md: log_time = start_unix_ns + t_s * 1e9 (truncated to ns).
    log, summary = _run(tmp_path)
    with open(log, "rb") as f:
        reader = make_reader(f)
        start = None
        checked = 0
        for _schema, channel, msg in reader.iter_messages():
            if channel.topic == "/piezo/meta":
                start = json.loads(msg.data)["start_unix_ns"]
                assert msg.log_time == start
            elif channel.topic == "/piezo/sample":
                t_s = json.loads(msg.data)["t_s"]
                assert abs(msg.log_time - (start + int(t_s * 1e9))) <= 1, (msg.log_time, start, t_s)
                assert msg.publish_time == msg.log_time
                checked += 1
            elif channel.topic == "/piezo/batch":
                first = int.from_bytes(msg.data[0:8], "little")
                assert abs(msg.log_time - (start + int(first * 1e-3 * 1e9))) <= 1
    # Every period the target ran has its sample at 1 kHz (a loaded machine's skipped
    # periods have none: 855 of 1000 in one CI run beside another).
    assert checked >= 100 and checked + summary["skipped_periods"] == summary["periods"], (checked, summary)


def test_load_killed_run(tmp_path):
    log, received, period_seen = _killed_run(tmp_path, 1000.0, wait_for=500)
    d = mcaplog.load(log)
    n = len(d["t_s"])
    # What was in the log when the kill was decided is still there (the log grew
    # on disk while the run went on: it is flushed during the run, not at its end) ...
    assert n >= 500 and d["period"][-1] >= period_seen
    assert np.all(np.diff(d["period"]) >= 1)
    # ... and the standard reader opens the killed run's file as it is.
    with open(log, "rb") as f:
        batch = sum(
            int.from_bytes(m.data[8:12], "little")
            for _s, c, m in make_reader(f).iter_messages()
            if c.topic == "/piezo/batch"
        )
    assert batch == n
    # The loss: periods the rig answered that are not in the log. On a machine that
    # runs the logger thread in time it is bounded by the 100 ms flush interval plus
    # the periods run between the kill's decision and the kill; how long a loaded
    # machine takes for those is not the log's guarantee, so it is printed, not
    # asserted. What is asserted: every logged period's command reached the rig (a
    # period's command is sent before its sample is logged; skipped periods send none).
    assert received >= n, (received, n)
    print("killed run: loss", received - n, "periods, after the decision", d["period"][-1] - period_seen)


def test_recover_a_cut_log(tmp_path):
    log, _, _ = _killed_run(tmp_path, 1000.0, wait_for=300)
    n = len(mcaplog.load(log)["t_s"])
    # Cut it in the middle of a record, as a kill inside a write could.
    cut = tmp_path / "cut.mcap"
    data = log.read_bytes()
    cut.write_bytes(data[: len(data) - 300])
    with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017 - whatever the reader raises
        list(make_reader(f).iter_messages())
    fixed = tmp_path / "fixed.mcap"
    r = mcaplog.recover(cut, fixed)
    assert not r["complete"] and r["messages"] > 0
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        topics = [c.topic for _s, c, _m in reader.iter_messages()]
    assert topics[0] == "/piezo/meta" and "/piezo/batch" in topics
    m = len(mcaplog.load(fixed)["t_s"])
    assert 0 < m <= n
    with pytest.raises(ValueError, match="not an MCAP file"):
        (tmp_path / "junk.mcap").write_bytes(b"not mcap at all")
        mcaplog.recover(tmp_path / "junk.mcap", tmp_path / "out.mcap")


def test_piezo_log_recover_cli(tmp_path):
    cli = pytest.importorskip("piezo_smc.cli")
    log, _, _ = _killed_run(tmp_path, 1000.0, wait_for=200)
    fixed = tmp_path / "fixed.mcap"
    assert cli.main(["log", "recover", str(log), "--out", str(fixed)]) == 0
    assert len(mcaplog.load(fixed)["t_s"]) == len(mcaplog.load(log)["t_s"])
    assert cli.main(["log", "recover", str(log), "--out", str(log)]) == 2
    assert cli.main(["log", "recover", str(tmp_path / "missing.mcap"), "--out", str(fixed)]) == 2
