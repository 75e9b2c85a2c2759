"""Config fuzz test (issue 11): at least 1000 mutated configurations per run.

Each is the default file with one to three mutations: a key deleted, an unknown
key added, a value replaced (wrong type, NaN, +-inf, 0, negative, huge, tiny,
scaled), a table deleted, or the text broken (truncated, a character inserted
or dropped, a line doubled). Whether a mutant is valid is decided here, from the
documented rules (docs/config.md: the keys and their defaults, the "Valid ranges"
table, the rules between keys), on the text parsed independently by `tomllib`,
never by asking the validator. Then:

* nothing hangs (a watchdog ends the process) or crashes (a panic is not a
  ConfigError and fails the test);
* every invalid mutant is refused with a ConfigError that names an offending key;
* a valid mutant is accepted, or refused only by the loop analysis;
* every accepted mutant gives a finite analysis and runs a few periods of a
  scenario (a result or a SimulationError).

Mutations of keys these rules do not know (added by later features) are only
checked for the first point. ``PIEZO_FUZZ_SEED`` and ``PIEZO_FUZZ_COUNT`` vary the run.
"""

from __future__ import annotations

import contextlib
import faulthandler
import io
import json
import math
import os
import random
import re
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import pytest
from piezo_smc import DEFAULT_CONFIG_TOML, Config, ConfigError, Simulation, SimulationError, cli

tomllib = pytest.importorskip("tomllib")

DOC = Path(__file__).resolve().parent.parent / "docs" / "config.md"
COUNT = int(os.environ.get("PIEZO_FUZZ_COUNT", "1200"))
SEED = int(os.environ.get("PIEZO_FUZZ_SEED", "11"))

# --- the documented rules -------------------------------------------------------


def documented_ranges() -> Dict[str, Tuple[float, bool, float, bool]]:
    """`key -> (low, low_open, high, high_open)` from the numeric rows of the
    "Valid ranges" table of docs/config.md."""
    text = DOC.read_text()
    section = text[text.index("## Valid ranges") :]
    out = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) < 2:
            continue
        m = re.fullmatch(r"([\[(])\s*([-+0-9.e]+)\s*,\s*([-+0-9.e]+)\s*([\])])", cells[1])
        if not m:
            continue
        for key in re.findall(r"`([a-z0-9_.]+)`", cells[0]):
            out[key] = (float(m.group(2)), m.group(1) == "(", float(m.group(3)), m.group(4) == ")")
    return out


RANGES = documented_ranges()
# The rows of that table that are not plain intervals, as intervals (the rules
# between keys, Nyquist and `100 Ts`, are checked in `judge`).
for _key in ("velocity_cutoff_hz", "hysteresis_input_cutoff_hz", "compensation_cutoff_hz"):
    RANGES[f"filter.{_key}"] = (0.0, True, math.inf, True)
RANGES["filter.position_compensation_cutoff_hz"] = RANGES["filter.compensation_lead_cutoff_hz"] = (
    0.0,
    True,
    math.inf,
    True,
)
RANGES["filter.compensation_lead_s"] = (0.0, False, math.inf, True)
RANGES["limits.safe_voltage_v"] = RANGES["amplifier.voltage_min_v"]
for _key in (
    "pid.derivative_cutoff_hz",
    "pid.notch_1.frequency_hz",
    "pid.notch_2.frequency_hz",
    "learning.q_cutoff_hz",
):
    RANGES[_key] = (0.0, True, math.inf, True)  # below Nyquist (q: and the Q-filter's taps), checked in `judge`
