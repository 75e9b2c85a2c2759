"""piezo identify: the excitation (scenario ``identification``) and the fit of a stack to a log."""

import math
from pathlib import Path

import numpy as np
import piezo_smc as ps
from piezo_smc import identification as idn
from piezo_smc import tuning

ROOT = Path(__file__).resolve().parents[1]


#: Stable gains for the flexure stage below (from `piezo tune`'s analysis stage,
#: `tuning.tune_toml(text, simulation=False)`); identification runs open loop, the
#: gains only make the configuration valid.
FLEXURE_GAINS = {
    "observer.c": 1.0e5,
    "observer.d": 9791.5,
    "observer.k_u": 3.088e-5,
    "controller.c": 31291.3,
    "controller.d": 31291.3,
    "controller.k_u": 3.088e-5,
    "force_controller.k_u": 5.26e-10,
    "filter.compensation_cutoff_hz": 1500.0,
    "filter.position_compensation_cutoff_hz": 1500.0,
    "filter.compensation_lead_s": 0.0,
}


def stack_text(mass_kg, stiffness_n_per_m, t_n_per_v, capacitance_f, zeta=0.05, **extra):
    """The default configuration with another stack in [plant] and [nominal]."""
    c = 2.0 * zeta * math.sqrt(stiffness_n_per_m * mass_kg)
    v = {}
    for table in ("plant", "nominal"):
        v.update(
            {
                f"{table}.mass_kg": mass_kg,
                f"{table}.damping_n_s_per_m": c,
                f"{table}.stiffness_n_per_m": stiffness_n_per_m,
                f"{table}.transformer_ratio_n_per_v": t_n_per_v,
                f"{table}.capacitance_f": capacitance_f,
            }
        )
    v.update(extra)
    return tuning.set_values(ps.DEFAULT_CONFIG_TOML, v)


def test_shipped_excitation_is_the_generated_one():
    for name in ("pst150.toml", "pst150-1khz.toml"):
        text = (ROOT / "configs" / name).read_text()
        shipped = idn.tomllib.loads(text)["scenario"]["identification"]
        assert idn.tomllib.loads(idn.excitation(text))["scenario"]["identification"] == shipped, name
        assert idn.with_excitation(text).count("[scenario.identification]") == 1


def test_excitation_scales_to_a_flexure_stage_and_stays_in_its_limits():
    # 100 g on 2 N/um, T 1.33 N/V, C 10 uF (first mode ~710 Hz): the default's 100 N
    # would push it 50 um; the generated load is 30 % of its blocked force at 50 V.
    text = stack_text(0.1, 2e6, 1.33, 10e-6)
    plan = idn.excitation_plan(idn.tomllib.loads(text))
    assert plan["load_n"] == 20.0 and plan["span_v"] == 100.0
    hyst = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 3e-5), ("b_f", 1.2e-5))}
    cfg = ps.Config.from_toml(tuning.set_values(idn.with_excitation(text), {**FLEXURE_GAINS, **hyst}))
    info = cfg.scenario_info("identification")
    assert info["mode"] == "open_loop" and info["duration_s"] == 1.75
    run = ps.simulate(cfg, "identification")
    assert run["first_fault"] is None
    slew = np.abs(np.diff(run["voltage_command_v"])).max() / cfg.sample_time_s
    assert slew <= 1e4 * (1 + 1e-9)  # the steps at the slew limit, the rest below half of it
    assert run["f_ext_n"].max() == 20.0
    assert run["x_m"].min() >= 0.0 and run["x_m"].max() < 0.9 * 100e-6
