"""piezo tune: gains and filters for a stack from its configuration."""

import math
import statistics

import piezo_smc as ps
import pytest
from conftest import ROOT, run_cli, stack_text
from piezo_smc import tuning


def short(text: str, duration_s: float) -> str:
    """The scenarios cut to `duration_s` (metrics from half of it), but those that learn
    (their metric is the period after the learning cycles)."""
    data = tuning.tomllib.loads(text)
    v = {}
    for name in data["scenario"]:
        if name in tuning.learning_scenarios(data):
            continue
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


def _check_tuned(text: str, report: tuning.TuneReport, run_scenarios: bool = True):
    """check-config accepts it; every loop (the PID's and the stiffened observer's too) within
    the stated margins; the learning's convergence factor within its margin; every scenario
    runs without a fault (unless the caller runs them)."""
    cfg = ps.Config.from_toml(text)  # what check-config runs
    for name, r in report.analysis.items():
        assert r["spectral_radius"] <= report.pole_radius + 1e-12, name
    loops = tuning.MODULUS_LOOPS + (tuning.PID_MODULUS_LOOPS if "pid" in cfg.to_dict() else ())
    if "learning_position" in report.analysis:  # the position law while learning
        loops += tuning.LEARNING_LAW_MODULUS_LOOPS
    if "observer_model" in cfg.to_dict():
        loops += ps.analysis.STIFFENED_LOOPS
        assert "stiffened_observer" in report.analysis
    for name in loops:
        assert report.analysis[name]["modulus_margin"] >= report.margins.modulus_margin, name
    data = tuning.tomllib.loads(text)
    if "learning" in data:
        lrn = data["learning"]
        for name in tuning.learning_scenarios(data):
            sc = data["scenario"][name]
            r = cfg.learning_convergence(
                lrn["gain"], lrn["lead_periods"], lrn["q_cutoff_hz"], sc["mode"], sc.get("compensation", False)
            )
            for plant in ("rig", "small_signal"):
                assert r[plant]["convergence_factor"] <= tuning.LEARNING_FACTOR_MAX, (name, plant, r)
    for name in cfg.scenario_names() if run_scenarios else ():
        run = ps.simulate(cfg, name)
        assert run["first_fault"] is None, (name, run["first_fault"])
    return cfg


def test_learning_convergence_binding_matches_the_config_check():
    cfg = ps.Config.default()
    r = cfg.learning_convergence(1.0, 3, 350.0)
    assert 0.0 < r["rig"]["convergence_factor"] < 1.0 and 0.0 < r["small_signal"]["convergence_factor"] < 1.0
    # The tuner's scan of many settings (numpy, on Rust's G) agrees with the Rust check.
    model = tuning._LearningModel([cfg], [("position", False, True)], cfg.sample_time_s)
    for gain, lead, q in ((1.0, 3, 350.0), (0.75, 1, 600.0), (1.25, 5, 200.0)):
        rust = cfg.learning_convergence(gain, lead, q)
        worst = max(rust["rig"]["convergence_factor"], rust["small_signal"]["convergence_factor"])
        assert math.isclose(model.factor(gain, lead, q), worst, rel_tol=1e-9), (gain, lead, q)
    # A setting the check refuses (factor >= 1) is refused by Config.from_toml too.
    bad = cfg.learning_convergence(1.9, 0, 2000.0)
    assert max(bad["rig"]["convergence_factor"], bad["small_signal"]["convergence_factor"]) >= 1.0
    text = tuning.set_values(
        cfg.text, {"learning.gain": 1.9, "learning.lead_periods": 0, "learning.q_cutoff_hz": 2000.0}
    )
    with pytest.raises(ps.ConfigError, match="learning"):
        ps.Config.from_toml(text)
    with pytest.raises(ValueError, match="learning.gain"):
        cfg.learning_convergence(2.5, 3, 350.0)
    with pytest.raises(ValueError, match="position loop"):
        cfg.learning_convergence(1.0, 3, 350.0, "open_loop")