INTEGER_KEYS = {
    "amplifier.dac_bits": (1, 32),
    "sensors.position.adc_bits": (1, 32),
    "sensors.force.adc_bits": (1, 32),
    "sensors.voltage.adc_bits": (1, 32),
    "simulator.substeps": (1, 10000),
    "limits.stale_after_periods": (1, 2**32 - 1),
    "learning.lead_periods": (0, 2048),
}
# Enumerated string keys and their documented values (docs/config.md).
ENUM_KEYS = {"simulator.scheme": ("runge_kutta", "taylor", "exponential")}
# Tables that may be left out, and keys with a documented default (docs/config.md).
OPTIONAL_TABLES = {"force_controller", "filter", "limits", "simulator", "sensors.voltage"}
# Tables that may be left out but whose keys are required when they are there.
OPTIONAL_KEYED_TABLES = {"pid", "pid.notch_1", "pid.notch_2", "learning", "learning.controller", "observer_model"}
# Required keys whose valid values depend on other keys (not plain intervals; a changed value is uncertain).
REQUIRED_KEYS = {"observer_model.small_signal_den_f", "observer_model.blend_cutoff_hz"}
DEFAULTED_KEYS = {"nominal.hysteresis.step_relaxation_per_v", "plant.hysteresis.step_relaxation_per_v"}
DEFAULTED_KEYS |= {
    "pid.notch_1.depth",
    "pid.notch_2.depth",
    "learning.reference_tolerance_m",
    "learning.error_window_m",
}
LEARNING_CAPACITY, MAX_Q_HALF_WIDTH = 4096, 64  # periods of the table, taps a side (docs/config.md)
REQUIRED_TABLES = {"plant", "plant.hysteresis", "amplifier", "sensors", "sensors.position", "sensors.force", "loop"}
REQUIRED_TABLES |= {"observer", "controller", "nominal", "nominal.hysteresis"}
SCENARIO_KEYS = {
    "mode": str,
    "compensation": bool,
    "feedforward": bool,
    "duration_s": float,
    "metric_from_s": float,
    "seed": int,
    "reference": dict,
    "external_force": dict,
    "description": str,
    "paper_value": float,
    "paper_claim": str,
    "learning_cycles": int,
}
SCENARIO_REQUIRED = {"mode", "duration_s", "reference"}
LEVELS = {"open_loop": 1e5, "position": 1.0, "position_pid": 1.0, "force": 1e7}
TIME, SPAN, FREQ, PHASE = (
    (0.0, False, 1e9, False),
    (0.0, True, 1e9, False),
    (0.0, False, 1e9, False),
    (-1e6, False, 1e6, False),
)
# reference kind -> {key: rule}; rule "level", or an interval; keys with a default are optional
REFERENCE_KINDS = {
    "constant": {"value": "level"},
    "step": {"initial": "level", "final": "level", "time_s": TIME},
    "trapezoid": {
        "low": "level",
        "high": "level",
        "delay_s": TIME,
        "rise_s": SPAN,
        "hold_s": TIME,
        "fall_s": SPAN,
        "period_s": SPAN,
    },
    "sine": {"offset": "level", "amplitude": "level", "frequency_hz": FREQ, "phase_rad": PHASE},
    "chirp": {"offset": "level", "amplitude": "level", "start_hz": FREQ, "end_hz": FREQ, "duration_s": SPAN},
    "sequence": {"segments": "segments"},
}
SEGMENT_KINDS = {
    "constant": {"duration_s": SPAN, "value": "level"},
    "ramp": {"duration_s": SPAN, "from": "level", "to": "level"},
    "sine": {"duration_s": SPAN, "offset": "level", "amplitude": "level", "frequency_hz": FREQ, "phase_rad": PHASE},
    "chirp": {"duration_s": SPAN, "offset": "level", "amplitude": "level", "start_hz": FREQ, "end_hz": FREQ},
}
OPTIONAL_REFERENCE_KEYS = {"phase_rad"}
MAX_SEGMENTS = 24
MAX_PERIODS = 1e7

BASE = tomllib.loads(DEFAULT_CONFIG_TOML)


def is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


