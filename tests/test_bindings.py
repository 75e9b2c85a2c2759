import math
import threading
import time

import numpy as np
import piezo_smc
import pytest
from piezo_smc import Config, ConfigError, Kernel, Simulation, analysis, simulate

E3 = "e3_closed_loop_compensated"


def test_simulate_arrays(default_config):
    run = simulate(default_config, E3)
    n = default_config.scenario_info(E3)["periods"]
    assert n == 10000
    for name in piezo_smc.RECORD_FIELDS:
        a = run[name]
        assert isinstance(a, np.ndarray), name
        assert a.shape == (n,), name
        assert a.dtype == (np.uint16 if name == "fault_code" else np.float64), name
        assert np.all(np.isfinite(a)), name
    settings = {"scenario", "mode", "compensation", "feedforward", "seed", "sample_time_s"}
    assert set(run) == set(piezo_smc.RECORD_FIELDS) | {"first_fault", "first_fault_time_s", "substeps"} | settings
    # The simulator's work with the default scheme ("exponential"): at least one step in every
    # period and fewer than the Runge-Kutta scheme's sub-steps, deterministic.
    assert default_config.to_dict()["simulator"]["scheme"] == "exponential"
    substeps = default_config.to_dict()["simulator"]["substeps"]
    assert isinstance(run["substeps"], int) and n <= run["substeps"] < n * substeps
    assert piezo_smc.simulate(default_config, E3)["substeps"] == run["substeps"]
    assert run["scenario"] == E3 and run["sample_time_s"] == default_config.sample_time_s
    assert run["first_fault"] is None and run["first_fault_time_s"] is None
    assert np.allclose(np.diff(run["time_s"]), default_config.sample_time_s)


@pytest.mark.parametrize("scheme", ["runge_kutta", "taylor"])
def test_simulate_other_schemes(default_config, scheme):
    """`simulator.scheme = "runge_kutta"` or `"taylor"` against the default `"exponential"`
    (docs/simulator.md, "Schemes"): the Runge-Kutta scheme's longest sub-step is
    `Ts / simulator.substeps`, so it takes at least the configured sub-steps a period; a Taylor
    step is longer, at least one a period and at most the configured sub-steps and the
    reversals' splits (about two a period on e3); the default's closed-form steps are the
    fewest; deterministic. Closing the loop turns the schemes' sub-nanometre difference into
    tens of nanometres (docs/simulator.md, "Why not two closed-loop runs"), so the closed loop's
    rms error is compared, within 10 % of the default scheme's."""
    other = default_config.replace({"simulator.scheme": scheme})
    assert other.to_dict()["simulator"]["scheme"] == scheme
    assert other != default_config
    n = other.scenario_info(E3)["periods"]
    substeps = other.to_dict()["simulator"]["substeps"]
    run = simulate(other, E3)
    default = simulate(default_config, E3)
    assert isinstance(run["substeps"], int)
    if scheme == "runge_kutta":
        assert run["substeps"] >= n * substeps
    else:
        assert n <= run["substeps"] <= n * (substeps + 3)
    assert run["substeps"] > default["substeps"]
    assert simulate(other, E3)["substeps"] == run["substeps"]
    assert np.all(np.isfinite(run["x_m"])) and run["first_fault"] is None
    after = run["time_s"] >= other.scenario_info(E3)["metric_from_s"]
    rms = float(np.sqrt(np.mean((run["reference"] - run["x_m"])[after] ** 2)))
    rms_default = float(np.sqrt(np.mean((default["reference"] - default["x_m"])[after] ** 2)))
    assert abs(rms - rms_default) <= 0.1 * rms_default, (rms, rms_default)
    with pytest.raises(ConfigError, match=r"simulator\.scheme.*runge_kutta.*taylor.*exponential"):
        default_config.replace({"simulator.scheme": "euler"})


