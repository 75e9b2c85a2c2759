"""piezo identify: the excitation (scenario ``identification``) and the fit of a stack to a log."""

from pathlib import Path

import numpy as np
import piezo_smc as ps
import pytest
from conftest import run_cli, stack_text
from piezo_smc import identification as idn
from piezo_smc import tuning

ROOT = Path(__file__).resolve().parents[1]


#: Stable gains for the flexure stage below (from `piezo tune`'s analysis stage,
#: `tuning.tune_toml(text, simulation=False)`); identification runs open loop, the
#: gains only make the configuration valid.
FLEXURE_GAINS = {
    "observer.c": 1.0e5,
    "observer.d": 9791.5,
    "observer.k_u": 3.088e-5,
    "controller.c": 31291.3,
    "controller.d": 31291.3,
    "controller.k_u": 3.088e-5,
    "force_controller.k_u": 5.26e-10,
    "filter.compensation_cutoff_hz": 1500.0,
    "filter.position_compensation_cutoff_hz": 1500.0,
    "filter.compensation_lead_s": 0.0,
}


def test_shipped_excitation_is_the_generated_one():
    for name in ("pst150.toml", "pst150-1khz.toml"):
        text = (ROOT / "configs" / name).read_text()
        shipped = idn.tomllib.loads(text)["scenario"]["identification"]
        assert idn.tomllib.loads(idn.excitation(text))["scenario"]["identification"] == shipped, name
        assert idn.with_excitation(text).count("[scenario.identification]") == 1


def test_excitation_scales_to_a_flexure_stage_and_stays_in_its_limits():
    # 100 g on 2 N/um, T 1.33 N/V, C 10 uF (first mode ~710 Hz): the default's 100 N
    # would push it 50 um; the generated load is 30 % of its blocked force at 50 V.
    text = stack_text(0.1, 2e6, 1.33, 10e-6)
    plan = idn.excitation_plan(idn.tomllib.loads(text))
    assert plan["load_n"] == 20.0 and plan["span_v"] == 100.0
    hyst = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 3e-5), ("b_f", 1.2e-5))}
    cfg = ps.Config.from_toml(tuning.set_values(idn.with_excitation(text), {**FLEXURE_GAINS, **hyst}))
    info = cfg.scenario_info("identification")
    assert info["mode"] == "open_loop" and info["duration_s"] == 1.75
    run = ps.simulate(cfg, "identification")
    assert run["first_fault"] is None
    slew = np.abs(np.diff(run["voltage_command_v"])).max() / cfg.sample_time_s
    assert slew <= 1e4 * (1 + 1e-9)  # the steps at the slew limit, the rest below half of it
    assert run["f_ext_n"].max() == 20.0
    assert run["x_m"].min() >= 0.0 and run["x_m"].max() < 0.9 * 100e-6


def test_identify_the_reference_rig_from_a_simulate_npz(tmp_path):
    # The prior is off by 7-10 % in k, T, a, b, alpha; the identification scenario
    # run on the true rig (noise 3 nm, 0.1 N) through `piezo simulate`.
    npz = tmp_path / "run.npz"
    p = run_cli("simulate", str(ROOT / "configs" / "pst150.toml"), "--scenario", "identification", "--out", str(npz))
    assert p.returncode == 0, p.stderr
    prior = {
        "nominal.stiffness_n_per_m": 14.6e6,
        "nominal.transformer_ratio_n_per_v": 6.44,
        "nominal.hysteresis.a_f": 5.5e-5,
        "nominal.hysteresis.b_f": 5.4e-6,
        "nominal.hysteresis.alpha_per_v": 0.0132,
    }
    src = tmp_path / "prior.toml"
    src.write_text(tuning.set_values(ps.DEFAULT_CONFIG_TOML, prior))
    out, rep = tmp_path / "stack.toml", tmp_path / "rep"
    p = run_cli(
        "identify", str(npz), "--config", str(src), "--out", str(out), "--report", str(rep), "--fit-from-s", "0.02"
    )
    assert p.returncode == 0, p.stderr
    assert "only locally well-posed" in p.stderr  # a = 50 uF >= 2 b + C = 16 uF
    assert "aliased" in p.stdout  # the 10 kHz mode at a 10 kHz rate: m and c kept
    assert run_cli("check-config", str(out)).returncode == 0
    assert {f.name for f in rep.iterdir()} == {"report.json", "fit.png", "loop.png"}
    got = idn.tomllib.loads(out.read_text())
    true = idn.tomllib.loads(ps.DEFAULT_CONFIG_TOML)["plant"]
    for key in ("stiffness_n_per_m", "transformer_ratio_n_per_v"):
        assert abs(got["nominal"][key] / true[key] - 1) < 0.03, key
        assert got["plant"][key] == got["nominal"][key]
    for key in ("a_f", "b_f", "alpha_per_v"):
        assert abs(got["nominal"]["hysteresis"][key] / true["hysteresis"][key] - 1) < 0.03, key
    assert got["nominal"]["mass_kg"] == true["mass_kg"]
    assert abs(got["sensors"]["position"]["noise_rms_m"] / 3e-9 - 1) < 0.05
    assert abs(got["sensors"]["force"]["noise_rms_n"] / 0.1 - 1) < 0.03
    import json

    r = json.loads((rep / "report.json").read_text())
    assert abs(r["loop_area_model_m_v"] / r["loop_area_measured_m_v"] - 1) < 0.1
    assert r["estimates"]["mass_kg"]["determined"] is False


