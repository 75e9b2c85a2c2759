"""The paper's experiments e1..e5 (section IV, Figs 7-10) on the simulated rig.

Metrics are computed on ``t >= metric_from_s`` of each scenario, against the
TRUE plant state recorded by the simulator:

* e1: max / rms ``|x - x_hat|`` (observer tracking, open loop);
* e2: max / rms ``|x - x_nominal|`` (compensated open loop follows the nominal model);
* e3, e4: rms / max ``|x_ref - x|`` (closed loop with / without compensation);
* e5: rms ``|F_ext_hat - F_ext|`` in N and relative to the force's amplitude
  (half its peak-to-peak in the window: 100 N on the reference rig).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ._native import Config, SimulationError, simulate

E1 = "e1_observer_trapezoid"
E2 = "e2_compensated_open_loop"
E3 = "e3_closed_loop_compensated"
E4 = "e4_closed_loop_uncompensated"
E5 = "e5_force_estimation"
EXPERIMENTS = (E1, E2, E3, E4, E5)

Progress = Callable[[str], None]


def stderr_progress(msg: str) -> None:
    """A simple progress line on stderr."""
    print(msg, file=sys.stderr, flush=True)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _max(a: np.ndarray) -> float:
    return float(np.max(np.abs(a)))


def metrics(name: str, run: Dict[str, Any], metric_from_s: float) -> Dict[str, float]:
    """The metric of experiment ``name`` from one ``simulate`` result."""
    sel = run["time_s"] >= metric_from_s
    if name == E1:
        e = run["x_m"][sel] - run["x_hat_m"][sel]
        return {"max_error_m": _max(e), "rms_error_m": _rms(e)}
    if name == E2:
        e = run["x_m"][sel] - run["x_nominal_m"][sel]
        return {"max_error_m": _max(e), "rms_error_m": _rms(e)}
    if name in (E3, E4):
        e = run["reference"][sel] - run["x_m"][sel]
        return {"rms_error_m": _rms(e), "max_error_m": _max(e)}
    if name == E5:
        e = run["f_ext_hat_n"][sel] - run["f_ext_n"][sel]
        rms = _rms(e)
        f = run["f_ext_n"][sel]
        amplitude = 0.5 * float(np.max(f) - np.min(f))
        relative = rms / amplitude if amplitude > 0.0 else math.inf
        return {"rms_error_n": rms, "rms_error_relative": relative}
    raise ValueError(f"unknown experiment `{name}` (expected one of: {', '.join(EXPERIMENTS)})")


def failed(results: Dict[str, Dict[str, Any]]) -> List[str]:
    """The experiments of ``results`` whose simulation failed (they hold ``{"error": reason}``)."""
    return [name for name, r in results.items() if "error" in r]


def run_experiments(
    config: Optional[Config] = None,
    out_dir: Optional[Path] = None,
    progress: Optional[Progress] = None,
    label: str = "",
) -> Dict[str, Dict[str, Any]]:
    """Runs e1..e5; returns ``{experiment: {metric: value}}``; writes one PNG per
    experiment into ``out_dir`` when given.

    An experiment whose simulation fails (``SimulationError``) does not stop the
    others: its entry is ``{"error": reason}`` (see :func:`failed`). A run in
    which the kernel latched a fault keeps its metrics and gets
    ``"fault": "name: reason at t = ... s"``."""
    cfg = config if config is not None else Config.default()
    results: Dict[str, Dict[str, Any]] = {}
    for i, name in enumerate(EXPERIMENTS, 1):
        if progress:
            progress(f"[{i}/{len(EXPERIMENTS)}]{label} {name}")
        info = cfg.scenario_info(name)
        try:
            run = simulate(cfg, name)
        except SimulationError as e:
            results[name] = {"error": str(e)}
            if progress:
                progress(f"  {name}: simulation failed: {e}")
            continue
        results[name] = metrics(name, run, info["metric_from_s"])
        if run["first_fault"] is not None:
            results[name]["fault"] = f"{run['first_fault']} at t = {run['first_fault_time_s']:g} s"
        if out_dir is not None:
            plot_experiment(name, run, info["metric_from_s"], Path(out_dir) / f"{name.split('_')[0]}.png")
    return results


#: (experiment, metric, bound, description). e4 is checked against e3 (see `bounds`).
PAPER_BOUNDS = (
    (E1, "max_error_m", 0.2e-6, "max |x - x_hat| <= 0.2 um (Fig. 7b)"),
    (E2, "max_error_m", 50e-9, "max |x - x_nominal| <= 50 nm (Fig. 7d)"),
    (E3, "rms_error_m", 10e-9, "rms |x_ref - x| <= 10 nm (Fig. 9b)"),
    (E4, "rms_error_m", None, "rms |x_ref - x| worse than e3 (Fig. 9a)"),
    (E5, "rms_error_relative", 0.05, "rms |F_ext_hat - F_ext| <= 5 % of the force amplitude, 100 N (Fig. 10)"),
)


def bounds(results: Dict[str, Dict[str, float]]) -> List[Dict[str, Any]]:
    """The paper-bounds table: one row per bound with value, bound and pass/fail."""
    rows = []
    for name, metric, bound, text in PAPER_BOUNDS:
        value = results[name].get(metric)
        if bound is None:  # e4 must be worse than e3
            bound = results[E3].get("rms_error_m")
            relation = ">"
            ok = value is not None and bound is not None and math.isfinite(value) and value > bound
        else:
            relation = "<="
            ok = value is not None and math.isfinite(value) and value <= bound
        row = {
            "experiment": name,
            "metric": metric,
            "value": value,
            "relation": relation,
            "bound": bound,
            "paper": text,
            "pass": bool(ok),
        }
        if "error" in results[name]:
            row["error"] = results[name]["error"]
        rows.append(row)
    return rows


def format_table(rows: List[Dict[str, Any]]) -> str:
    """The bounds table as text."""
    lines = [f"{'experiment':<30} {'metric':<20} {'value':>12} {'':2} {'bound':>10}  {'':4}  paper"]

    def num(v: Optional[float], width: int) -> str:
        return f"{'n/a':>{width}}" if v is None else f"{v:>{width}.4g}"

    for r in rows:
        lines.append(
            f"{r['experiment']:<30} {r['metric']:<20} {num(r['value'], 12)} {r['relation']:>2} "
            f"{num(r['bound'], 10)}  {'PASS' if r['pass'] else 'FAIL':4}  {r['paper']}"
        )
        if "error" in r:
            lines.append(f"{'':<30} simulation failed: {r['error']}")
    return "\n".join(lines)


# --- figures -----------------------------------------------------------------


def plot_experiment(name: str, run: Dict[str, Any], metric_from_s: float, path: Path) -> None:
    """One figure like the paper's Figs 7-10: signals on top, error below."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = run["time_s"]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(7, 5), constrained_layout=True)
    um, nm = 1e6, 1e9
    if name == E1:
        ax1.plot(t, run["x_m"] * um, label="x (true)")
        ax1.plot(t, run["x_hat_m"] * um, "--", label="x_hat (observer)")
        ax1.set_ylabel("position [um]")
        ax2.plot(t, (run["x_m"] - run["x_hat_m"]) * um)
        ax2.set_ylabel("x - x_hat [um]")
        title = "e1: observer tracking, trapezoidal voltage (cf. Fig. 7a/b)"
    elif name == E2:
        ax1.plot(t, run["x_m"] * um, label="x (compensated plant)")
        ax1.plot(t, run["x_nominal_m"] * um, "--", label="x_nominal (model 15)")
        ax1.set_ylabel("position [um]")
        ax2.plot(t, (run["x_m"] - run["x_nominal_m"]) * nm)
        ax2.set_ylabel("x - x_nominal [nm]")
        title = "e2: compensated open loop (cf. Fig. 7c/d)"
    elif name in (E3, E4):
        ax1.plot(t, run["reference"] * um, label="x_ref")
        ax1.plot(t, run["x_m"] * um, "--", label="x (true)")
        ax1.set_ylabel("position [um]")
        ax2.plot(t, (run["reference"] - run["x_m"]) * nm)
        ax2.set_ylabel("x_ref - x [nm]")
        title = (
            "e3: closed loop with compensation (cf. Fig. 8/9b)"
            if name == E3
            else "e4: closed loop without compensation (cf. Fig. 9a)"
        )
    elif name == E5:
        ax1.plot(t, run["f_ext_n"], label="F_ext (true)")
        ax1.plot(t, run["f_ext_hat_n"], "--", label="F_ext_hat (estimate)")
        ax1.set_ylabel("force [N]")
        ax2.plot(t, run["f_ext_hat_n"] - run["f_ext_n"])
        ax2.set_ylabel("F_ext_hat - F_ext [N]")
        title = "e5: external force estimation (cf. Fig. 10)"
    else:
        raise ValueError(f"unknown experiment `{name}`")
    # scale the error axis to the metric window (the start-up transient is off-scale)
    err = ax2.lines[0].get_ydata()
    window = np.asarray(err)[t >= metric_from_s]
    if window.size and np.all(np.isfinite(window)):
        lo, hi = float(window.min()), float(window.max())
        pad = 0.1 * (hi - lo) or 1.0
        ax2.set_ylim(lo - pad, hi + pad)
    ax2.set_title("error (axis scaled to t >= metric_from_s)", fontsize=8, color="grey", loc="right")
    for ax in (ax1, ax2):
        ax.axvline(metric_from_s, color="grey", lw=0.8, ls=":")
        ax.grid(True, alpha=0.3)
    ax1.legend(loc="best", fontsize=8)
    ax1.set_title(title, fontsize=10)
    ax2.set_xlabel("time [s]")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_run(run: Dict[str, Any], path: Path, title: str = "") -> None:
    """A generic figure of one `simulate` result: reference/positions, voltages, forces."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = run["time_s"]
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(7, 7), constrained_layout=True)
    axes[0].plot(t, run["x_m"] * 1e6, label="x")
    axes[0].plot(t, run["x_hat_m"] * 1e6, "--", label="x_hat")
    axes[0].set_ylabel("position [um]")
    axes[1].plot(t, run["voltage_v"], label="v")
    axes[1].plot(t, run["v_ctr_v"], "--", label="v_ctr")
    axes[1].plot(t, run["v_h_v"], ":", label="v_h")
    axes[1].set_ylabel("voltage [V]")
    axes[2].plot(t, run["f_ext_n"], label="F_ext")
    axes[2].plot(t, run["f_ext_hat_n"], "--", label="F_ext_hat")
    axes[2].set_ylabel("force [N]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.legend(loc="best", fontsize=8)
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title, fontsize=10)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