class Verdict:
    """What the documented rules say of one parsed document."""

    def __init__(self) -> None:
        self.violations: List[Tuple[str, str]] = []  # (dotted key, what)
        self.uncertain = False  # a key these rules do not know was touched

    def bad(self, path: str, what: str) -> None:
        self.violations.append((path, what))

    def number(self, path: str, v: Any, rule: Optional[Tuple[float, bool, float, bool]] = None) -> Optional[float]:
        if not is_number(v):
            self.bad(path, f"not a number: {v!r}")
            return None
        v = float(v)
        if not math.isfinite(v):
            self.bad(path, "not finite")
            return None
        if rule is not None:
            lo, lo_open, hi, hi_open = rule
            if v < lo or (lo_open and v == lo) or v > hi or (hi_open and v == hi):
                self.bad(path, f"{v} outside {rule}")
                return None
        return v

    def integer(self, path: str, v: Any, lo: int, hi: int) -> None:
        if not isinstance(v, int) or isinstance(v, bool):
            self.bad(path, f"not an integer: {v!r}")
        elif not lo <= v <= hi:
            self.bad(path, f"{v} outside [{lo}, {hi}]")


def judge(doc: Dict[str, Any]) -> Verdict:
    """The documented rules applied to `doc` (a tomllib document)."""
    out = Verdict()

    def table(path: str, value: Any, base: Dict[str, Any]) -> Dict[str, Any]:
        if not isinstance(value, dict):
            out.bad(path, "not a table")
            return {}
        for key in value:
            if key not in base and f"{path}.{key}" not in DEFAULTED_KEYS:
                out.bad(f"{path}.{key}", "unknown key")
        for key, sub in base.items():
            full = f"{path}.{key}"
            if key not in value:
                if isinstance(sub, dict):
                    if full in REQUIRED_TABLES:
                        out.bad(full, "required table missing")
                    elif full not in OPTIONAL_TABLES | OPTIONAL_KEYED_TABLES:
                        out.uncertain = True
                elif path in OPTIONAL_TABLES or full in DEFAULTED_KEYS:
                    pass
                elif full in RANGES or full in INTEGER_KEYS or full in REQUIRED_KEYS:
                    out.bad(full, "required key missing")
                else:
                    out.uncertain = True
        return value

    def scalars(path: str, value: Dict[str, Any], base: Dict[str, Any]) -> None:
        for key, v in value.items():
            full = f"{path}.{key}"
            if key not in base:
                if full == "plant.hysteresis.step_relaxation_per_v" and out.number(full, v) not in (None, 0.0):
                    out.bad(full, "must be 0 in the plant")
                elif full in DEFAULTED_KEYS:
                    out.number(full, v, RANGES.get(full))
                continue
            ref = base[key]
            if isinstance(ref, dict):
                scalars(full, table(full, v, ref), ref)
            elif full in INTEGER_KEYS:
                out.integer(full, v, *INTEGER_KEYS[full])
            elif isinstance(ref, list):
                if not (isinstance(v, list) and len(v) == 2):
                    out.bad(full, "not a [min, max] pair")
                    continue
                vals = [out.number(full, x, RANGES.get(full)) for x in v]
                if None not in vals and not vals[0] < vals[1]:
                    out.bad(full, "min not below max")
            elif full in ENUM_KEYS:
                if not isinstance(v, str) or v not in ENUM_KEYS[full]:
                    out.bad(full, f"not one of {ENUM_KEYS[full]}: {v!r}")
            elif isinstance(ref, bool) or isinstance(ref, str):
                if type(v) is not type(ref):
                    out.bad(full, "wrong type")
            elif is_number(ref):
                if full not in RANGES and out.number(full, v) is not None and v != ref:
                    out.uncertain = True  # a number these rules give no range for
                elif full in RANGES:
                    out.number(full, v, RANGES[full])

    plain = {k: v for k, v in BASE.items() if k != "scenario"}
    for key in doc:
        if key not in BASE and key != "scenario":
            out.bad(key, "unknown table")
    for key, ref in plain.items():
        if key not in doc:
            if key in REQUIRED_TABLES:
                out.bad(key, "required table missing")
            elif key not in OPTIONAL_TABLES | OPTIONAL_KEYED_TABLES:
                out.uncertain = True
            continue
        scalars(key, table(key, doc[key], ref), ref)

    # rules between keys
    get = lambda *p: _get(doc, p)  # noqa: E731
    ts = get("loop", "sample_time_s")
    ts = (
        float(ts)
        if is_number(ts) and RANGES["loop.sample_time_s"][0] <= ts <= RANGES["loop.sample_time_s"][2]
        else None
    )
    vmin, vmax = get("amplifier", "voltage_min_v"), get("amplifier", "voltage_max_v")
    if is_number(vmin) and is_number(vmax) and math.isfinite(vmin) and math.isfinite(vmax) and not vmin < vmax:
        out.bad("amplifier.voltage_min_v", "not below voltage_max_v")
    safe = get("limits", "safe_voltage_v")
    safe = 0.0 if safe is None and isinstance(doc.get("limits", {}), dict) else safe
    if is_number(safe) and is_number(vmin) and is_number(vmax) and not vmin <= safe <= vmax:
        out.bad("limits.safe_voltage_v", "outside the amplifier range")
    if ts is not None:
        defaults = {"velocity_cutoff_hz": 2000.0, "hysteresis_input_cutoff_hz": 1000.0, "compensation_cutoff_hz": 470.0}
        defaults.update(position_compensation_cutoff_hz=230.0, compensation_lead_cutoff_hz=260.0)
        filt = doc.get("filter", {}) if isinstance(doc.get("filter", {}), dict) else {}
        for key, default in defaults.items():
            v = filt.get(key, default)
            if is_number(v) and math.isfinite(v) and v >= 0.5 / ts:
                out.bad(f"filter.{key}", "not below Nyquist")
        lead = filt.get("compensation_lead_s", 1.1e-4)
        if is_number(lead) and math.isfinite(lead) and lead > 100 * ts:
            out.bad("filter.compensation_lead_s", "above 100 Ts")
        for key in ("pid.derivative_cutoff_hz", "pid.notch_1.frequency_hz", "learning.q_cutoff_hz"):
            v = get(*key.split("."))
            if is_number(v) and math.isfinite(v) and v >= 0.5 / ts:
                out.bad(key, "not below Nyquist")
        if q_half_width(get("learning", "q_cutoff_hz"), ts) > MAX_Q_HALF_WIDTH:
            out.bad("learning.q_cutoff_hz", "too low for the Q-filter's 64 taps a side")

    scenarios = doc.get("scenario", {})
    if not isinstance(scenarios, dict):
        out.bad("scenario", "not a table")
        return out
    for name, sc in scenarios.items():
        judge_scenario(out, f"scenario.{name}", sc, ts)
        if isinstance(sc, dict):
            judge_learning_and_pid(out, f"scenario.{name}", sc, doc, ts)
    return out


