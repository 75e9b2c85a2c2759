"""Robustness against the true rig: simulate_rigs (Rust threads, GIL released),
the spread study and its report, Dask, and the nominal-mismatch study."""

import json
import threading
import time

import numpy as np
import piezo_smc as ps
import pytest
from conftest import run_cli
from piezo_smc import ConfigError
from piezo_smc import experiments as ex
from piezo_smc import robustness as rb
from piezo_smc._native import rig_parameters, simulate_rigs

E3 = "e3_closed_loop_compensated"
E5 = "e5_force_estimation"
REPORT_KEYS = {"metric", "nominal", "p50", "p95", "max", "ill_posed", "failures", "failed"}

#: The reference rig with C and b 10 % low and a 10 % high: its Duhem model has no
#: solution on e5's excitation at t = 0.169 s (paper-notes note 10).
ILL_POSED_FACTORS = {"plant.capacitance_f": 0.9, "plant.hysteresis.a_f": 1.1, "plant.hysteresis.b_f": 0.9}


def short(cfg, duration_s=0.05, metric_from_s=0.02):
    """Every scenario of ``cfg`` cut to ``duration_s`` (fast tests); a learning scenario,
    whose run must be whole reference periods, runs without its learning then."""
    changes = {}
    scenarios = cfg.to_dict()["scenario"]
    for n in cfg.scenario_names():
        changes[f"scenario.{n}.duration_s"] = duration_s
        changes[f"scenario.{n}.metric_from_s"] = metric_from_s
        if scenarios[n].get("learning_cycles", 0) > 0:
            changes[f"scenario.{n}.learning_cycles"] = 0
    return cfg.replace(changes)


@pytest.fixture(scope="module")
def cfg():
    return short(ps.Config.default())


def test_simulate_rigs_nominal_equals_simulate(cfg):
    nominal = rig_parameters(cfg)
    assert set(nominal) == set(rb.DRAWN_KEYS) | {"simulator.substeps"}
    base = ps.simulate(cfg, E3)
    same, heavier = simulate_rigs(cfg, E3, [{}, {"plant.mass_kg": 1.1 * nominal["plant.mass_kg"]}])
    for f in ps.RECORD_FIELDS:
        np.testing.assert_array_equal(same[f], base[f])
    assert same["error"] is None and same["ill_posed"] is False and same["first_fault"] is None
    assert heavier["error"] is None and not np.array_equal(heavier["x_m"], base["x_m"])


def test_simulate_rigs_is_independent_of_threads(cfg):
    rigs = rb.draw_rigs(cfg, 5, 0.1, 3)
    one = simulate_rigs(cfg, E3, rigs, threads=1)
    two = simulate_rigs(cfg, E3, rigs, threads=2)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a["x_m"], b["x_m"])


def test_simulate_rigs_releases_the_gil():
    # With the GIL held no main-thread tick could fall inside the call; the 4 rigs of a
    # 5 s scenario make it long enough that one does however loaded the machine.
    cfg = ps.Config.default().replace({f"scenario.{E3}.duration_s": 5.0})
    rigs = rb.draw_rigs(cfg, 4, 0.05, 1)
    ticks, span = [], []

    def worker():
        t0 = time.perf_counter()
        simulate_rigs(cfg, E3, rigs, threads=2)
        span.extend([t0, time.perf_counter()])

    t = threading.Thread(target=worker)
    t.start()
    while t.is_alive():
        ticks.append(time.perf_counter())
        time.sleep(0.001)
    t.join()
    assert len(span) == 2
    assert any(span[0] < x < span[1] for x in ticks), "the main thread was blocked during simulate_rigs (GIL held?)"


