"""Any reference and any force from Python; editable, comparable, picklable
configurations; run files (docs/run-files.md)."""

import json
import multiprocessing
import pickle

import numpy as np
import piezo_smc as ps
import pytest
from conftest import run_cli
from piezo_smc import Config, ConfigError, Simulation, simulate

E3 = "e3_closed_loop_compensated"
E5 = "e5_force_estimation"


def test_simulate_own_reference_matches_the_scenario(default_config):
    """The scenario's reference, sampled at Ts and given as an array, gives the
    same run up to the reference's derivatives: the feed-forward gets the
    forward difference instead of the analytic rate (a sine here)."""
    ts = default_config.sample_time_s
    base = simulate(default_config, E3)
    run = simulate(default_config, E3, reference=base["reference"])
    assert run["scenario"] == E3 and run["mode"] == "position" and run["compensation"] is True
    np.testing.assert_array_equal(run["reference"], base["reference"])
    np.testing.assert_array_equal(run["time_s"], np.arange(len(base["time_s"])) * ts)
    sel = run["time_s"] >= default_config.scenario_info(E3)["metric_from_s"]
    err = run["reference"][sel] - run["x_m"][sel]
    err_base = base["reference"][sel] - base["x_m"][sel]
    assert np.sqrt(np.mean(err**2)) < 1.5 * np.sqrt(np.mean(err_base**2)) + 5e-9
    assert run["first_fault"] is None


def test_simulate_without_scenario():
    cfg = Config.default()
    ts = cfg.sample_time_s
    n = 3000
    t = np.arange(n) * ts
    ref = 30e-6 + 10e-6 * np.sin(2 * np.pi * 20 * t)
    run = simulate(cfg, reference=ref)
    assert run["scenario"] is None and run["mode"] == "position"
    assert run["compensation"] is True and run["feedforward"] is True and run["seed"] == 1
    assert run["sample_time_s"] == ts and len(run["x_m"]) == n
    assert run["first_fault"] is None
    # It tracks: after the start-up transient the error is a small part of the motion.
    late = t > 0.05
    assert np.max(np.abs(ref[late] - run["x_m"][late])) < 1e-6
    # Options apply; integer dtypes are accepted.
    off = simulate(cfg, reference=np.full(n, 20, dtype=np.int64) * 1e-6, compensation=False, seed=3)
    assert off["compensation"] is False and off["seed"] == 3
    ol = simulate(cfg, reference=np.full(100, 10, dtype=np.int32), mode="open_loop")
    assert ol["mode"] == "open_loop" and ol["v_ctr_v"][-1] == pytest.approx(10.0)


