"""`piezo tune` on a spread of generated stacks (docs/tuning.md, "Other stacks").

    python benchmarks/tune_spread.py [--quick] [--out DIR] [--stacks NAME ...] [--random N [--seed S]]

For each stack: a configuration built from the reference rig with the stack's
mechanics as both [plant] and [nominal], e1..e5 scaled to it (`--scale-experiments`),
tuned with the default margins, validated (what check-config runs), every scenario
simulated at full length; prints the margins reached, the first fault (must be none)
and the scaled e1..e5, e3_pid_baseline and e3_learned (the PID's loops keep the margins too,
the learning its convergence factor). `--quick`: analysis only and short scenarios (no
search); `--stacks`: only these (names of `STACKS`, e.g. to run the spread in two processes);
`--random N`: instead, N stacks drawn (log-uniformly, seeded by `--seed`) from the ranges
`piezo tune` is specified for (`random_stacks`), stacks nobody chose.
Exit status 1 if a stack cannot be tuned, violates a margin or faults.
"""

from __future__ import annotations

import argparse
import math
import os
import random
import sys
import time
from pathlib import Path

import piezo_smc as ps
from piezo_smc import experiments as ex
from piezo_smc import tuning

#: (name, mass kg, stiffness N/m, stroke m over 0..150 V, capacitance F, sample time s, damping ratio)
STACKS = (
    ("flexure-712Hz", 0.1, 2e6, None, 10e-6, 1e-4, 0.05),  # the stage: T = 1.33 N/V
    ("heavy-503Hz", 0.2, 2e6, 100e-6, 12e-6, 1e-4, 0.05),
    ("slow-1kHz", 0.025, 1e6, 120e-6, 8e-6, 1e-4, 0.05),
    ("soft-5kHz", 1e-3, 1e6, 120e-6, 2e-6, 1e-4, 0.05),
    ("mid-3.6kHz-25kHz", 0.02, 10e6, 60e-6, 4e-6, 4e-5, 0.05),
    ("stiff-16kHz-20kHz", 0.01, 100e6, 15e-6, 6e-6, 5e-5, 0.05),
    ("fast-39kHz-50kHz", 1e-3, 60e6, 40e-6, 3e-6, 2e-5, 0.05),
    ("fast-40kHz-10kHz", 1.6e-3, 100e6, 30e-6, 5e-6, 1e-4, 0.02),
)


#: The ranges `piezo tune` is specified for (issue 9, docs/tuning.md "Other stacks"): first mode Hz,
#: mass kg, stiffness N/m, stroke m, sample rate Hz; with capacitance F and damping ratio.
RANGES = {
    "first_mode_hz": (500.0, 40e3),
    "mass_kg": (1e-3, 0.2),
    "stiffness_n_per_m": (1e6, 100e6),
    "stroke_m": (15e-6, 120e-6),
    "sample_rate_hz": (10e3, 50e3),
    "capacitance_f": (1e-6, 20e-6),
    "damping_ratio": (0.02, 0.1),
}


def random_stacks(n: int, seed: int) -> list:
    """``n`` stacks drawn log-uniformly from :data:`RANGES` (mass and stiffness redrawn until
    the first mode is in its range; the sample time rounded to 1 us), as rows of ``STACKS``."""
    rng = random.Random(seed)

    def draw(key: str) -> float:
        lo, hi = RANGES[key]
        return math.exp(rng.uniform(math.log(lo), math.log(hi)))

    out = []
    while len(out) < n:
        m, k = draw("mass_kg"), draw("stiffness_n_per_m")
        f_mode = math.sqrt(k / m) / (2 * math.pi)
        lo, hi = RANGES["first_mode_hz"]
        if not lo <= f_mode <= hi:
            continue
        stroke, cap, zeta = draw("stroke_m"), draw("capacitance_f"), draw("damping_ratio")
        ts = round(1e6 / draw("sample_rate_hz")) / 1e6
        name = f"random{seed}-{len(out)}-{f_mode / 1e3:.2g}kHz-{1e-3 / ts:.3g}kHz"
        out.append((name, m, k, stroke, cap, ts, zeta))
    return out