def test_simulate_rigs_errors(cfg):
    with pytest.raises(ValueError, match="`plant.mas_kg` is not a rig parameter.*plant.mass_kg"):
        simulate_rigs(cfg, E3, [{"plant.mas_kg": 1.0}])
    with pytest.raises(TypeError, match=r"rigs\[0\]\[.plant.mass_kg.\] must be a number"):
        simulate_rigs(cfg, E3, [{"plant.mass_kg": "heavy"}])
    with pytest.raises(TypeError, match=r"rigs\[1\] must be a dict"):
        simulate_rigs(cfg, E3, [{}, 3])
    with pytest.raises(ValueError, match="no scenario `nope`"):
        simulate_rigs(cfg, "nope", [{}])
    with pytest.raises(ValueError, match="threads must be >= 1"):
        simulate_rigs(cfg, E3, [{}], threads=0)
    with pytest.raises(ValueError, match="substeps"):
        simulate_rigs(cfg, E3, [{"simulator.substeps": 2.5}])
    assert simulate_rigs(cfg, E3, []) == []
    # An invalid drawn rig is a result, not an exception; the others still run.
    bad, good = simulate_rigs(cfg, E3, [{"plant.mass_kg": -1.0}, {}])
    assert "plant.mass_kg" in bad["error"] and bad["ill_posed"] is False and bad["error_time_s"] is None
    assert good["error"] is None


def test_ill_posed_draw_is_confirmed_and_counted_apart():
    cfg = ps.Config.default().replace({f"scenario.{E5}.duration_s": 0.18, f"scenario.{E5}.metric_from_s": 0.1})
    nominal = rig_parameters(cfg)
    rig = {k: nominal[k] * f for k, f in ILL_POSED_FACTORS.items()}
    raw = simulate_rigs(cfg, E5, [rig])[0]
    assert raw["ill_posed"] is True and "ill-posed" in raw["error"] and raw["error_time_s"] > 0.1
    (item,) = rb.evaluate(cfg, E5, [(7, rig)])
    assert item["status"] == "ill_posed" and item["draw"] == 7
    assert f"confirmed at {rb.FINE_SUBSTEPS_FACTOR}x finer sub-steps" in item["reason"]
    # A draw that faults in the kernel is a failure with its reason.
    (fault,) = rb.evaluate(cfg.replace({"limits.following_error_max_m": 1e-9}), E3, [(2, {})])
    assert fault["status"] == "failed" and "kernel fault" in fault["reason"]


def test_draws():
    cfg = ps.Config.default()
    a = rb.draw_rigs(cfg, 50, 0.1, 5)
    assert a == rb.draw_rigs(cfg, 50, 0.1, 5) and a != rb.draw_rigs(cfg, 50, 0.1, 6)
    nominal = rig_parameters(cfg)
    f = np.array([[r[k] / nominal[k] for k in rb.DRAWN_KEYS] for r in a])
    assert f.min() >= 0.9 and f.max() <= 1.1 and f.std() > 0.03  # every parameter drawn at once
    assert np.all(np.ptp(f, axis=0) > 0.1)
    assert rb.draw_rigs(cfg, 2, 0.0, 1)[0] == {k: nominal[k] for k in rb.DRAWN_KEYS}
    for bad in ({"draws": 0}, {"spread": 1.0}, {"spread": -0.1}, {"spread": float("nan")}):
        kw = {"draws": 2, "spread": 0.1, **bad}
        with pytest.raises(ValueError):
            rb.draw_rigs(cfg, kw["draws"], kw["spread"], 1)


def test_spread_report(cfg):
    report = rb.rig_spread(cfg, draws=6, spread=0.1, seed=2)
    assert set(report) == set(cfg.scenario_names())
    for name, r in report.items():
        assert set(r) == REPORT_KEYS, name
        assert r["ill_posed"] + r["failures"] <= 6
        assert r["failures"] == len(r["failed"])
        if r["p50"] is not None:
            assert r["p50"] <= r["p95"] <= r["max"]
    # The nominal value is the experiment's metric on the configured rig.
    info = cfg.scenario_info(E3)
    expected = ex.metrics(E3, ps.simulate(cfg, E3), info["metric_from_s"])["rms_error_m"]
    assert report[E3]["metric"] == "rms_error_m" and report[E3]["nominal"] == expected
    assert report[E5]["metric"] == "rms_error_relative"
    # No spread: every draw is the configured rig.
    flat = rb.rig_spread(cfg, draws=3, spread=0.0, scenarios=[E3])
    assert flat[E3]["p50"] == flat[E3]["max"] == flat[E3]["nominal"]
    with pytest.raises(ValueError, match="nope"):
        rb.rig_spread(cfg, draws=1, scenarios=["nope"])