def q_half_width(q: Any, ts: float) -> int:
    """The Q-filter's taps a side (docs/config.md, `learning.q_cutoff_hz`); 0 when `q` is not a valid number."""
    if not (is_number(q) and math.isfinite(q) and q > 0):
        return 0
    return math.ceil(4.0 * math.sqrt(math.log(2.0)) / (2.0 * math.pi * q * ts))


def judge_learning_and_pid(
    out: Verdict, path: str, sc: Dict[str, Any], doc: Dict[str, Any], ts: Optional[float]
) -> None:
    """The rules of the modes and keys that need `[pid]` or `[learning]` (docs/config.md)."""
    mode = sc.get("mode")
    if mode == "position_pid":
        if "pid" not in doc:
            out.bad(f"{path}.mode", "position_pid needs [pid]")
        if sc.get("compensation") is True:
            out.bad(f"{path}.compensation", "not with position_pid")
    cycles = sc.get("learning_cycles", 0)
    if not isinstance(cycles, int) or isinstance(cycles, bool) or cycles <= 0:
        return
    if "learning" not in doc:
        out.bad(f"{path}.learning_cycles", "needs [learning]")
    if isinstance(mode, str) and mode not in ("position", "position_pid"):
        out.bad(f"{path}.learning_cycles", "needs a position mode")
    ref = sc.get("reference")
    period = None
    if isinstance(ref, dict) and ref.get("kind") == "sine" and is_number(ref.get("frequency_hz")):
        period = 1.0 / ref["frequency_hz"] if ref["frequency_hz"] > 0 else None
    elif isinstance(ref, dict) and ref.get("kind") == "trapezoid" and is_number(ref.get("period_s")):
        period = float(ref["period_s"])
    elif isinstance(ref, dict) and ref.get("kind") in ("sine", "trapezoid"):
        return  # the reference's own rules name the key
    if period is None or not math.isfinite(period) or period <= 0:
        out.bad(f"{path}.learning_cycles", "needs a periodic reference")
        return
    d, m = sc.get("duration_s"), sc.get("metric_from_s", 0.0)
    tol = 1e-9 * period * (cycles + 1)
    if is_number(m) and math.isfinite(m) and abs(m - cycles * period) > tol:
        out.bad(f"{path}.metric_from_s", "not learning_cycles periods")
    if is_number(d) and math.isfinite(d) and abs(d - (cycles + 1) * period) > tol:
        out.bad(f"{path}.duration_s", "not learning_cycles + 1 periods")
    learning = doc.get("learning")
    if ts is None or not isinstance(learning, dict):
        return
    p = round(period / ts)
    lead = learning.get("lead_periods")
    lead = lead if isinstance(lead, int) and not isinstance(lead, bool) and 0 <= lead <= 2048 else 0
    if abs(p * ts - period) > 1e-6 * period or p > LEARNING_CAPACITY:
        out.bad(f"{path}.reference", "period not a whole number of loop periods, or longer than the table")
    elif p <= 2 * min(q_half_width(learning.get("q_cutoff_hz"), ts), MAX_Q_HALF_WIDTH + 1) + lead + 1:
        out.bad(f"{path}.reference", "period too short for the Q-filter and the lead")


