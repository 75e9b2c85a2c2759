"""Drive piezo-rig-emu through python-can's slcan interface (piezo_smc.hw).

Skips without python-can or without the built emulator binary
(``cargo build -p piezo-hw``; honours CARGO_TARGET_DIR).
"""

import importlib.util
import os
import pathlib
import subprocess

import numpy as np
import pytest

pytest.importorskip("can")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _module(name):
    spec = importlib.util.spec_from_file_location(f"_piezo_{name}", ROOT / "python" / "piezo_smc" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


hw = _module("hw")


def _binary(name, profiles=("debug", "release")):
    """The built binary ``name`` from the first of ``profiles`` that has it, in
    ``$CARGO_TARGET_DIR`` or target/; skips the test when none has."""
    for d in [os.environ.get("CARGO_TARGET_DIR"), str(ROOT / "target")]:
        if d:
            for profile in profiles:
                p = pathlib.Path(d) / profile / name
                if p.exists():
                    return p
    flag = " --release" if tuple(profiles) == ("release",) else ""
    pytest.skip(f"{name} not built (cargo build{flag} -p piezo-hw)")


def config_at(hz, tmp_path):
    """configs/pst150.toml at ``hz``: filters at most 0.3 x rate, sub-step kept at 12.5 us;
    without the 10 kHz baselines (`[pid]`, `[learning]` and their scenarios), whose gains
    hold at that rate only."""
    out = []
    skipping = False
    for line in (ROOT / "configs" / "pst150.toml").read_text().splitlines():
        if line.startswith("["):
            table = line.split("]")[0].strip("[")
            skipping = table.split(".")[0] in ("pid", "learning") or table in (
                "scenario.e3_learned",
                "scenario.e3_pid_baseline",
            )
        if skipping:
            continue
        key = line.split("=")[0].strip()
        repl = {
            "sample_time_s": f"sample_time_s = {1.0 / hz:e}",
            "substeps": f"substeps = {int(80_000 / hz)}",
            # A shared 2-core CI machine can hold a process off the CPU for tens of ms;
            # these tests are not about the staleness limit (rt_emu.rs tests it).
            "stale_after_periods": "stale_after_periods = 200",
        }
        if key.endswith("_cutoff_hz"):
            value = float(line.split("=")[1].split("#")[0])
            line = f"{key} = {min(value, 0.3 * hz):.1f}"
        out.append(repl.get(key, line))
    p = tmp_path / f"cfg_{hz}.toml"
    p.write_text("\n".join(out) + "\n")
    return p


@pytest.fixture
def emu(tmp_path):
    procs = []

    def start(*args):
        # The rig's command watchdog widened to 200 periods (1 s at 200 Hz) unless a
        # test sets it: this non-real-time test process, on a loaded machine, leaves
        # more than the default 5 periods between two commands now and then, and the
        # rig then goes to its safe state (the watchdog's own tests are in rt_emu.rs).
        if "--watchdog" not in args:
            args = (*args, "--watchdog", "200")
        p = subprocess.Popen(
            [
                str(_binary("piezo-rig-emu")),
                "--listen",
                "127.0.0.1:0",
                "--once",
                "--config",
                str(config_at(1000.0, tmp_path)),
                *args,
            ],
            stdout=subprocess.PIPE,
            text=True,
        )
        procs.append(p)
        line = p.stdout.readline().strip()
        assert line.startswith("listening "), line
        return "socket://" + line.split(" ", 1)[1]

    yield start
    for p in procs:
        p.kill()
        p.wait()


def test_hello_status_command_and_trajectory(emu):
    # The rig's command watchdog widened to 1 s (200 periods): this non-real-time test
    # process, on a loaded machine, leaves more than the default 5 periods (25 ms)
    # between two commands now and then, and the rig then goes to its safe state.
    with hw.Rig(emu("--watchdog", "200"), timeout_s=1.0) as rig:
        ack = rig.hello(rate_hz=200)
        assert ack["rate_hz"] == 200 and ack["major"] == 1
        assert rig.sensors[0][2] == pytest.approx(100e-6)
        st = rig.status()
        assert st["state"] in ("idle", "running") and st["fault"] == "none"
        m = rig.command(0.0)
        assert "enabled" in m["flags"] and abs(m["position_m"]) < 1e-6
        v = np.concatenate([np.linspace(0, 100, 60), np.full(40, 100.0)])
        rec = rig.run_trajectory(v, rate_hz=200)
        # An answer later than its deadline (this loaded machine, not the rig) is
        # recorded missing, NaN; run_trajectory raises after 5 in a row, so the 40
        # periods of the hold have at least 8 answers.
        got = ~rec["missing"]
        assert np.array_equal(np.isnan(rec["position_m"]), rec["missing"])
        hold = np.flatnonzero(got[60:]) + 60
        assert len(hold) >= 8
        # ~7 V/um static gain (T/k): 100 V gives tens of um, the monitor follows.
        assert 20e-6 < rec["position_m"][hold[-1]] < 80e-6
        assert rec["voltage_v"][hold[-1]] == pytest.approx(100.0, abs=1.0)
        ramp = rec["position_m"][:60][got[:60]]
        assert np.all(np.diff(ramp) > -5e-9)
        m = rig.safe()
        assert "safe_state" in m["flags"]


def test_timeouts_raise_instead_of_hanging(emu):
    # The rig goes silent 0.05 s of its time in: 10 periods at 200 Hz, or fewer commands
    # when this process is slow (between two commands more than 1.5 periods apart the rig
    # runs periods on its own clock). The first command is answered (the rig runs no
    # period of its own before it); a command after the silence raises RigTimeout after
    # timeout_s, never hangs.
    answered = 0
    with hw.Rig(emu("--bus-off-after", "0.05"), timeout_s=0.3) as rig:
        rig.hello(rate_hz=200)
        with pytest.raises(hw.RigTimeout):
            for _ in range(200):
                rig.command(5.0)
                answered += 1
    assert 1 <= answered <= 11, answered  # 11: the plant time summed period by period


def test_amplifier_fault_is_visible(emu):
    with hw.Rig(emu("--amplifier-fault-after", "0.05"), timeout_s=1.0) as rig:
        rig.hello(rate_hz=200)
        rec = rig.run_trajectory(np.full(40, 20.0), rate_hz=200)
        assert rec["status"][-1] & (1 << 3)  # AMP_FAULT
        assert rig.status()["fault"] == "amplifier"


def test_refused_rate_is_a_clear_error(emu):
    with hw.Rig(emu(), timeout_s=1.0) as rig:
        with pytest.raises(hw.RigError, match="refused"):
            rig.hello(rate_hz=0)
