"""Robustness of the loops against the true rig: ``piezo robustness``.

Two studies, each with one name:

* **Spread of the true rig** (``rig_spread``, the default of ``piezo robustness``): each draw sets
  every rig parameter at once (m, c, k, T, C, a, b, alpha and the amplifier lag), uniformly
  within ``+/- spread`` of the configured value; the kernel keeps the configuration's nominal
  model and gains. Every scenario of the configuration runs on every draw, in parallel Rust
  threads with the GIL released (``simulate_rigs``), or on a Dask cluster (``client=``).
* **Nominal mismatch** (``nominal_mismatch``, ``piezo robustness --nominal-mismatch``): the
  rig as configured, the kernel's nominal model off by -/+10 %, one parameter at a time.

Per scenario the spread reports ``{"metric", "nominal", "p50", "p95", "max", "ill_posed",
"failures", "failed"}`` (docs/robustness.md). ``ill_posed`` counts the draws whose own Duhem
model (7) has no solution on that scenario's excitation, confirmed at
``FINE_SUBSTEPS_FACTOR`` times finer Runge-Kutta sub-steps: a property of the drawn model
(paper-notes note 10), not of the controller or the integrator. ``failures`` counts every
other run that faults or cannot be simulated; ``failed`` names each with its parameters and
the reason. A failing draw never stops the sweep.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import experiments as ex
from ._native import Config, rig_parameters, simulate_rigs

#: The rig parameters each draw sets (configuration keys).
DRAWN_KEYS = (
    "plant.mass_kg",
    "plant.damping_n_s_per_m",
    "plant.stiffness_n_per_m",
    "plant.transformer_ratio_n_per_v",
    "plant.capacitance_f",
    "plant.hysteresis.a_f",
    "plant.hysteresis.b_f",
    "plant.hysteresis.alpha_per_v",
    "amplifier.time_constant_s",
)

#: An ill-posed run is confirmed with this many times the configured simulator sub-steps.
FINE_SUBSTEPS_FACTOR = 8

#: Draws per batch handed to the Rust threads (or to one Dask task).
CHUNK_DRAWS = 25

#: The headline metric of each of the paper's experiments (the one its bound is on).
HEADLINE_METRICS = {name: metric for name, metric, _bound, _text in ex.PAPER_BOUNDS}

Progress = Callable[[str], None]


def draw_rigs(config: Config, draws: int, spread: float, seed: int) -> List[Dict[str, float]]:
    """``draws`` rigs, each every one of ``DRAWN_KEYS`` times an independent factor
    uniform in ``[1 - spread, 1 + spread]`` (NumPy's PCG64 seeded with ``seed``)."""
    if not (isinstance(draws, int) and draws >= 1):
        raise ValueError(f"draws must be an integer >= 1 (got {draws!r})")
    if not (math.isfinite(spread) and 0.0 <= spread < 1.0):
        raise ValueError(f"spread must be in [0, 1) (got {spread!r})")
    nominal = rig_parameters(config)
    factors = np.random.default_rng(seed).uniform(1.0 - spread, 1.0 + spread, size=(draws, len(DRAWN_KEYS)))
    return [{k: float(nominal[k] * f) for k, f in zip(DRAWN_KEYS, row)} for row in factors]


def scenario_metric(config: Config, name: str, run: Dict[str, Any]) -> Tuple[str, float]:
    """(metric name, value) of one run of scenario ``name``: the paper's headline
    metric for e1..e5 (``experiments.metrics``), else by mode: rms ``|reference - x|``
    (position, position_pid), rms ``|reference - F_ext|`` (force), max ``|x - x_hat|`` (open loop)."""
    info = config.scenario_info(name)
    sel = run["time_s"] >= info["metric_from_s"]
    if name in HEADLINE_METRICS:
        metric = HEADLINE_METRICS[name]
        return metric, float(ex.metrics(name, run, info["metric_from_s"])[metric])
    if info["mode"] in ("position", "position_pid"):
        e = run["reference"][sel] - run["x_m"][sel]
        return "rms_error_m", float(np.sqrt(np.mean(e**2)))
    if info["mode"] == "force":
        e = run["reference"][sel] - run["f_ext_n"][sel]
        return "rms_error_n", float(np.sqrt(np.mean(e**2)))
    e = run["x_m"][sel] - run["x_hat_m"][sel]
    return "max_error_m", float(np.max(np.abs(e)))


def evaluate(
    config: Config, name: str, draws: Sequence[Tuple[int, Dict[str, float]]], threads: Optional[int] = None
) -> List[Dict[str, Any]]:
    """Runs scenario ``name`` on each ``(index, rig)`` of ``draws``; returns one
    ``{"draw", "status", ...}`` per draw: status ``"ok"`` with ``metric`` and
    ``value``, ``"ill_posed"`` or ``"failed"`` with ``reason``. Ill-posed runs are
    rerun at ``FINE_SUBSTEPS_FACTOR`` times finer Runge-Kutta sub-steps
    (``simulator.scheme = "runge_kutta"``) to confirm them."""
    rigs = [r for _, r in draws]
    results = simulate_rigs(config, name, rigs, threads=threads)
    substeps = rig_parameters(config)["simulator.substeps"]
    suspects = [i for i, r in enumerate(results) if r["error"] is not None and r["ill_posed"]]
    # Confirmed on the Runge-Kutta sub-steps: under the closed-form steps of the default
    # ``exponential`` scheme the sub-steps set only the reversal grid (docs/simulator.md).
    fine = simulate_rigs(
        config.replace({"simulator.scheme": "runge_kutta"}) if suspects else config,
        name,
        [dict(rigs[i], **{"simulator.substeps": substeps * FINE_SUBSTEPS_FACTOR}) for i in suspects],
        threads=threads,
    )
    confirmation = dict(zip(suspects, fine))
    out = []
    for i, ((index, _rig), res) in enumerate(zip(draws, results)):
        item: Dict[str, Any] = {"draw": index}
        if res["error"] is None and res["first_fault"] is None:
            item["status"] = "ok"
            item["metric"], item["value"] = scenario_metric(config, name, res)
        elif res["error"] is None:
            item["status"] = "failed"
            item["reason"] = f"kernel fault at t = {res['first_fault_time_s']:.6g} s: {res['first_fault']}"
        elif i in confirmation:
            f = confirmation[i]
            if f["error"] is not None and f["ill_posed"]:
                item["status"] = "ill_posed"
                item["reason"] = f"{res['error']} (confirmed at {FINE_SUBSTEPS_FACTOR}x finer sub-steps)"
            else:
                item["status"] = "failed"
                fine_outcome = f["error"] or f["first_fault"] or "ran to the end"
                item["reason"] = (
                    f"{res['error']}; at {FINE_SUBSTEPS_FACTOR}x finer sub-steps not ill-posed ({fine_outcome})"
                )
        else:
            item["status"] = "failed"
            item["reason"] = f"cannot be simulated: {res['error']}"
        out.append(item)
    return out


def _evaluate_text(text: str, name: str, draws: Sequence[Tuple[int, Dict[str, float]]]) -> List[Dict[str, Any]]:
    """``evaluate`` on a configuration given as TOML text (a Dask task)."""
    return evaluate(Config.from_toml(text), name, draws)


def _summary(metric: str, nominal: Optional[float], items: List[Dict[str, Any]], rigs) -> Dict[str, Any]:
    values = np.array([it["value"] for it in items if it["status"] == "ok"], dtype=np.float64)
    failed = [
        {"draw": it["draw"], "parameters": rigs[it["draw"]], "reason": it["reason"]}
        for it in items
        if it["status"] == "failed"
    ]

    def pct(q: float) -> Optional[float]:
        return float(np.percentile(values, q)) if values.size else None

    return {
        "metric": metric,
        "nominal": nominal,
        "p50": pct(50),
        "p95": pct(95),
        "max": float(values.max()) if values.size else None,
        "ill_posed": sum(it["status"] == "ill_posed" for it in items),
        "failures": len(failed),
        "failed": failed,
    }


def rig_spread(
    config: Optional[Config] = None,
    draws: int = 200,
    spread: float = 0.1,
    seed: int = 1,
    scenarios: Optional[Sequence[str]] = None,
    client: Any = None,
    threads: Optional[int] = None,
    progress: Optional[Progress] = None,
) -> Dict[str, Dict[str, Any]]:
    """The spread study: ``{scenario: {"metric", "nominal", "p50", "p95", "max",
    "ill_posed", "failures", "failed"}}`` over every scenario of ``config`` (or
    ``scenarios``). With a ``dask.distributed.Client`` as ``client`` the draws run as
    tasks on its cluster (each worker needs piezo-smc installed); the result is the same."""
    cfg = config if config is not None else Config.default()
    names = list(scenarios) if scenarios is not None else cfg.scenario_names()
    for n in names:
        cfg.scenario_info(n)  # unknown names fail before any run
    rigs = draw_rigs(cfg, draws, spread, seed)
    indexed = list(enumerate(rigs))
    chunks = [indexed[i : i + CHUNK_DRAWS] for i in range(0, len(indexed), CHUNK_DRAWS)]
    futures: Dict[str, Any] = {}
    if client is not None:
        for n in names:
            futures[n] = [client.submit(_evaluate_text, cfg.text, n, c, pure=False) for c in chunks]
            futures[n].append(client.submit(_evaluate_text, cfg.text, n, [(-1, {})], pure=False))
    report: Dict[str, Dict[str, Any]] = {}
    for k, n in enumerate(names, 1):
        if progress:
            progress(f"[{k}/{len(names)}] {n}: {draws} draws at +/-{spread:g}" + (" (dask)" if client else ""))
        if client is not None:
            parts = client.gather(futures[n])
            nominal_item = parts.pop()[0]
            items = [it for p in parts for it in p]
        else:
            nominal_item = evaluate(cfg, n, [(-1, {})], threads=threads)[0]
            items = []
            for c in chunks:
                items.extend(evaluate(cfg, n, c, threads=threads))
        metric = nominal_item.get("metric") or next((it["metric"] for it in items if it["status"] == "ok"), "")
        nominal = nominal_item.get("value")
        report[n] = _summary(metric, nominal, items, rigs)
        if nominal_item["status"] != "ok":
            report[n]["nominal_error"] = nominal_item["reason"]
    return report


def format_spread(report: Dict[str, Dict[str, Any]]) -> str:
    """The spread report as a table."""

    def g(x: Optional[float]) -> str:
        return "-" if x is None else f"{x:.4g}"

    lines = [
        f"{'scenario':<32} {'metric':<20} {'nominal':>10} {'p50':>10} {'p95':>10} {'max':>10} "
        f"{'ill-posed':>9} {'failures':>8}"
    ]
    for n, r in report.items():
        lines.append(
            f"{n:<32} {r['metric']:<20} {g(r['nominal']):>10} {g(r['p50']):>10} {g(r['p95']):>10} "
            f"{g(r['max']):>10} {r['ill_posed']:>9} {r['failures']:>8}"
        )
        for f in r["failed"]:
            lines.append(f"    draw {f['draw']}: {f['reason']}")
    return "\n".join(lines)


# --- nominal mismatch --------------------------------------------------------

MECHANICAL_KEYS = ("mass_kg", "damping_n_s_per_m", "stiffness_n_per_m", "transformer_ratio_n_per_v")
HYSTERESIS_KEYS = ("alpha_per_v", "a_f", "b_f")

#: (label, {nominal key: factor}). Each of m, c, k and T off by -10 % and +10 % on
#: its own (scaling all four by one factor would leave the nominal transfer function
#: T / (m s^2 + c s + k) unchanged), then the three hysteresis parameters together.
NOMINAL_MISMATCH_CASES = tuple(
    [
        (f"nominal {short} x{f}", {f"nominal.{key}": f})
        for short, key in (
            ("m", "mass_kg"),
            ("c", "damping_n_s_per_m"),
            ("k", "stiffness_n_per_m"),
            ("T", "transformer_ratio_n_per_v"),
        )
        for f in (0.9, 1.1)
    ]
    + [(f"nominal hysteresis x{f}", {f"nominal.hysteresis.{k}": f for k in HYSTERESIS_KEYS}) for f in (0.9, 1.1)]
)


def scale_nominal(config: Config, factors: Dict[str, float]) -> Config:
    """``config`` with each ``[nominal]`` key of ``factors`` scaled by its factor
    (``{"nominal.mass_kg": 1.1}``); validated (raises ConfigError)."""
    tables = config.to_dict()
    changes = {}
    for key, f in factors.items():
        parts = key.split(".")
        if parts[0] != "nominal":
            raise ValueError(f"cannot scale `{key}`: only [nominal] keys")
        value: Any = tables
        for p in parts:
            if not isinstance(value, dict) or p not in value:
                raise ValueError(f"cannot scale `{key}`: not in the configuration")
            value = value[p]
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ValueError(f"cannot scale `{key}`: not a number")
        changes[key] = float(value) * f
    return config.replace(changes)


def nominal_mismatch(config: Optional[Config] = None, progress: Optional[Progress] = None) -> Dict[str, Any]:
    """e1..e5 with the kernel's nominal model mismatched, one case of
    ``NOMINAL_MISMATCH_CASES`` at a time. Reported, not gated; a case whose
    configuration is rejected (e.g. an unstable loop) reports the error."""
    cfg = config if config is not None else Config.default()
    report: Dict[str, Any] = {}
    for label, factors in NOMINAL_MISMATCH_CASES:
        try:
            case = scale_nominal(cfg, factors)
            res = ex.run_experiments(case, progress=progress, label=f" ({label})")
            report[label] = {"results": res, "bounds": {r["experiment"]: r["pass"] for r in ex.bounds(res)}}
        except ValueError as e:  # ConfigError included
            report[label] = {"error": str(e)}
    return report


def format_nominal_mismatch(report: Dict[str, Any]) -> str:
    """The nominal-mismatch report as text."""
    lines = ["nominal mismatch (reported, not gated):"]
    for label, case in report.items():
        if "error" in case:
            lines.append(f"  {label}: configuration rejected: {case['error']}")
            continue
        r = case["results"]

        def show(name: str, metric: str, r: Dict[str, Any] = r) -> str:
            # an experiment whose simulation failed holds {"error": reason}
            return "failed" if "error" in r[name] else f"{r[name][metric]:.3g}"

        lines.append(
            f"  {label}: e1 max {show(ex.E1, 'max_error_m')} m, e2 max {show(ex.E2, 'max_error_m')} m, "
            f"e3 rms {show(ex.E3, 'rms_error_m')} m, e4 rms {show(ex.E4, 'rms_error_m')} m, "
            f"e5 rel {show(ex.E5, 'rms_error_relative')}; bounds met: "
            f"{sum(case['bounds'].values())}/{len(case['bounds'])}"
        )
    return "\n".join(lines)