def test_dc_group_delay_and_the_compensation_lag():
    ts = 1e-4
    assert math.isclose(tuning.dc_group_delay_s([1.0], [1.0, 0.0], ts), ts)  # 1/z
    g = 0.3
    assert math.isclose(tuning.dc_group_delay_s([g, 0.0], [1.0, g - 1.0], ts), (1.0 - g) * ts / g)  # the Q-filter
    # The lag is the observer estimate's T = L/(1 + L) delay at DC, the Q-filter's and the amplifier's.
    cfg = ps.Config.default()
    tf = cfg.loop_transfer_functions()["observer"]
    w, ts = 2.0 * math.pi * 0.1, cfg.sample_time_s
    z = complex(math.cos(w * ts), math.sin(w * ts))
    ev = lambda c: sum(a * z ** (len(c) - 1 - i) for i, a in enumerate(c))  # noqa: E731
    loop = ev(tf["num"]) / ev(tf["den"])
    t_delay = -math.atan2((loop / (1.0 + loop)).imag, (loop / (1.0 + loop)).real) / w
    q = 1.0 - math.exp(-2.0 * math.pi * 1000.0 * ts)
    lag = tuning.compensation_lag_s(cfg, 1000.0, 2e-5)
    assert math.isclose(lag, t_delay + (1.0 - q) * ts / q + 2e-5, rel_tol=1e-4), (lag, t_delay)
    assert lag > 0.0


def test_search_moves_jump_the_lead_to_the_analysed_lag():
    stack = tuning.Stack.of(tuning.tomllib.loads((ROOT / "configs" / "pst150.toml").read_text()))
    best = {k: 1.0 for k in tuning.SEARCH_KEYS}
    best["filter.compensation_lead_s"] = 2e-4
    lag = lambda v: 1e-4 * float(v["observer.k_u"]) + 1e-4  # noqa: E731  (2e-4 at best)
    lead = lambda moves: [m for m in moves if "filter.compensation_lead_s" in m]  # noqa: E731
    # First the lead to the analysed lag, then the factors; the other keys' moves leave the lead.
    moves = tuning._search_moves({**best, "observer.k_u": 4.0}, 2.0, stack, lag)
    assert lead(moves) == [{"filter.compensation_lead_s": v} for v in (5e-4, 4e-4, 1e-4, 0.0)]
    # A lag one of the factors' moves reaches (within 0.5 %) is not tried twice.
    assert lead(tuning._search_moves({**best, "observer.k_u": 3.0}, 2.0, stack, lag)) == [
        {"filter.compensation_lead_s": v} for v in (4e-4, 1e-4, 0.0)
    ]
    # At the lag already (and without it): the factors alone.
    factors = [{"filter.compensation_lead_s": v} for v in (4e-4, 1e-4, 0.0)]
    assert lead(tuning._search_moves(best, 2.0, stack, lag)) == factors
    assert lead(tuning._search_moves(best, 2.0, stack)) == factors
    assert lead(tuning._search_moves({**best, "filter.compensation_lead_s": 0.0}, 2.0, stack, lag)) == [
        {"filter.compensation_lead_s": 2e-4},
        {"filter.compensation_lead_s": stack.sample_time_s},
    ]


def test_tune_a_fast_stiff_stack_at_50_khz():
    # 1 g on 60 N/um: first mode 39 kHz, sampled at 50 kHz; 40 um stroke over 0..150 V.
    text = stack_text(1e-3, 60e6, 16.0, 3e-6, hysteresis="scaled", sample_time_s=20e-6)
    with pytest.raises(ps.ConfigError):
        ps.Config.from_toml(text)  # the reference rig's gains do not fit it
    text = short(tuning.scale_experiments(text), 0.2)
    tuned, report = tuning.tune_toml(text, max_evaluations=3)
    _check_tuned(tuned, report)
    assert report.simulations >= 3 and set(report.stage2_errors) == set(report.stage1_errors)
    assert "piezo tune" in tuned
    # The PID baseline and the learned feed-forward are tuned and their scenarios kept.
    data = tuning.tomllib.loads(tuned)
    assert {"e3_pid_baseline", "e3_learned"} <= set(data["scenario"]) and "pid" in data and "learning" in data
    assert set(report.pid_stage2_errors) == {"e3_pid_baseline"} and set(report.learning_errors) == {"e3_learned"}
    # Stage 1 depends on the stack only, not on the gains it starts from, and is deterministic:
    # tuning the tuned configuration (Python API, analysis only) gives the analysis-only design again.
    again = ps.tune(ps.Config.from_toml(tuned), simulation=False)
    data = tuning.tomllib.loads(again.text)
    assert {k: data[t][n] for k in report.stage1_values for t, _, n in [k.rpartition(".")]} == report.stage1_values


