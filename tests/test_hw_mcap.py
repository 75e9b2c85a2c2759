"""Read a piezo-rt MCAP log with the ``mcap`` package (piezo_smc.mcaplog).

Runs piezo-rt against piezo-rig-emu for 1 s at 1 kHz; skips without the
``mcap`` package or the built binaries.
"""

import importlib.util
import json
import pathlib
import subprocess

import numpy as np
import pytest

pytest.importorskip("mcap")

ROOT = pathlib.Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("_piezo_mcaplog", ROOT / "python" / "piezo_smc" / "mcaplog.py")
mcaplog = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mcaplog)

from test_hw_slcan import _binary, config_at  # noqa: E402


def _run(tmp_path, kill_after=None):
    cfg = config_at(1000.0, tmp_path)
    emu = subprocess.Popen(
        [str(_binary("piezo-rig-emu")), "--listen", "127.0.0.1:0", "--once", "--config", str(cfg)],
        stdout=subprocess.PIPE,
        text=True,
    )
    addr = emu.stdout.readline().strip().split(" ", 1)[1]
    log = tmp_path / "run.mcap"
    cmd = [
        str(_binary("piezo-rt")),
        "--config",
        str(cfg),
        "--link",
        f"tcp://{addr}",
        "--duration",
        "1",
        "--log",
        str(log),
    ]
    try:
        if kill_after is None:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            assert r.returncode == 0, r.stderr
            summary = json.loads(r.stdout.split("piezo-rt summary ", 1)[1].splitlines()[0])
        else:
            p = subprocess.Popen(
                cmd[:-4] + ["--duration", "30", "--log", str(log)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
            )
            import time

            time.sleep(kill_after)
            p.kill()
            p.wait()
            summary = None
    finally:
        emu.kill()
        emu.wait()
    return log, summary


def test_load_full_run(tmp_path):
    log, s = _run(tmp_path)
    d = mcaplog.load(log)
    n = s["periods"]
    assert len(d["t_s"]) == n
    assert np.array_equal(d["period"], np.arange(n))
    assert np.allclose(np.diff(d["t_s"]), 1e-3)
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


def test_load_killed_run(tmp_path):
    log, _ = _run(tmp_path, kill_after=1.2)
    d = mcaplog.load(log)
    assert len(d["t_s"]) >= 700
    assert np.array_equal(d["period"], np.arange(len(d["t_s"])))
