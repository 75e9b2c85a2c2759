"""Where the Duhem law (7) is well-posed (paper-notes note 10, docs/simulator.md):
`piezo check-config` warns with the domain, a run that leaves it names the rig's
parameters, a well-posed set gets no warning."""

import pytest
from conftest import run_cli
from piezo_smc import DEFAULT_CONFIG_TOML, Config, SimulationError, simulate

E3 = "e3_closed_loop_compensated"


def test_reference_rig_domain():
    d = Config.default().hysteresis_domain()
    assert not d["globally_well_posed"] and d["a_f"] >= d["limit_f"]
    # docs/simulator.md: 0 -> 44 V in one period runs, 0 -> 150 V does not.
    assert 44.0 < d["step_from_rest_v"] < 150.0
    assert d["step_from_rest_v"] < d["quasi_static_sweep_v"] < 150.0


def test_check_config_warns_with_the_domain(tmp_path):
    p = run_cli("check-config", "configs/pst150.toml")
    assert p.returncode == 0, p.stderr
    assert "only locally well-posed" in p.stderr and "`plant.hysteresis.a_f`" in p.stderr, p.stderr
    assert "steps from rest of up to" in p.stderr and "quasi-static sweeps" in p.stderr, p.stderr
    assert "slew_rate_v_per_s" not in p.stderr  # 1e4 V/s: 1 V per period
    fast = tmp_path / "fast.toml"
    fast.write_text(Config.default().replace({"limits.slew_rate_v_per_s": 1e6}).text)
    p = run_cli("check-config", str(fast))
    assert p.returncode == 0, p.stderr
    assert "`limits.slew_rate_v_per_s` = 1e+06 V/s lets the command change by 100 V" in p.stderr, p.stderr


def test_a_well_posed_set_gets_no_warning(tmp_path):
    cfg = Config.default()
    h = cfg.to_dict()["plant"]
    a = 0.9 * (2 * h["hysteresis"]["b_f"] + h["capacitance_f"])
    well = cfg.replace({"plant.hysteresis.a_f": a, "nominal.hysteresis.a_f": a})
    d = well.hysteresis_domain()
    assert d["globally_well_posed"] and d["step_from_rest_v"] is None and d["quasi_static_sweep_v"] is None
    path = tmp_path / "well.toml"
    path.write_text(well.text)
    p = run_cli("check-config", str(path))
    assert p.returncode == 0 and "well-posed" not in p.stderr, p.stderr


@pytest.mark.parametrize("scenario", [E3, "e4_closed_loop_uncompensated"])
def test_a_run_that_leaves_the_domain_names_the_rig_parameters(scenario):
    # Issue 11: slew 1e6 V/s on e3 and e4 (a 100 V step in the first period).
    cfg = Config.default().replace({"limits.slew_rate_v_per_s": 1e6})
    with pytest.raises(SimulationError) as e:
        simulate(cfg, scenario)
    msg = str(e.value)
    assert "Duhem model ill-posed" in msg
    assert "`plant.hysteresis.a_f`" in msg and "`plant.hysteresis.b_f`" in msg and "`plant.capacitance_f`" in msg, msg
    assert DEFAULT_CONFIG_TOML  # the default itself runs (tests/test_experiments.py)


def test_check_config_names_the_scenarios_beyond_the_quasi_static_sweep():
    # Issue 11 item 2: e5 sweeps open loop to 100 V, beyond the 52.8 V a
    # quasi-static sweep may reach and turn back; with the plant's mass 12 %
    # lower it stops at the reversal near the peak (ill-posed in the fine
    # solution too, crates/piezo-core/tests/accuracy.rs). check-config names it
    # before a run; closed-loop scenarios are not judged by their reference.
    p = run_cli("check-config", "configs/pst150.toml")
    assert p.returncode == 0, p.stderr
    assert "scenario `e5_force_estimation` drives the stack open loop up to 100 V" in p.stderr, p.stderr
    assert f"scenario `{E3}`" not in p.stderr, p.stderr


def test_a_lighter_mass_stops_e5_naming_the_rig_parameters():
    cfg = Config.default()
    m = cfg.to_dict()["plant"]["mass_kg"]
    with pytest.raises(SimulationError) as e:
        simulate(cfg.replace({"plant.mass_kg": 0.88 * m}), "e5_force_estimation")
    msg = str(e.value)
    assert "Duhem model ill-posed" in msg and "`plant.hysteresis.a_f`" in msg, msg