def test_user_csv_layout_and_errors(tmp_path):
    cfg = ps.Config.default()
    run = ps.simulate(cfg, "identification")
    n = 4000
    cols = [
        run["time_s"],
        run["voltage_command_v"],
        run["voltage_measured_v"],
        run["x_measured_m"],
        run["f_measured_n"],
    ]
    csv = tmp_path / "mine.csv"
    np.savetxt(csv, np.column_stack([c[:n] for c in cols]), delimiter=",", header=",".join(idn.COLUMNS), comments="")
    d = idn.load_data(csv)
    assert abs(d.sample_time_s - 1e-4) < 1e-12 and np.allclose(
        d.position_m, run["x_measured_m"][:n], rtol=1e-15, atol=0
    )
    np.savez(tmp_path / "mine.npz", t_s=cols[0][:n], command_v=cols[1][:n], position_m=cols[3][:n])
    d = idn.load_data(tmp_path / "mine.npz")
    assert np.all(np.isnan(d.force_n)) and np.all(np.isnan(d.voltage_v))
    bad = tmp_path / "bad.csv"
    bad.write_text("time,volts\n0,1\n")
    try:
        idn.load_data(bad)
    except idn.IdentifyError as e:
        assert "t_s" in str(e) and "position_m" in str(e)
    else:
        raise AssertionError("missing columns accepted")
    np.savez(
        tmp_path / "gap.npz",
        t_s=np.r_[cols[0][:200], cols[0][300:500]],
        command_v=np.zeros(400),
        position_m=np.zeros(400),
    )
    try:
        idn.load_data(tmp_path / "gap.npz").check()
    except idn.IdentifyError as e:
        assert "uniformly" in str(e)
    else:
        raise AssertionError("non-uniform sampling accepted")


def _identify_stack(truth_text, prior_factors, hysteresis_prior):
    """Runs the identification scenario on the true rig of `truth_text` and
    identifies it from a prior with [nominal] scaled by `prior_factors` and the
    hysteresis values `hysteresis_prior`; returns the result and the true [plant]."""
    truth = ps.Config.from_toml(truth_text)
    r = ps.simulate(truth, "identification")
    assert r["first_fault"] is None
    data = idn.Data(
        r["time_s"], r["voltage_command_v"], r["x_measured_m"], r["voltage_measured_v"], r["f_measured_n"], "sim", 0.02
    )
    plant = idn.tomllib.loads(truth_text)["plant"]
    vals = {f"nominal.{k}": plant[k] * f for k, f in prior_factors.items()}
    vals.update({f"nominal.hysteresis.{k}": v for k, v in hysteresis_prior.items()})
    prior = ps.Config.from_toml(tuning.set_values(truth_text, vals))
    return idn.identify(data, prior), plant


def _assert_within(res, plant, keys, tol=0.03):
    for k in keys:
        true = plant["hysteresis"][k] if k in ("a_f", "b_f", "alpha_per_v") else plant[k]
        e = res.estimates[k]
        assert e.determined, (k, e.note)
        assert abs(e.value / true - 1) < tol, (k, e.value, true)
    assert abs(res.estimates["sensors.position.noise_rms_m"].value / 3e-9 - 1) < tol
    assert abs(res.estimates["sensors.force.noise_rms_n"].value / 0.1 - 1) < tol
    assert abs(res.loop_area_model / res.loop_area_measured - 1) < 0.1


