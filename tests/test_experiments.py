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
}

LIMIT_CYCLE = (
    "not yet met on the reference rig: a ~2 kHz limit cycle through the compensation while the "
    "reference moves fast, and the transient after each hysteresis reversal (docs/gains.md)"
)


@pytest.fixture(scope="module")
def results():
    return ex.run_experiments()


def test_structure_and_finite(results):
    assert {k: set(v) for k, v in results.items()} == EXPECTED_KEYS
    json.loads(json.dumps(results, allow_nan=False))
    for metrics in results.values():
        for v in metrics.values():
            assert isinstance(v, float) and math.isfinite(v) and v >= 0


def test_e1_observer_bound(results):
    assert results["e1_observer_trapezoid"]["max_error_m"] <= 0.2e-6


def test_e4_worse_than_e3(results):
    assert results["e4_closed_loop_uncompensated"]["rms_error_m"] > results["e3_closed_loop_compensated"]["rms_error_m"]


@pytest.mark.xfail(strict=True, reason=LIMIT_CYCLE)
def test_e2_bound(results):
    assert results["e2_compensated_open_loop"]["max_error_m"] <= 50e-9


@pytest.mark.xfail(strict=True, reason=LIMIT_CYCLE)
def test_e3_bound(results):
    assert results["e3_closed_loop_compensated"]["rms_error_m"] <= 10e-9


def test_e5_bound(results):
    assert results["e5_force_estimation"]["rms_error_relative"] <= 0.05


def test_bounds_table_consistent(results):
    rows = ex.bounds(results)
    assert [r["experiment"] for r in rows] == list(EXPECTED_KEYS)
    for r in rows:
        ok = r["value"] <= r["bound"] if r["relation"] == "<=" else r["value"] > r["bound"]
        assert r["pass"] == ok


def test_figures(tmp_path):
    ex.run_experiments(out_dir=tmp_path)
    for i in range(1, 6):
        png = tmp_path / f"e{i}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