def _get(doc: Any, path: Tuple[str, ...]) -> Any:
    for p in path:
        if not isinstance(doc, dict):
            return None
        doc = doc.get(p)
    return doc


def judge_scenario(out: Verdict, path: str, sc: Any, ts: Optional[float]) -> None:
    if not isinstance(sc, dict):
        out.bad(path, "not a table")
        return
    for key, v in sc.items():
        kind = SCENARIO_KEYS.get(key)
        if kind is None:
            out.bad(f"{path}.{key}", "unknown key")
        elif kind is float:
            out.number(f"{path}.{key}", v)
        elif kind is int:
            out.integer(f"{path}.{key}", v, 0, 2**32 - 1 if key == "learning_cycles" else 2**64 - 1)
        elif kind is not dict and type(v) is not kind:
            out.bad(f"{path}.{key}", "wrong type")
    for key in SCENARIO_REQUIRED - set(sc):
        out.bad(f"{path}.{key}", "required key missing")
    mode = sc.get("mode")
    if isinstance(mode, str) and mode not in LEVELS:
        out.bad(f"{path}.mode", "unknown mode")
    level = LEVELS.get(mode, 1e7) if isinstance(mode, str) else 1e7
    d, m = sc.get("duration_s"), sc.get("metric_from_s", 0.0)
    if is_number(d) and math.isfinite(d):
        if not 0 < d <= 1e9:
            out.bad(f"{path}.duration_s", "outside (0, 1e9]")
        elif ts is not None and not (1.0 - 1e-9 <= d / ts <= MAX_PERIODS):
            out.bad(f"{path}.duration_s", "not 1 to 1e7 periods")
        if is_number(m) and math.isfinite(m) and not 0 <= m < d:
            out.bad(f"{path}.metric_from_s", "not in [0, duration_s)")
    if "reference" in sc:
        judge_reference(out, f"{path}.reference", sc["reference"], level)
    ext = sc.get("external_force", {"kind": "none"})
    if not isinstance(ext, dict) or not isinstance(ext.get("kind"), str):
        out.bad(f"{path}.external_force", "not a table with a kind")
        return
    expected = {"none": set(), "prescribed": {"force_n"}, "contact": {"stiffness_n_per_m", "position_m"}}
    keys = expected.get(ext["kind"])
    if keys is None or set(ext) - {"kind"} != keys:
        out.bad(f"{path}.external_force", "unknown kind or keys")
        return
    if ext["kind"] == "prescribed":
        judge_reference(out, f"{path}.external_force.force_n", ext["force_n"], 1e7)
    elif ext["kind"] == "contact":
        out.number(f"{path}.external_force.stiffness_n_per_m", ext["stiffness_n_per_m"], (0.0, True, 1e12, False))
        out.number(f"{path}.external_force.position_m", ext["position_m"], (-1.0, False, 1.0, False))