def test_identify_a_slow_flexure_stage_with_its_mode():
    # 100 g on 2 N/um (first mode 712 Hz, below Nyquist at 10 kHz): m and c are fitted too.
    hyst = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 3e-5), ("b_f", 1.2e-5))}
    truth_text = tuning.set_values(idn.with_excitation(stack_text(0.1, 2e6, 1.33, 10e-6)), {**FLEXURE_GAINS, **hyst})
    factors = {"mass_kg": 1.08, "damping_n_s_per_m": 0.85, "stiffness_n_per_m": 1.1, "transformer_ratio_n_per_v": 0.92}
    res, plant = _identify_stack(truth_text, factors, {"a_f": 3.3e-5, "b_f": 1.1e-5, "alpha_per_v": 0.0132})
    _assert_within(res, plant, list(idn.PARAMETERS))
    assert res.warnings == []  # a = 30 uF < 2 b + C = 34 uF: well-posed
    assert not res.estimates["amplifier.time_constant_s"].determined  # 20 us at 10 kHz: below the resolution
    ps.Config.from_toml(res.text)


def test_identify_a_small_fast_stack_whose_mode_aliases():
    # 1 g on 20 N/um (first mode 22 kHz, aliased at 10 kHz), T 5 N/V, C 2 uF, with a prior
    # 8 % off in m and 15 % in c: m and c are not determined and stay at the prior, and the
    # identifiability check says which fitted values depend on them (the in-period ringing,
    # and with it the Duhem law's ratchet, moves a): those are not determined either.
    hyst = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 5e-6), ("b_f", 2e-6))}
    hyst.update({"plant.hysteresis.alpha_per_v": 0.02, "nominal.hysteresis.alpha_per_v": 0.02})
    truth_text = tuning.set_values(idn.with_excitation(stack_text(1e-3, 20e6, 5.0, 2e-6)), hyst)
    factors = {"mass_kg": 1.08, "damping_n_s_per_m": 0.85, "stiffness_n_per_m": 0.9, "transformer_ratio_n_per_v": 1.08}
    res, plant = _identify_stack(truth_text, factors, {"a_f": 5.4e-6, "b_f": 1.85e-6, "alpha_per_v": 0.018})
    for k in ("mass_kg", "damping_n_s_per_m"):
        e = res.estimates[k]
        assert not e.determined and "aliased" in e.note and e.value == e.prior
    a = res.estimates["a_f"]
    assert not a.determined and "apart from the kept prior mass_kg" in a.note, a.note
    determined = [k for k in idn.PARAMETERS if res.estimates[k].determined]
    assert {"stiffness_n_per_m", "transformer_ratio_n_per_v", "alpha_per_v"} <= set(determined)
    _assert_within(res, plant, determined)  # every value the check calls determined is within 3 %
    ps.Config.from_toml(res.text)


def test_without_a_load_t_is_kept_at_the_prior():
    cfg = ps.Config.default()
    r = ps.simulate(cfg, "e1_observer_trapezoid")
    data = idn.Data(r["time_s"], r["voltage_command_v"], r["x_measured_m"], r["voltage_measured_v"], r["f_measured_n"])
    prior = ps.Config.from_toml(tuning.set_values(ps.DEFAULT_CONFIG_TOML, {"nominal.transformer_ratio_n_per_v": 7.7}))
    res = idn.identify(data, prior)
    e = res.estimates["transformer_ratio_n_per_v"]
    assert not e.determined and e.value == 7.7 and "no load change" in e.note
    ps.Config.from_toml(res.text)


