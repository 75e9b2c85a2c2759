"""piezo tune: gains and filters for a stack from its configuration."""

import math

import piezo_smc as ps
import pytest
from conftest import run_cli, stack_text
from piezo_smc import tuning


def short(text: str, duration_s: float) -> str:
    """The scenarios cut to `duration_s` (metrics from half of it)."""
    data = tuning.tomllib.loads(text)
    v = {}
    for name in data["scenario"]:
        v[f"scenario.{name}.duration_s"] = duration_s
        v[f"scenario.{name}.metric_from_s"] = 0.5 * duration_s
    return tuning.set_values(text, v)


def test_set_values_replaces_adds_and_keeps_comments():
    text = "# head\n[a]  # table a\nx = 1.0  # unit\ny = 2\n\n[b.c]\nz = 'k'\n"
    out = tuning.set_values(text, {"a.x": 3.5, "a.w": True, "b.c.z": '"m"', "d.q": 4}, note="n")
    data = tuning.tomllib.loads(out)
    assert data == {"a": {"x": 3.5, "y": 2, "w": True}, "b": {"c": {"z": "m"}}, "d": {"q": 4}}
    assert "# head" in out and "# table a" in out and "x = 3.5  # n" in out
    with pytest.raises(ValueError):
        tuning.set_values(text, {"nodot": 1.0})
    with pytest.raises(ValueError):
        tuning.set_values(text, {"a.x": math.nan})


def test_margins_state_the_classical_bounds():
    m = tuning.Margins()
    assert m.modulus_margin == 0.5
    assert math.isclose(m.phase_margin_deg, 28.955, abs_tol=1e-3)
    assert m.gain_margin == 2.0
    assert math.isclose(m.pole_radius(1e-4), math.exp(-0.1))
    assert math.isclose(m.pole_radius(1e-4, 0.99), 0.99**0.25)
    with pytest.raises(ValueError):
        tuning.Margins(modulus_margin=1.5)


def test_scaled_experiments_reproduce_the_reference_rig():
    text = ps.DEFAULT_CONFIG_TOML
    values, scale = tuning.scaled_experiments(text)
    assert math.isclose(scale["position_amplitude_m"], 24e-6, rel_tol=1e-9)
    assert math.isclose(scale["force_amplitude_n"], 100.0, rel_tol=1e-9)
    assert math.isclose(values["limits.following_error_max_m"], 40e-6, rel_tol=1e-9)
    cfg = ps.Config.from_toml(tuning.scale_experiments(text))
    assert cfg.scenario_names() == ps.Config.default().scenario_names()


def _check_tuned(text: str, report: tuning.TuneReport):
    cfg = ps.Config.from_toml(text)  # what check-config runs
    for name, r in report.analysis.items():
        assert r["spectral_radius"] <= report.pole_radius + 1e-12, name
    for name in tuning.MODULUS_LOOPS:
        assert report.analysis[name]["modulus_margin"] >= report.margins.modulus_margin, name
    for name in cfg.scenario_names():
        run = ps.simulate(cfg, name)
        assert run["first_fault"] is None, (name, run["first_fault"])
    return cfg


def test_tune_a_fast_stiff_stack_at_50_khz():
    # 1 g on 60 N/um: first mode 39 kHz, sampled at 50 kHz; 40 um stroke over 0..150 V.
    text = stack_text(1e-3, 60e6, 16.0, 3e-6, hysteresis="scaled", sample_time_s=20e-6)
    with pytest.raises(ps.ConfigError):
        ps.Config.from_toml(text)  # the reference rig's gains do not fit it
    text = short(tuning.scale_experiments(text), 0.2)
    tuned, report = tuning.tune_toml(text, max_evaluations=3)
    _check_tuned(tuned, report)
    assert report.simulations == 3 and set(report.stage2_errors) == set(report.stage1_errors)
    assert "piezo tune" in tuned
    # Stage 1 depends on the stack only, not on the gains it starts from, and is deterministic:
    # tuning the tuned configuration (Python API, analysis only) gives the analysis-only design again.
    again = ps.tune(ps.Config.from_toml(tuned), simulation=False)
    data = tuning.tomllib.loads(again.text)
    assert {k: data[t][n] for k in report.stage1_values for t, _, n in [k.rpartition(".")]} == report.stage1_values


def test_cli_tunes_the_flexure_stage(tmp_path):
    # The flexure stage: 100 g on 2 N/um (first mode ~710 Hz), T 1.33 N/V, C 10 uF.
    text = stack_text(0.1, 2e6, 1.33, 10e-6, hysteresis="scaled")
    src = tmp_path / "flexure.toml"
    src.write_text(text)
    p = run_cli("check-config", str(src))
    assert p.returncode == 2 and "unstable" in p.stderr  # the default gains do not fit it
    out = tmp_path / "tuned.toml"
    p = run_cli("tune", str(src), "--scale-experiments", "--max-evaluations", "4", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert "modulus >= 0.5" in p.stdout and "stage 2" in p.stderr
    p = run_cli("check-config", str(out))
    assert p.returncode == 0, p.stderr
    p = run_cli("experiments", "--config", str(out), "--json")
    assert p.returncode in (0, 1), p.stderr
    cfg = ps.Config.load(out)
    for name in cfg.scenario_names():
        assert ps.simulate(cfg, name)["first_fault"] is None, name


def test_tune_errors(tmp_path):
    with pytest.raises(ps.ConfigError):
        tuning.tune_toml("[plant]\nmass_kg = 1.0\n")
    bad = ps.DEFAULT_CONFIG_TOML.replace("[plant]", "[plant]\nbogus = 1", 1)
    with pytest.raises(ps.ConfigError, match="bogus"):
        tuning.tune_toml(bad)
    bad = tuning.set_values(ps.DEFAULT_CONFIG_TOML, {"plant.mass_kg": -1.0})
    with pytest.raises(ps.ConfigError, match="plant.mass_kg"):
        tuning.tune_toml(bad)
    p = run_cli("tune", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "x.toml"))
    assert p.returncode == 2
    p = run_cli("tune", "configs/pst150.toml")
    assert p.returncode == 2  # --out is required
