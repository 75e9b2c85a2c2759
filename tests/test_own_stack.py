"""Your own stack, end to end as a new user would (README "Your own stack"): the
excitation on the (simulated) rig with a prior that is off, `identify` from its log,
`tune` the identified configuration, then the experiments, scaled to the stack, on the
true rig with the tuned gains. For the reference rig and four stacks built here
(none of them in configs/): other masses, stiffnesses, hysteresis and sample rates.

What is asserted is what the toolkit states: every value `identify` reports determined
within 3 % of the true rig and the hysteresis loop area within 10 % (docs/identify.md);
the tuned configuration passes check-config, keeps the stated margins on the identified
model (docs/tuning.md), is accepted with the true rig as [plant], and runs every
scenario without a fault. (Stage 2 of `piezo tune` runs a short budget here; the
comparison with the reference rig's hand-tuned gains, within 10 % on every
experiment, takes the default budget: docs/tuning.md, "Measured".)"""

import math

import piezo_smc as ps
import pytest
from conftest import ROOT, stack_text
from piezo_smc import experiments as ex
from piezo_smc import identification as idn
from piezo_smc import tuning

#: The prior's error on each [nominal] value (m and c only where the data determine
#: them, i.e. the mode lies below 0.3 of the rate; where it aliases the prior carries
#: the datasheet's resonance: docs/identify.md, "What an aliased mode costs").
PRIOR_ERROR = {
    "stiffness_n_per_m": 1.08,
    "transformer_ratio_n_per_v": 0.93,
    "hysteresis.a_f": 1.1,
    "hysteresis.b_f": 0.92,
    "hysteresis.alpha_per_v": 1.1,
}
MODE_PRIOR_ERROR = {"mass_kg": 1.05, "damping_n_s_per_m": 0.85}


def own_stack(mass_kg, stiffness, t_n_per_v, capacitance_f, sample_time_s, a_ratio, b_fraction, alpha_per_v):
    """A stack behind the reference rig's amplifier: hysteresis `a = a_ratio (C + T^2/k)`,
    `b = b_fraction a` (well-posed: a < 2 b + C), the gauge over -0.3..1.3 of the stroke and
    the load cell over +-1.8 blocked forces; e1..e5 and the excitation scaled to it."""
    a = a_ratio * (capacitance_f + t_n_per_v**2 / stiffness)
    stroke = t_n_per_v / stiffness * 150.0
    mode_hz = math.sqrt(stiffness / mass_kg) / (2.0 * math.pi)
    extra = {
        f"{table}.hysteresis.{key}": v
        for table in ("plant", "nominal")
        for key, v in (("a_f", a), ("b_f", b_fraction * a), ("alpha_per_v", alpha_per_v))
    }
    extra.update(
        {
            "nominal.hysteresis.step_relaxation_per_v": 0.0,
            "sensors.position.range_m": f"[{-0.3 * stroke!r}, {1.3 * stroke!r}]",
            "sensors.force.range_n": f"[{-270.0 * t_n_per_v!r}, {270.0 * t_n_per_v!r}]",
            "simulator.substeps": max(13, math.ceil(20.0 * mode_hz * sample_time_s)),
        }
    )
    text = stack_text(mass_kg, stiffness, t_n_per_v, capacitance_f, sample_time_s=sample_time_s, **extra)
    return tuning.scale_experiments(text)


STACKS = {
    # the reference rig: 10.4 kHz mode sampled at 10 kHz
    "reference": lambda: (ROOT / "configs" / "pst150.toml").read_text(),
    # a flexure stage, 60 g on 1.5 N/um: 796 Hz mode at 10 kHz (m and c identified), 120 um stroke
    "flexure-60g": lambda: own_stack(0.06, 1.5e6, 1.2, 8e-6, 1e-4, 5.0, 0.55, 0.015),
    # a stiffer stack, 20 g on 10 N/um: 3.6 kHz mode at 20 kHz (m and c identified), 60 um stroke
    "mid-20g-20kHz": lambda: own_stack(0.02, 10e6, 4.0, 4e-6, 5e-5, 8.0, 0.7, 0.01),
    # a soft stack, 3 g on 4 N/um: 5.8 kHz mode at 25 kHz (m and c identified), 112 um stroke
    "soft-3g-25kHz": lambda: own_stack(3e-3, 4e6, 3.0, 3e-6, 4e-5, 6.0, 0.6, 0.02),
    # a light, stiff stack with a large hysteresis, 8 g on 30 N/um: 9.7 kHz mode at 20 kHz
    # (aliased), 60 um stroke, 1.5 nm of position per half step of its load cell's ADC
    # (the median of the quantised readings once put `a` 9.4 % off: docs/identify.md)
    "light-8g-20kHz": lambda: own_stack(8e-3, 30e6, 12.0, 5e-6, 5e-5, 8.0, 0.7, 0.01),
}