def test_a_log_on_the_rigs_timeline_with_the_command_in_effect():
    # Logged periods 0 1 2 5 6 7 8 (3 and 4 skipped); period 6 started 0.3 T late, period 7
    # 0.9 T late, period 2's measurement missing. The command computed in period i goes
    # out at the start of the next logged period. The rig held the command of period 2's
    # start through the gap (2 periods on its own clock: 1.5 and 2.5 T after it), and ran
    # one more before period 7's (1.6 T after period 6's).
    ts = 1e-3
    period = np.array([0, 1, 2, 5, 6, 7, 8])
    cmd = np.array([10.0, 11.0, 12.0, 15.0, 16.0, 17.0, 18.0])
    pos = np.array([0.0, 1.0, 2.0, 5.0, 6.0, 7.0, 8.0])
    held = np.array([False, False, True, False, False, False, False])
    jitter = np.array([0.0, 0.0, 0.0, 0.0, 0.3e-3, 0.9e-3, 0.0])
    t, command, (x,), out, free = idn._applied(period, ts, cmd, (pos,), held, jitter)
    assert free == 3 and np.allclose(t, np.arange(10) * ts)
    # command[j] takes effect in period j; the sample at j answers command[j - 1].
    assert list(command) == [10.0, 11.0, 11.0, 11.0, 12.0, 15.0, 15.0, 16.0, 17.0, 18.0]
    assert list(np.flatnonzero(np.isfinite(x))) == [0, 1, 2, 5, 6, 8, 9]
    assert list(x[[5, 6, 8, 9]]) == [5.0, 6.0, 7.0, 8.0]
    # Out of the contract: the missing one, the periods without a command, the sample
    # after the gap, the one 0.3 T late and the one after the rig's own period.
    assert list(np.flatnonzero(out)) == [2, 3, 4, 5, 6, 7, 8]
    # Consecutive periods on time: the log as it is.
    t, command, _, out, free = idn._applied(np.arange(4), ts, cmd[:4], (pos[:4],), np.zeros(4, bool), np.zeros(4))
    assert free == 0 and list(command) == list(cmd[:4]) and not out.any()


def test_the_rigs_period_counter_places_the_free_periods():
    # The log of the test above, from a rig that counts its periods in its seq
    # (RIG_PERIOD_SEQ): it did not see period 7's command late (1.6 T after the one
    # before it on the target's clock, less on the rig's: the delivery jitter) but saw
    # period 6's (1.3 T, not late to the target) 1.5 T after the last, and ran a period
    # of its own there. The counter moves that free period from before the sample of
    # period 7 to before that of period 6; the number of periods stays 10.
    ts = 1e-3
    period = np.array([0, 1, 2, 5, 6, 7, 8])
    cmd = np.array([10.0, 11.0, 12.0, 15.0, 16.0, 17.0, 18.0])
    pos = np.array([0.0, 1.0, np.nan, 5.0, 6.0, 7.0, 8.0])
    held = np.array([False, False, True, False, False, False, False])
    jitter = np.array([0.0, 0.0, 0.0, 0.0, 0.3e-3, 0.9e-3, 0.0])
    cmd_seq = np.arange(1, 8)
    rig_seq = np.array([0, 1, 0, 5, 7, 8, 9])  # 0 where no fresh measurement came
    report = {}
    t, command, (x,), out, free = idn._applied(period, ts, cmd, (pos,), held, jitter, rig_seq, cmd_seq, report)
    assert free == 3 and np.allclose(t, np.arange(10) * ts) and report == {"moved": 2, "unexplained": 0}
    assert list(np.flatnonzero(np.isfinite(x))) == [0, 1, 5, 7, 8, 9]
    assert list(x[[5, 7, 8, 9]]) == [5.0, 6.0, 7.0, 8.0]
    assert list(command) == [10.0, 11.0, 11.0, 11.0, 12.0, 12.0, 15.0, 16.0, 17.0, 18.0]
    assert list(np.flatnonzero(out)) == [2, 3, 4, 5, 6, 7, 8]
    # A free period where the send times show none at all (every command on time to
    # the target): the counter inserts it, and the sample after it is out of contract.
    n = 6
    rig_seq = np.array([0, 1, 2, 4, 5, 6])
    t, command, (x,), out, free = idn._applied(
        np.arange(n), ts, cmd[:n], (pos[[0, 1, 3, 4, 5, 6]],), np.zeros(n, bool), np.zeros(n), rig_seq, np.arange(n)
    )
    assert free == 1 and len(t) == 7 and list(np.flatnonzero(np.isfinite(x))) == [0, 1, 2, 4, 5, 6]
    assert list(command[:5]) == [10.0, 11.0, 11.0, 12.0, 15.0] and list(np.flatnonzero(out)) == [3, 4]
    # Fewer rig periods than commands (a command lost on the way): not explained by the
    # counter, the send times decide, and the report says so.
    report = {}
    rig_seq = np.array([0, 1, 2, 3, 3, 4])
    t, *_, free = idn._applied(
        np.arange(n), ts, cmd[:n], (), np.zeros(n, bool), np.zeros(n), rig_seq, np.arange(n), report
    )
    assert free == 0 and len(t) == n and report == {"moved": 0, "unexplained": 1}


