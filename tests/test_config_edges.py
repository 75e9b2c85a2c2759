"""Configuration and API edge cases as a new user meets them (issue 11, item 3):
NaN, huge, missing and mistyped values through the Python API and the CLI, a
missing file, Ctrl-C during `simulate`, and the CLI's exit codes."""

import json
import re
import signal
import subprocess
import sys
import time

import pytest
from conftest import run_cli, sigint_default
from piezo_smc import DEFAULT_CONFIG_TOML, Config, ConfigError


def with_value(key: str, value: str) -> str:
    """The default file with the first `key = ...` (on a line or in an inline table) set to `value`."""
    pattern = rf"(?<![A-Za-z0-9_.])({re.escape(key)}\s*=\s*)([^,}}\s#]+)"
    text, n = re.subn(pattern, lambda m: m.group(1) + value, DEFAULT_CONFIG_TOML, count=1)
    assert n == 1, key
    return text


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("mass_kg", "1e-300", "plant.mass_kg"),
        ("damping_n_s_per_m", "1e300", "plant.damping_n_s_per_m"),
        ("stiffness_n_per_m", "1e300", "plant.stiffness_n_per_m"),
        ("transformer_ratio_n_per_v", "1e300", "plant.transformer_ratio_n_per_v"),
        ("time_constant_s", "1e-300", "amplifier.time_constant_s"),
        ("compensation_cutoff_hz", "nan", "filter.compensation_cutoff_hz"),
        ("compensation_cutoff_hz", "-inf", "filter.compensation_cutoff_hz"),
        ("c", "1e300", "observer.c"),
        ("voltage_min_v", "200.0", "amplifier.voltage_min_v"),
        ("duration_s", "1e9", "scenario.e1_observer_trapezoid.duration_s"),
        ("rise_s", "-0.04", "scenario.e1_observer_trapezoid.reference.rise_s"),
        ("dac_bits", "300", "amplifier.dac_bits"),
        ("dac_bits", "1.5", "amplifier.dac_bits"),
        ("mass_kg", '"3.4 g"', "plant.mass_kg"),
        ("seed", "-1", "scenario.e1_observer_trapezoid.seed"),
    ],
)
def test_bad_value_is_named_with_its_reason(key, value, named):
    if key == "seed":
        text = DEFAULT_CONFIG_TOML.replace('mode = "open_loop"', 'mode = "open_loop"\nseed = -1', 1)
    else:
        text = with_value(key, value)
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as e:
        Config.from_toml(text)
    msg = str(e.value)
    assert named in msg, msg
    for rust in ("u8", "u32", "u64", "f64", "usize", "PanicException"):
        assert f"expected {rust}" not in msg, msg
    assert len(msg) < 400, msg  # no 300-digit numbers
    assert time.monotonic() - t0 < 60  # generous: a hang would never get here


def test_documented_defaults_apply_without_their_keys():
    """`[simulator]` with no `substeps`, `[limits]` with one key, `[filter]` left out."""
    text = DEFAULT_CONFIG_TOML.replace("substeps = 13", "", 1)
    text = re.sub(r"(?m)^stale_after_periods = 3.*$", "", text)
    text = re.sub(r"(?ms)^\[filter\].*?(?=^\[limits\])", "", text)
    cfg = Config.from_toml(text)
    assert cfg.scenario_names()


def test_missing_file_names_the_path(tmp_path):
    path = tmp_path / "nope" / "rig.toml"
    with pytest.raises(FileNotFoundError) as e:
        Config.load(path)
    assert str(path) in str(e.value)
    p = run_cli("check-config", str(path))
    assert p.returncode == 2 and str(path) in p.stderr, p.stderr


def test_check_config_prints_readable_numbers(root):
    p = run_cli("check-config", str(root / "configs" / "pst150.toml"))
    assert p.returncode == 0, p.stderr
    # The numbers, not the loop names (small_signal_learning_compensated_position is 42 long).
    numbers = [tok for line in p.stdout.splitlines()[1:] for tok in line.split() if not re.fullmatch(r"[a-z_]+", tok)]
    assert max(len(tok) for tok in numbers) < 40, p.stdout


