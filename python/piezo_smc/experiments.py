"""The paper's experiments e1..e5 (section IV, Figs 7-10) on the simulated rig.

Metrics are computed on ``t >= metric_from_s`` of each scenario, against the
TRUE plant state recorded by the simulator:

* e1: max / rms ``|x - x_hat|`` (observer tracking, open loop);
* e2: max / rms ``|x - x_nominal|`` (compensated open loop follows the nominal model);
* e3, e4: rms / max ``|x_ref - x|`` (closed loop with / without compensation);
* e5: rms ``|F_ext_hat - F_ext|`` in N and relative to the force's amplitude
  (half its peak-to-peak in the window: 100 N on the reference rig);
* e3_learned: rms / max ``|x_ref - x|`` over the last reference period, after
  ``learning_cycles`` periods of the learned feed-forward (reported with it);
* e3_pid_baseline: rms / max ``|x_ref - x|`` of e3's reference under the PID baseline.

The last two run when the configuration has them (the default does).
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
E3_LEARNED = "e3_learned"
E3_PID = "e3_pid_baseline"
#: Beyond the paper (issue 8): run when the configuration has them.
EXTRA_EXPERIMENTS = (E3_LEARNED, E3_PID)

Progress = Callable[[str], None]


def stderr_progress(msg: str) -> None:
    """A simple progress line on stderr."""
    print(msg, file=sys.stderr, flush=True)


def _rms(a: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def _max(a: np.ndarray) -> float:
    return float(np.max(np.abs(a)))


def metrics(name: str, run: Dict[str, Any], metric_from_s: float, learning_cycles: int = 0) -> Dict[str, Any]:
    """The metric of experiment ``name`` from one ``simulate`` result."""
    sel = run["time_s"] >= metric_from_s
    if name == E1:
        e = run["x_m"][sel] - run["x_hat_m"][sel]
        return {"max_error_m": _max(e), "rms_error_m": _rms(e)}
    if name == E2:
        e = run["x_m"][sel] - run["x_nominal_m"][sel]
        return {"max_error_m": _max(e), "rms_error_m": _rms(e)}
    if name in (E3, E4, E3_PID):
        e = run["reference"][sel] - run["x_m"][sel]
        return {"rms_error_m": _rms(e), "max_error_m": _max(e)}
    if name == E3_LEARNED:
        e = run["reference"][sel] - run["x_m"][sel]
        return {"rms_error_m": _rms(e), "max_error_m": _max(e), "learning_cycles": int(learning_cycles)}
    if name == E5:
        e = run["f_ext_hat_n"][sel] - run["f_ext_n"][sel]
        rms = _rms(e)
        f = run["f_ext_n"][sel]
        amplitude = 0.5 * float(np.max(f) - np.min(f))
        relative = rms / amplitude if amplitude > 0.0 else math.inf
        return {"rms_error_n": rms, "rms_error_relative": relative}
    raise ValueError(f"unknown experiment `{name}` (expected one of: {', '.join(EXPERIMENTS + EXTRA_EXPERIMENTS)})")


def failed(results: Dict[str, Dict[str, Any]]) -> List[str]:
    """The experiments of ``results`` whose simulation failed (they hold ``{"error": reason}``)."""
    return [name for name, r in results.items() if "error" in r]


def run_experiments(
    config: Optional[Config] = None,
    out_dir: Optional[Path] = None,
    progress: Optional[Progress] = None,
    label: str = "",
    seed: Optional[int] = None,
) -> Dict[str, Dict[str, Any]]:
    """Runs e1..e5 and those of ``EXTRA_EXPERIMENTS`` the configuration has;
    returns ``{experiment: {metric: value}}``; writes one PNG per experiment into
    ``out_dir`` when given (``e1.png`` ... ``e5.png``, ``e3_learned.png``,
    ``e3_pid_baseline.png``). ``seed``: the noise seed of every experiment (None:
    each scenario's own ``seed``, default 1).

    An experiment whose simulation fails (``SimulationError``) does not stop the
    others: its entry is ``{"error": reason}`` (see :func:`failed`). A run in
    which the kernel latched a fault keeps its metrics and gets
    ``"fault": "name: reason at t = ... s"``."""
    cfg = config if config is not None else Config.default()
    present = set(cfg.scenario_names())
    names = list(EXPERIMENTS) + [n for n in EXTRA_EXPERIMENTS if n in present]
    results: Dict[str, Dict[str, Any]] = {}
    for i, name in enumerate(names, 1):
        if progress:
            progress(f"[{i}/{len(names)}]{label} {name}")
        info = cfg.scenario_info(name)
        try:
            run = simulate(cfg, name, seed=seed)
        except SimulationError as e:
            results[name] = {"error": str(e)}
            if progress:
                progress(f"  {name}: simulation failed: {e}")
            continue
        results[name] = metrics(name, run, info["metric_from_s"], info["learning_cycles"])
        if run["first_fault"] is not None:
            results[name]["fault"] = f"{run['first_fault']} at t = {run['first_fault_time_s']:g} s"
        if out_dir is not None:
            png = f"{name.split('_')[0]}.png" if name in EXPERIMENTS else f"{name}.png"
            plot_experiment(name, run, info["metric_from_s"], Path(out_dir) / png)
    return results


#: (experiment, metric, bound, description). e4 is checked against e3 (see `bounds`).
PAPER_BOUNDS = (
    (E1, "max_error_m", 0.2e-6, "max |x - x_hat| <= 0.2 um (Fig. 7b)"),
    (E2, "max_error_m", 50e-9, "max |x - x_nominal| <= 50 nm (Fig. 7d)"),
    (E3, "rms_error_m", 10e-9, "rms |x_ref - x| <= 10 nm (Fig. 9b)"),
    (E4, "rms_error_m", None, "rms |x_ref - x| worse than e3 (Fig. 9a)"),
    (E5, "rms_error_relative", 0.05, "rms |F_ext_hat - F_ext| <= 5 % of the force amplitude, 100 N (Fig. 10)"),
)


#: Bounds beyond the paper, checked when the experiment ran.
ISSUE_BOUNDS = (
    (E3_LEARNED, "rms_error_m", 3e-9, "rms |x_ref - x| <= 3 nm, last period (learned feed-forward)"),
)


def bounds(results: Dict[str, Dict[str, Any]]) -> List[Dict[str, Any]]:
    """The bounds table: one row per bound (the paper's, then ``ISSUE_BOUNDS``
    of the experiments that ran) with value, bound and pass/fail."""
    rows = []
    extra = tuple(b for b in ISSUE_BOUNDS if b[0] in results)
    for name, metric, bound, text in PAPER_BOUNDS + extra:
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
    elif name in (E3, E4, E3_LEARNED, E3_PID):
        ax1.plot(t, run["reference"] * um, label="x_ref")
        ax1.plot(t, run["x_m"] * um, "--", label="x (true)")
        ax1.set_ylabel("position [um]")
        ax2.plot(t, (run["reference"] - run["x_m"]) * nm)
        ax2.set_ylabel("x_ref - x [nm]")
        title = {
            E3: "e3: closed loop with compensation (cf. Fig. 8/9b)",
            E4: "e4: closed loop without compensation (cf. Fig. 9a)",
            E3_LEARNED: "e3_learned: e3's reference with the learned feed-forward (last period is the metric)",
            E3_PID: "e3_pid_baseline: e3's reference with the PID-with-notches baseline, no observer",
        }[name]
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
