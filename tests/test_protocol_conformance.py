"""`piezo-rt` against a rig written from docs/protocol.md alone (tests/rig_from_protocol.py).

Needs the release binary (``cargo build --release -p piezo-hw``, as .ci/run builds it;
honours CARGO_TARGET_DIR) and skips without it. Asserts what the protocol and
docs/piezo-rt.md guarantee (exit codes, the session, the commands' sequence, the safe
state on a fault, the decode-error counts), never machine speed.
"""

import os
import pathlib
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import rig_from_protocol as rig  # noqa: E402

RATE_HZ = 2000
# Generous limits for a plain-Python rig on a loaded 2-core machine: 1000 stale periods
# (0.5 s) before the stale fault, 2000 missing ones before the dead link (the tests of
# those two paths set their own), and the rig's watchdog at 2000 periods (below).
STALE_AFTER = 1000
DEAD_AFTER = "2000"


def _binary(name):
    """The release binary `name` in $CARGO_TARGET_DIR or target/ (as .ci/run builds it)."""
    for d in [os.environ.get("CARGO_TARGET_DIR"), str(ROOT / "target")]:
        if d:
            p = pathlib.Path(d) / "release" / name
            if p.exists():
                return p
    pytest.skip(f"{name} not built (cargo build --release -p piezo-hw)")


@pytest.fixture(scope="module")
def piezo_rt():
    return _binary("piezo-rt")


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    """configs/pst150-1khz.toml (filters below 1 kHz) for 2 kHz: without its 0.75 ms
    loop.delay_s, which is longer than a 2 kHz period (piezo-rt raises 0 to 0.75 T)."""
    lines = []
    for line in (ROOT / "configs" / "pst150-1khz.toml").read_text().splitlines():
        if line.startswith("delay_s"):
            continue
        if line.startswith("stale_after_periods"):
            line = f"stale_after_periods = {STALE_AFTER}"
        lines.append(line)
    path = tmp_path_factory.mktemp("conformance") / "pst150-2khz.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(piezo_rt, config, protocol, *extra, fault=None, after_s=0.2, every=50, duration=0.6, dead_after=DEAD_AFTER):
    target = [str(piezo_rt), "--config", str(config), "--rate-hz", str(RATE_HZ), "--protocol", protocol]
    target += ["--duration", str(duration), *extra]
    if dead_after is not None:
        target += ["--dead-after", dead_after]
    # The rig's command watchdog at 2000 periods (1 s): the protocol's 5 (2.5 ms) would trip
    # on any stall of a loaded machine; these tests are not about it.
    return rig.run(protocol, target, fault=fault, after_s=after_s, every=every, timeout_s=20.0, watchdog_periods=2000)


def _safe_state_requested(r):
    """The target commanded the safe state: a command with the safe-state flag at the
    configuration's safe voltage (limits.safe_voltage_v = 0 V)."""
    assert r["safe_request_s"] is not None, r["stderr"]
    assert r["safe_request_voltage_v"] == 0.0


def _said(r, text):
    return text in (r["stderr"] + r["stdout"]).lower()


@pytest.mark.parametrize("protocol", ["serial", "slcan"])
def test_a_clean_run(piezo_rt, config, protocol, tmp_path):
    mcap_reader = pytest.importorskip("mcap.reader")
    log = tmp_path / "run.mcap"
    r = _run(piezo_rt, config, protocol, "--log", str(log), duration=1.0)
    assert r["exit_code"] == 0, r["stderr"]
    hello = r["hello"]
    assert (hello["major"], hello["rate_hz"]) == (1, RATE_HZ)
    assert hello["caps"] & rig.CAP_VOLTAGE
    assert bool(hello["caps"] & rig.CAP_PERIOD_SEQ) == (protocol == "serial")
    if protocol == "slcan":
        assert r["node"] == 1  # --node's default
        assert r["slcan_lines"][:3] == ["C", "S8", "O"]  # 1 Mbit/s
    s = r["summary"]
    assert s is not None, r["stdout"]
    # Each command's seq one more than the last (TCP loses nothing); every command
    # answered or counted missing; voltage set-points only, enabled, then safe at the end.
    assert r["commands"] == s["commands_sent"] > 0
    assert r["cmd_seq_gaps"] == 0
    assert s["commands_sent"] == s["measurements_received"] + s["measurements_missing"]
    assert s["measurements_received"] > 0
    assert set(r["flags_seen"]) == {rig.F_ENABLE | rig.F_VOLTAGE, rig.F_SAFE | rig.F_VOLTAGE}
    _safe_state_requested(r)
    assert r["target_heartbeats"] >= 3  # every 100 ms over about 1 s
    assert r["our_decode_errors"] == 0
    assert r["target_decode_errors"] == 0 == s["decode_errors"]
    with open(log, "rb") as f:
        reader = mcap_reader.make_reader(f)
        topics = {ch.topic for ch in reader.get_summary().channels.values()}
        n = sum(1 for _ in reader.iter_messages())
    assert {"/piezo/meta", "/piezo/sample"} <= topics
    assert n > 0