def test_simulate_external_force_array():
    """A prescribed force given as samples equals the same force from a scenario;
    the load cell and the record carry it."""
    cfg = Config.default()
    ts = cfg.sample_time_s
    n = 2000
    t = np.arange(n) * ts
    force = np.where(t >= 0.05, 40.0, 0.0)
    ref = np.full(n, 20e-6)
    run = simulate(cfg, reference=ref, external_force=force)
    np.testing.assert_array_equal(run["f_ext_n"], force)
    assert abs(np.mean(run["f_measured_n"][t > 0.1] - 40.0)) < 0.1
    # The closed loop rejects the load: position back near the reference.
    assert abs(run["x_m"][-1] - 20e-6) < 0.2e-6
    # A smooth load as samples and as a scenario environment give the same run
    # within the linear interpolation between samples.
    smooth = 20.0 - 20.0 * np.cos(2 * np.pi * 5.0 * t)
    run = simulate(cfg, reference=ref, external_force=smooth)
    cfg2 = cfg.replace(
        {
            "scenario.load": {
                "mode": "position",
                "compensation": True,
                "duration_s": n * ts,
                "reference": {"kind": "constant", "value": 20e-6},
                "external_force": {
                    "kind": "prescribed",
                    "force_n": {
                        "kind": "sine",
                        "offset": 20.0,
                        "amplitude": 20.0,
                        "frequency_hz": 5.0,
                        "phase_rad": -np.pi / 2,
                    },
                },
            }
        }
    )
    env = simulate(cfg2, "load")
    np.testing.assert_allclose(env["f_ext_n"], smooth, atol=1e-9)
    assert np.max(np.abs(env["x_m"] - run["x_m"])) < 5e-9
    # Force only, with a scenario: its reference, the given force.
    e5 = simulate(cfg, E5, external_force=np.zeros(500))
    assert len(e5["x_m"]) == 500 and np.all(e5["f_ext_n"] == 0.0)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({}, ValueError, "scenario name or a reference"),
        ({"reference": np.zeros((10, 2))}, ValueError, r"reference must be a 1-D array.*shape \[10, 2\]"),
        ({"reference": np.zeros(0)}, ValueError, "reference must not be empty"),
        ({"reference": np.array([0.0, np.nan, 1.0])}, ValueError, r"reference\[1\] is NaN: every sample must be"),
        ({"reference": np.array([0.0, np.inf])}, ValueError, r"reference\[1\] is inf"),
        ({"reference": np.zeros(4, dtype=complex)}, TypeError, "reference must hold real numbers.*complex"),
        ({"reference": np.array(["a", "b"])}, TypeError, "reference must hold real numbers"),
        ({"reference": np.zeros(4, dtype=bool)}, TypeError, "reference must hold real numbers.*bool"),
        ({"reference": np.zeros(4), "external_force": np.zeros(5)}, ValueError, "got 4 and 5"),
        ({"reference": np.zeros(4), "external_force": [0.0, 1.0, np.nan, 0.0]}, ValueError, r"external_force\[2\]"),
        ({"reference": np.zeros(4), "mode": "velocity"}, ValueError, "unknown mode `velocity`"),
    ],
)
def test_simulate_refuses_bad_arrays(default_config, kwargs, exc, match):
    with pytest.raises(exc, match=match):
        simulate(default_config, **kwargs)


def test_simulate_accepts_lists_and_views(default_config):
    a = simulate(default_config, reference=[1e-6] * 50)
    b = simulate(default_config, reference=np.full(100, 1e-6)[::2])
    np.testing.assert_array_equal(a["x_m"], b["x_m"])


def test_simulation_step_with_setpoints():
    cfg = Config.default()
    sim = Simulation(cfg)
    assert sim.scenario is None and sim.periods is None and not sim.ended
    assert sim.mode == "position" and sim.compensation
    ref = np.full(300, 15e-6)
    run = simulate(cfg, reference=ref)
    for k in range(300):
        rec = sim.step(15e-6)
        assert rec["x_m"] == run["x_m"][k], k
    assert sim.period == 300 and not sim.ended and sim.fault is None
    with pytest.raises(ValueError, match="no scenario: pass a setpoint"):
        sim.step()
    with pytest.raises(TypeError, match="not iterable"):
        iter(sim)
    with pytest.raises(ValueError, match="need a setpoint"):
        Simulation(cfg, E3).step(rate=1.0)
    rec = sim.step(15e-6, rate=0.0, accel=0.0, external_force_n=25.0)
    assert rec["f_ext_n"] == 25.0


def test_simulation_says_when_the_scenario_ended():
    cfg = Config.default().replace(
        {"scenario.e3_closed_loop_compensated.duration_s": 0.01, "scenario.e3_closed_loop_compensated.metric_from_s": 0}
    )
    sim = Simulation(cfg, E3, seed=2)
    assert sim.periods == 100 and sim.scenario == E3
    recs = list(sim)
    assert len(recs) == 100 and sim.ended and sim.period == 100
    with pytest.raises(RuntimeError, match="ended after 100 periods"):
        sim.step()
    run = simulate(cfg, E3, seed=2)
    assert [r["x_m"] for r in recs] == list(run["x_m"])
    rec = sim.step(run["reference"][-1])  # own setpoints go on
    assert sim.period == 101 and np.isfinite(rec["x_m"])