def test_the_rigs_period_counter_takes_away_more_free_periods_than_gaps():
    # Three late sends (1.7, 2.8 and 1.6 periods: 1 + 2 + 1 free periods by the send
    # times) between two fresh samples, where the rig counted none of its own (it got
    # each command sooner after the last than the target sent it). All four go, one at
    # a time, and no gap is left with a negative count: CI-K's round trip, where taking
    # them round-robin over the gaps that had one gave -1, and a later row written over
    # an earlier one.
    ts = 1e-3
    period = np.array([0, 1, 4, 6, 7, 8])  # sent at 0, 1.7, 4.5, 6.1, 7.1, 8.1 ms
    jitter = np.array([0.0, 0.7, 0.5, 0.1, 0.1, 0.1]) * 1e-3
    n = len(period)
    held = np.array([False, True, True, True, False, False])
    pos = np.where(held, np.nan, np.arange(n, dtype=float))
    rig_seq = np.array([0, 0, 0, 0, 4, 5])  # 4 periods for the 4 commands: none of its own
    report = {}
    t, command, (x,), out, free = idn._applied(
        period, ts, np.arange(n, dtype=float), (pos,), held, jitter, rig_seq, np.arange(n), report
    )
    assert report == {"moved": 4, "unexplained": 0} and free == 0 and len(t) == n
    assert list(np.flatnonzero(np.isfinite(x))) == [0, 4, 5] and list(x[[4, 5]]) == [4.0, 5.0]
    assert list(command) == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]


_OLD_FIELDS = (
    "t_s:f64:0,reference:f64:8,position_m:f64:16,force_n:f64:24,voltage_v:f64:32,command_v:f64:40,"
    "x_hat_m:f64:48,u_c_v:f64:56,f_ext_hat_n:f64:64,error:f64:72,period:u32:80,rig_status:u16:84,"
    "flags:u8:86,state:u8:87,fault_code:u16:88,cmd_seq:u16:90,jitter_us:f32:92,rtt_us:f32:96,"
    "compute_us:f32:100"
)


def _write_log(path, rows, with_rig_seq):
    """A piezo-rt MCAP log of ``rows`` (dict of arrays), in the layout before
    ``rig_seq`` (104-byte records, no ``rig_seq_counts_periods``) or after it."""
    import json
    import struct

    from mcap.writer import Writer
    from piezo_smc import mcaplog

    fields, record_len = _OLD_FIELDS, 104
    if with_rig_seq:
        fields, record_len = fields + ",rig_seq:u16:104", 112
    dtype = mcaplog._dtype(fields, record_len)
    n = len(rows["t_s"])
    rec = np.zeros(n, dtype=dtype)
    for k, v in rows.items():
        rec[k] = v
    meta = {"program": "piezo-rt", "scenario": "identification", "rate_hz": 1000.0}
    if with_rig_seq:
        meta["rig_seq_counts_periods"] = True
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        md = {"fields": fields, "record_len": str(record_len), "header_len": "16"}
        batch = w.register_channel("/piezo/batch", "piezo-sample-batch-v1", 0, md)
        meta_ch = w.register_channel("/piezo/meta", "json", 0)
        w.add_message(meta_ch, 0, json.dumps(meta).encode(), 0)
        header = struct.pack("<QII", 0, n, record_len)
        w.add_message(batch, 0, header + rec.tobytes(), 0)
        w.finish()


def test_load_data_reads_old_logs_and_uses_the_rigs_counter_in_new_ones(tmp_path):
    # 200 periods at 1 kHz, every command on time to the target, every measurement
    # fresh; the rig ran one period of its own before the sample of row 100 (its
    # counter jumps by 2 there), which the send times cannot show.
    pytest.importorskip("mcap")
    from piezo_smc import mcaplog

    n = 200
    k = np.arange(n)
    rows = {
        "t_s": k * 1e-3,
        "position_m": 1e-6 * np.sin(k / 10.0),
        "command_v": 10.0 + np.sin(k / 7.0),
        "period": k,
        "flags": np.ones(n),
        "cmd_seq": k + 1,
        "jitter_us": np.full(n, 20.0),
    }
    old = tmp_path / "old.mcap"
    _write_log(old, rows, with_rig_seq=False)
    assert "rig_seq" not in mcaplog.load(old)
    d = idn.load_data(old)
    assert not d.rig_seq_timeline and len(d.t_s) == n and d.skipped_periods == 0
    new = tmp_path / "new.mcap"
    _write_log(new, dict(rows, rig_seq=k + (k >= 100)), with_rig_seq=True)
    raw = mcaplog.load(new)
    assert list(raw["rig_seq"][98:102]) == [98, 99, 101, 102]
    d = idn.load_data(new)
    assert d.rig_seq_timeline and len(d.t_s) == n + 1 and d.skipped_periods == 1
    assert np.isnan(d.position_m[100]) and d.position_m[101] == rows["position_m"][100]
    assert d.out_of_contract[100] and d.out_of_contract[101] and np.count_nonzero(d.out_of_contract) == 2
    # The free period (99, from sample 99 to the inserted 100) held the command in effect
    # before it; the late command acts in period 100, answered by the sample at 101.
    assert d.command_v[99] == d.command_v[98] == rows["command_v"][98]
    assert d.command_v[100] == rows["command_v"][99]