@pytest.mark.parametrize("protocol", ["serial", "slcan"])
def test_silent_rig_is_a_dead_link(piezo_rt, config, protocol):
    """No more measurements (heartbeats go on): the safe command, then the dead link after
    --dead-after (10) missing ones: exit 5."""
    r = _run(piezo_rt, config, protocol, fault="stop", dead_after=None)
    assert r["exit_code"] == 5, r["stderr"]
    assert _said(r, "dead link")
    _safe_state_requested(r)


def test_stale_measurements_fault(piezo_rt, config):
    """The dead-link limit out of the way: the stale fault itself, the safe command, exit 4."""
    r = _run(piezo_rt, config, "serial", fault="stop", dead_after="100000", duration=1.5)
    assert r["exit_code"] == 4, r["stderr"]
    assert _said(r, "stale")
    _safe_state_requested(r)


@pytest.mark.parametrize("protocol", ["serial", "slcan"])
def test_lost_rig_heartbeat_is_a_dead_link(piezo_rt, config, protocol):
    """Measurements go on, heartbeats stop: the rig is lost after 350 ms, exit 5."""
    r = _run(piezo_rt, config, protocol, fault="no_heartbeat", duration=1.5)
    assert r["exit_code"] == 5, r["stderr"]
    assert _said(r, "heartbeat")
    _safe_state_requested(r)


@pytest.mark.parametrize(
    ("protocol", "fault", "what"),
    [
        ("serial", "sensor_fault", "not finite"),  # SENSOR_FAULT: the position is NaN
        ("slcan", "full_scale", "out_of_range"),  # a code at full scale reads beyond it
        ("serial", "over_bits", "out_of_range"),  # a count above 2^bits - 1
        ("serial", "heartbeat_fault", "amplifier fault"),  # the rig's heartbeat: fault 2
        ("slcan", "safe_heartbeat", "safe state"),  # state 3 without a fault code
    ],
)
def test_faults_give_the_safe_state_and_exit_4(piezo_rt, config, protocol, fault, what):
    r = _run(piezo_rt, config, protocol, fault=fault)
    assert r["exit_code"] == 4, r["stderr"]
    assert _said(r, what), r["stderr"]
    _safe_state_requested(r)


@pytest.mark.parametrize(("protocol", "fault"), [("serial", "corrupt"), ("slcan", "corrupt"), ("serial", "garbage")])
def test_damaged_frames_are_counted_and_dropped(piezo_rt, config, protocol, fault):
    """A bad CRC / a non-hex digit / a malformed frame costs that frame only: counted in
    the target's decode errors (summary and heartbeat), the run goes on and ends with 0."""
    r = _run(piezo_rt, config, protocol, fault=fault, after_s=0.1, every=40)
    assert r["exit_code"] == 0, r["stderr"]
    assert r["injected"] > 0
    # each counted once; the last one may be unread when the target closes the link
    assert r["injected"] - 1 <= r["summary"]["decode_errors"] <= r["injected"]
    assert 0 < r["target_decode_errors"] <= r["injected"]


def test_major_version_mismatch(piezo_rt, config):
    r = _run(piezo_rt, config, "serial", fault="major")
    assert r["exit_code"] == 6, r["stderr"]
    assert r["commands"] == 0


def test_a_lower_granted_rate_is_run(piezo_rt, config):
    r = _run(piezo_rt, config, "serial", fault="grant_half")
    assert r["exit_code"] == 0, r["stderr"]
    assert r["summary"]["rate_hz"] == RATE_HZ // 2
    assert _said(r, f"granted {RATE_HZ // 2} hz")
