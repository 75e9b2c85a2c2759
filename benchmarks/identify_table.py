"""The "Measured" table of docs/identify.md: each stack's identification scenario run on
the simulated rig (noise 3 nm, 0.1 N, seed 1), identified from a prior off by the row's
factors, errors against the true rig (`n`: reported not determined).

    python benchmarks/identify_table.py [--rows 1,2,...]

Uses the stacks and priors of tests/test_identify.py (run from the repository root).
"""

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import stack_text  # noqa: E402
from piezo_smc import identification as idn  # noqa: E402
from piezo_smc import tuning  # noqa: E402
from test_identify import FLEXURE_GAINS, _identify_stack  # noqa: E402

REF = {"stiffness_n_per_m": 14.6e6 / 13.3e6, "transformer_ratio_n_per_v": 6.44 / 7.0}
REF_H = {"a_f": 5.5e-5, "b_f": 5.4e-6, "alpha_per_v": 0.0132}
MC = {"mass_kg": 1.08, "damping_n_s_per_m": 0.85}


def flexure():
    h = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 3e-5), ("b_f", 1.2e-5))}
    return tuning.set_values(idn.with_excitation(stack_text(0.1, 2e6, 1.33, 10e-6)), {**FLEXURE_GAINS, **h})


def small():
    h = {f"{t}.hysteresis.{k}": v for t in ("plant", "nominal") for k, v in (("a_f", 5e-6), ("b_f", 2e-6))}
    h.update({"plant.hysteresis.alpha_per_v": 0.02, "nominal.hysteresis.alpha_per_v": 0.02})
    return tuning.set_values(idn.with_excitation(stack_text(1e-3, 20e6, 5.0, 2e-6)), h)


SMALL = {"stiffness_n_per_m": 0.9, "transformer_ratio_n_per_v": 1.08}
SMALL_H = {"a_f": 5.4e-6, "b_f": 1.85e-6, "alpha_per_v": 0.018}


def reference():
    return (ROOT / "configs/pst150.toml").read_text()


ROWS = [
    ("reference rig (`pst150.toml`, 10 kHz), true m, c", reference, REF, REF_H),
    ("the same, prior m +8 %, c -15 %", reference, {**REF, **MC}, REF_H),
    (
        "flexure stage (100 g, 2 N/um)",
        flexure,
        {**MC, "stiffness_n_per_m": 1.1, "transformer_ratio_n_per_v": 0.92},
        {"a_f": 3.3e-5, "b_f": 1.1e-5, "alpha_per_v": 0.0132},
    ),
    ("small fast stack (1 g, 20 N/um), true m, c", small, SMALL, SMALL_H),
    ("the same, prior m +8 %, c -15 % (the test)", small, {**SMALL, **MC}, SMALL_H),
    (
        "reference rig at 1 kHz (`pst150-1khz.toml`), true m, c",
        lambda: (ROOT / "configs/pst150-1khz.toml").read_text(),
        REF,
        REF_H,
    ),
]
KEYS = ("stiffness_n_per_m", "transformer_ratio_n_per_v", "a_f", "b_f", "alpha_per_v", "mass_kg", "damping_n_s_per_m")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rows", default=",".join(str(i + 1) for i in range(len(ROWS))))
    args = ap.parse_args()
    print("| stack | k | T | a | b | alpha | m | c | loop area | position noise | force noise |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for i in (int(r) - 1 for r in args.rows.split(",")):
        name, text, factors, hyst = ROWS[i]
        res, plant = _identify_stack(text(), factors, hyst)
        cells = []
        for k in KEYS:
            true = plant["hysteresis"][k] if k in ("a_f", "b_f", "alpha_per_v") else plant[k]
            e = res.estimates[k]
            if e.value == e.prior and not e.determined and k in ("mass_kg", "damping_n_s_per_m"):
                cells.append("kept")
                continue
            cells.append(f"{(e.value / true - 1) * 100:+.2f} %" + ("" if e.determined else " n"))
        cells.append(f"{(res.loop_area_model / res.loop_area_measured - 1) * 100:+.3f} %")
        cells.append(f"{(res.estimates['sensors.position.noise_rms_m'].value / 3e-9 - 1) * 100:+.1f} %")
        cells.append(f"{(res.estimates['sensors.force.noise_rms_n'].value / 0.1 - 1) * 100:+.1f} %")
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