#: Stage 2 of `piezo tune`: simulated scenario sets (the default budget takes minutes on 2 cores).
EVALUATIONS = 6


def _plant_values(plant):
    values = {f"plant.{k}": v for k, v in plant.items() if not isinstance(v, dict)}
    values.update({f"plant.hysteresis.{k}": v for k, v in plant["hysteresis"].items()})
    return values


@pytest.mark.parametrize("name", list(STACKS))
def test_identify_tune_experiments(name):
    truth = STACKS[name]()
    plant = idn.tomllib.loads(truth)["plant"]
    stack = tuning.Stack.of(idn.tomllib.loads(truth))
    errors = dict(PRIOR_ERROR)
    if stack.first_mode_hz <= idn.MODE_FRACTION_OF_RATE / stack.sample_time_s:
        errors.update(MODE_PRIOR_ERROR)
    prior_values = {}
    for key, factor in errors.items():
        true = plant["hysteresis"][key.split(".")[1]] if "." in key else plant[key]
        prior_values[f"nominal.{key}"] = true * factor
    # The prior's gains: chosen by piezo tune's analysis (the excitation is open loop; they
    # only make the configuration valid), [plant] the true rig the excitation runs on.
    prior_text, _ = tuning.tune_toml(tuning.set_values(truth, prior_values), simulation=False)
    prior = ps.Config.from_toml(prior_text)
    run = ps.simulate(prior, "identification")
    assert run["first_fault"] is None, run["first_fault"]
    data = idn.Data(
        run["time_s"],
        run["voltage_command_v"],
        run["x_measured_m"],
        run["voltage_measured_v"],
        run["f_measured_n"],
        name,
        prior.scenario_info("identification")["metric_from_s"],
    )

    result = idn.identify(data, prior)
    determined = [k for k in idn.PARAMETERS if result.estimates[k].determined]
    if "nominal.mass_kg" in prior_values:
        # m and c are fitted: the data determine the stack apart from no kept prior.
        assert {"stiffness_n_per_m", "transformer_ratio_n_per_v", "mass_kg"} <= set(determined), result.table()
    # The values reported determined within 3 % as stated (docs/identify.md).
    for key in determined:
        true = plant["hysteresis"][key] if key in ("a_f", "b_f", "alpha_per_v") else plant[key]
        assert abs(result.estimates[key].value / true - 1) < 0.03, (key, result.table())
    assert abs(result.loop_area_model / result.loop_area_measured - 1) < 0.1
    ps.Config.from_toml(result.text)  # check-config

    tuned, report = tuning.tune_toml(result.text, max_evaluations=EVALUATIONS)
    ps.Config.from_toml(tuned)  # check-config
    for loop, r in report.analysis.items():
        assert r["spectral_radius"] <= report.pole_radius + 1e-12, loop
    for loop in tuning.MODULUS_LOOPS:
        assert report.analysis[loop]["modulus_margin"] >= report.margins.modulus_margin, loop

    # The tuned gains on the true rig.
    cfg = ps.Config.from_toml(tuning.set_values(tuned, _plant_values(plant)))
    metrics = {}
    for scenario in cfg.scenario_names():
        out = ps.simulate(cfg, scenario)
        assert out["first_fault"] is None, (scenario, out["first_fault"])
        if scenario in ex.EXPERIMENTS:
            start = cfg.scenario_info(scenario)["metric_from_s"]
            metrics[scenario] = next(iter(ex.metrics(scenario, out, start).values()))
    assert set(metrics) == set(ex.EXPERIMENTS)
    assert all(math.isfinite(v) for v in metrics.values()), metrics