def judge_fields(out: Verdict, path: str, table: Dict[str, Any], rules: Dict[str, Any], level: float) -> None:
    vals = {}
    for key, rule in rules.items():
        if key not in table:
            if key not in OPTIONAL_REFERENCE_KEYS:
                out.bad(f"{path}.{key}", "required key missing")
            continue
        if rule == "level":
            vals[key] = out.number(f"{path}.{key}", table[key], (-level, False, level, False))
        elif rule != "segments":
            vals[key] = out.number(f"{path}.{key}", table[key], rule)
    for key in set(table) - set(rules) - {"kind"}:
        out.bad(f"{path}.{key}", "unknown key")
    off, amp = vals.get("offset"), vals.get("amplitude")
    if off is not None and amp is not None and abs(off) + abs(amp) > level:
        out.bad(f"{path}.amplitude", "offset +/- amplitude outside the level range")
    phases = [vals.get(k) for k in ("delay_s", "rise_s", "hold_s", "fall_s", "period_s")]
    if "period_s" in rules and None not in phases and sum(phases[:4]) > phases[4] * (1 + 1e-12):
        out.bad(f"{path}.period_s", "shorter than its phases")


def judge_reference(out: Verdict, path: str, ref: Any, level: float) -> None:
    if not isinstance(ref, dict) or not isinstance(ref.get("kind"), str) or ref["kind"] not in REFERENCE_KINDS:
        out.bad(path, "not a reference table with a known kind")
        return
    judge_fields(out, path, ref, REFERENCE_KINDS[ref["kind"]], level)
    if ref["kind"] == "sequence" and "segments" in ref:
        segs = ref["segments"]
        if not isinstance(segs, list) or not 1 <= len(segs) <= MAX_SEGMENTS:
            out.bad(f"{path}.segments", "not 1 to 24 segments")
            return
        for seg in segs:
            if not isinstance(seg, dict) or not isinstance(seg.get("kind"), str) or seg["kind"] not in SEGMENT_KINDS:
                out.bad(f"{path}.segments", "not a segment table with a known kind")
                continue
            judge_fields(out, f"{path}.segments", seg, SEGMENT_KINDS[seg["kind"]], level)


# --- TOML writing and mutations ---------------------------------------------------


def scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
    raise TypeError(v)