def test_config_replace():
    cfg = Config.default()
    new = cfg.replace({"plant.mass_kg": 3.0e-3, "plant.hysteresis.alpha_per_v": 0.013})
    assert new != cfg and new == new.replace({})
    assert new.to_dict()["plant"]["mass_kg"] == 3.0e-3
    assert new.to_dict()["plant"]["hysteresis"]["alpha_per_v"] == 0.013
    assert cfg.to_dict()["plant"]["mass_kg"] == 3.4e-3  # the original is unchanged
    assert "# the simulated rig's true stack" in new.text  # comments kept
    assert new.replace({"plant.mass_kg": 3.4e-3, "plant.hysteresis.alpha_per_v": 0.012}) == cfg
    # A key the file leaves out (a default) can be set, and removed again with None.
    assert cfg.replace({"limits.stale_after_periods": 5}).to_dict()["limits"]["stale_after_periods"] == 5
    s = cfg.replace({"simulator": None})
    assert "simulator" not in s.to_dict() and "[simulator]" not in s.text
    # defaults=True: the settings in effect, each left-out key at its documented default.
    bare = cfg.replace({"simulator": None, "limits": None, "filter.velocity_cutoff_hz": None})
    full = bare.to_dict(defaults=True)
    assert full["simulator"] == {"substeps": 13, "scheme": "exponential"}
    assert full["limits"]["slew_rate_v_per_s"] == 1.0e4 and full["filter"]["velocity_cutoff_hz"] == 2000.0
    assert full["filter"]["compensation_cutoff_hz"] == cfg.to_dict()["filter"]["compensation_cutoff_hz"]  # as written
    assert full["loop"]["delay_s"] == 0.0 and full["scenario"] == bare.to_dict()["scenario"]
    assert Config.from_dict(full) == bare
    # Removing a scenario.
    assert E5 not in cfg.replace({f"scenario.{E5}": None}).scenario_names()


@pytest.mark.parametrize(
    ("changes", "exc", "match"),
    [
        ({"plant.mass_kg": -1.0}, ConfigError, r"plant\.mass_kg.*must be finite, between 1e-9 and 1e3 kg"),
        ({"plant.masss_kg": 1.0}, ConfigError, "masss_kg"),
        ({"plant.mass_kg": "heavy"}, ConfigError, "mass_kg"),
        ({"plant.mass_kg.x": 1.0}, ValueError, r"`plant\.mass_kg` is not a table"),
        ({"plant..mass_kg": 1.0}, ValueError, "not a dotted key"),
        ({1: 1.0}, TypeError, "dotted strings"),
        ({"plant.mass_kg": object()}, TypeError, "cannot store a object"),
    ],
)
def test_config_replace_errors(changes, exc, match):
    with pytest.raises(exc, match=match):
        Config.default().replace(changes)


def test_config_dict_round_trip_and_equality():
    cfg = Config.default()
    d = cfg.to_dict()
    assert set(d) >= {"plant", "amplifier", "loop", "scenario"}
    assert isinstance(d["sensors"]["position"]["range_m"], list) and isinstance(d["plant"]["mass_kg"], float)
    back = Config.from_dict(d)
    assert back == cfg and not (back != cfg)
    assert back.text != cfg.text  # regenerated text, same values
    assert cfg != "not a config" and cfg != 1
    with pytest.raises(TypeError):
        hash(cfg)
    d["plant"]["stiffness_n_per_m"] = 0.0
    with pytest.raises(ConfigError, match="stiffness_n_per_m"):
        Config.from_dict(d)


def _e3_rms(cfg):
    run = simulate(cfg, reference=np.full(200, 10e-6))
    return float(run["x_m"][-1])


def test_config_pickles_for_multiprocessing():
    cfg = Config.default().replace({"plant.mass_kg": 3.2e-3})
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg and back.text == cfg.text
    expected = _e3_rms(cfg)
    with multiprocessing.get_context("spawn").Pool(1) as pool:
        got = pool.map(_e3_rms, [cfg])
    assert got == [expected]