def test_cli_tunes_the_flexure_stage(tmp_path):
    # The issue's flexure stage: 100 g on 2 N/um (first mode ~710 Hz), T 1.33 N/V, C 10 uF.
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


def _spread_stack(name: str) -> str:
    """A stack of benchmarks/tune_spread.py (docs/tuning.md, "Other stacks"), e1..e5,
    e3_pid_baseline and e3_learned scaled to it."""
    import sys

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import tune_spread

    row = next(s for s in tune_spread.STACKS if s[0] == name)
    base = (ROOT / "configs" / "pst150.toml").read_text()
    return tuning.scale_experiments(tune_spread.stack_config(base, *row[1:]))


#: The spread's corners: first modes 0.5 to 40 kHz, 1 g to 200 g, 1 to 100 N/um,
#: strokes 15 to 120 um, sample rates 10 to 50 kHz.
SPREAD = ("heavy-503Hz", "soft-5kHz", "stiff-16kHz-20kHz", "fast-39kHz-50kHz", "fast-40kHz-10kHz")


@pytest.mark.parametrize("name", SPREAD)
def test_tuned_stacks_keep_the_margins_and_run_without_a_fault(name):
    text = short(_spread_stack(name), 0.3)
    tuned, report = tuning.tune_toml(text, max_evaluations=2)
    cfg = _check_tuned(tuned, report)
    # The simulated work stage 2 measured (the configured scheme's runs, or runge_kutta's where
    # the configured scheme is not one of SEARCH_SCHEMES, as the default exponential): with the
    # Runge-Kutta scheme at least the configured sub-steps in every period (its longest sub-step
    # is Ts / substeps); the Taylor scheme steps from reversal to reversal (docs/simulator.md), at
    # least once a period.
    sim = cfg.to_dict()["simulator"]
    _, primary = tuning._search_texts(tuned)
    least = sim["substeps"] if tuning.SEARCH_SCHEMES[primary] == "runge_kutta" else 1
    assert report.substeps_per_period >= least


def test_stage_2_does_not_depend_on_the_configured_scheme():
    # Stage 2 runs every candidate with both of the simulator's schemes and searches on the
    # geometric mean of their errors (docs/tuning.md, "The simulation's noise floor"): the
    # sliding-mode design and its errors are the same whichever scheme the configuration selects,
    # to the last digit (a search on one scheme's errors takes another path with the other).
    text = short(_spread_stack("soft-5kHz"), 0.3)
    designs = []
    for scheme in tuning.SEARCH_SCHEMES + ("exponential",):  # the default, not searched
        tuned, report = tuning.tune_toml(
            tuning.set_values(text, {"simulator.scheme": f'"{scheme}"'}), max_evaluations=6
        )
        data = tuning.tomllib.loads(tuned)
        assert data["simulator"]["scheme"] == scheme
        keys = tuning.SEARCH_KEYS + tuning.STIFFENED_KEYS
        values = {k: data[t].get(n) for k in keys for t, _, n in [k.rpartition(".")] if t in data}
        designs.append((values, report.stage1_errors, report.stage2_errors))
    assert designs[0][1] and designs[0][2]
    assert designs[0] == designs[1] == designs[2]


