"""Loop analysis in the field's terms (docs/analysis.md).

The numbers come from the Rust loop analysis (``Config.analysis``,
``Config.frequency_response``, ``Config.loop_transfer_functions``); this module
formats them, draws the Bode and sensitivity figure, and hands each loop's return
ratio to python-control or SciPy as a discrete transfer function.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from ._native import Config

#: Every loop of ``Config.analysis`` (and ``frequency_response``, ``loop_transfer_functions``),
#: in the order of docs/analysis.md.
LOOPS = (
    "observer",
    "position",
    "compensated_open_loop",
    "compensated_position",
    "small_signal_position",
    "small_signal_compensated_open_loop",
    "small_signal_compensated_position",
)
#: The loops of the PID baseline, after ``LOOPS`` when the configuration has ``[pid]``.
PID_LOOPS = ("pid_position", "small_signal_pid_position")
#: The loops with ``[learning.controller]``'s position gains, after ``PID_LOOPS`` when configured.
LEARNING_LOOPS = (
    "learning_position",
    "small_signal_learning_position",
    "learning_compensated_position",
    "small_signal_learning_compensated_position",
)
#: The stiffened observer's own loop, after ``LEARNING_LOOPS`` when ``[observer_model]`` is configured.
STIFFENED_LOOPS = ("stiffened_observer",)
#: The loops drawn by ``plot`` (the small-signal ones are in ``Config.analysis`` too).
PLOT_LOOPS = ("observer", "position", "compensated_open_loop", "compensated_position")


def margins(config: Config) -> Dict[str, Dict[str, float]]:
    """Per loop: ``phase_margin_deg``, ``gain_margin`` (factor) and ``gain_margin_db``,
    ``modulus_margin``, ``sensitivity_peak`` and ``sensitivity_peak_db``,
    ``crossover_hz``, ``bandwidth_hz``, ``spectral_radius`` (NaN: not defined for the loop)."""
    out = {}
    for name, r in config.analysis().items():
        gm = r["gain_margin"]
        ms = r["sensitivity_peak"]
        out[name] = {
            "phase_margin_deg": r["phase_margin_deg"],
            "gain_margin": gm,
            "gain_margin_db": 20 * math.log10(gm) if gm > 0 and math.isfinite(gm) else gm,
            "modulus_margin": r["modulus_margin"],
            "sensitivity_peak": ms,
            "sensitivity_peak_db": 20 * math.log10(ms) if ms > 0 and math.isfinite(ms) else ms,
            "sensitivity_peak_hz": r["sensitivity_peak_hz"],
            "crossover_hz": r["crossover_hz"],
            "bandwidth_hz": r["bandwidth_hz"],
            "spectral_radius": r["spectral_radius"],
        }
    return out


def format_margins(config: Config) -> str:
    """The margins as a table."""

    def g(x: float, fmt: str) -> str:
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, fmt)

    lines = [
        f"{'loop':<36} {'|z|max':>7} {'PM deg':>7} {'GM dB':>7} {'mod.m.':>7} {'|S|pk dB':>8} "
        f"{'f_c Hz':>8} {'BW Hz':>8}"
    ]
    for name, m in margins(config).items():
        lines.append(
            f"{name:<36} {g(m['spectral_radius'], '7.4f')} {g(m['phase_margin_deg'], '7.1f')} "
            f"{g(m['gain_margin_db'], '7.1f')} {g(m['modulus_margin'], '7.3f')} "
            f"{g(m['sensitivity_peak_db'], '8.2f')} {g(m['crossover_hz'], '8.1f')} {g(m['bandwidth_hz'], '8.1f')}"
        )
    return "\n".join(lines)


def transfer_functions(config: Config, backend: str = "auto") -> Dict[str, Any]:
    """Each loop's return ratio ``L(z)`` as a discrete transfer function with
    ``dt = Ts``: python-control ``TransferFunction`` (``backend="control"``) or
    SciPy ``dlti`` (``"scipy"``); ``"auto"`` takes python-control when installed."""
    if backend not in ("auto", "control", "scipy"):
        raise ValueError(f"unknown backend `{backend}` (expected auto, control or scipy)")
    tfs = config.loop_transfer_functions()
    if backend in ("auto", "control"):
        try:
            import control
        except ImportError:
            if backend == "control":
                raise ImportError("backend 'control' needs python-control (pip install control)") from None
        else:
            return {n: control.tf(t["num"], t["den"], t["dt"]) for n, t in tfs.items()}
    from scipy import signal

    return {n: signal.dlti(t["num"], t["den"], dt=t["dt"]) for n, t in tfs.items()}


def plot(config: Config, path: Path, loops: Optional[List[str]] = None, title: str = "") -> Path:
    """Bode plot of each loop's return ratio (magnitude, phase) and its
    sensitivity ``|1 / (1 + L)|``, with the crossovers, margins and bandwidths marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(loops) if loops else [n for n in PLOT_LOOPS]
    fr = config.frequency_response()
    m = margins(config)
    fig, (ax_m, ax_p, ax_s) = plt.subplots(3, 1, sharex=True, figsize=(8, 9), constrained_layout=True)
    for name in names:
        if name not in fr:
            raise ValueError(f"no loop `{name}` with a return ratio (have: {', '.join(fr)})")
        r = fr[name]
        f, lz, s = r["frequency_hz"], r["open_loop"], r["sensitivity"]
        if not np.any(np.abs(lz) > 0):
            continue  # L = 0 (the compensated open loop with an exact nominal model)
        mm = m[name]
        label = f"{name} (PM {mm['phase_margin_deg']:.0f} deg, |S| peak {mm['sensitivity_peak_db']:.1f} dB)"
        (line,) = ax_m.semilogx(f, 20 * np.log10(np.abs(lz)), label=label)
        ax_p.semilogx(f, np.degrees(np.angle(lz)), color=line.get_color())
        ax_s.semilogx(f, 20 * np.log10(np.abs(s)), color=line.get_color())
        if math.isfinite(mm["crossover_hz"]):
            ax_m.axvline(mm["crossover_hz"], color=line.get_color(), ls=":", lw=0.8)
        if math.isfinite(mm["bandwidth_hz"]):
            ax_s.axvline(mm["bandwidth_hz"], color=line.get_color(), ls=":", lw=0.8)
    ax_m.axhline(0.0, color="k", lw=0.6)
    ax_m.set_ylabel("|L| [dB]")
    ax_m.legend(fontsize=7, loc="best")
    ax_p.axhline(-180.0, color="k", lw=0.6)
    ax_p.axhline(180.0, color="k", lw=0.6)
    ax_p.set_ylabel("arg L [deg]")
    ax_s.axhline(0.0, color="k", lw=0.6)
    ax_s.set_ylabel("|S| = |1/(1+L)| [dB]")
    ax_s.set_xlabel("frequency [Hz]")
    for ax in (ax_m, ax_p, ax_s):
        ax.grid(True, which="both", alpha=0.3)
    ax_m.set_title(title or f"return ratios and sensitivities, Ts = {config.sample_time_s:g} s", fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
