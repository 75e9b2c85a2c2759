import json

from conftest import run_cli


def test_experiments_json_exit_code():
    p = run_cli("experiments", "--json")
    results = json.loads(p.stdout)  # only the JSON object on stdout
    assert set(results) == {
        "e1_observer_trapezoid",
        "e2_compensated_open_loop",
        "e3_closed_loop_compensated",
        "e4_closed_loop_uncompensated",
        "e5_force_estimation",
        "e3_learned",
        "e3_pid_baseline",
    }
    assert set(results["e3_learned"]) == {"rms_error_m", "max_error_m", "learning_cycles"}
    assert set(results["e3_pid_baseline"]) == {"rms_error_m", "max_error_m"}
    assert "[1/7]" in p.stderr  # progress on stderr
    from piezo_smc import experiments as ex

    all_pass = all(r["pass"] for r in ex.bounds(results))
    assert p.returncode == (0 if all_pass else 1), p.stderr


def test_experiments_table_and_out(tmp_path):
    p = run_cli("experiments", "--out", str(tmp_path))
    assert p.returncode in (0, 1), p.stderr
    assert "e3_closed_loop_compensated" in p.stdout and ("PASS" in p.stdout or "FAIL" in p.stdout)
    assert (tmp_path / "e3.png").exists() and (tmp_path / "results.json").exists()
    assert (tmp_path / "e3_learned.png").exists() and (tmp_path / "e3_pid_baseline.png").exists()
    assert "e3_pid_baseline: rms" in p.stdout


def test_check_config(tmp_path, root):
    p = run_cli("check-config", str(root / "configs" / "pst150.toml"))
    assert p.returncode == 0, p.stderr
    assert "spectral radius" in p.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text((root / "configs" / "pst150.toml").read_text().replace("[plant]", "[plant]\nbogus = 1", 1))
    p = run_cli("check-config", str(bad))
    assert p.returncode == 2 and "bogus" in p.stderr
    p = run_cli("check-config", str(tmp_path / "missing.toml"))
    assert p.returncode == 2


def test_usage_errors():
    assert run_cli().returncode == 2
    assert run_cli("frobnicate").returncode == 2
    assert run_cli("experiments", "--bogus").returncode == 2


def test_simulate(tmp_path, root):
    import numpy as np

    out, plot = tmp_path / "e3.npz", tmp_path / "e3.png"
    p = run_cli(
        "simulate",
        str(root / "configs" / "pst150.toml"),
        "--scenario",
        "e3_closed_loop_compensated",
        "--out",
        str(out),
        "--plot",
        str(plot),
    )
    assert p.returncode == 0, p.stderr
    data = np.load(out)
    assert data["x_m"].shape == (10000,) and data["fault_code"].dtype == np.uint16
    assert plot.exists()
    p = run_cli("simulate", str(root / "configs" / "pst150.toml"), "--scenario", "nope")
    assert p.returncode == 2 and "nope" in p.stderr


def test_analyze():
    p = run_cli("analyze")
    assert p.returncode == 0 and "poles" in p.stdout


def test_experiments_seed_sets_every_experiments_noise_seed():
    # `piezo experiments --seed K` runs every experiment at noise seed K (the same as
    # `simulate(..., seed=K)`); a seed outside [0, 2**64) is a usage error.
    import piezo_smc as ps
    from piezo_smc import experiments as ex

    p = run_cli("experiments", "--json", "--seed", "2")
    results = json.loads(p.stdout)
    cfg = ps.Config.default()
    name = "e3_closed_loop_compensated"
    info = cfg.scenario_info(name)
    own = ex.metrics(name, ps.simulate(cfg, name, seed=2), info["metric_from_s"])
    seed_1 = ex.metrics(name, ps.simulate(cfg, name), info["metric_from_s"])
    assert results[name] == own
    assert results[name] != seed_1
    assert run_cli("experiments", "--seed", "-1").returncode == 2
