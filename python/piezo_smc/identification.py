"""Identification of a stack from measured data: ``piezo identify`` (docs/identify.md).

This module holds the excitation (the scenario ``identification``, scaled to a
stack) and, in :func:`identify`, the fit of the stack's model to a log.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib  # type: ignore[no-redef]

#: The scenario name of the excitation.
SCENARIO = "identification"

_HEADER = re.compile(r"^\s*\[([^\[\]]+)\]")
#: The three sweeps of the excitation hold at least this many samples together.
SWEEP_SAMPLES = 8000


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
    ``v0``. Each sweep runs at least two cycles, and more at low sample rates, so
    that the three hold :data:`SWEEP_SAMPLES` samples (what determines the Duhem
    ``a`` and ``alpha`` at 1 kHz, docs/identify.md). The sweeps' and the chirp's
    slopes stay below half the slew limit (the steps run at it); the sweeps' top
    stays below 90 % of the position gauge (``T/k v``)."""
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
    sweep_hz = _round(sweep_hz)
    # Enough sweep samples for the hysteresis at this rate (at least 2 cycles each).
    sweep_cycles = max(2, math.ceil(SWEEP_SAMPLES * ts * sweep_hz / 3.0 - 1e-9))
    return {
        "v0": v0,
        "span_v": span,
        "sweep_hz": sweep_hz,
        "sweep_cycles": sweep_cycles,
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
    cycles = p["sweep_cycles"] / f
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


# --- data -----------------------------------------------------------------------

#: Columns of a user's CSV or npz (the names of the piezo-rt log, docs/identify.md).
COLUMNS = ("t_s", "command_v", "voltage_v", "position_m", "force_n")
#: Of those, the ones a file must have.
REQUIRED = ("t_s", "command_v", "position_m")


class IdentifyError(ValueError):
    """Data or settings that identification cannot use (the message says why)."""


@dataclass
class Data:
    """Measured signals, one sample per control period (SI units).

    ``command_v[k]`` is the command applied over period k; ``position_m[k]``,
    ``voltage_v[k]`` and ``force_n[k]`` are sampled at ``t_s[k]``, before it.
    ``voltage_v`` and ``force_n`` may be all NaN (not measured); NaN position
    samples are left out of the fit. ``fit_from_s``: the fit starts there."""

    t_s: np.ndarray
    command_v: np.ndarray
    position_m: np.ndarray
    voltage_v: np.ndarray
    force_n: np.ndarray
    source: str = ""
    fit_from_s: float = 0.0
    config_text: Optional[str] = None
    #: Periods of the rig without a command (an MCAP log: the loop skipped them, or a
    #: command came 1.5 periods late, so the rig ran them on its own clock; see
    #: :func:`_applied`): filled in with the held command and no measurement.
    skipped_periods: int = 0
    #: Periods out of the timing contract (an MCAP log: skipped, no fresh measurement,
    #: or a late command; see :func:`_applied`), or None: all in contract. The fit
    #: leaves them out, with the plant's settling time after each.
    out_of_contract: Optional[np.ndarray] = None
    #: True when the rig's period counter (its ``Measurement.seq`` under
    #: ``RIG_PERIOD_SEQ``, the log's ``rig_seq``; docs/protocol.md) placed every fresh
    #: sample on the rig's timeline; False: the timeline is inferred from the send times
    #: alone (classic CAN, an older log or rig; see :func:`_applied`).
    rig_seq_timeline: bool = False

    @property
    def sample_time_s(self) -> float:
        return float(np.median(np.diff(self.t_s)))

    def check(self) -> None:
        n = len(self.t_s)
        if n < 100:
            raise IdentifyError(f"{self.source}: {n} samples; identification needs at least 100")
        for name in ("command_v", "position_m", "voltage_v", "force_n"):
            a = getattr(self, name)
            if a.shape != (n,):
                raise IdentifyError(f"{self.source}: `{name}` has {a.shape[0]} samples, `t_s` {n}")
        if not np.all(np.isfinite(self.t_s)) or not np.all(np.isfinite(self.command_v)):
            raise IdentifyError(f"{self.source}: `t_s` and `command_v` must be finite everywhere")
        dt = np.diff(self.t_s)
        ts = self.sample_time_s
        if ts <= 0.0 or np.max(np.abs(dt - ts)) > 1e-3 * ts:
            raise IdentifyError(
                f"{self.source}: `t_s` must be uniformly sampled (one sample per period); "
                f"steps from {dt.min():g} to {dt.max():g} s"
            )
        if np.count_nonzero(np.isfinite(self.position_m)) < 100:
            raise IdentifyError(f"{self.source}: fewer than 100 finite `position_m` samples")
        if self.out_of_contract is not None and np.shape(self.out_of_contract) != (n,):
            shape = np.shape(self.out_of_contract)
            raise IdentifyError(f"{self.source}: `out_of_contract` has {shape} samples, `t_s` {n}")


def _columns(get, keys, source: str) -> Dict[str, np.ndarray]:
    missing = [c for c in REQUIRED if c not in keys]
    if missing:
        raise IdentifyError(
            f"{source}: missing column(s) {', '.join(missing)}; expected {', '.join(COLUMNS)} "
            "(voltage_v and force_n optional; docs/identify.md)"
        )
    n = len(np.asarray(get("t_s")))
    out = {}
    for c in COLUMNS:
        out[c] = np.asarray(get(c), dtype=float).reshape(-1) if c in keys else np.full(n, np.nan)
    return out


#: A command that went out more than this fraction of a period later than one
#: period after the one before it marks its period out of the timing contract: the
#: rig held the previous command that much longer, and whether it ran a period of
#: its own clock in between (it does after 1.5 periods without a command,
#: docs/protocol.md) depends on the link's latency, which varies.
LATE_COMMAND_FRACTION = 0.25
#: A rig that sees no command for this many periods after the last one runs a
#: period on its own clock with the last command held (docs/protocol.md).
RIG_FREE_RUN_PERIODS = 1.5


#: The rig's seq and the commands' seq are 16-bit counters.
SEQ_MODULUS = 1 << 16


def _seq_free(free, gap, fresh, rig_seq, cmd_seq):
    """Correct the inferred free periods ``free`` (before each logged row after the
    first; ``gap``: the send gaps in periods) with the rig's period counter.

    Between two fresh rows ``a < b`` the rig ran ``rig_seq[b] - rig_seq[a]`` periods
    (mod 2^16), of them one per command it got (``cmd_seq[b] - cmd_seq[a]``, all of them
    on a link that loses none); the rest are periods on its own clock. Where the inferred
    count between them differs, the difference goes to (or comes from) the send gaps
    nearest to the 1.5-period threshold: the rig saw that gap on the other side of it
    (delivery jitter). An interval that the counter cannot explain (fewer periods than
    commands: commands lost on the way) keeps the inference.

    Returns ``(free, moved, unexplained)``: the corrected counts, the number of free
    periods added or removed, and the number of intervals left to the inference."""
    free = free.copy()
    rows = np.flatnonzero(fresh)
    moved = unexplained = 0
    for a, b in zip(rows[:-1], rows[1:]):
        d_rig = (int(rig_seq[b]) - int(rig_seq[a])) % SEQ_MODULUS
        d_cmd = (int(cmd_seq[b]) - int(cmd_seq[a])) % SEQ_MODULUS
        own = d_rig - d_cmd
        span = slice(a, b)  # free[j] is before row j + 1
        diff = own - int(free[span].sum())
        if own < 0 or d_cmd != b - a:
            unexplained += 1
            continue
        if diff == 0:
            continue
        g, f = gap[span], free[span]
        # One period at a time, each to the gap nearest its threshold as the counts
        # stand (a gap that got or lost one has its threshold moved by a period).
        for _ in range(abs(diff)):
            if diff > 0:
                # The gap nearest below the threshold of one more free period.
                f[int(np.argmin((RIG_FREE_RUN_PERIODS + f) - g))] += 1
            else:
                # Of the gaps with a free period counted (there are at least -diff
                # periods among them: own >= 0), the one nearest above the threshold
                # of its last one.
                cand = np.flatnonzero(f > 0)
                f[cand[int(np.argmin(g[cand] - (RIG_FREE_RUN_PERIODS + f[cand] - 1)))]] -= 1
        moved += abs(diff)
    return free, moved, unexplained


def _applied(period, ts, command_v, channels, held, jitter_s, rig_seq=None, cmd_seq=None, report=None):
    """A piezo-rt log on the rig's timeline, with the command in effect in each period.

    ``period``: the logged periods (increasing; gaps where the loop skipped periods,
    docs/piezo-rt.md); ``command_v[i]``: the command computed in logged period ``i``,
    which went out at the start of the next logged period, ``jitter_s[i + 1]`` after
    its schedule; ``channels``: the measured signals of each logged period (NaN where
    ``held``: no fresh measurement).

    The rig's periods follow the timing contract (docs/protocol.md): each command
    starts one; where none came for :data:`RIG_FREE_RUN_PERIODS` periods after the
    last one (a skipped period, or a command that went out late), the rig ran
    periods on its own clock with the last command held, one per period from then
    on. Those periods are inserted (inferred from the send times), so the replay gets
    the sequence of commands the plant saw, and each sample sits after the command
    it answers.

    Returns ``(t_s, command, channels, out_of_contract, free)`` on that timeline:
    ``command[j]`` takes effect in period ``j`` (the convention of :class:`Data`);
    ``out_of_contract[j]`` marks the samples that may not be what those commands
    give (no fresh measurement, a period without a command, or a command more than
    :data:`LATE_COMMAND_FRACTION` of a period later than one period after the one
    before it); ``free`` counts the inserted periods.

    ``rig_seq`` and ``cmd_seq`` (a log of a rig that granted ``RIG_PERIOD_SEQ``: its
    period counter in each fresh measurement, and the seq of each logged command) make
    the timeline exact between fresh samples: the free periods are those the rig counted
    (:func:`_seq_free`), every fresh sample lands in the period the rig took it in, and a
    row after free periods the send times did not show is marked out of contract too.
    ``report``, a dict, gets ``moved`` and ``unexplained`` from :func:`_seq_free`."""
    period = np.asarray(period, dtype=np.int64)
    command_v = np.asarray(command_v, dtype=float)
    n = len(period)
    send_s = period * ts + np.asarray(jitter_s, dtype=float)
    gap = np.diff(send_s) / ts if n > 1 else np.zeros(0)
    free = np.where(gap >= RIG_FREE_RUN_PERIODS, np.floor(gap - RIG_FREE_RUN_PERIODS) + 1, 0).astype(np.int64)
    fresh = ~np.asarray(held, dtype=bool)
    if rig_seq is not None and cmd_seq is not None and n > 1:
        free, moved, unexplained = _seq_free(free, gap, fresh, rig_seq, cmd_seq)
        if report is not None:
            report.update(moved=moved, unexplained=unexplained)
    # The sample of logged period i sits at q[i]; the command it answers acts in
    # period q[i] - 1, the free periods before it hold the one before that.
    q = np.concatenate([[0], np.cumsum(free + 1)]) if n > 1 else np.zeros(1, dtype=np.int64)
    n_full = int(q[-1]) + 1
    command = np.full(n_full, np.nan)
    command[q[1:] - 1] = command_v[:-1]
    command[q[-1]] = command_v[-1]
    have = np.isfinite(command)
    first = int(np.argmax(have))
    command[:first] = command[first]
    idx = np.maximum.accumulate(np.where(have, np.arange(n_full), 0))
    command = command[idx]
    filled = []
    for c in channels:
        x = np.full(n_full, np.nan)
        x[q] = c
        filled.append(x)
    out = np.ones(n_full, dtype=bool)
    out[q] = np.asarray(held, dtype=bool)
    if n > 1:
        out[q[1:]] |= (gap > 1.0 + LATE_COMMAND_FRACTION) | (free > 0)
    t_s = (period[0] + np.arange(n_full)) * ts
    return t_s, command, filled, out, int(n_full - n)


def load_data(path, scenario: Optional[str] = None) -> Data:
    """Measured data from a file: a piezo-rt MCAP log (``.mcap``), an ``.npz`` from
    ``piezo simulate`` (``scenario`` picks one of several), or the user's CSV or
    npz with the columns :data:`COLUMNS` (docs/identify.md)."""
    path = Path(path)
    source = str(path)
    if not path.exists():
        raise IdentifyError(f"{source}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".mcap":
        from . import mcaplog

        d = mcaplog.load(path)
        if "t_s" not in d:
            raise IdentifyError(f"{source}: no /piezo/batch samples in the log")
        flags = d["flags"].astype(np.int64)
        # A period without a fresh measurement holds the previous one in every channel.
        held = (flags & 0b1) == 0
        pos, volt, force = (d[c].astype(float).copy() for c in ("position_m", "voltage_v", "force_n"))
        for c in (pos, volt, force):
            c[held] = np.nan
        meta = d["meta"][0] if len(d["meta"]) else {}
        text = meta.get("config_toml")
        fit_from = 0.0
        name = meta.get("scenario")
        if text and name:
            try:
                fit_from = float(tomllib.loads(text)["scenario"][name].get("metric_from_s", 0.0))
            except (KeyError, tomllib.TOMLDecodeError):
                fit_from = 0.0
        period = d["period"].astype(np.int64) if "period" in d else np.arange(len(d["t_s"]), dtype=np.int64)
        if len(period) > 1 and np.any(np.diff(period) <= 0):
            raise IdentifyError(f"{source}: the log's periods do not increase")
        t_log = d["t_s"].astype(float)
        ts_log = float(np.median(np.diff(t_log) / np.diff(period))) if len(period) > 1 else 0.0
        jitter_s = d["jitter_us"].astype(float) * 1e-6 if "jitter_us" in d else np.zeros(len(period))
        # The rig's period counter, where the rig granted it (docs/mcap-log.md: the
        # `rig_seq` field and `rig_seq_counts_periods` in /piezo/meta); older logs and
        # classic CAN have none.
        by_seq = bool(meta.get("rig_seq_counts_periods")) and "rig_seq" in d and "cmd_seq" in d
        t_s, command, (pos, volt, force), out, skipped = _applied(
            period,
            ts_log,
            d["command_v"],
            (pos, volt, force),
            held,
            jitter_s,
            rig_seq=d["rig_seq"] if by_seq else None,
            cmd_seq=d["cmd_seq"] if by_seq else None,
        )
        return Data(
            t_s,
            command,
            pos,
            volt,
            force,
            source,
            fit_from,
            text,
            skipped_periods=skipped,
            out_of_contract=out,
            rig_seq_timeline=by_seq,
        )
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            if any(k.endswith("x_measured_m") for k in keys):
                prefixes = sorted({k[: -len("x_measured_m")] for k in keys if k.endswith("x_measured_m")})
                if scenario is not None:
                    prefix = f"{scenario}." if f"{scenario}.x_measured_m" in keys else None
                    if prefix is None and prefixes == [""]:
                        prefix = ""
                    if prefix is None:
                        raise IdentifyError(f"{source}: no scenario `{scenario}` in the file")
                elif len(prefixes) == 1:
                    prefix = prefixes[0]
                else:
                    names = ", ".join(p.rstrip(".") for p in prefixes)
                    raise IdentifyError(f"{source}: several scenarios ({names}); pick one with --scenario")
                cols = {
                    "t_s": "time_s",
                    "command_v": "voltage_command_v",
                    "voltage_v": "voltage_measured_v",
                    "position_m": "x_measured_m",
                    "force_n": "f_measured_n",
                }
                c = {k: np.asarray(z[prefix + v], dtype=float) for k, v in cols.items()}
            else:
                c = _columns(lambda k: z[k], keys, source)
        return Data(c["t_s"], c["command_v"], c["position_m"], c["voltage_v"], c["force_n"], source)
    if suffix == ".csv":
        try:
            arr = np.genfromtxt(path, delimiter=",", names=True, dtype=float, encoding="utf-8")
        except ValueError as e:
            raise IdentifyError(f"{source}: not a CSV with a header row of column names: {e}") from e
        if arr.dtype.names is None:
            raise IdentifyError(f"{source}: no header row (expected {', '.join(COLUMNS)})")
        c = _columns(lambda k: arr[k], set(arr.dtype.names), source)
        return Data(c["t_s"], c["command_v"], c["position_m"], c["voltage_v"], c["force_n"], source)
    raise IdentifyError(f"{source}: unknown data format `{suffix}` (.mcap, .npz or .csv)")


# --- the fit --------------------------------------------------------------------

#: Parameters of the stack the fit can determine, with the `[nominal]`/`[plant]` key.
PARAMETERS = {
    "mass_kg": "mass_kg",
    "damping_n_s_per_m": "damping_n_s_per_m",
    "stiffness_n_per_m": "stiffness_n_per_m",
    "transformer_ratio_n_per_v": "transformer_ratio_n_per_v",
    "a_f": "hysteresis.a_f",
    "b_f": "hysteresis.b_f",
    "alpha_per_v": "hysteresis.alpha_per_v",
}
#: A parameter whose relative standard deviation (from the fit's Jacobian, at the
#: prior's noise level) is above this is not determined by the data.
DETERMINED_REL_STD = 0.01
#: A direction of the parameter space (an eigenvector of the fit's information
#: matrix) whose relative standard deviation is above this (the 3 % the toolkit
#: states for identified values) is not determined: the fit keeps the prior along it.
HELD_DIRECTION_STD = 0.03
#: ... and a parameter is determined only if a prior error of PRIOR_REL_ERROR
#: along such a direction, or in a parameter kept at the prior (m, c where the mode
#: aliases; T without a load change), moves it by at most DETERMINED_PRIOR_SHIFT.
PRIOR_REL_ERROR = 0.1
DETERMINED_PRIOR_SHIFT = 0.03
#: The step (in log) of the sensitivity to a parameter kept at the prior.
KEPT_SENSITIVITY_STEP = 1.0e-3
#: The first mode must lie below this fraction of the sample rate (0.3: 60 % of
#: Nyquist) for m and c to be fitted; above, it aliases and the prior is kept.
MODE_FRACTION_OF_RATE = 0.3
#: The weak prior on every fitted parameter, a standard deviation in log (30 %).
PRIOR_LOG_STD = 0.3
#: Cut-off (Hz) of the zero-phase low-pass on the measured force before it drives
#: the model, at sample rates above 1 / FORCE_SMOOTHING_FRACTION of it; at lower
#: rates the force drives the model as measured (a cut-off that close to Nyquist
#: removes little noise, and a lower one smears the load's steps).
FORCE_SMOOTHING_HZ = 500.0
#: See :data:`FORCE_SMOOTHING_HZ`: the low-pass only where its cut-off is below this fraction of the rate.
FORCE_SMOOTHING_FRACTION = 0.25
#: After a period out of the timing contract (:attr:`Data.out_of_contract`), the
#: fit leaves out the samples for this many of the prior's slowest time constants
#: (the amplifier's lag, the mechanics' decay ``2 m / c``): the plant settles from
#: what the log does not show (a longer hold, a period on the rig's own clock).
OUT_OF_CONTRACT_SETTLING = 5.0
#: A load change must hold this long to count (the window of the median filter
#: that decides whether the data have one), s.
LOAD_MEDIAN_S = 5.0e-3
#: Where the low-passed force changes faster than this fraction of its fastest
#: change, and LOAD_CHANGE_GUARD_S either side, the samples are left out of the fit.
LOAD_CHANGE_FRACTION = 0.05
LOAD_CHANGE_GUARD_S = 5.0e-3
#: A stretch between load changes whose (low-passed) force stays within this many
#: noise levels of its median is a steady load: held at the median.
STEADY_LOAD_NOISE = 6.0


@dataclass
class Estimate:
    """One identified quantity: value, prior, relative standard deviation (None
    where not fitted), whether the data determine it, and why not."""

    value: float
    prior: float
    rel_std: Optional[float]
    determined: bool
    note: str = ""


@dataclass
class Result:
    """What :func:`identify` found: the estimates, the complete configuration
    text, warnings, residuals and the replayed model."""

    estimates: Dict[str, Estimate]
    text: str
    warnings: List[str]
    residual_rms_m: float
    position_offset_m: float
    loop_area_measured: float
    loop_area_model: float
    model_position_m: np.ndarray = field(repr=False)
    data: Data = field(repr=False)
    #: Periods of the fit window out of the timing contract (:attr:`Data.out_of_contract`).
    out_of_contract_periods: int = 0
    #: Periods of the fit window left out for them: those and the plant's settling after each.
    excluded_periods: int = 0

    def table(self) -> str:
        """The estimates as a text table."""
        rows = [f"{'parameter':<28} {'identified':>12} {'prior':>12} {'rel. std':>9}  note"]
        for name, e in self.estimates.items():
            std = f"{100 * e.rel_std:.2f} %" if e.rel_std is not None else "-"
            rows.append(f"{name:<28} {e.value:>12.5g} {e.prior:>12.5g} {std:>9}  {e.note}")
        return "\n".join(rows)

    def to_json(self) -> Dict[str, Any]:
        return {
            "source": self.data.source,
            "estimates": {
                k: {
                    "value": e.value,
                    "prior": e.prior,
                    "rel_std": e.rel_std,
                    "determined": e.determined,
                    "note": e.note,
                }
                for k, e in self.estimates.items()
            },
            "warnings": self.warnings,
            "residual_rms_m": self.residual_rms_m,
            "position_offset_m": self.position_offset_m,
            "loop_area_measured_m_v": self.loop_area_measured,
            "loop_area_model_m_v": self.loop_area_model,
            "out_of_contract_periods": self.out_of_contract_periods,
            "excluded_periods": self.excluded_periods,
        }


def _dac(u: np.ndarray, vmin: float, vmax: float, bits: int) -> np.ndarray:
    """The command after the DAC (as the rig: clamped, quantised)."""
    lsb = (vmax - vmin) / (2.0**bits - 1.0)
    return vmin + np.round((np.clip(u, vmin, vmax) - vmin) / lsb) * lsb


def _amplifier_lag(
    data: Data, u: np.ndarray, prior_tau: float, ts: float, lsb_v: float, usable: Optional[np.ndarray] = None
) -> Tuple[Estimate, Optional[float]]:
    """The amplifier's first-order lag from the measured voltage:
    ``v[k+1] - u[k] = p (v[k] - u[k])`` (``u`` after the DAC), ``tau = -Ts / ln p``;
    and the voltage noise from the regression's residual."""
    v = data.voltage_v
    if not np.any(np.isfinite(v)):
        return Estimate(prior_tau, prior_tau, None, False, "no measured voltage: prior kept"), None
    a, b = v[:-1] - u[:-1], v[1:] - u[:-1]
    ok = np.isfinite(a) & np.isfinite(b) & (np.abs(a) > 20.0 * lsb_v)
    if usable is not None:
        ok &= usable[:-1] & usable[1:]
    if np.count_nonzero(ok) < 20:
        return Estimate(prior_tau, prior_tau, None, False, "the command hardly moves: prior kept"), None
    a, b = a[ok], b[ok]
    p = float(np.dot(a, b) / np.dot(a, a))
    resid = b - p * a
    s2 = float(np.dot(resid, resid) / max(len(a) - 1, 1))
    p_std = math.sqrt(s2 / float(np.dot(a, a)))
    noise = math.sqrt(max(s2 / (1.0 + p * p) - lsb_v**2 / 12.0, 0.0))
    if not (0.0 < p < 1.0) or p_std > 0.2 * p:
        note = f"lag below the voltage resolution at this rate (p = {p:.3g} +- {p_std:.2g}): prior kept"
        return Estimate(prior_tau, prior_tau, None, False, note), noise
    tau = -ts / math.log(p)
    rel = p_std / (p * abs(math.log(p)))
    # What is left of a step after one period must span many voltage codes, or
    # the codes' rounding biases p.
    det = rel <= 0.03 and p * float(np.median(np.abs(a))) >= 20.0 * lsb_v
    if not det:
        codes = p * float(np.median(np.abs(a))) / lsb_v
        note = f"the lag's trace after one period is {codes:.1f} voltage codes: prior kept"
        return Estimate(prior_tau, prior_tau, rel, False, note), noise
    return Estimate(tau, prior_tau, rel, True), noise


def _robust_noise(x: np.ndarray, lsb: float, block: int = 200, order: int = 4) -> float:
    """White-noise rms from differences of ``order`` (variance ``C(2 order, order)
    sigma^2``; a fourth difference keeps 0.1 % of the power of a motion at 0.07 of
    the sample rate): the median of their variance over blocks of ``block``
    samples (robust to the few blocks with steps, edges or model error), less the
    quantisation's ``lsb^2 / 12``."""
    x = x[np.isfinite(x)]
    if len(x) < 10:
        return float("nan")
    d2 = np.diff(x, order)
    n = max(min(block, len(d2)), 3)
    blocks = d2[: len(d2) // n * n].reshape(-1, n)
    var = float(np.median(np.var(blocks, axis=1, ddof=1)))
    # The median of a chi-square with n - 1 degrees of freedom, relative to its mean.
    var /= (1.0 - 2.0 / (9.0 * (n - 1))) ** 3
    return math.sqrt(max(var / math.comb(2 * order, order) - lsb**2 / 12.0, 0.0))


def _loop_area(v: np.ndarray, x: np.ndarray) -> float:
    """Area of the voltage-position loop (V m), ``|sum x dv|`` over the samples."""
    return float(abs(np.sum(0.5 * (x[1:] + x[:-1]) * np.diff(v))))


def _force_input(t_s: np.ndarray, force: np.ndarray, noise: float, ts: float) -> Tuple[np.ndarray, np.ndarray]:
    """The measured force as the model's input, and where the load changes.

    Replayed period by period, the load cell's noise would ring the stack and
    ratchet its hysteresis as no real load does. So: the force zero-phase
    low-passed at :data:`FORCE_SMOOTHING_HZ` (at rates where that is below
    :data:`FORCE_SMOOTHING_FRACTION` of the rate; at lower rates as measured);
    where it changes faster than :data:`LOAD_CHANGE_FRACTION` of its fastest
    change, and :data:`LOAD_CHANGE_GUARD_S` either side, the load is *changing*
    (those samples are left out of the fit: the low-pass rounds the load's
    corners there); every stretch in between whose force stays within
    :data:`STEADY_LOAD_NOISE` noise levels of its median is held at its mean (a steady
    load, no noise replayed; the mean, not the median, of readings quantised near their
    noise level is the load). Where the force is not low-passed (low rates), the steady
    stretches reach up to the change itself: the guard is left out of the fit, but its
    force is held too (the load cell's noise replayed at the foot of a ramp ratchets
    the model's hysteresis)."""
    from scipy.ndimage import binary_dilation, label
    from scipy.signal import butter, filtfilt

    ok = np.isfinite(force)
    f = np.where(ok, force, np.interp(t_s, t_s[ok], force[ok]))
    smoothed = FORCE_SMOOTHING_HZ < FORCE_SMOOTHING_FRACTION / ts
    if smoothed:
        fb, fa = butter(2, FORCE_SMOOTHING_HZ * 2.0 * ts)
        smooth = filtfilt(fb, fa, f)
    else:
        smooth = f.copy()
    rate = np.abs(np.gradient(smooth))
    core = rate > LOAD_CHANGE_FRACTION * rate.max()
    changing = binary_dilation(core, iterations=max(1, round(LOAD_CHANGE_GUARD_S / ts)))
    # The guard either side is left out of the fit. Its force is held at the steady
    # level too where the force was not low-passed (nothing rounded its corners there):
    # replayed raw, the load cell's noise at the foot of each ramp would ratchet the
    # model's hysteresis as the true, steady load does not, and bias a and alpha by
    # about a percent at 1 kHz for each noise draw (docs/identify.md).
    runs, n = label(~(changing if smoothed else core))
    level = STEADY_LOAD_NOISE * max(noise if math.isfinite(noise) else 0.0, 1e-12)
    for i in range(1, n + 1):
        run = runs == i
        # Steady if within the noise levels of its median (robust); held at its mean: the
        # median of readings quantised at about their noise level sits on a code, up to half
        # an ADC step off (0.05 N on a 16-bit +-3.2 kN load cell: 1.5 nm on a 30 N/um stack,
        # a different offset in each stretch), where the noise dithers the mean to the load.
        median = float(np.median(f[run]))
        if np.max(np.abs(smooth[run] - median)) <= level:
            smooth[run] = float(np.mean(f[run]))
    return np.ascontiguousarray(smooth), changing


def identify(data: Data, prior: Any, *, progress=None) -> Result:
    """Fits the stack of ``prior`` (a :class:`piezo_smc.Config`; its ``[nominal]``
    values are the start and the prior) to ``data`` (docs/identify.md)."""
    from scipy.optimize import least_squares

    from ._native import Config, ConfigError, SimulationError, replay
    from .tuning import set_values, tune_toml

    data.check()
    say = progress or (lambda _m: None)
    pd = tomllib.loads(prior.text)
    nominal = pd["nominal"]
    amp = pd["amplifier"]
    sens = pd["sensors"]
    ts = data.sample_time_s
    warnings: List[str] = []
    cfg_ts = float(pd["loop"]["sample_time_s"])
    if abs(ts - cfg_ts) > 1e-6 * cfg_ts:
        warnings.append(f"the data are sampled every {ts:g} s, the configuration's loop every {cfg_ts:g} s")
    if data.skipped_periods:
        warnings.append(
            f"{data.skipped_periods} period(s) of the rig without a command (skipped by the loop, or a command "
            "1.5 periods late: the rig's own clock, docs/protocol.md): filled in with the held command, no measurement"
        )
    estimates: Dict[str, Estimate] = {}

    # Periods out of the timing contract, and the plant's settling after each: left out.
    n_all = len(data.t_s)
    excluded = np.zeros(n_all, dtype=bool)
    events = np.zeros(n_all, dtype=bool) if data.out_of_contract is None else np.asarray(data.out_of_contract, bool)
    if np.any(events):
        decay_s = 2.0 * float(nominal["mass_kg"]) / float(nominal["damping_n_s_per_m"])
        slowest = max(float(amp["time_constant_s"]), decay_s)
        guard = int(math.ceil(OUT_OF_CONTRACT_SETTLING * slowest / ts))
        for i in np.flatnonzero(events):
            excluded[i : i + guard + 1] = True
    in_window = data.t_s >= data.fit_from_s
    excluded_periods = int(np.count_nonzero(excluded & in_window))
    out_periods = int(np.count_nonzero(events & in_window))
    if excluded_periods:
        warnings.append(
            f"{excluded_periods} period(s) of the fit window left out: {out_periods} out "
            f"of the timing contract (skipped, no fresh measurement, or a command late) and the plant's settling "
            f"after each (docs/identify.md)"
        )

    # Amplifier lag and voltage noise.
    vspan = float(amp["voltage_max_v"]) - float(amp["voltage_min_v"])
    v_lsb = vspan / 2 ** int(sens.get("voltage", {}).get("adc_bits", 16))
    u_dac = _dac(data.command_v, float(amp["voltage_min_v"]), float(amp["voltage_max_v"]), int(amp["dac_bits"]))
    tau_est, v_noise = _amplifier_lag(data, u_dac, float(amp["time_constant_s"]), ts, v_lsb, ~excluded)
    estimates["amplifier.time_constant_s"] = tau_est

    # Which parameters the data determine.
    prior_vals = {
        k: float(nominal[k]) if "." not in key else float(nominal["hysteresis"][key.split(".")[1]])
        for k, key in PARAMETERS.items()
    }
    f_lsb = (sens["force"]["range_n"][1] - sens["force"]["range_n"][0]) / 2 ** int(sens["force"]["adc_bits"])
    force = data.force_n
    has_force = np.any(np.isfinite(force))
    f_noise = _robust_noise(force, f_lsb) if has_force else float("nan")
    fin = force[np.isfinite(force)]
    # The load's span: the force median-filtered over LOAD_MEDIAN_S (the noise's
    # outliers go, a load step held that long stays, however short a part of the
    # run it is: a 40 ms step is 0.5 % of the 9 s excitation at 1 kHz).
    load_span = 0.0
    if has_force:
        from scipy.ndimage import median_filter

        width = max(3, 2 * int(round(LOAD_MEDIAN_S / ts / 2.0)) + 1)
        fmed = median_filter(fin, size=width, mode="nearest")
        load_span = float(fmed.max() - fmed.min())
    loaded = has_force and load_span > max(20.0 * (f_noise if math.isfinite(f_noise) else 0.0), 10.0 * f_lsb)
    mode_hz = math.sqrt(prior_vals["stiffness_n_per_m"] / prior_vals["mass_kg"]) / (2 * math.pi)
    fixed: Dict[str, str] = {}
    if not loaded:
        fixed["transformer_ratio_n_per_v"] = "no load change in the data: T not determined apart from k, prior kept"
    aliased = mode_hz > MODE_FRACTION_OF_RATE / ts
    if aliased:
        rate = f"{MODE_FRACTION_OF_RATE:g} x the {1 / ts:.0f} Hz rate"
        note = f"first mode ~{mode_hz:.0f} Hz above {rate} (aliased): prior kept"
        fixed["mass_kg"] = note
        fixed["damping_n_s_per_m"] = note
    force_in = None
    load_changing = np.zeros(len(data.t_s), dtype=bool)
    if loaded:
        force_in, load_changing = _force_input(data.t_s, force, f_noise, ts)

    # The residual: replayed model against the measured position, on the fit window,
    # inside the gauge's range (saturated readings left out); an offset projected out.
    x_lo, x_hi = (float(r) for r in sens["position"]["range_m"])
    x_lsb = (x_hi - x_lo) / 2 ** int(sens["position"]["adc_bits"])
    pos = data.position_m
    mask = (data.t_s >= data.fit_from_s) & np.isfinite(pos) & (pos > x_lo + x_lsb) & (pos < x_hi - x_lsb)
    mask &= ~load_changing
    mask &= ~excluded
    if np.count_nonzero(mask) < 100:
        raise IdentifyError(f"{data.source}: fewer than 100 usable position samples after {data.fit_from_s} s")
    sigma0 = max(float(sens["position"]["noise_rms_m"]), x_lsb)
    cmd = np.ascontiguousarray(data.command_v, dtype=float)
    fit_names = [n for n in PARAMETERS if n not in fixed]
    base_plant = dict(prior_vals)
    base_plant.update({"capacitance_f": float(nominal["capacitance_f"]), "time_constant_s": tau_est.value})

    def plant_of(theta: np.ndarray) -> Dict[str, float]:
        p = dict(base_plant)
        p.update({n: float(math.exp(t)) for n, t in zip(fit_names, theta)})
        return p

    def model(theta: np.ndarray) -> Optional[np.ndarray]:
        try:
            return replay(prior, cmd, force_in, plant=plant_of(theta), sample_time_s=ts)["x_m"]
        except (SimulationError, ConfigError):
            return None

    def data_residual(theta: np.ndarray) -> np.ndarray:
        x = model(theta)
        if x is None:
            return np.full(np.count_nonzero(mask), 1e3)
        d = pos[mask] - x[mask]
        return (d - d.mean()) / sigma0

    def residual(theta: np.ndarray) -> np.ndarray:
        # The data, and a weak prior (PRIOR_LOG_STD in log) on each parameter: it
        # keeps the fit off the directions the data leave flat, and moves a
        # determined parameter by far less than its uncertainty.
        return np.concatenate([data_residual(theta), (theta - theta_prior) / PRIOR_LOG_STD])

    theta_prior = np.log([prior_vals[n] for n in fit_names])
    say(f"fitting {', '.join(fit_names)} to {np.count_nonzero(mask)} samples")
    r0 = data_residual(theta_prior)
    if np.all(r0 == 1e3):
        raise IdentifyError("the prior's model fails on this excitation (ill-posed Duhem law); check the prior")
    nfev = 60 * (len(theta_prior) + 1)
    sol = least_squares(
        residual,
        theta_prior,
        method="trf",
        diff_step=1e-4,
        x_scale="jac",
        max_nfev=nfev,
    )
    theta = sol.x
    # Identifiability at the prior's noise level (a misfit is not the data's lack of
    # information), from the information matrix J^T J of the log parameters: each
    # parameter's own standard deviation, and the directions (eigenvectors) the
    # data leave wider than HELD_DIRECTION_STD. The fit keeps the prior along those
    # and fits the rest again. A parameter is determined when its standard deviation
    # is within DETERMINED_REL_STD and a PRIOR_REL_ERROR error of the prior along the
    # held directions moves it by at most DETERMINED_PRIOR_SHIFT.
    n_data = np.count_nonzero(mask)
    lam, vec = np.linalg.eigh(sol.jac[:n_data].T @ sol.jac[:n_data])
    held = ~(lam > HELD_DIRECTION_STD**-2)
    with np.errstate(divide="ignore"):
        bound = np.sqrt(vec**2 @ np.where(lam > 0.0, 1.0 / lam, np.inf))
    shift = np.abs(vec[:, held]).max(axis=1) * PRIOR_REL_ERROR if held.any() else np.zeros(len(theta))
    determined = (bound <= DETERMINED_REL_STD) & (shift <= DETERMINED_PRIOR_SHIFT)
    weakest = vec[:, int(np.argmin(lam))]
    combo = " ".join(f"{weakest[j]:+.2f} ln {fit_names[j]}" for j in np.argsort(-np.abs(weakest))[:3])
    for i, n in enumerate(fit_names):
        if determined[i]:
            continue
        if bound[i] > DETERMINED_REL_STD:
            why = f"relative std {100 * bound[i]:.1f} %"
        else:
            why = f"{100 * PRIOR_REL_ERROR:g} % off the prior along the held direction moves it {100 * shift[i]:.1f} %"
        where = "held at the prior" if held.any() else "fitted"
        fixed[n] = f"not determined by the data ({why}; the weakest combination, {where}: {combo})"
    # The second fit (from the first's result: trust-region steps along a nearly
    # flat valley stop early) in the determined directions.
    strong = vec[:, ~held]
    if held.any():
        say(f"refitting with the prior kept along {int(held.sum())} undetermined direction(s) of the parameters")
    if strong.shape[1]:

        def sub_residual(beta: np.ndarray) -> np.ndarray:
            return residual(theta_prior + strong @ beta)

        sub = least_squares(
            sub_residual,
            strong.T @ (theta - theta_prior),
            method="trf",
            diff_step=1e-4,
            x_scale="jac",
            max_nfev=60 * (strong.shape[1] + 1),
        )
        theta = theta_prior + strong @ sub.x
        jac_fit, fun = sub.jac[:n_data], sub.fun[:n_data]
    else:
        jac_fit, fun = np.zeros((n_data, 0)), sol.fun[:n_data]
    # The reported uncertainty: the fit's covariance at its residual level.
    dof = max(len(fun) - jac_fit.shape[1], 1)
    s2 = max(float(np.dot(fun, fun)) / dof, 1.0)
    try:
        cov = strong @ np.linalg.inv(jac_fit.T @ jac_fit) @ strong.T * s2
        rel = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        rel = np.full(len(theta), np.inf)
    # The parameters kept at the prior by rule (m and c where the mode aliases, T
    # without a load change): how far a PRIOR_REL_ERROR error in each moves the
    # fitted ones, -(J^T J)^-1 J^T J_kept (linearised). A fitted parameter that
    # moves more than DETERMINED_PRIOR_SHIFT is not determined apart from that prior.
    kept_by_rule = [n for n in PARAMETERS if n not in fit_names]
    if kept_by_rule and fit_names:
        r_fit = data_residual(theta)
        j_kept = []
        for n in kept_by_rule:
            saved = base_plant[n]
            base_plant[n] = saved * math.exp(KEPT_SENSITIVITY_STEP)
            j_kept.append((data_residual(theta) - r_fit) / KEPT_SENSITIVITY_STEP)
            base_plant[n] = saved
        j_full = sol.jac[:n_data]
        moves = -np.linalg.lstsq(j_full, np.column_stack(j_kept), rcond=None)[0] * PRIOR_REL_ERROR
        for i, n in enumerate(fit_names):
            k = int(np.argmax(np.abs(moves[i])))
            if determined[i] and abs(moves[i, k]) > DETERMINED_PRIOR_SHIFT:
                determined[i] = False
                fixed[n] = (
                    f"not determined apart from the kept prior {kept_by_rule[k]}: {100 * PRIOR_REL_ERROR:g} % off "
                    f"there moves it {100 * abs(moves[i, k]):.1f} %"
                )
    # At the fit's residual level too: where the model does not fit the data to the
    # noise (s2 > 1), a value is determined only if its uncertainty there is small.
    for i, n in enumerate(fit_names):
        if determined[i] and not rel[i] <= DETERMINED_REL_STD:
            determined[i] = False
            fixed[n] = (
                f"not determined by the data at the fit's residual level (relative std {100 * rel[i]:.1f} %, "
                f"residual {math.sqrt(s2):.2g} x the noise)"
            )
    values = plant_of(theta)
    for n in PARAMETERS:
        if n not in fit_names:
            estimates[n] = Estimate(prior_vals[n], prior_vals[n], None, False, fixed.get(n, ""))
            continue
        i = fit_names.index(n)
        if determined[i]:
            estimates[n] = Estimate(values[n], prior_vals[n], float(rel[i]), True)
        else:
            estimates[n] = Estimate(values[n], prior_vals[n], float(bound[i]), False, fixed[n])
    x_model = model(theta)
    assert x_model is not None
    diff = pos[mask] - x_model[mask]
    offset = float(diff.mean())
    resid_rms = float(np.sqrt(np.mean((diff - offset) ** 2)))
    x_noise = _robust_noise(diff - offset, x_lsb)
    estimates["sensors.position.noise_rms_m"] = Estimate(
        x_noise,
        float(sens["position"]["noise_rms_m"]),
        1.0 / math.sqrt(len(diff)),
        True,
        "fit residual, fourth differences",
    )
    if has_force and math.isfinite(f_noise):
        estimates["sensors.force.noise_rms_n"] = Estimate(
            f_noise, float(sens["force"]["noise_rms_n"]), 1.0 / math.sqrt(len(fin)), True, "fourth differences"
        )
    if v_noise is not None:
        estimates["sensors.voltage.noise_rms_v"] = Estimate(
            v_noise, float(sens.get("voltage", {}).get("noise_rms_v", 0.0)), None, True, "lag regression residual"
        )

    # Well-posedness (paper-notes note 10).
    a, b, cap = values["a_f"], values["b_f"], values["capacitance_f"]
    if a >= 2.0 * b + cap:
        warnings.append(
            f"a = {a:.4g} F >= 2 b + C = {2 * b + cap:.4g} F: the Duhem law with these values is only locally "
            "well-posed (paper-notes note 10); keep excitations as smooth and small as the identification's"
        )

    # The hysteresis loop (largest sweep: the whole fit window), measured against the model.
    sel = mask
    area_meas = _loop_area(data.command_v[sel], pos[sel] - offset)
    area_model = _loop_area(data.command_v[sel], x_model[sel])

    # The complete configuration: [nominal] and [plant] hold the identified stack.
    updates: Dict[str, Any] = {}
    for n, key in PARAMETERS.items():
        for table in ("nominal", "plant"):
            updates[f"{table}.{key}"] = estimates[n].value
    updates["amplifier.time_constant_s"] = estimates["amplifier.time_constant_s"].value
    for k in ("sensors.position.noise_rms_m", "sensors.force.noise_rms_n", "sensors.voltage.noise_rms_v"):
        if k in estimates:
            updates[k] = estimates[k].value
    header = (
        f"# Identified by `piezo identify` from {data.source} (docs/identify.md): [nominal] and [plant]\n"
        "# hold the identified stack (C and the hysteresis estimator's step relaxation kept from the prior).\n"
    )
    text = header + set_values(prior.text, updates, note="piezo identify")
    try:
        Config.from_toml(text)
    except ConfigError as e:
        say(f"the prior's gains do not fit the identified stack ({e}); choosing them by piezo tune's analysis")
        text, _ = tune_toml(text, simulation=False)
        warnings.append("gains re-chosen by `piezo tune`'s analysis stage: run `piezo tune` for the full search")
        Config.from_toml(text)
    return Result(
        estimates,
        text,
        warnings,
        resid_rms,
        offset,
        area_meas,
        area_model,
        x_model,
        data,
        out_of_contract_periods=out_periods,
        excluded_periods=excluded_periods,
    )


def write_report(result: Result, out_dir) -> List[Path]:
    """``report.json`` (estimates, uncertainties, warnings, residuals) and the
    figures ``fit.png`` (measured against model position, residual) and
    ``loop.png`` (voltage-position loops) in ``out_dir``."""
    import json

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    d = result.data
    paths = [out / "report.json", out / "fit.png", out / "loop.png"]
    paths[0].write_text(json.dumps(result.to_json(), indent=2) + "\n")
    meas = d.position_m - result.position_offset_m
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax[0].plot(d.t_s, meas * 1e6, lw=0.6, label="measured (offset removed)")
    ax[0].plot(d.t_s, result.model_position_m * 1e6, lw=0.6, label="identified model")
    ax[0].set_ylabel("position (um)")
    ax[0].legend(loc="upper right")
    ax[1].plot(d.t_s, (meas - result.model_position_m) * 1e9, lw=0.5)
    ax[1].set_ylabel("measured - model (nm)")
    ax[1].set_xlabel("time (s)")
    ax[0].set_title(f"{d.source}: residual {result.residual_rms_m * 1e9:.2f} nm rms")
    fig.tight_layout()
    fig.savefig(paths[1], dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 5))
    sel = d.t_s >= d.fit_from_s
    ax.plot(d.command_v[sel], meas[sel] * 1e6, lw=0.6, label="measured")
    ax.plot(d.command_v[sel], result.model_position_m[sel] * 1e6, lw=0.6, label="identified model")
    ax.set_xlabel("command (V)")
    ax.set_ylabel("position (um)")
    ax.set_title(f"loop area: measured {result.loop_area_measured:.4g}, model {result.loop_area_model:.4g} V m")
    ax.legend()
    fig.tight_layout()
    fig.savefig(paths[2], dpi=120)
    plt.close(fig)
    return paths
