"""Ctrl-C during the Rust-threaded rig runs (`simulate_rigs`, the engine of
`piezo robustness`): KeyboardInterrupt from the API, exit 130 from the CLI, as
for `simulate` (tests/test_config_edges.py)."""

import signal
import subprocess
import sys
import time

from conftest import sigint_default
from piezo_smc import DEFAULT_CONFIG_TOML

LONG_E3 = DEFAULT_CONFIG_TOML.replace(
    "duration_s = 1.0\nmetric_from_s = 0.2\npaper_value = 10.0e-9",
    "duration_s = 100.0\nmetric_from_s = 0.2\npaper_value = 10.0e-9",
    1,
)


def _interrupt(args, tmp_path, ready_on):
    """Starts `args`, waits for its first line on `ready_on` ("stdout" or
    "stderr": it is running), sends SIGINT 0.3 s later; its exit status and the
    rest of its output."""
    assert LONG_E3 != DEFAULT_CONFIG_TOML
    p = subprocess.Popen(
        args,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=tmp_path,
        preexec_fn=sigint_default,
    )
    first = getattr(p, ready_on).readline()
    assert first, p.communicate(timeout=300)
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    return p.returncode, first, out, err


def test_ctrl_c_stops_simulate_rigs_with_keyboard_interrupt(tmp_path):
    """Eight 100 s runs of e3 on four threads (minutes of CPU): SIGINT stops them
    all and raises KeyboardInterrupt, no PanicException, no results."""
    (tmp_path / "long.toml").write_text(LONG_E3)
    code = (
        "import piezo_smc as ps\n"
        "from piezo_smc._native import simulate_rigs\n"
        "cfg = ps.Config.load('long.toml')\n"
        "try:\n"
        "    print('ready', flush=True)\n"
        "    simulate_rigs(cfg, 'e3_closed_loop_compensated', [{}] * 8, threads=4)\n"
        "    print('finished', flush=True)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n"
    )
    status, first, out, err = _interrupt([sys.executable, "-c", code], tmp_path, "stdout")
    assert first.strip() == "ready"
    assert out.strip() == "interrupted", (out, err)
    assert status == 0 and "PanicException" not in err, err


def test_ctrl_c_stops_piezo_robustness_with_exit_130(tmp_path):
    (tmp_path / "long.toml").write_text(LONG_E3)
    args = [sys.executable, "-m", "piezo_smc.cli", "robustness", "--config", "long.toml", "--draws", "8"]
    status, first, out, err = _interrupt(args, tmp_path, "stderr")
    assert status == 130, (status, first, out, err)
    assert "interrupted" in err and "Traceback" not in err, err
