import math
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


@pytest.fixture(scope="session")
def default_config():
    import piezo_smc

    return piezo_smc.Config.default()


def sigint_default() -> None:
    """``preexec_fn`` for a child that a test interrupts with SIGINT: its SIGINT back to
    the default, so that Python installs its KeyboardInterrupt handler. A shell that
    starts the suite in the background without job control (``.ci/run &`` from a
    script, nohup) leaves SIGINT ignored, children inherit that, and the signal would
    not reach them at all."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """`python -m piezo_smc.cli ARGS` in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "piezo_smc.cli", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


def stack_text(
    mass_kg: float,
    stiffness_n_per_m: float,
    t_n_per_v: float,
    capacitance_f: float,
    *,
    zeta: float = 0.05,
    hysteresis: str = "base",
    sample_time_s=None,
    base=None,
    **extra,
) -> str:
    """A configuration for another stack: `base` (default: the shipped default) with
    these mechanics as [plant] and [nominal], damping `zeta` of critical.

    `hysteresis="base"` keeps the base's Duhem values; `"scaled"` sets a well-posed
    one (a < 2 b + C) that takes 13 % of a slow voltage change on its centre line, as
    on the reference rig: `a = 6.5 (C + T^2/k)`, `b = 0.6 a`. `extra`: more dotted
    keys (`tuning.set_values`)."""
    import piezo_smc as ps
    from piezo_smc import tuning

    c = 2.0 * zeta * math.sqrt(stiffness_n_per_m * mass_kg)
    values = {}
    for table in ("plant", "nominal"):
        values.update(
            {
                f"{table}.mass_kg": mass_kg,
                f"{table}.damping_n_s_per_m": c,
                f"{table}.stiffness_n_per_m": stiffness_n_per_m,
                f"{table}.transformer_ratio_n_per_v": t_n_per_v,
                f"{table}.capacitance_f": capacitance_f,
            }
        )
        if hysteresis == "scaled":
            a = 6.5 * (capacitance_f + t_n_per_v**2 / stiffness_n_per_m)
            values.update({f"{table}.hysteresis.a_f": a, f"{table}.hysteresis.b_f": 0.6 * a})
        elif hysteresis != "base":
            raise ValueError(f"hysteresis must be 'base' or 'scaled' (got {hysteresis!r})")
    if sample_time_s is not None:
        values["loop.sample_time_s"] = sample_time_s
    values.update(extra)
    # The [pid] and [learning] baselines are tuned for the reference rig only.
    return tuning.without_baselines(tuning.set_values(base if base is not None else ps.DEFAULT_CONFIG_TOML, values))