def test_round_trip_over_the_hardware_path(tmp_path):
    """The excitation through piezo-rt on the emulated rig (TCP, the serial framing,
    1 kHz), with the target stalled now and then, the MCAP log, `piezo identify`. Skips
    without the `mcap` package or the built binaries (cargo build --release -p piezo-hw).
    The serial framing carries the rig's own seq, its period counter (RIG_PERIOD_SEQ,
    docs/protocol.md), so the log's timeline is checked against the plant's exactly;
    classic CAN has no room for it (the inference from the send times alone is tested
    in test_late_commands_put_the_log_on_the_rigs_timeline and the tests above)."""
    import json
    import os
    import signal
    import subprocess
    import threading
    import time

    import pytest

    pytest.importorskip("mcap")
    from piezo_smc import mcaplog
    from test_hw_slcan import _binary as _any_binary

    # The release builds only (.ci/run builds them): the debug emulator, unoptimised,
    # falls behind the 1 kHz clock it must hold on a loaded machine and runs periods of
    # its own that no late command in the log explains (the check below failed so with
    # the debug binaries in .ci/run; the release ones passed 3 of 3 runs at load ~10).
    def _binary(name):
        return _any_binary(name, profiles=("release",))

    # The data path is under test here, not this shared machine's timing: the link's
    # staleness limit, the rig's command watchdog and the dead-link limit are widened to
    # 1000-2000 periods (1-2 s; the 9 s excitation at 1 kHz otherwise meets a scheduling
    # stall now and then under load, and a shared 2-core CI machine stalls for tens to
    # hundreds of ms). The tests of those limits are in crates/piezo-hw/tests/rt_emu.rs.
    # Where the load made periods run out of the timing contract (skipped, commands
    # late, measurements missing), load_data puts the log on the rig's timeline and the
    # fit leaves those periods out, and says how many.
    shipped = ROOT / "configs" / "pst150-1khz.toml"
    cfg = tmp_path / "pst150-1khz.toml"
    cfg.write_text(tuning.set_values(shipped.read_text(), {"limits.stale_after_periods": 1000}))
    emu = subprocess.Popen(
        [
            str(_binary("piezo-rig-emu")),
            "--listen",
            "127.0.0.1:0",
            "--once",
            "--watchdog",
            "1000",
            "--config",
            str(cfg),
            "--scenario",
            "identification",
            "--protocol",
            "serial",
            "--trace",
            str(tmp_path / "plant.csv"),
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    log = tmp_path / "ident.mcap"
    try:
        addr = emu.stdout.readline().strip().split(" ", 1)[1]
        cmd = [str(_binary("piezo-rt")), "--config", str(cfg), "--scenario", "identification"]
        cmd += ["--link", f"tcp://{addr}", "--protocol", "serial", "--log", str(log), "--dead-after", "2000"]
        rt = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # Stalls of the target as a loaded machine makes them, injected: stopped for
        # 3 ms every 0.4 s (late commands, skipped periods, missing measurements; the
        # rig runs periods on its own clock). What is asserted below holds however many
        # of them land, and wherever.
        done = threading.Event()

        def stall():
            while not done.wait(0.4):
                try:
                    os.kill(rt.pid, signal.SIGSTOP)
                    time.sleep(3e-3)
                    os.kill(rt.pid, signal.SIGCONT)
                except ProcessLookupError:
                    return

        staller = threading.Thread(target=stall, daemon=True)
        staller.start()
        try:
            stdout, stderr = rt.communicate(timeout=120)
        finally:
            done.set()
            staller.join()
            if rt.poll() is None:
                os.kill(rt.pid, signal.SIGCONT)
                rt.kill()
                rt.wait()
        assert rt.returncode == 0, stderr
        summary = json.loads(stdout.split("piezo-rt summary ", 1)[1].splitlines()[0])
        # The rig's counters line comes when the connection has ended and its plant
        # timeline is written (--once: then it exits).
        stats = json.loads(emu.communicate(timeout=60)[0].strip().splitlines()[-1])
    finally:
        emu.kill()
        emu.wait()
    data = idn.load_data(log)
    # What the emulated plant did (--trace), against what the log says. Every command
    # sent reached the plant, in order, with the logged value (5 mV on the wire); the
    # log's samples are the plant's positions (3 nm of gauge noise); and the plant ran
    # periods on its own clock only where the log shows the loop late (skipped periods
    # or a late command: out of the timing contract, left out of the fit).
    plant = np.genfromtxt(tmp_path / "plant.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert stats["commands"] == summary["commands_sent"]
    commanded = np.flatnonzero(plant["kind"] == "command")
    assert len(commanded) == summary["commands_sent"]
    raw = mcaplog.load(log)
    n_log = len(raw["t_s"])
    assert np.abs(plant["command_v"][commanded[1:n_log]] - raw["command_v"][: n_log - 1]).max() < 5e-3
    fresh = (raw["flags"].astype(int) & 0b1) != 0  # FLAG_FRESH (docs/mcap-log.md)
    seen = plant["x_m"][commanded[:n_log]]
    assert np.abs(raw["position_m"][fresh] - seen[fresh]).max() < 10 * 3e-9
    # The rig's period counter (its seq, RIG_PERIOD_SEQ over the serial framing) is in
    # every fresh sample of the log: the index of the plant's period it ended, mod 2^16,
    # the plant's own periods (no command for 1.5 periods) included.
    assert raw["meta"][0]["rig_seq_counts_periods"] is True
    assert np.array_equal(raw["rig_seq"][fresh], commanded[:n_log][fresh] % 65536)
    # load_data builds its timeline from it: every fresh sample lands in the period of
    # the plant that took it, so every period the plant ran on its own clock up to the
    # last fresh sample is on the timeline, where it ran (the send times alone cannot
    # say that: the rig's and the target's gaps differ by the delivery jitter).
    assert data.rig_seq_timeline
    rows = np.flatnonzero(fresh)
    assert np.array_equal(data.position_m[commanded[rows]], raw["position_m"][rows])
    last = rows[-1]
    free_in_plant = int(np.count_nonzero(plant["kind"][: commanded[last] + 1] == "free"))
    # On the timeline: the periods before the last fresh sample, less the logged rows.
    free_on_timeline = int(np.flatnonzero(np.isfinite(data.position_m))[-1]) - last
    assert free_on_timeline == free_in_plant, (free_on_timeline, free_in_plant)
    # ... and each with the command the plant held in it: over every step between two
    # consecutive fresh rows (where the counter says exactly where the free periods were).
    steps = rows[1:][np.diff(rows) == 1]
    periods = np.concatenate([np.arange(commanded[b - 1] + 1, commanded[b] + 1) for b in steps])
    assert np.abs(data.command_v[periods - 1] - plant["command_v"][periods]).max() < 5e-3
    # Up to the end of the log: as many periods as the plant ran, but for the rows after
    # the last fresh sample (if any), which only the send times place. There a late
    # command's gap, as the rig saw it, differs from the sent one by the delivery
    # jitter of both commands: it ran between none and one more than the free periods
    # the send times give (CI-K: a 2.53-period send gap that the rig saw under 1.5).
    send_s = raw["period"] * 1e-3 + raw["jitter_us"] * 1e-6
    tail_gaps = np.diff(send_s)[last:] / 1e-3
    tail_late = tail_gaps > 1.0 + idn.LATE_COMMAND_FRACTION
    tail_free = np.where(tail_gaps >= idn.RIG_FREE_RUN_PERIODS, np.floor(tail_gaps - idn.RIG_FREE_RUN_PERIODS) + 1, 0)
    tail_slack = int(np.sum(tail_free[tail_late] + 1))
    assert abs(len(data.t_s) - (commanded[n_log - 1] + 1)) <= tail_slack, (tail_gaps, len(data.t_s))
    # What the send times alone would have said (the timeline of classic CAN and of older
    # logs), for the record: the free periods they put elsewhere.
    report = {}
    ts_log = 1e-3
    idn._applied(
        raw["period"],
        ts_log,
        raw["command_v"],
        (),
        ~fresh,
        raw["jitter_us"] * 1e-6,
        raw["rig_seq"],
        raw["cmd_seq"],
        report,
    )
    print(
        "free periods of the plant:",
        int(np.count_nonzero(plant["kind"] == "free")),
        "up to the last fresh sample:",
        free_in_plant,
        "moved from the send-time inference by the rig's seq:",
        report,
    )
    assert report["unexplained"] == 0
    assert data.fit_from_s == 0.02 and abs(data.sample_time_s - 1e-3) < 1e-9
    # A loop more than a period behind skips periods of the schedule and counts them
    # (this machine's load, not the path): the log has a row for every other period.
    # load_data fills in the periods the rig ran on its own clock, which need not be as
    # many (CI-A, under load: the target skipped 151, the plant ran 148 free periods, 135
    # of them up to the last fresh sample): a skip after a command that went out late can
    # leave the rig a gap under its free-run threshold, and a late command without a skip
    # gives it one. Up to the last fresh sample the timeline has exactly the plant's
    # (above); after it, those that the send times give (within the tail's slack).
    if summary["log_dropped"] == 0:
        assert n_log + summary["skipped_periods"] == summary["periods"], (n_log, summary)
    free_logged = int(np.count_nonzero(plant["kind"][: commanded[n_log - 1] + 1] == "free"))
    assert free_in_plant <= data.skipped_periods <= free_logged + tail_slack, (
        data.skipped_periods,
        free_in_plant,
        free_logged,
        tail_slack,
    )
    assert len(data.t_s) == summary["periods"] + data.skipped_periods - summary["skipped_periods"]
    prior = {
        "nominal.stiffness_n_per_m": 14.6e6,
        "nominal.transformer_ratio_n_per_v": 6.44,
        "nominal.hysteresis.a_f": 5.5e-5,
        "nominal.hysteresis.b_f": 5.4e-6,
        "nominal.hysteresis.alpha_per_v": 0.0132,
    }
    src = tmp_path / "prior.toml"
    src.write_text(tuning.set_values(cfg.read_text(), prior))
    out = tmp_path / "stack.toml"
    # (The fit's time is this machine's: a generous limit only against a hang.)
    p = run_cli("identify", str(log), "--config", str(src), "--out", str(out), timeout=1800)
    assert p.returncode == 0, p.stderr
    assert run_cli("check-config", str(out)).returncode == 0
    got = idn.tomllib.loads(out.read_text())["nominal"]
    true = idn.tomllib.loads(cfg.read_text())["plant"]
    errors = {k: got[k] / true[k] - 1 for k in ("stiffness_n_per_m", "transformer_ratio_n_per_v")}
    errors.update({k: got["hysteresis"][k] / true["hysteresis"][k] - 1 for k in ("a_f", "b_f", "alpha_per_v")})
    print(
        "round trip:",
        summary["skipped_periods"],
        "skipped,",
        stats["free_periods"],
        "free periods of the rig,",
        {k: f"{100 * e:+.2f} %" for k, e in errors.items()},
    )
    for key in ("stiffness_n_per_m", "transformer_ratio_n_per_v"):
        assert abs(got[key] / true[key] - 1) < 0.03, key
    # At 1 kHz the excitation's sweeps run longer (identification.SWEEP_SAMPLES), so the
    # Duhem a and alpha have a relative std below 1 % there; with the true m and c in the
    # prior every value lands within 3 %. The identifiability check states that they
    # depend on the kept (aliased) m (docs/identify.md).
    for key in ("a_f", "b_f", "alpha_per_v"):
        assert abs(got["hysteresis"][key] / true["hysteresis"][key] - 1) < 0.03, key
    assert "apart from the kept prior mass_kg" in p.stdout
    # The periods out of the timing contract (every skipped one among them), left out
    # and counted in the report.
    window = data.t_s >= data.fit_from_s
    out_of_contract = int(np.count_nonzero(data.out_of_contract & window))
    assert np.count_nonzero(data.out_of_contract) >= data.skipped_periods
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("left out of the fit: "))
    excluded = int(line.split()[5])
    assert f", {out_of_contract} out of the timing contract" in line and excluded >= out_of_contract, line
