import json
import math

import pytest
from piezo_smc import experiments as ex

EXPECTED_KEYS = {
    "e1_observer_trapezoid": {"max_error_m", "rms_error_m"},
    "e2_compensated_open_loop": {"max_error_m", "rms_error_m"},
    "e3_closed_loop_compensated": {"rms_error_m", "max_error_m"},
    "e4_closed_loop_uncompensated": {"rms_error_m", "max_error_m"},
    "e5_force_estimation": {"rms_error_n", "rms_error_relative"},
    "e3_learned": {"rms_error_m", "max_error_m", "learning_cycles"},
    "e3_pid_baseline": {"rms_error_m", "max_error_m"},
}
PAPER_KEYS = list(EXPECTED_KEYS)[:5]


@pytest.fixture(scope="module")
def results():
    return ex.run_experiments()


def test_structure_and_finite(results):
    assert {k: set(v) for k, v in results.items()} == EXPECTED_KEYS
    json.loads(json.dumps(results, allow_nan=False))
    for name, metrics in results.items():
        for key, v in metrics.items():
            if key == "learning_cycles":
                assert isinstance(v, int) and v > 0
                continue
            assert isinstance(v, float) and math.isfinite(v) and v >= 0, (name, key)


def test_learned_feedforward_runs_its_cycles(results, default_config):
    info = default_config.scenario_info("e3_learned")
    assert results["e3_learned"]["learning_cycles"] == info["learning_cycles"] > 0
    # It converged: the start from rest is 24 um off, the error of the first period microns.
    assert results["e3_learned"]["rms_error_m"] <= 10e-9


def test_learned_feedforward_bound(results):
    # issue 8's must, with the [learning] and [learning.controller] that `piezo tune` designs
    # (seeds 1-6: 2.56-2.80 nm, docs/gains.md).
    assert results["e3_learned"]["rms_error_m"] <= 3e-9


def test_e1_observer_bound(results):
    assert results["e1_observer_trapezoid"]["max_error_m"] <= 0.2e-6


def test_e4_worse_than_e3(results):
    assert results["e4_closed_loop_uncompensated"]["rms_error_m"] > results["e3_closed_loop_compensated"]["rms_error_m"]


def test_e2_bound(results):
    assert results["e2_compensated_open_loop"]["max_error_m"] <= 50e-9


def test_e3_bound(results):
    assert results["e3_closed_loop_compensated"]["rms_error_m"] <= 10e-9


def test_e5_bound(results):
    assert results["e5_force_estimation"]["rms_error_relative"] <= 0.05


def test_bounds_table_consistent(results):
    rows = ex.bounds(results)
    assert [r["experiment"] for r in rows] == PAPER_KEYS + ["e3_learned"]
    for r in rows:
        ok = r["value"] <= r["bound"] if r["relation"] == "<=" else r["value"] > r["bound"]
        assert r["pass"] == ok


def test_figures(tmp_path):
    ex.run_experiments(out_dir=tmp_path)
    for name in [f"e{i}" for i in range(1, 6)] + ["e3_learned", "e3_pid_baseline"]:
        png = tmp_path / f"{name}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