def test_simulate_releases_gil(default_config):
    """simulate runs with the GIL released: the main thread runs Python code while a
    run is inside simulate, and two runs in threads give the same result as one in the
    main thread. With the GIL held no main-thread tick could fall inside a run; the
    5 s scenario makes each run long enough that one does however loaded the machine."""
    long = default_config.replace({f"scenario.{E3}.duration_s": 5.0})
    expected = simulate(long, E3)["x_m"]
    results, spans = {}, {}
    ticks = []

    def worker(i):
        t0 = time.perf_counter()
        results[i] = simulate(long, E3)["x_m"]
        spans[i] = (t0, time.perf_counter())

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    while any(t.is_alive() for t in threads):
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    for t in threads:
        t.join()
    for i in range(2):
        np.testing.assert_array_equal(results[i], expected)
    inside = [t for t in ticks if any(a < t < b for a, b in spans.values())]
    assert inside, "the main thread was blocked during simulate (GIL held?)"


def test_simulation_step_matches_simulate(default_config):
    run = simulate(default_config, E3)
    sim = Simulation(default_config, E3)
    assert sim.periods == 10000 and sim.time_s == 0.0
    for k in range(200):
        rec = sim.step()
        for name in piezo_smc.RECORD_FIELDS:
            assert rec[name] == run[name][k], (name, k)
    assert math.isclose(sim.time_s, 200 * default_config.sample_time_s)
    assert sim.state == "running"


def test_unknown_scenario(default_config):
    with pytest.raises(ValueError, match="no scenario `nope`.*e3_closed_loop_compensated"):
        simulate(default_config, "nope")
    with pytest.raises(ValueError, match="nope"):
        Simulation(default_config, "nope")
    with pytest.raises(ValueError, match="nope"):
        default_config.scenario_info("nope")


def test_kernel_bad_arguments(default_config):
    with pytest.raises(ValueError, match="unknown mode `velocity`"):
        Kernel(default_config, "velocity")
    k = Kernel(default_config, "position")
    with pytest.raises(ValueError, match="sequence"):
        k.step(-1, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="sequence"):
        k.step(2**32, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(TypeError):
        k.step("a", 0.0, 0.0, 0.0, 0.0)


def test_kernel_step_and_nan_fault(default_config):
    k = Kernel(default_config, "position", compensation=True)
    assert k.state == "running" and k.mode == "position" and k.compensation
    out = k.step(0, 1e-6, 0.0, 10.0, 1e-6)
    assert out["state"] == "running" and out["fault"] is None and out["fault_code"] == 0
    assert math.isfinite(out["voltage_v"])
    out = k.step(1, float("nan"), 0.0, 10.0, 1e-6)
    assert out["state"] == "faulted"
    assert out["fault_code"] != 0 and "non_finite" in out["fault"]
    assert k.state == "faulted" and k.fault is not None
    assert out["voltage_v"] == 0.0  # limits.safe_voltage_v
    k.reset()
    assert k.state == "running" and k.fault is None


def test_kernel_nan_setpoint_faults(default_config):
    k = Kernel(default_config, "open_loop")
    out = k.step(0, 0.0, 0.0, 0.0, float("nan"))
    assert out["state"] == "faulted" and out["fault_code"] != 0


def test_analysis(default_config):
    a = default_config.analysis()
    # The default config has [pid], [learning.controller] and [observer_model].
    assert tuple(a) == analysis.LOOPS + analysis.PID_LOOPS + analysis.LEARNING_LOOPS + analysis.STIFFENED_LOOPS
    for r in a.values():
        assert r["stable"] is True
        assert 0 <= r["spectral_radius"] < 1
        assert all(isinstance(p, complex) for p in r["poles"]) and r["poles"]
        assert max(abs(p) for p in r["poles"]) == pytest.approx(r["spectral_radius"])


def test_default_config_text():
    cfg = Config.from_toml(piezo_smc.DEFAULT_CONFIG_TOML)
    assert cfg.scenario_names() == Config.default().scenario_names()
    assert cfg.text == piezo_smc.DEFAULT_CONFIG_TOML
    assert issubclass(ConfigError, ValueError)
