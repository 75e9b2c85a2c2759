"""Identification of a stack from measured data: ``piezo identify`` (docs/identify.md).

This module holds the excitation (the scenario ``identification``, scaled to a
stack) and, in :func:`identify`, the fit of the stack's model to a log.
"""

from __future__ import annotations

import math
import re
from typing import Any, Dict, List, Mapping, Tuple

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore[no-redef]

#: The scenario name of the excitation.
SCENARIO = "identification"

_HEADER = re.compile(r"^\s*\[([^\[\]]+)\]")


def _round(v: float, digits: int = 2) -> float:
    """``v`` to ``digits`` significant digits (readable levels in the file)."""
    if v == 0.0 or not math.isfinite(v):
        return v
    e = math.floor(math.log10(abs(v)))
    return round(v, digits - 1 - e)


def _num(v: float) -> str:
    return repr(float(v))


def _segment(kind: str, duration_s: float, **kv: float) -> str:
    body = ", ".join(f"{k} = {_num(v)}" for k, v in kv.items())
    return f'    {{ kind = "{kind}", duration_s = {_num(duration_s)}, {body} }},'


def excitation_plan(data: Mapping[str, Any]) -> Dict[str, Any]:
    """The excitation's levels and times for the stack of a parsed configuration
    (``[nominal]``, ``[amplifier]``, ``[limits]``, sensor ranges, ``[loop]``).

    Open loop. Voltages from ``v0 = max(voltage_min_v, 0)`` over two thirds of
    the amplifier's span above it (``0..100 V`` of ``0..150 V``): three ``-cos``
    sweeps of 20, 60 and 100 % of that span, small to large so that the Duhem
    state stays where the model is well-posed (paper-notes note 10), then a hold
    at the middle with a load step of 30 % of the blocked force there
    (``0.3 T (v_mid - v0)``, at most 45 % of the load cell's range), steps of
    +-20 % of the span, a chirp from 20 Hz to 0.4 of the sample rate, and back to
    ``v0``. The sweeps' and the chirp's slopes stay below half the slew limit (the
    steps run at it); the sweeps' top stays below
    90 % of the position gauge (``T/k v``)."""
    nominal = data["nominal"]
    amp = data["amplifier"]
    ts = float(data["loop"]["sample_time_s"])
    slew = float(data.get("limits", {}).get("slew_rate_v_per_s", 1.0e4))
    k = float(nominal["stiffness_n_per_m"])
    t_ratio = float(nominal["transformer_ratio_n_per_v"])
    vmin, vmax = float(amp["voltage_min_v"]), float(amp["voltage_max_v"])
    v0 = max(vmin, 0.0) if vmin <= 0.0 < vmax else vmin
    span = (vmax - v0) * 2.0 / 3.0
    x_max = float(data["sensors"]["position"]["range_m"][1])
    span = min(span, 0.9 * x_max * k / t_ratio)
    span = _round(span)
    half = span / 2.0
    sweep_hz = min(5.0, 0.5 * slew / (2.0 * math.pi * half))
    v_mid = v0 + half
    f_max = float(data["sensors"]["force"]["range_n"][1])
    load_n = _round(min(0.3 * t_ratio * half, 0.45 * f_max))
    chirp_end_hz = _round(0.4 / ts)
    chirp_amp = _round(min(0.003 * span, 0.4 * slew / (2.0 * math.pi * chirp_end_hz)))
    return {
        "v0": v0,
        "span_v": span,
        "sweep_hz": _round(sweep_hz),
        "v_mid": v_mid,
        "step_v": _round(0.4 * half),
        "load_n": load_n,
        "chirp_start_hz": 20.0,
        "chirp_end_hz": chirp_end_hz,
        "chirp_amplitude_v": chirp_amp,
    }