def dumps(doc: Dict[str, Any]) -> str:
    """TOML text of `doc`: tables down to depth 2 (`[plant.hysteresis]`,
    `[scenario.NAME]`) as tables, deeper ones inline."""
    lines: List[str] = []

    def emit(path: List[str], table: Dict[str, Any]) -> None:
        subs = []
        if path:
            lines.append(f"[{'.'.join(path)}]")
        for k, v in table.items():
            if isinstance(v, dict) and len(path) < 2:
                subs.append((k, v))
            else:
                lines.append(f"{k} = {scalar(v)}")
        for k, v in subs:
            emit(path + [k], v)

    top = {k: v for k, v in doc.items() if not isinstance(v, dict)}
    for k, v in top.items():
        lines.append(f"{k} = {scalar(v)}")
    emit([], {k: v for k, v in doc.items() if isinstance(v, dict)})
    return "\n".join(lines) + "\n"


def paths(doc: Any, prefix: Tuple[Any, ...] = ()) -> List[Tuple[Any, ...]]:
    """Every key path in `doc` (into tables, inline tables and lists)."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else []
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(paths(v, prefix + (k,)))
    return out


def parent_of(doc: Any, path: Tuple[Any, ...]) -> Any:
    for p in path[:-1]:
        doc = doc[p]
    return doc


def bad_values(rng: random.Random, old: Any) -> Any:
    pool: List[Any] = [float("nan"), float("inf"), float("-inf"), 0, 0.0, -1, -1.5, 1e300, -1e300, 1e-300, 1e9]
    pool += [2**40, -(2**40), "text", True, [1.0, 2.0], {"x": 1}, 300, 1e-9, 33]
    if is_number(old) and math.isfinite(old):
        pool += [old * 10.0 ** rng.randint(-6, 6), -old, old * rng.uniform(0.5, 2.0), float(old), int(old)]
    return rng.choice(pool)


def mutate(rng: random.Random, doc: Dict[str, Any]) -> str:
    """One to three structural mutations of `doc` (in place), then maybe a textual one."""
    for _ in range(rng.choice((1, 1, 2, 3))):
        candidates = paths(doc)
        path = rng.choice(candidates)
        parent = parent_of(doc, path)
        op = rng.random()
        if op < 0.55:
            parent[path[-1]] = bad_values(rng, parent[path[-1]])
        elif op < 0.8:
            if isinstance(parent, dict):
                del parent[path[-1]]
            else:
                parent.pop(path[-1])
        else:
            target = parent if isinstance(parent, dict) else doc
            target[rng.choice(("zz_unknown", "mass_g", "Kind", "substep"))] = rng.choice((1, 1.0, "x"))
    text = dumps(doc)
    if rng.random() < 0.15:
        i = rng.randrange(len(text))
        kind = rng.randrange(4)
        if kind == 0:
            text = text[:i]
        elif kind == 1:
            text = text[:i] + rng.choice("=[]{}\"',#.") + text[i:]
        elif kind == 2:
            text = text[:i] + text[i + 1 :]
        else:
            lines = text.splitlines(keepends=True)
            j = rng.randrange(len(lines))
            text = "".join(lines[: j + 1] + [lines[j]] + lines[j + 1 :])
    return text


def names_a_key(msg: str, violations: List[Tuple[str, str]]) -> bool:
    """Whether `msg` names one of the offending keys (or its table, for values
    read inside a reference whose fields serde does not name)."""
    for path, what in violations:
        parts = path.split(".")
        least = min(3, len(parts)) if parts[0] == "scenario" else 1
        for n in range(len(parts), least - 1, -1):
            if ".".join(parts[:n]) in msg:
                return True
        if what == "unknown key" and parts[-1] in msg:
            return True
    return False


# --- the test ---------------------------------------------------------------------


def test_dumps_round_trips_the_default():
    assert tomllib.loads(dumps(BASE)) == BASE
    assert not judge(BASE).violations and not judge(BASE).uncertain
    Config.from_toml(dumps(BASE))


def test_ranges_come_from_the_docs():
    for key in ("plant.mass_kg", "nominal.mass_kg", "observer.c", "limits.slew_rate_v_per_s", "loop.sample_time_s"):
        assert key in RANGES, key
    assert RANGES["plant.mass_kg"] == (1e-9, False, 1e3, False)
    assert RANGES["observer.k_u"][1] is True  # (0, 1e9]


def test_config_fuzz(tmp_path):
    rng = random.Random(SEED)
    stats = {"total": 0, "toml_error": 0, "invalid": 0, "valid_accepted": 0, "valid_unstable": 0, "uncertain": 0}
    stats["ran"] = 0
    problems: List[str] = []
    faulthandler.dump_traceback_later(600, exit=True)  # a hang ends the run (generous: the whole loop takes seconds)
    try:
        for i in range(COUNT):
            doc = json.loads(json.dumps(BASE))  # deep copy
            text = mutate(rng, doc)
            try:
                parsed: Optional[Dict[str, Any]] = tomllib.loads(text)
            except tomllib.TOMLDecodeError:
                parsed = None
            verdict = judge(parsed) if parsed is not None else None
            try:
                cfg = Config.from_toml(text)
                error = None
            except ConfigError as e:
                cfg, error = None, str(e)
            stats["total"] += 1
            where = f"mutant {i} (PIEZO_FUZZ_SEED={SEED}):\n{text}\n"
            if parsed is None:
                stats["toml_error"] += 1
                if error is None:
                    stats["uncertain"] += 1  # TOML 1.1 (the Rust parser) accepts a little more than tomllib's 1.0
                elif "line" not in error:
                    problems.append(f"{where}a TOML error without its line: {error}")
                continue
            if verdict.violations:
                stats["invalid"] += 1
                if error is None:
                    problems.append(f"{where}accepted although invalid: {verdict.violations}")
                elif not names_a_key(error, verdict.violations):
                    problems.append(f"{where}the error names none of {verdict.violations}: {error}")
                continue
            if verdict.uncertain:
                stats["uncertain"] += 1
            elif error is not None:
                if "loop is unstable" in error or "loop cannot be analysed" in error or "would not converge" in error:
                    stats["valid_unstable"] += 1
                else:
                    problems.append(f"{where}refused although valid by the documented rules: {error}")
                continue
            if cfg is not None:
                stats["valid_accepted"] += 1
                # What `piezo check-config` prints of it (the analysis, the hysteresis warnings,
                # which read optional tables) runs to its end: a config without [limits] crashed it.
                path = tmp_path / "mutant.toml"
                path.write_text(text)
                out, err = io.StringIO(), io.StringIO()
                try:
                    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
                        rc = cli.main(["check-config", str(path)])
                    if rc != 0:
                        problems.append(f"{where}check-config exits {rc}: {err.getvalue()}")
                except Exception as e:  # noqa: BLE001 - any exception is the finding
                    problems.append(f"{where}check-config raises {e!r}")
                for name, report in cfg.analysis().items():
                    # the margins are NaN for the coupled loops (documented), inf without a crossover
                    keys = ("spectral_radius",) if "compensated" in name else ("spectral_radius", "modulus_margin")
                    for key in keys:
                        v = report[key]
                        if not (math.isfinite(v) or v == math.inf):
                            problems.append(f"{where}analysis {name}.{key} = {v}")
                if stats["ran"] < 40 and cfg.scenario_names():
                    stats["ran"] += 1
                    sim = Simulation(cfg, rng.choice(cfg.scenario_names()))
                    try:
                        for _ in range(20):
                            sim.step()
                    except SimulationError:
                        pass
            if len(problems) >= 5:
                break
    finally:
        faulthandler.cancel_dump_traceback_later()
    assert not problems, "\n\n".join(problems[:5])
    print(stats)
    assert stats["total"] == COUNT >= 1000
    assert stats["invalid"] >= COUNT // 3 and stats["toml_error"] >= COUNT // 20 and stats["valid_accepted"] >= 20, (
        stats
    )