def test_run_file_round_trip(tmp_path):
    cfg = Config.default().replace(
        {"scenario.e3_closed_loop_compensated.duration_s": 0.02, "scenario.e3_closed_loop_compensated.metric_from_s": 0}
    )
    run = simulate(cfg, E3)
    path = tmp_path / "e3.npz"
    ps.save_run(path, run, cfg)
    back = ps.load_run(path)
    for f in ps.RECORD_FIELDS:
        np.testing.assert_array_equal(back[f], run[f])
        assert back[f].dtype == run[f].dtype
    assert back["config"] == cfg and back["config_toml"] == cfg.text
    assert back["sample_time_s"] == cfg.sample_time_s and back["periods"] == 200
    assert back["scenario"] == E3 and back["mode"] == "position" and back["first_fault"] is None
    assert back["units"]["x_m"] == "m" and back["units"]["reference"] == "m"
    assert back["units"]["voltage_v"] == "V" and back["units"]["f_ext_n"] == "N"
    assert back["units"]["time_s"] == "s" and back["units"]["fault_code"] == ""
    # Plain numpy reads it without pickles.
    with np.load(path, allow_pickle=False) as raw:
        meta = json.loads(str(raw["metadata"][()]))
    assert meta["format"] == "piezo-smc-run" and meta["version"] == 1
    # A run file with a fault keeps it.
    bad = simulate(cfg, reference=np.r_[np.full(50, 10e-6), np.full(50, 90e-6)])
    assert bad["first_fault"] is not None
    ps.save_run(tmp_path / "bad.npz", bad, cfg)
    b = ps.load_run(tmp_path / "bad.npz")
    assert b["first_fault"] == bad["first_fault"] and b["first_fault_time_s"] == bad["first_fault_time_s"]
    assert b["scenario"] is None and b["units"]["reference"] == "m"
    # Not a run file.
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a piezo-smc run file"):
        ps.load_run(tmp_path / "plain.npz")


def test_load_samples(tmp_path):
    ts = 1e-4
    p = tmp_path / "ref.csv"
    p.write_text(
        "# a comment\ntime_s,reference,external_force_n,note\n0.0,1e-6,0,1\n0.0001,2e-6,5,2\n0.0002,3e-6,5,3\n"
    )
    ref, force = ps.load_samples(p, ts)
    np.testing.assert_array_equal(ref, [1e-6, 2e-6, 3e-6])
    np.testing.assert_array_equal(force, [0.0, 5.0, 5.0])
    q = tmp_path / "ref.npz"
    np.savez(q, reference=np.zeros(4))
    ref, force = ps.load_samples(q, ts)
    assert len(ref) == 4 and force is None
    cases = {
        "time_s,reference\n0.0,0\n0.0002,0\n": r"time_s\[1\] = 0.0002 s, expected 0.0001",
        "reference\n0\nabc\n": r"data row 3, column `reference`: 'abc' is not a number",
        "reference\n0\nnan\n": r"`reference`\[1\] is nan",
        "x,y\n0,0\n": "no `reference` column",
        "reference,external_force_n\n0,1\n0\n": "data row 3 has 1 values",
        "": "empty CSV",
    }
    for text, match in cases.items():
        p.write_text(text)
        with pytest.raises(ValueError, match=match):
            ps.load_samples(p, ts)
    with pytest.raises(ValueError, match=r"expected a \.csv or \.npz"):
        ps.load_samples(tmp_path / "ref.txt", ts)


def test_cli_simulate_reference(tmp_path, root):
    ts = Config.default().sample_time_s
    n = 500
    ref = np.full(n, 12e-6)
    src = tmp_path / "ref.csv"
    src.write_text("time_s,reference\n" + "".join(f"{k * ts!r},{float(v)!r}\n" for k, v in enumerate(ref)))
    out = tmp_path / "run.npz"
    cfg_path = str(root / "configs" / "pst150.toml")
    p = run_cli("simulate", cfg_path, "--reference", str(src), "--out", str(out), "--no-compensation", "--seed", "4")
    assert p.returncode == 0, p.stderr
    assert "500 periods" in p.stdout and "compensation off" in p.stdout
    back = ps.load_run(out)
    assert back["periods"] == n and back["compensation"] is False and back["seed"] == 4
    np.testing.assert_array_equal(back["reference"], ref)
    expected = simulate(Config.load(cfg_path), reference=ref, compensation=False, seed=4)
    np.testing.assert_array_equal(back["x_m"], expected["x_m"])
    # The run file is a sample file too.
    p = run_cli("simulate", cfg_path, "--reference", str(out), "--scenario", E3)
    assert p.returncode == 0, p.stderr
    bad = tmp_path / "bad.csv"
    bad.write_text("reference\n0\nnan\n")
    p = run_cli("simulate", cfg_path, "--reference", str(bad))
    assert p.returncode == 2 and "every sample must be finite" in p.stderr
    p = run_cli("simulate", cfg_path, "--reference", str(src), "--seed", "-1")
    assert p.returncode == 2