def test_stage_2_runs_the_second_scheme_at_the_next_noise_seed():
    # Each candidate runs under each of SEARCH_SCHEMES, the i-th at every scenario's seed + i
    # (docs/tuning.md, "Two noise seeds"); the configured scheme's run is the one whose
    # sub-steps are reported, or the first's where the configured scheme is not one of them (the
    # default exponential), and every text names its scheme.
    base = tuning.set_values(ps.DEFAULT_CONFIG_TOML, {"scenario.e3_closed_loop_compensated.seed": 2**64 - 1})
    for configured in tuning.SEARCH_SCHEMES + ("exponential",):
        text = tuning.set_values(base, {"simulator.scheme": f'"{configured}"'})
        texts, primary = tuning._search_texts(text)
        searched = configured in tuning.SEARCH_SCHEMES
        assert tuning.SEARCH_SCHEMES[primary] == (configured if searched else tuning.SEARCH_SCHEMES[0])
        assert len(texts) == len(tuning.SEARCH_SCHEMES)
        for i, (t, scheme) in enumerate(zip(texts, tuning.SEARCH_SCHEMES)):
            cfg = ps.Config.from_toml(t)  # valid, the seed's wrap included
            data = tuning.tomllib.loads(t)
            assert data["simulator"]["scheme"] == scheme
            for name, sc in data["scenario"].items():
                own = tuning.tomllib.loads(text)["scenario"][name].get("seed", 1)
                assert sc.get("seed", 1) == (own + i) % 2**64, (name, i)
            assert cfg.scenario_names() == ps.Config.from_toml(text).scenario_names()


def test_held_out_draws_are_none_of_the_searched_ones():
    # Stage 2's discrete choices are taken on noise draws the searches never ran (docs/tuning.md,
    # "Held-out draws"): every scenario's seeds under the held-out texts and their schemes are
    # apart from the searched ones, and the texts are valid configurations (the u64 seed's wrap).
    text = tuning.set_values(ps.DEFAULT_CONFIG_TOML, {"scenario.e3_closed_loop_compensated.seed": 2**64 - 2})

    def draws(t):
        texts, _ = tuning._search_texts(t)
        out = {}
        for u in texts:
            data = tuning.tomllib.loads(u)
            for name, sc in data["scenario"].items():
                scheme = data.get("simulator", {}).get("scheme", tuning._default_scheme())
                out.setdefault(name, set()).add((scheme, sc.get("seed", 1)))
        return out

    searched = draws(text)
    held = tuning._held_out_texts(text)
    assert len(held) == len(tuning.HELD_OUT_SEED_OFFSETS) >= 2
    seen = {name: set() for name in searched}
    for t in held:
        ps.Config.from_toml(t)
        for name, d in draws(t).items():
            assert not d & searched[name], (name, d & searched[name])
            assert not d & seen[name], name  # each held-out draw is a new one
            seen[name] |= d
    assert {s for _, s in seen["e3_closed_loop_compensated"]} == {0, 1, 2, 3}  # 2**64 - 2 + 2 ... + 5, wrapped


def test_held_out_costs_compare_candidates_with_the_reference_on_the_same_draws(monkeypatch):
    # held_out_costs: the geometric mean of each scenario's error over the held-out texts, the
    # weighted cost (log ratios, increases weighted) relative to the reference's errors there;
    # infinite for a candidate that faults on one draw, and for all where the reference faults.
    seen = []

    def simulate_set(ev, text, values):
        seed = tuning.tomllib.loads(text)["scenario"]["e3_closed_loop_compensated"].get("seed", 1)
        seen.append((seed, values["k"]))
        if values["k"] == "faulty" and seed == 5:
            return {"a": tuning.ScenarioResult(1.0, "following_error"), "b": tuning.ScenarioResult(1.0, None)}
        scale = {"ref": 1.0, "better": 0.5, "worse": 2.0, "faulty": 1.0}[values["k"]]
        return {"a": tuning.ScenarioResult(scale * seed, None), "b": tuning.ScenarioResult(seed, None)}

    monkeypatch.setattr(tuning, "_simulate_set", simulate_set)
    monkeypatch.setattr(tuning, "_submit_set", lambda ev, text, values: None)
    text = ps.DEFAULT_CONFIG_TOML
    costs = tuning.held_out_costs(None, text, {"k": "ref"}, [{"k": "better"}, {"k": "worse"}, {"k": "faulty"}])
    assert costs[0] == pytest.approx(math.log(0.5))
    assert costs[1] == pytest.approx((1 + tuning.WORSENING_WEIGHT) * math.log(2.0))
    assert costs[2] == math.inf
    assert {s for s, _ in seen} == {1 + o for o in tuning.HELD_OUT_SEED_OFFSETS}  # the held-out texts only
    monkeypatch.setattr(
        tuning, "_simulate_set", lambda ev, t, v: {"a": tuning.ScenarioResult(math.inf, "diverged")}
    )
    assert tuning.held_out_costs(None, text, {"k": "ref"}, [{"k": "better"}]) == [math.inf]