def excitation(text: str) -> str:
    """The ``[scenario.identification]`` table (TOML text) for the stack of ``text``
    (see :func:`excitation_plan`)."""
    p = excitation_plan(tomllib.loads(text))
    v0, half, f = p["v0"], p["span_v"] / 2.0, p["sweep_hz"]
    cycles = 2.0 / f
    neg_cos = -math.pi / 2.0
    segs: List[str] = [_segment("constant", 0.02, value=v0)]
    for frac in (0.2, 0.6, 1.0):
        a = _round(frac * half)
        segs.append(_segment("sine", cycles, offset=v0 + a, amplitude=a, frequency_hz=f, phase_rad=neg_cos))
    v_mid, dv = p["v_mid"], p["step_v"]
    segs += [
        _segment("ramp", 0.05, **{"from": v0, "to": v_mid}),
        _segment("constant", 0.1, value=v_mid),
        _segment("constant", 0.03, value=v_mid + dv),
        _segment("constant", 0.03, value=v_mid - dv),
        _segment("constant", 0.03, value=v_mid),
        _segment(
            "chirp",
            0.2,
            offset=v_mid,
            amplitude=p["chirp_amplitude_v"],
            start_hz=p["chirp_start_hz"],
            end_hz=p["chirp_end_hz"],
        ),
        _segment("ramp", 0.05, **{"from": v_mid, "to": v0}),
        _segment("constant", 0.04, value=v0),
    ]
    load_at = 0.02 + 3 * cycles + 0.05 + 0.02
    duration = _round(load_at - 0.02 + 0.1 + 0.09 + 0.2 + 0.05 + 0.04, 6)
    load, ramp = p["load_n"], 0.005
    forces = [
        _segment("constant", _round(load_at, 6), value=0.0),
        _segment("ramp", ramp, **{"from": 0.0, "to": load}),
        _segment("constant", 0.04, value=load),
        _segment("ramp", ramp, **{"from": load, "to": 0.0}),
        _segment("constant", 0.01, value=0.0),
    ]
    lines = [
        f"[scenario.{SCENARIO}]           # the excitation `piezo identify` fits the stack to (docs/identify.md)",
        f'description = "open-loop excitation for identification (piezo_smc.identification.excitation): '
        f"{v0:g} V rest, {f:g} Hz sweeps of {0.4 * half:g}, {1.2 * half:g} and {2 * half:g} V, a {v_mid:g} V hold "
        f'with a {load:g} N load step, steps, a small chirp to {p["chirp_end_hz"]:g} Hz"',
        'mode = "open_loop"',
        f"duration_s = {_num(duration)}",
        "metric_from_s = 0.02",
        "# Sweeps and chirp within half the slew limit; sweeps from small to large so the Duhem state",
        "# stays where the model is well-posed (paper-notes note 10).",
        'reference = { kind = "sequence", segments = [',
        *segs,
        "] }",
        "# The load step during the hold (prescribed on the simulated rig; on hardware: the rig's own load).",
        'external_force = { kind = "prescribed", force_n = { kind = "sequence", segments = [',
        *forces,
        "] } }",
    ]
    return "\n".join(lines) + "\n"


def _table_spans(text: str, table: str) -> List[Tuple[int, int]]:
    """Line ranges ``[start, end)`` of ``[table]`` and its sub-tables."""
    lines = text.splitlines(keepends=True)
    spans, start = [], None
    for i, line in enumerate(lines):
        m = _HEADER.match(line)
        if m:
            name = m.group(1).replace(" ", "").replace('"', "")
            inside = name == table or name.startswith(table + ".")
            if start is not None and not inside:
                spans.append((start, i))
                start = None
            if inside and start is None:
                start = i
    if start is not None:
        spans.append((start, len(lines)))
    return spans


def with_excitation(text: str) -> str:
    """``text`` with ``[scenario.identification]`` replaced (or appended) by
    :func:`excitation` for its stack; everything else is kept."""
    block = excitation(text)
    lines = text.splitlines(keepends=True)
    spans = _table_spans(text, f"scenario.{SCENARIO}")
    for start, end in reversed(spans):
        # Keep the blank lines and comments that separate it from what follows.
        del lines[start:end]
    out = "".join(lines)
    if not out.endswith("\n"):
        out += "\n"
    return out.rstrip("\n") + "\n\n" + block