def test_spread_on_dask_equals_local(cfg):
    distributed = pytest.importorskip("distributed")
    local = rb.rig_spread(cfg, draws=4, spread=0.1, seed=4, scenarios=[E3, E5])
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=2, dashboard_address=None) as client:
        remote = rb.rig_spread(cfg, draws=4, spread=0.1, seed=4, scenarios=[E3, E5], client=client)
    assert remote == local


def test_cli_robustness_json(tmp_path, cfg):
    path = tmp_path / "short.toml"
    path.write_text(cfg.text)
    p = run_cli("robustness", "--config", str(path), "--draws", "3", "--scenario", E3, "--json")
    assert p.returncode == 0, p.stderr
    report = json.loads(p.stdout)
    assert set(report) == {E3} and set(report[E3]) == REPORT_KEYS
    assert report == rb.rig_spread(cfg, draws=3, spread=0.1, seed=1, scenarios=[E3])
    p = run_cli("robustness", "--config", str(path), "--draws", "2", "--scenario", E3)
    assert p.returncode == 0 and "p95" in p.stdout and E3 in p.stdout
    assert run_cli("robustness", "--draws", "0").returncode == 2
    assert run_cli("robustness", "--spread", "1.5", "--draws", "1").returncode == 2


def test_cli_robustness_exit_1_on_failures(tmp_path, cfg):
    path = tmp_path / "tight.toml"
    path.write_text(cfg.replace({"limits.following_error_max_m": 1e-9}).text)
    p = run_cli("robustness", "--config", str(path), "--draws", "2", "--scenario", E3, "--json")
    assert p.returncode == 1
    r = json.loads(p.stdout)[E3]
    assert r["failures"] == 2 and {f["draw"] for f in r["failed"]} == {0, 1}
    assert set(r["failed"][0]["parameters"]) == set(rb.DRAWN_KEYS) and "kernel fault" in r["failed"][0]["reason"]


def test_scale_nominal(default_config):
    case = rb.scale_nominal(default_config, {"nominal.mass_kg": 1.1, "nominal.hysteresis.a_f": 0.9})
    d, d0 = case.to_dict(), default_config.to_dict()
    assert d["plant"] == d0["plant"]  # the rig untouched
    assert d["nominal"]["mass_kg"] == pytest.approx(1.1 * d0["nominal"]["mass_kg"])
    assert d["nominal"]["hysteresis"]["a_f"] == pytest.approx(0.9 * d0["nominal"]["hysteresis"]["a_f"])
    with pytest.raises(ValueError, match="only \\[nominal\\]"):
        rb.scale_nominal(default_config, {"plant.mass_kg": 1.1})
    with pytest.raises(ValueError, match="not in the configuration"):
        rb.scale_nominal(default_config, {"nominal.bogus": 1.1})
    with pytest.raises(ConfigError):
        rb.scale_nominal(default_config, {"nominal.mass_kg": -1.0})


def test_nominal_mismatch_reports(default_config):
    report = rb.nominal_mismatch(short(default_config, 0.1, 0.05))
    assert list(report) == [label for label, _ in rb.NOMINAL_MISMATCH_CASES]
    for case in report.values():
        assert "error" in case or set(ex.EXPERIMENTS) <= set(case["results"])
    assert "nominal m x0.9" in rb.format_nominal_mismatch(report)


def test_the_pid_baseline_is_measured_by_its_tracking_error():
    """A position_pid scenario has no observer: its metric is rms |reference - x|, as in
    position mode, never the observer's |x - x_hat|."""
    import numpy as np

    cfg = ps.Config.default()
    assert cfg.scenario_info("e3_pid_baseline")["mode"] == "position_pid"
    t = np.linspace(0.0, 1.0, 11)
    run = {"time_s": t, "reference": np.full(11, 2e-9), "x_m": np.zeros(11), "x_hat_m": np.full(11, 1.0)}
    metric, value = rb.scenario_metric(cfg, "e3_pid_baseline", run)
    assert metric == "rms_error_m" and value == pytest.approx(2e-9)