def test_budgets_shrink_with_the_simulated_work():
    # The searches' budgets are simulated work (docs/tuning.md, stage 2): a stack whose simulation
    # takes more sub-steps a period than SUBSTEPS_PER_PERIOD_BUDGETED gets proportionally fewer runs.
    per_set = 28000  # periods of the reference rig's shortened stage-2 set at 10 kHz
    assert tuning.work_evaluations(200, tuning.SIMULATED_SUBSTEPS, per_set, 19.4, least=10) == 200
    assert tuning.work_evaluations(200, tuning.SIMULATED_SUBSTEPS, per_set, 83.5, least=10) == 61
    assert tuning.work_evaluations(200, tuning.SIMULATED_SUBSTEPS, per_set, 1e4, least=10) == 10
    learning_periods = tuning.LEARNING_SEEDS * 42000
    assert tuning.work_evaluations(80, tuning.LEARNING_SIMULATED_SUBSTEPS, learning_periods, 19.4) == 80
    assert tuning.work_evaluations(80, tuning.LEARNING_SIMULATED_SUBSTEPS, learning_periods, 83.5) == 22
    assert tuning.work_evaluations(80, tuning.LEARNING_SIMULATED_SUBSTEPS, learning_periods, None) == 80
    assert tuning.work_evaluations(60, tuning.PID_SIMULATED_SUBSTEPS, 6000, 1e4) == tuning.WORK_EVALUATIONS_MIN


@pytest.mark.parametrize("delay_fraction", [0.5, 1.0])
def test_tune_with_a_loop_delay(delay_fraction):
    # The 20 g stack on 10 N/um (3.6 kHz mode) at 25 kHz, with a loop delay of half and one
    # sample time (docs/config.md `loop.delay_s`): the analysis models the delay, so the
    # tuned loops keep the stated margins, and the scenarios run without a fault.
    text = _spread_stack("mid-3.6kHz-25kHz")
    ts = tuning.tomllib.loads(text)["loop"]["sample_time_s"]
    text = short(tuning.set_values(text, {"loop.delay_s": delay_fraction * ts}), 0.3)
    tuned, report = tuning.tune_toml(text, max_evaluations=2)
    assert tuning.tomllib.loads(tuned)["loop"]["delay_s"] == delay_fraction * ts
    _check_tuned(tuned, report)


@pytest.fixture(scope="module")
def reference_rig():
    """`piezo tune configs/pst150.toml` with the default margins and budget, run once for the
    tests that need it (it is the longest run of this file)."""
    text = (ROOT / "configs" / "pst150.toml").read_text()
    tuned, report = tuning.tune_toml(text)
    return text, tuned, report


#: The noise seeds the tuned reference rig is compared with the default at: the errors vary by up to
#: 10 % from seed to seed (e2's max error 37.6-40.5 nm for the default at seeds 1-6), and the
#: closed loops turn a change of the last bits into another trajectory (docs/tuning.md, "The
#: simulation's noise floor"), so one seed's ratio says little.
COMPARED_SEEDS = (1, 2, 3)


@pytest.fixture(scope="module")
def reference_experiments(reference_rig):
    """e1..e5, e3_pid_baseline and e3_learned (full length) on the shipped default and on the
    tuned reference rig at each of :data:`COMPARED_SEEDS`, after the tuned configuration's checks:
    ``{experiment: {metric: [value at each seed]}}`` for each."""
    from piezo_smc import experiments as ex

    _, tuned, report = reference_rig
    _check_tuned(tuned, report, run_scenarios=False)  # the experiments run every scenario
    out = []
    for cfg in (ps.Config.default(), ps.Config.from_toml(tuned)):
        runs = [ex.run_experiments(cfg, seed=seed) for seed in COMPARED_SEEDS]
        assert all(set(r) == set(ex.EXPERIMENTS + ex.EXTRA_EXPERIMENTS) for r in runs)
        for r in runs:
            for name in r:
                assert "fault" not in r[name], (name, r[name])
        out.append({name: {k: [r[name][k] for r in runs] for k in runs[0][name]} for name in runs[0]})
    return tuple(out)