def stack_config(base: str, mass_kg, stiffness, stroke_m, capacitance_f, sample_time_s, zeta) -> str:
    """The base configuration with this stack as rig and nominal model."""
    t = 1.33 if stroke_m is None else stroke_m * stiffness / 150.0
    c = 2.0 * zeta * math.sqrt(stiffness * mass_kg)
    stroke = t / stiffness * 150.0
    # hysteresis: v_h / v = 0.13 on the loop's centre line as on the reference rig; well-posed (a < 2 b + C)
    a = 6.5 * (capacitance_f + t * t / stiffness)
    f_mode = math.sqrt(stiffness / mass_kg) / (2 * math.pi)
    v = {}
    for table in ("plant", "nominal"):
        v.update(
            {
                f"{table}.mass_kg": mass_kg,
                f"{table}.damping_n_s_per_m": c,
                f"{table}.stiffness_n_per_m": stiffness,
                f"{table}.transformer_ratio_n_per_v": t,
                f"{table}.capacitance_f": capacitance_f,
                f"{table}.hysteresis.a_f": a,
                f"{table}.hysteresis.b_f": 0.6 * a,
                f"{table}.hysteresis.alpha_per_v": 0.012,
            }
        )
    v["nominal.hysteresis.step_relaxation_per_v"] = 0.0
    v["loop.sample_time_s"] = sample_time_s
    v["sensors.position.range_m"] = f"[{-0.3 * stroke!r}, {1.3 * stroke!r}]"
    v["sensors.position.noise_rms_m"] = 3e-9 * stroke / 60e-6
    blocked = t * 180.0
    v["sensors.force.range_n"] = f"[{-1.5 * blocked!r}, {1.5 * blocked!r}]"
    v["simulator.substeps"] = max(13, math.ceil(20.0 * f_mode * sample_time_s))
    return tuning.set_values(base, v)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", metavar="DIR")
    p.add_argument("--stacks", nargs="+", metavar="NAME", choices=[s[0] for s in STACKS])
    p.add_argument("--random", type=int, metavar="N", help="N stacks drawn from RANGES instead of STACKS")
    p.add_argument("--seed", type=int, default=1, help="the seed of --random (default 1)")
    args = p.parse_args()
    stacks = random_stacks(args.random, args.seed) if args.random else STACKS
    base = (Path(__file__).resolve().parent.parent / "configs" / "pst150.toml").read_text()
    failed = []
    for name, m, k, stroke, cap, ts, zeta in stacks:
        if args.stacks and name not in args.stacks:
            continue
        text = tuning.scale_experiments(stack_config(base, m, k, stroke, cap, ts, zeta))
        t0, c0 = time.time(), time.process_time()
        try:
            tuned, rep = tuning.tune_toml(text, simulation=not args.quick)
        except tuning.TuneError as e:
            print(f"{name}: cannot tune: {e}")
            failed.append(name)
            continue
        dt, cpu = time.time() - t0, time.process_time() - c0
        if args.out:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            (Path(args.out) / f"{name}.toml").write_text(tuned)
        cfg = ps.Config.from_toml(tuned)
        loops = tuning.MODULUS_LOOPS + tuple(n for n in tuning.PID_MODULUS_LOOPS if n in rep.analysis)
        mm = min(rep.analysis[n]["modulus_margin"] for n in loops)
        radius = max(r["spectral_radius"] for r in rep.analysis.values())
        ok = mm >= rep.margins.modulus_margin and radius <= rep.pole_radius
        faults, metrics = [], {}
        for sc in cfg.scenario_names():
            run = ps.simulate(cfg, sc)
            if run["first_fault"] is not None:
                faults.append(f"{sc}: {run['first_fault']}")
            elif sc in ex.EXPERIMENTS + ex.EXTRA_EXPERIMENTS:
                label = sc[:2] if sc in ex.EXPERIMENTS else sc
                metrics[label] = next(iter(ex.metrics(sc, run, cfg.scenario_info(sc)["metric_from_s"]).values()))
        st = tuning.Stack.of(tuning.tomllib.loads(tuned))
        print(
            f"{name}: {m * 1e3:.3g} g, {k * 1e-6:.3g} N/um, C {cap * 1e6:.3g} uF, zeta {zeta:.3g}; "
            f"mode {st.first_mode_hz:.0f} Hz at {1 / ts:.0f} Hz, stroke {st.stroke_m * 1e6:.0f} um; "
            f"tuned in {dt:.0f} s ({cpu:.0f} s of CPU, load average {os.getloadavg()[0]:.1f}); "
            f"modulus margin {mm:.3f} (>= {rep.margins.modulus_margin}), "
            f"radius {radius:.4f} "
            f"(<= {rep.pole_radius:.4f}); learning factor {rep.learning_factor or float('nan'):.3f}; "
            f"faults: {'; '.join(faults) or 'none'}; " + " ".join(f"{k} {v:.3g}" for k, v in metrics.items()),
            flush=True,
        )
        if faults or not ok:
            failed.append(name)
    if failed:
        print(f"failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