@pytest.mark.parametrize(
    "key, value, named",
    [
        ("mass_kg", "nan", "plant.mass_kg"),
        ("duration_s", "1e9", "duration_s"),
        ("substeps", "1e3", "simulator.substeps"),
    ],
)
def test_cli_rejects_bad_values_by_name(tmp_path, key, value, named):
    bad = tmp_path / "bad.toml"
    bad.write_text(with_value(key, value))
    for cmd in ("check-config", "simulate"):
        p = run_cli(cmd, str(bad))
        assert p.returncode == 2, (cmd, p.stdout, p.stderr)
        assert named in p.stderr and "Traceback" not in p.stderr, (cmd, p.stderr)


def test_simulate_open_loop_reports_volts_and_metres(root):
    p = run_cli("simulate", str(root / "configs" / "pst150.toml"), "--scenario", "e1_observer_trapezoid")
    assert p.returncode == 0, p.stderr
    assert "max |reference - x|" not in p.stdout, p.stdout
    assert " V, " in p.stdout and "max |x - x_hat|" in p.stdout, p.stdout


def test_simulate_exit_code_of_a_faulted_run(tmp_path):
    # a following-error limit the e3 start (24 um from rest) violates at once
    bad = tmp_path / "tight.toml"
    bad.write_text(with_value("following_error_max_m", "1.0e-9"))
    p = run_cli("simulate", str(bad), "--scenario", "e3_closed_loop_compensated", "--out", str(tmp_path / "r.npz"))
    assert p.returncode == 4, (p.stdout, p.stderr)
    assert "following_error" in p.stdout and (tmp_path / "r.npz").exists()


def test_simulation_failure_has_its_own_exit_code_and_results_for_what_ran(tmp_path, monkeypatch):
    """`piezo experiments`: a scenario whose simulation fails is marked in
    results.json with the reason, the others are written, exit 3."""
    from piezo_smc import SimulationError, cli
    from piezo_smc import experiments as ex

    real = ex.simulate

    def failing(cfg, name, **options):
        if name == ex.E2:
            raise SimulationError("simulation failed at t = 0.1 s: plant hysteresis: ill-posed (test)")
        return real(cfg, name, **options)

    monkeypatch.setattr(ex, "simulate", failing)
    code = cli.main(["experiments", "--out", str(tmp_path)])
    assert code == cli.EXIT_SIMULATION_FAILED == 3
    results = json.loads((tmp_path / "results.json").read_text())
    assert "ill-posed (test)" in results[ex.E2]["error"]
    for name in (ex.E1, ex.E3, ex.E4, ex.E5):
        assert "error" not in results[name] and results[name], name
    rows = json.loads((tmp_path / "bounds.json").read_text())
    e2 = next(r for r in rows if r["experiment"] == ex.E2)
    assert e2["pass"] is False and e2["value"] is None and "ill-posed" in e2["error"]


def test_ctrl_c_during_simulate_raises_keyboard_interrupt(tmp_path):
    """A long `simulate` (100 s of rig, some seconds of CPU) is interrupted by
    SIGINT: KeyboardInterrupt, not a PanicException after the run."""
    text = DEFAULT_CONFIG_TOML.replace(
        "duration_s = 1.0\nmetric_from_s = 0.2\npaper_value = 10.0e-9",
        "duration_s = 100.0\nmetric_from_s = 0.2\npaper_value = 10.0e-9",
        1,
    )
    assert text != DEFAULT_CONFIG_TOML
    cfg_path = tmp_path / "long.toml"
    cfg_path.write_text(text)
    code = (
        "import piezo_smc as ps\n"
        f"cfg = ps.Config.load({str(cfg_path)!r})\n"
        "try:\n"
        "    print('ready', flush=True)\n"
        "    ps.simulate(cfg, 'e3_closed_loop_compensated')\n"
        "    print('finished', flush=True)\n"
        "except KeyboardInterrupt:\n"
        "    print('interrupted', flush=True)\n"
    )
    p = subprocess.Popen(
        [sys.executable, "-c", code],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=sigint_default,
    )
    assert p.stdout.readline().strip() == "ready"
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=300)
    assert out.strip() == "interrupted", (out, err)
    assert "PanicException" not in err, err