def test_tuned_reference_rig_is_within_10_percent_of_the_defaults_on_every_experiment(reference_experiments):
    # The issue's must: `piezo tune configs/pst150.toml` (default margins and budget) does at
    # least as well as the hand-tuned shipped default (docs/gains.md, round 4, with its
    # stiffened observer), within 10 %, on every experiment the configuration has (e1..e5,
    # e3_pid_baseline, e3_learned; full length), without a fault: the median over the compared
    # noise seeds of each experiment's metric.
    default, mine = reference_experiments
    for name, metrics in default.items():
        key = next(iter(metrics))
        ours, theirs = statistics.median(mine[name][key]), statistics.median(metrics[key])
        assert ours <= 1.1 * theirs, (name, key, mine[name][key], metrics[key])


def test_tuned_reference_rig_balances_the_position_law(reference_rig):
    # The position law is balanced between the compensated (e3) and the uncompensated (e4)
    # closed loop (its summary says what it chose, against the search's law), and the compensated
    # loops keep the margins (checked in _check_tuned).
    _, tuned, report = reference_rig
    assert tuning.position_scenarios(tuning.tomllib.loads(tuned)) == (
        ["e3_closed_loop_compensated"],
        ["e4_closed_loop_uncompensated"],
    )
    assert report.position_balance.startswith("K_u C D x"), report.position_balance
    assert set(report.stage2_errors) >= {"e3_closed_loop_compensated", "e4_closed_loop_uncompensated"}


def test_tuned_reference_rig_designs_the_stiffened_observer(reference_rig):
    # tune designs [observer_model] from the stack: den within the range of the Duhem
    # coefficient the nominal hysteresis model spans, the stiffened observer's own loop within
    # the margins (checked in _check_tuned), and it says whether it kept it.
    text, tuned, report = reference_rig
    assert report.observer_model.startswith("kept"), report.observer_model
    data = tuning.tomllib.loads(tuned)
    lo, hi = tuning.Stack.of(data).small_signal_den_range_f
    m = data["observer_model"]
    assert lo <= m["small_signal_den_f"] <= hi
    assert set(m) == {k.rpartition(".")[2] for k in tuning.STIFFENED_KEYS}
    assert report.analysis["stiffened_observer"]["modulus_margin"] >= report.margins.modulus_margin
    # Not the shipped values: designed, not copied.
    shipped = tuning.tomllib.loads(text)["observer_model"]
    assert m != shipped


def test_small_signal_den_range_follows_the_duhem_parameters():
    # den = b + C + alpha s (a v_h - q): b + C on the centre line, a + C along a saturated branch,
    # 2 b + C - a right after a reversal from it (paper-notes note 10); never below C + b/2
    # (the stiffened plant needs den > C).
    def stack(a, b, c):
        text = tuning.set_values(
            ps.DEFAULT_CONFIG_TOML,
            {"nominal.hysteresis.a_f": a, "nominal.hysteresis.b_f": b, "nominal.capacitance_f": c},
        )
        return tuning.Stack.of(tuning.tomllib.loads(text))

    ref = stack(5.0e-5, 6.4875e-6, 4.0e-6)  # the reference rig: locally well-posed only
    assert ref.small_signal_den_range_f == pytest.approx((4.0e-6 + 0.5 * 6.4875e-6, 5.4e-5))
    assert ref.centre_line_den_f == pytest.approx(1.04875e-5)
    wp = stack(2.0e-5, 1.6e-5, 3.0e-6)  # well-posed everywhere: a < 2 b + C
    assert wp.small_signal_den_range_f == pytest.approx((1.5e-5, 2.3e-5))
    low = stack(2.0e-5, 1.2e-5, 3.0e-6)  # well-posed, but 2 b + C - a = 7 uF < C + b/2 = 9 uF
    assert low.small_signal_den_range_f == pytest.approx((9.0e-6, 2.3e-5))
    lo, hi = wp.small_signal_den_range_f
    assert lo < wp.centre_line_den_f < hi
