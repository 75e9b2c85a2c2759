"""Automatic tuning of every loop of a configuration (``piezo tune``).

:func:`tune` chooses the observer, position and force controller gains and the
filters (velocity estimate, the compensation's Q-filters and lead, the
hysteresis estimator's input filter) from what the configuration says about the
stack: the nominal model ``[nominal]`` (mechanics and hysteresis), the
amplifier's lag, the sample time and, through the Rust loop analysis, every
block the kernel runs. The ``[plant]`` table (the simulated rig) is only used
to check the result and to run the scenarios. It works in two stages:

1. **Discrete-time analysis** (``Config.analysis``, in Rust) on the nominal plant
   and on its small-signal plant, with the margins of :class:`Margins`: for each
   sliding-mode law the largest integral gain ``K_u C D`` whose loop keeps the
   modulus margin and the pole radius, then the highest Q-filter cut-offs whose
   coupled (compensated) loops keep the pole radius.
2. **Simulation** of the configuration's scenarios (``simulate``, in Rust),
   shortened to their metric window: a deterministic coordinate search, in log
   steps, on the scenarios' errors (each the geometric mean over both of the
   simulator's schemes at two noise seeds, :data:`SEARCH_SCHEMES`), every step re-checked with the analysis. Half
   way, the stiffened observer ``[observer_model]`` (docs/gains.md, round 4) is
   designed on top (:func:`design_stiffened`: its model's ``den`` from the nominal
   Duhem parameters, its law within the margins) and kept, and searched on, only
   where it lowers the scenarios' errors on noise draws that no search ran
   (:func:`held_out_costs`; :attr:`TuneReport.observer_model` says which).

The result is the input configuration's text with the tuned keys replaced
(comments and scenarios kept), validated by ``Config.from_toml`` (what
``piezo check-config`` runs). Deterministic: no randomness, no wall-clock
budget; the work is a fixed number of analyses and simulations.

:func:`scale_experiments` writes the paper's five experiments (e1..e5) scaled
to a stack's stroke and force range, so that they compare across stacks.
"""

from __future__ import annotations

import functools
import math
import os
import re
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import analysis, identification, robustness
from . import experiments as ex
from ._native import Config, ConfigError, SimulationError, simulate

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python < 3.11 only
    import tomli as tomllib

Progress = Callable[[str], None]
Value = Union[float, int, bool, str]


class TuneError(ValueError):
    """The configuration cannot be tuned (the message says why)."""


@dataclass(frozen=True)
class Margins:
    """The stability margins every tuned loop keeps, on the nominal plant and on
    its small-signal plant (``piezo_core::analysis::small_signal_plant``).

    * ``modulus_margin``: smallest distance ``min |1 + L|`` of the observer's and
      the position controller's open loop ``L`` from -1. It bounds the other
      classical margins: phase margin >= ``2 asin(Mm / 2)`` and gain margin
      >= ``1 / (1 - Mm)`` (:attr:`phase_margin_deg`, :attr:`gain_margin`).
    * ``slowest_time_constant_s`` (``tau``): every closed-loop pole, of the
      separate and of the coupled (compensated) loops, has
      ``|z| <= max(exp(-Ts / tau), rho_N^(1/4))``, ``rho_N`` the pole radius of the
      nominal mechanics sampled at ``Ts`` (:meth:`pole_radius`). No loop mode is
      slower than ``tau``, except on a stack whose own mode rings longer (a
      lightly damped mode below the Nyquist frequency, e.g. a flexure stage):
      there the loops must decay at least at a quarter of the stack's own rate
      (in log radius), since no gain of these laws damps the mode with the modulus margin.
    """

    modulus_margin: float = 0.5
    slowest_time_constant_s: float = 1.0e-3

    def __post_init__(self) -> None:
        if not (0.0 < self.modulus_margin < 1.0):
            raise ValueError(f"modulus_margin must be in (0, 1) (got {self.modulus_margin})")
        if not (self.slowest_time_constant_s > 0.0 and math.isfinite(self.slowest_time_constant_s)):
            raise ValueError(f"slowest_time_constant_s must be finite and > 0 (got {self.slowest_time_constant_s})")

    @property
    def phase_margin_deg(self) -> float:
        """The phase margin the modulus margin guarantees, in degrees."""
        return math.degrees(2.0 * math.asin(self.modulus_margin / 2.0))

    @property
    def gain_margin(self) -> float:
        """The gain margin (a factor) the modulus margin guarantees."""
        return 1.0 / (1.0 - self.modulus_margin)

    def pole_radius(self, sample_time_s: float, nominal_radius: float = 0.0) -> float:
        """The largest closed-loop pole modulus allowed at this sample time, for
        nominal mechanics whose sampled poles have modulus ``nominal_radius``."""
        return max(math.exp(-sample_time_s / self.slowest_time_constant_s), max(nominal_radius, 0.0) ** 0.25)


# --- TOML text editing (comments and layout kept) ----------------------------

_HEADER = re.compile(r"\s*\[\s*([A-Za-z0-9_.\"-]+)\s*\]")
_KEY = re.compile(r"(\s*)([A-Za-z0-9_]+)(\s*=\s*)")


def _toml_value(v: Value) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(v):
            raise ValueError(f"cannot write a non-finite value ({v})")
        return repr(float(v))
    return str(v)  # already TOML (an inline table, an array)


def set_values(text: str, values: Mapping[str, Value], note: str = "") -> str:
    """``text`` with each dotted key (``"observer.k_u"``) set to its value.

    A key present in its table has its line replaced (``note`` becomes the
    line's comment); a missing key is added under its table's header, and a
    missing table is appended. Strings are written as given (TOML fragments such
    as inline tables). Other lines, comments included, are kept."""
    by_table: Dict[str, Dict[str, Value]] = {}
    for key, v in values.items():
        table, _, k = key.rpartition(".")
        if not table or not k:
            raise ValueError(f"`{key}` is not a dotted key of a table")
        by_table.setdefault(table, {})[k] = v
    comment = f"  # {note}" if note else ""
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    table = ""
    out: List[str] = []
    done = set()
    header_at: Dict[str, int] = {}
    for line in lines:
        m = _HEADER.match(line)
        if m and not line.lstrip().startswith("[["):
            table = m.group(1).replace(" ", "").replace('"', "")
            out.append(line)
            header_at[table] = len(out)
            continue
        m = _KEY.match(line)
        if m and m.group(2) in by_table.get(table, {}):
            k = m.group(2)
            out.append(f"{m.group(1)}{k}{m.group(3)}{_toml_value(by_table[table][k])}{comment}\n")
            done.add((table, k))
            continue
        out.append(line)
    inserts: List[Tuple[int, List[str]]] = []
    for t, kv in by_table.items():
        body = [f"{k} = {_toml_value(v)}{comment}\n" for k, v in kv.items() if (t, k) not in done]
        if not body:
            continue
        if t in header_at:
            inserts.append((header_at[t], body))
        else:
            inserts.append((len(out), ["\n", f"[{t}]\n", *body]))
    for at, body in sorted(inserts, key=lambda x: -x[0]):
        out[at:at] = body
    return "".join(out)


# --- the stack as the tuner sees it --------------------------------------------


@dataclass(frozen=True)
class Stack:
    """What the tuner takes from a configuration (SI units)."""

    sample_time_s: float
    mass_kg: float
    damping_n_s_per_m: float
    stiffness_n_per_m: float
    transformer_ratio_n_per_v: float
    capacitance_f: float
    hysteresis: Dict[str, float]
    voltage_min_v: float
    voltage_max_v: float

    @classmethod
    def of(cls, data: Mapping[str, Any]) -> "Stack":
        """From the parsed TOML of a configuration."""
        n = data["nominal"]
        return cls(
            sample_time_s=float(data["loop"]["sample_time_s"]),
            mass_kg=float(n["mass_kg"]),
            damping_n_s_per_m=float(n["damping_n_s_per_m"]),
            stiffness_n_per_m=float(n["stiffness_n_per_m"]),
            transformer_ratio_n_per_v=float(n["transformer_ratio_n_per_v"]),
            capacitance_f=float(n["capacitance_f"]),
            hysteresis={k: float(v) for k, v in n["hysteresis"].items()},
            voltage_min_v=float(data["amplifier"]["voltage_min_v"]),
            voltage_max_v=float(data["amplifier"]["voltage_max_v"]),
        )

    @property
    def position_gain_unit(self) -> float:
        """``k_N Ts^2 / T_N``: the position laws' ``k_u`` at unit loop gain (V s^2/m)."""
        return self.stiffness_n_per_m * self.sample_time_s**2 / self.transformer_ratio_n_per_v

    @property
    def first_mode_hz(self) -> float:
        """The nominal mechanics' undamped natural frequency."""
        return math.sqrt(self.stiffness_n_per_m / self.mass_kg) / (2.0 * math.pi)

    @property
    def pole_radius(self) -> float:
        """Modulus of the nominal mechanics' poles sampled at ``Ts`` (zero-order hold)."""
        m, c, k = self.mass_kg, self.damping_n_s_per_m, self.stiffness_n_per_m
        poles = np.roots([m, c, k])
        return float(np.max(np.abs(np.exp(poles * self.sample_time_s))))

    @property
    def nyquist_hz(self) -> float:
        """Half the sample rate."""
        return 0.5 / self.sample_time_s

    @property
    def centre_line_gain(self) -> float:
        """The fraction of a slow voltage change that moves the stack on the
        hysteresis loop's centre line ``q = a v_h``: ``1 - dv_h/dv = a / (a + C + T^2/k)``
        (no load; 0.87 on the reference rig)."""
        t, k = self.transformer_ratio_n_per_v, self.stiffness_n_per_m
        a = self.hysteresis["a_f"]
        return a / (a + self.capacitance_f + t * t / k)

    @property
    def stroke_m(self) -> float:
        """The nominal free stroke over the amplifier range on the hysteresis
        loop's centre line, ``T/k (v_max - v_min)`` times :attr:`centre_line_gain`."""
        span = self.voltage_max_v - self.voltage_min_v
        return self.transformer_ratio_n_per_v / self.stiffness_n_per_m * span * self.centre_line_gain

    @property
    def small_signal_den_range_f(self) -> Tuple[float, float]:
        """The range of the Duhem coefficient ``den`` of ``dv_h/dt`` (``piezo_core::duhem``,
        ``den = b + C + alpha s (a v_h - q)``) that the stiffened model may sit at, in F.

        On the loop's centre line it is ``b + C``; along a branch it tends to ``a + C``,
        and right after a reversal from a saturated branch to ``2 b + C - a``
        (``../shared/paper-notes.md`` note 10). The stiffened plant needs ``den > C``
        (``T' = T (1 - C/den) > 0``), so the lower end is at least ``C + b / 2``."""
        h, c = self.hysteresis, self.capacitance_f
        a, b = h["a_f"], h["b_f"]
        return max(2.0 * b + c - a, c + 0.5 * b), a + c

    @property
    def centre_line_den_f(self) -> float:
        """The Duhem coefficient on the hysteresis loop's centre line, ``b + C`` (F): the
        small-signal plant of the loop analysis (``piezo_core::analysis::small_signal_plant``)."""
        return self.hysteresis["b_f"] + self.capacitance_f

    @property
    def blocked_force_n(self) -> float:
        """The nominal blocked force over the amplifier range, ``T (v_max - v_min)``."""
        return self.transformer_ratio_n_per_v * (self.voltage_max_v - self.voltage_min_v)


# --- the design: gains and filters in normalised coordinates -------------------

#: The tuned keys, in the order of the coordinate search.
SEARCH_KEYS = (
    "observer.k_u",
    "observer.c",
    "observer.d",
    "controller.k_u",
    "controller.c",
    "controller.d",
    "filter.velocity_cutoff_hz",
    "filter.compensation_cutoff_hz",
    "filter.position_compensation_cutoff_hz",
    "filter.compensation_lead_s",
    "filter.compensation_lead_cutoff_hz",
)
#: The stiffened observer's keys (``[observer_model]``), searched after ``SEARCH_KEYS`` where it is designed.
STIFFENED_KEYS = (
    "observer_model.small_signal_den_f",
    "observer_model.k_u",
    "observer_model.c",
    "observer_model.d",
    "observer_model.blend_cutoff_hz",
)


def _clip_below_nyquist(stack: Stack, f_hz: float) -> float:
    return float(min(f_hz, 0.45 / stack.sample_time_s))


def dc_group_delay_s(num: Sequence[float], den: Sequence[float], ts: float) -> float:
    """The group delay at DC of ``num(z) / den(z)`` (descending powers of z), in s:
    ``Ts (den'(1) / den(1) - num'(1) / num(1))``."""
    n, d = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    slope = lambda p: np.polyval(np.polyder(p), 1.0) / np.polyval(p, 1.0)  # noqa: E731
    return float(ts * (slope(d) - slope(n)))


def compensation_lag_s(cfg: Config, compensation_cutoff_hz: float, amplifier_lag_s: float) -> float:
    """The open-loop compensation's lag behind the disturbance at low frequency, in s: the group
    delay at DC of the observer's estimate ``u_c = T d``, ``T = H G_N / (1 + H G_N)`` (the
    ``observer`` loop of ``cfg``), plus the Q-filter's ``(1 - g) Ts / g`` at
    ``compensation_cutoff_hz`` and ``amplifier_lag_s`` (the amplifier's time constant and the
    loop delay, which the compensated command passes through and the disturbance does not). The
    lead ``1 + lead V_l`` advances by ``lead`` at DC: a lead equal to this lag cancels the
    first-order term of the residual ``(lag - lead) d'`` (docs/tuning.md, "The compensation
    lead")."""
    ts = cfg.sample_time_s
    tf = cfg.loop_transfer_functions()["observer"]
    num = np.asarray(tf["num"], dtype=float)
    den = np.asarray(tf["den"], dtype=float)
    m = np.polyadd(den, num)  # T = num / (den + num)
    g = 1.0 - math.exp(-2.0 * math.pi * compensation_cutoff_hz * ts)
    return dc_group_delay_s(num, m, ts) + (1.0 - g) * ts / g + amplifier_lag_s


def _force_gains(stack: Stack) -> Dict[str, float]:
    """The force law on ``F_ext_hat``: mostly integral action, ``K_u C D`` a fixed
    fraction (0.07 per period) of the stiffest possible contact's force gain ``T_N``."""
    ts = stack.sample_time_s
    return {
        "force_controller.c": 1.0 / ts,
        "force_controller.d": 1.0 / ts,
        "force_controller.k_u": 0.07 * ts * ts / stack.transformer_ratio_n_per_v,
    }


class _Evaluator:
    """Counts and caches the Rust analyses of candidate designs."""

    def __init__(self, text: str, stack: Stack, margins: Margins, check_texts: List[str]) -> None:
        self.text = text
        self.stack = stack
        self.margins = margins
        self.radius = margins.pole_radius(stack.sample_time_s, stack.pole_radius)
        self.check_texts = check_texts
        self.analyses = 0
        #: Guards the counter and the configurations' eviction (checks run side by side, :func:`_in_order`).
        self._lock = threading.Lock()
        self._cache: Dict[Tuple[Tuple[str, float], ...], Optional[Dict[str, Dict[str, Any]]]] = {}
        self._configs: Dict[Tuple[str, Tuple[Tuple[str, str], ...]], Tuple[Optional[Config], str]] = {}
        self._same: Dict[str, bool] = {}
        #: Each simulated (text, point)'s scenario results (the searches of stage 2 meet points again).
        self.results: Dict[Tuple[str, Tuple[Tuple[str, str], ...]], Optional[Dict[str, ScenarioResult]]] = {}
        #: Sets started ahead of being asked for (:func:`_submit_set`), by (text, point).
        self.pending: Dict[Tuple[str, Tuple[Tuple[str, str], ...]], Optional["_Pending"]] = {}
        self._search_texts: Dict[str, Tuple[List[str], int]] = {}
        #: :meth:`lag` by point.
        self._lags: Dict[Tuple[Tuple[str, str], ...], Optional[float]] = {}

    def search_texts(self, text: str) -> Tuple[List[str], int]:
        """:func:`_search_texts` of ``text`` (remembered)."""
        if text not in self._search_texts:
            self._search_texts[text] = _search_texts(text)
        return self._search_texts[text]

    def config(self, text: str, values: Mapping[str, Value]) -> Optional[Config]:
        """``Config.from_toml`` of ``text`` with ``values`` (None where it is refused), the last
        few remembered: the check of a candidate and its simulation use the same configuration."""
        return self._config_error(text, values)[0]

    def _config_error(self, text: str, values: Mapping[str, Value]) -> Tuple[Optional[Config], str]:
        """:meth:`config` and the refusal's message ("" where it is accepted)."""
        key = (text, _point(values))
        found = self._configs.get(key)
        if found is None:
            try:
                found = (Config.from_toml(set_values(text, values)), "")
            except ConfigError as e:
                found = (None, str(e))
            with self._lock:
                while len(self._configs) >= 64:
                    self._configs.pop(next(iter(self._configs)))
                self._configs[key] = found
        return found

    def _checked_plant(self) -> Optional[str]:
        """The first checked text whose configuration is the analysed one's but for the scenarios
        (the same [plant], e.g. a stack whose rig is its nominal model), or None."""
        if not self.check_texts:
            return None
        key = self.check_texts[0]
        if key not in self._same:
            strip = lambda d: {k: v for k, v in d.items() if k != "scenario"}  # noqa: E731
            self._same[key] = strip(tomllib.loads(self.text)) == strip(tomllib.loads(key))
        return key if self._same[key] else None

    def analysis(self, values: Mapping[str, Value]) -> Optional[Dict[str, Dict[str, Any]]]:
        """The loop analysis on the nominal plant, or None if a loop is unstable.

        Where the checked configuration differs from the analysed one only in its scenarios, its
        configuration with ``values`` (:meth:`config`, made for the check and the runs anyway) has
        the same analysis (``Config.from_toml`` analyses [plant] and the gains, not the scenarios):
        taken from it, one ``Config.from_toml`` less per candidate (the same results)."""
        key = tuple(sorted((k, float(v)) for k, v in values.items()))  # type: ignore[arg-type]
        if key not in self._cache:
            with self._lock:
                self.analyses += 1
            checked = self._checked_plant()
            if checked is not None:
                cfg, error = self._config_error(checked, values)
                if cfg is not None:
                    self._cache[key] = cfg.analysis()
                    return self._cache[key]
                if "is unstable with these gains" in error:  # the same analysis refused
                    self._cache[key] = None
                    return None
            try:
                self._cache[key] = Config.from_toml(set_values(self.text, values)).analysis()
            except ConfigError:
                self._cache[key] = None
        return self._cache[key]

    def lag(self, values: Mapping[str, Value]) -> Optional[float]:
        """:func:`compensation_lag_s` of the design ``values`` on the analysed configuration (None
        where it is refused, with the stiffened observer, whose estimate is blended, or where the
        lag is not a positive number); remembered by the point without the lead's keys."""
        if any(k.startswith("observer_model.") for k in values):
            return None
        point = _point({k: v for k, v in values.items() if not k.startswith("filter.compensation_lead")})
        if point not in self._lags:
            lag: Optional[float] = None
            cfg = self.config(self._checked_plant() or self.text, values)
            if cfg is not None:
                try:
                    # The settings in effect (a key the text leaves out at its default).
                    settings = cfg.to_dict(defaults=True)
                    q_hz = float(settings["filter"]["compensation_cutoff_hz"])
                    amplifier_lag = float(settings["amplifier"]["time_constant_s"]) + float(settings["loop"]["delay_s"])
                    lag = compensation_lag_s(cfg, q_hz, amplifier_lag)
                except (KeyError, ValueError, ZeroDivisionError, FloatingPointError):
                    lag = None
                if lag is not None and not (math.isfinite(lag) and lag > 0.0):
                    lag = None
            with self._lock:
                self._lags[point] = lag
        return self._lags[point]

    def meets(self, a: Optional[Dict[str, Dict[str, Any]]], loops: Tuple[str, ...], modulus: Tuple[str, ...]) -> bool:
        if a is None:
            return False
        if any(a[name]["spectral_radius"] > self.radius for name in loops):
            return False
        return all(a[name]["modulus_margin"] >= self.margins.modulus_margin for name in modulus)

    def feasible(self, values: Mapping[str, Value]) -> bool:
        """Every loop within the margins on the nominal plant (the stiffened observer's
        too, where ``[observer_model]`` is designed), and the checked configurations (the
        user's, with its own [plant]) accepted."""
        a = self.analysis(values)
        stiffened = tuple(n for n in analysis.STIFFENED_LOOPS if a is not None and n in a)
        if not self.meets(a, ALL_LOOPS + stiffened, MODULUS_LOOPS + stiffened):
            return False
        return all(self.config(text, values) is not None for text in self.check_texts)


#: The loops every design keeps within the pole radius.
ALL_LOOPS = analysis.LOOPS
#: The loops that also keep the modulus margin.
MODULUS_LOOPS = ("observer", "position", "small_signal_position")


def _law(prefix: str, stack: Stack, kappa: float, c_n: float, d_n: float) -> Dict[str, float]:
    ts = stack.sample_time_s
    return {f"{prefix}.k_u": kappa * stack.position_gain_unit, f"{prefix}.c": c_n / ts, f"{prefix}.d": d_n / ts}


def _largest_gain(feasible: Callable[[float], bool], lo: float = 1e-5, hi: float = 30.0, steps: int = 3) -> float:
    """The largest ``kappa`` in ``[lo, hi]`` with ``feasible(kappa)``, 0 if none
    is found: a descending scan in factors of 10^(1/4) (too little gain leaves a
    slow pole, too much breaks a margin, so the feasible set is an interval),
    then a log bisection towards the next scan point."""
    ratio = 10.0**0.25
    k = hi
    while k >= lo * 0.999:
        if feasible(k):
            a, b = math.log(k), math.log(min(k * ratio, hi)) if k < hi else math.log(k)
            for _ in range(steps if b > a else 0):
                m = 0.5 * (a + b)
                if feasible(math.exp(m)):
                    a = m
                else:
                    b = m
            return math.exp(a)
        k /= ratio
    return 0.0


#: The grid of the manifold slope ``C Ts`` and the reaching rate ``D Ts``.
_SHAPE_GRID = tuple(float(x) for x in np.geomspace(0.003, 30.0, 5))
#: The pattern search's factors on C Ts and D Ts after the grid.
_SHAPE_STEPS = (10.0**0.5, 10.0**0.25)
#: The velocity filter's cut-off in stage 1, as a fraction of the Nyquist frequency.
_VELOCITY_FRACTION = 0.4
#: Q-filter cut-offs tried, as fractions of the Nyquist frequency (descending).
_Q_FRACTIONS = tuple(float(x) for x in np.geomspace(0.3, 0.003, 21))


def _design_law(
    ev: _Evaluator,
    base: Dict[str, Value],
    prefix: str,
    loops: Tuple[str, ...],
    modulus: Tuple[str, ...],
) -> Tuple[Dict[str, float], float]:
    """For each (C Ts, D Ts) the largest ``kappa`` within the margins on ``loops``;
    returns the law with the largest integral gain ``kappa C D Ts^2``. The shapes:
    a coarse log grid, then a pattern search around the best one."""
    found: Dict[Tuple[float, float], float] = {}

    def gain(c_n: float, d_n: float) -> float:
        key = (round(math.log10(c_n), 6), round(math.log10(d_n), 6))
        if key not in found:

            def ok(kappa: float) -> bool:
                v = dict(base)
                v.update(_law(prefix, ev.stack, kappa, c_n, d_n))
                return ev.meets(ev.analysis(v), loops, modulus)

            found[key] = _largest_gain(ok) * c_n * d_n
        return found[key]

    grid = [(c, d) for c in _SHAPE_GRID for d in _SHAPE_GRID]
    _in_order(lambda cd: gain(*cd), grid)  # the grid's shapes side by side (each its own analyses)
    best = max(((gain(c, d), c, d) for c, d in grid), key=lambda x: x[0])
    for factor in _SHAPE_STEPS:
        moved = True
        while moved and best[0] > 0.0:
            moved = False
            _, c0, d0 = best
            for c, d in ((c0 * factor, d0), (c0 / factor, d0), (c0, d0 * factor), (c0, d0 / factor)):
                g = gain(c, d)
                if g > best[0] * (1.0 + 1e-6):
                    best, moved = (g, c, d), True
                    break
    g, c, d = best
    if g <= 0.0:
        return {}, 0.0
    return _law(prefix, ev.stack, g / (c * d), c, d), g


def design_by_analysis(ev: _Evaluator, progress: Optional[Progress] = None) -> Dict[str, Value]:
    """Stage 1: the gains and filters from the loop analysis alone."""
    stack = ev.stack
    nyq = stack.nyquist_hz
    # While one law is designed the others sit at a slow, safely stable setting.
    q_slow = 1.0 / (2.0 * math.pi * ev.margins.slowest_time_constant_s)
    slow: Dict[str, Value] = {}
    slow.update(_law("observer", stack, 1e-3, 1.0, 1.0))
    slow.update(_law("controller", stack, 1e-3, 1.0, 1.0))
    slow.update(
        {
            "filter.compensation_cutoff_hz": q_slow,
            "filter.position_compensation_cutoff_hz": q_slow,
            "filter.compensation_lead_s": 0.0,
            "filter.compensation_lead_cutoff_hz": 0.1 * nyq,
            "filter.hysteresis_input_cutoff_hz": 0.2 * nyq,
        }
    )
    slow.update(_force_gains(stack))
    # First each law on its own loops; if no Q-filter then keeps the coupled
    # loops within the margins, each law again with the coupled loops included
    # (the Q-filters at 0.1 Nyquist while the laws are designed).
    coupled_q = {"filter.compensation_cutoff_hz": 0.1 * nyq, "filter.position_compensation_cutoff_hz": 0.1 * nyq}
    obs_loops = (("observer",), ("observer", "compensated_open_loop", "small_signal_compensated_open_loop"))
    ctl_loops = (
        ("position", "small_signal_position"),
        ("position", "small_signal_position", "compensated_position", "small_signal_compensated_position"),
    )
    for attempt in range(2):
        v = dict(slow)
        if attempt:
            v.update(coupled_q)
            if progress:
                progress("  again with the coupled loops in each law's design")
        v["filter.velocity_cutoff_hz"] = _VELOCITY_FRACTION * nyq
        obs, obs_gain = _design_law(ev, v, "observer", obs_loops[attempt], ("observer",))
        if not obs:
            continue
        v.update(obs)
        ctl, ctl_gain = _design_law(ev, v, "controller", ctl_loops[attempt], ("position", "small_signal_position"))
        if not ctl:
            continue
        v.update(ctl)
        if progress:
            progress(f"  integral gain K_u C D Ts^2 T/k: observer {obs_gain:.3g}, controller {ctl_gain:.3g}")
        tuned = _q_filters(ev, v, q_slow, progress)
        if tuned is not None:
            return tuned
    raise TuneError(
        "no gains and Q-filters keep the observer, the position loop and the coupled (compensated) loops "
        "within the margins on the nominal model"
    )


def _q_filters(
    ev: _Evaluator,
    designed: Dict[str, Value],
    q_slow: float,
    progress: Optional[Progress],
    fractions: Tuple[float, ...] = _Q_FRACTIONS,
) -> Optional[Dict[str, Value]]:
    """The highest Q-filter cut-offs (``fractions`` of the Nyquist frequency, descending)
    whose coupled loops keep the margins; where there is none, both laws back off
    together. None if nothing works."""
    nyq = ev.stack.nyquist_hz
    q_loops = (
        ("filter.compensation_cutoff_hz", ("compensated_open_loop", "small_signal_compensated_open_loop")),
        ("filter.position_compensation_cutoff_hz", ("compensated_position", "small_signal_compensated_position")),
    )
    q_grid = [f for f in (frac * nyq for frac in fractions) if f > 1.05 * q_slow]
    for backoff in _BACKOFF:
        v = dict(designed)
        for key in ("observer.k_u", "controller.k_u"):
            v[key] = float(designed[key]) * backoff  # type: ignore[arg-type]
        found = 0
        for key, loops in q_loops:
            for f in q_grid:
                trial = dict(v)
                trial[key] = f
                if ev.meets(ev.analysis(trial), loops, ()):
                    v = trial
                    found += 1
                    break
        if found == len(q_loops) and ev.feasible(v):
            if progress and backoff < 1.0:
                progress(f"  both laws' K_u x {backoff:g} for the coupled loops")
            return v
    return None


#: Factors on both laws' gains tried when no Q-filter keeps the coupled loops within the margins.
_BACKOFF = (1.0, 0.7, 0.5, 0.35, 0.25, 0.18, 0.12)
#: The stiffened observer's blend cut-off in stage 1, as a fraction of the Nyquist frequency.
_BLEND_FRACTION = 0.1
#: Q-filter cut-offs tried with the stiffened observer (it follows the fast mismatch the
#: nominal observer leaves, so the coupled loops admit higher ones): the steps of
#: ``_Q_FRACTIONS`` from 0.75 of the Nyquist frequency.
_STIFFENED_Q_FRACTIONS = tuple(0.3 * 10.0 ** (0.1 * k) for k in range(4, -21, -1))


#: The stiffened model's ``den`` in stage 1: the centre line's ``b + C`` times these factors
#: (within :attr:`Stack.small_signal_den_range_f`), each a start of stage 2's second part.
_DEN_FACTORS = (1.0 / 1.4, 1.0, 1.4)


def design_stiffened(
    ev: _Evaluator, design: Dict[str, Value], progress: Optional[Progress] = None
) -> List[Dict[str, Value]]:
    """The stiffened observer ``[observer_model]`` added to the sliding-mode ``design``
    (the nominal structure after the first part of stage 2): the candidate designs,
    best guess first.

    The model is stiffened at the Duhem coefficient of the loop's centre line,
    ``b + C`` (:attr:`Stack.centre_line_den_f`), and at its neighbours ``_DEN_FACTORS``, all
    within :attr:`Stack.small_signal_den_range_f` (which also bounds the search); the blend's
    cut-off at ``_BLEND_FRACTION`` of the Nyquist frequency. Its law (14) has the nominal
    observer's manifold and reaching rate (``C``, ``D``) and the largest ``K_u``
    (:func:`_largest_gain`) whose own loop (``stiffened_observer``) keeps the pole radius and
    the modulus margin and whose compensated open loops keep the pole radius. With each
    ``den``: the design's Q-filters, and the highest open-loop Q-filter cut-off (up to 0.75
    Nyquist) that the coupled loops now admit; where the design's break a margin, both are
    designed again (:func:`_q_filters`). Every candidate keeps every loop within the margins
    (:meth:`_Evaluator.feasible`); an empty list where none does."""
    stack = ev.stack
    lo, hi = stack.small_signal_den_range_f
    ts, nyq = stack.sample_time_s, stack.nyquist_hz
    base = {k: x for k, x in design.items() if not k.startswith("observer_model.")}
    c_n, d_n = float(base["observer.c"]) * ts, float(base["observer.d"]) * ts  # type: ignore[arg-type]
    loops = ("stiffened_observer", "compensated_open_loop", "small_signal_compensated_open_loop")
    q_slow = 1.0 / (2.0 * math.pi * ev.margins.slowest_time_constant_s)
    out: List[Dict[str, Value]] = []
    dens = sorted(
        {min(max(stack.centre_line_den_f * f, lo), hi) for f in _DEN_FACTORS},
        key=lambda d: abs(math.log(d / stack.centre_line_den_f)),
    )

    def model(den: float) -> Dict[str, Value]:
        v = dict(base)
        v["observer_model.small_signal_den_f"] = den
        v["observer_model.blend_cutoff_hz"] = _BLEND_FRACTION * nyq
        return v

    def largest(den: float) -> float:
        v = model(den)

        def ok(kappa: float) -> bool:
            return ev.meets(ev.analysis({**v, **_law("observer_model", stack, kappa, c_n, d_n)}), loops, loops[:1])

        return _largest_gain(ok)

    kappas = _in_order(largest, dens)  # each den's gain on its own (side by side)
    for den, kappa in zip(dens, kappas):
        v = model(den)
        if kappa <= 0.0:
            continue
        v.update(_law("observer_model", stack, kappa, c_n, d_n))
        if not ev.feasible(v):
            redesigned = _q_filters(ev, v, q_slow, None, _STIFFENED_Q_FRACTIONS)
            if redesigned is not None:
                out.append(redesigned)
            continue
        out.append(v)
        key = "filter.compensation_cutoff_hz"
        for frac in _STIFFENED_Q_FRACTIONS:
            if frac * nyq <= float(v[key]):  # type: ignore[arg-type]
                break
            trial = {**v, key: frac * nyq}
            if ev.feasible(trial):
                out.append(trial)
                break
    if progress:
        progress(
            f"  stiffened observer: {len(out)} designs within the margins, den "
            + ", ".join(f"{d:.3g}" for d in dens)
            + f" F (range {lo:.3g} to {hi:.3g}), the observer's C and D"
        )
    return out


def _design_text(text: str, data: Mapping[str, Any]) -> str:
    """The configuration with its [plant] replaced by the nominal model (the
    analysis then runs on the nominal and its small-signal plant)."""
    n = data["nominal"]
    values: Dict[str, Value] = {f"plant.{k}": float(n[k]) for k in robustness.MECHANICAL_KEYS + ("capacitance_f",)}
    values.update({f"plant.hysteresis.{k}": float(n["hysteresis"][k]) for k in robustness.HYSTERESIS_KEYS})
    return set_values(text, values)


# --- stage 2: the scenarios in simulation --------------------------------------


def scenario_error(cfg: Config, name: str, run: Mapping[str, Any]) -> float:
    """The error the search minimises for one scenario run: the experiment's own
    metric for e1..e5, e3_learned and e3_pid_baseline (``experiments.metrics``: e1 max
    ``|x - x_hat|``, e2 max ``|x - x_nominal|``, e3/e4/e3_learned/e3_pid_baseline rms
    ``|x_ref - x|``, e5 rms ``|F_ext_hat - F_ext|``), otherwise by mode: position and
    position_pid rms ``|x_ref - x|``, force rms ``|F_ref - F_ext|``,
    compensated open loop max ``|x - x_nominal|``, open loop under a load rms
    ``|F_ext_hat - F_ext|``, open loop max ``|x - x_hat|``; on ``t >= metric_from_s``."""
    info = cfg.scenario_info(name)
    if name in ex.EXPERIMENTS + ex.EXTRA_EXPERIMENTS:
        return float(next(iter(ex.metrics(name, dict(run), info["metric_from_s"]).values())))
    sel = run["time_s"] >= info["metric_from_s"]
    if info["mode"] in ("position", "position_pid"):
        e = run["reference"][sel] - run["x_m"][sel]
        return float(np.sqrt(np.mean(e * e)))
    if info["mode"] == "force":
        e = run["reference"][sel] - run["f_ext_n"][sel]
        return float(np.sqrt(np.mean(e * e)))
    if info["compensation"]:
        return float(np.max(np.abs(run["x_m"][sel] - run["x_nominal_m"][sel])))
    if np.any(run["f_ext_n"][sel] != 0.0):
        e = run["f_ext_hat_n"][sel] - run["f_ext_n"][sel]
        return float(np.sqrt(np.mean(e * e)))
    return float(np.max(np.abs(run["x_m"][sel] - run["x_hat_m"][sel])))


@dataclass
class ScenarioResult:
    """One scenario's run in the search."""

    error: float
    fault: Optional[str]
    #: The simulator's sub-steps over the run (its deterministic work; 0 where it failed).
    substeps: int = 0
    #: The sub-steps of every run behind ``error`` (stage 2 runs each of :data:`SEARCH_SCHEMES`;
    #: 0: ``substeps``, a single run).
    work_substeps: int = 0

    @property
    def work(self) -> int:
        """The simulator's sub-steps of every run behind this result."""
        return self.work_substeps or self.substeps


def _shortened(text: str, data: Mapping[str, Any], window_s: float) -> str:
    """The scenarios cut to at most ``window_s`` after their metric start."""
    values: Dict[str, Value] = {}
    for name, sc in data.get("scenario", {}).items():
        start = float(sc.get("metric_from_s", 0.0))
        if float(sc["duration_s"]) > start + window_s:
            values[f"scenario.{name}.duration_s"] = start + window_s
    return set_values(text, values) if values else text


def _run_one(cfg: Config, name: str) -> ScenarioResult:
    try:
        run = simulate(cfg, name)
    except SimulationError as e:
        return ScenarioResult(math.inf, f"simulation failed: {e}")
    err = scenario_error(cfg, name, run)
    return ScenarioResult(err if math.isfinite(err) else math.inf, run["first_fault"], int(run["substeps"]))


_POOL: Optional[ThreadPoolExecutor] = None


def _usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, e.g. under ``taskset`` or a
    container's cpuset), not the machine's count; at least 1. The tuned result does not
    depend on it (the runs' results are collected in order)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # no affinity on this platform (macOS, Windows)
        return max(1, os.cpu_count() or 1)


def _pool() -> ThreadPoolExecutor:
    """The tuner's simulation threads, one per core (``simulate`` releases the GIL), made once:
    the runs of a candidate (and, while they run, the next candidate's) are queued on it while
    the calling thread prepares the next configurations (``Config.from_toml`` holds the GIL)."""
    global _POOL
    if _POOL is None:
        _POOL = ThreadPoolExecutor(max_workers=_usable_cores(), thread_name_prefix="piezo-tune")
    return _POOL


_CHECKS: Optional[ThreadPoolExecutor] = None


def _checks() -> ThreadPoolExecutor:
    """The tuner's check threads, one per core, made once: the analyses of a list of candidates
    known before their results (a grid's shapes, the stiffened model's ``den``), each a chain of
    ``Config.from_toml`` (which analyses without the GIL) run side by side (:func:`_in_order`).
    Apart from :func:`_pool`: a check never waits on a simulation, nor a simulation on a check."""
    global _CHECKS
    if _CHECKS is None:
        _CHECKS = ThreadPoolExecutor(max_workers=_usable_cores(), thread_name_prefix="piezo-check")
    return _CHECKS


def _in_order(fn: Callable[[Any], Any], items: Sequence[Any]) -> List[Any]:
    """``[fn(x) for x in items]`` with the calls on the check threads (:func:`_checks`), the
    results in the order of ``items`` (the search's course the same as one after the other).
    ``fn`` must not itself call :func:`_in_order` (a check thread waiting on the others)."""
    if len(items) < 2 or _usable_cores() < 2:
        return [fn(x) for x in items]
    futures = [_checks().submit(fn, x) for x in items]
    try:
        return [f.result() for f in futures]
    except BaseException:
        for f in futures:
            f.cancel()
        raise


def _drop_pool() -> None:
    """Cancels the tuner's queued runs not begun and lets its threads end (a new pool is made
    when one is needed again)."""
    global _POOL, _CHECKS
    if _POOL is not None:
        _POOL.shutdown(wait=False, cancel_futures=True)
        _POOL = None
    if _CHECKS is not None:
        _CHECKS.shutdown(wait=False, cancel_futures=True)
        _CHECKS = None


def run_scenarios(cfg: Config, names: Optional[List[str]] = None) -> Dict[str, ScenarioResult]:
    """Runs scenarios of ``cfg`` (default: all) and returns each one's error and first fault
    (the runs on the tuner's threads, :func:`_pool`; the results in the order of ``names``)."""
    names = list(names if names is not None else cfg.scenario_names())
    futures = [_pool().submit(_run_one, cfg, name) for name in names]
    return {name: f.result() for name, f in zip(names, futures)}


#: Stage 2's step sizes (factors; :func:`coordinate_search`), and the largest at which the lead
#: also moves to the analysed compensation lag (:func:`_search_moves`): the last.
SEARCH_STEPS = (2.0, 1.4, 1.15)
LAG_MOVE_STEP = SEARCH_STEPS[-1]


def _search_moves(
    best: Mapping[str, Value],
    step: float,
    stack: Stack,
    lag: Optional[Callable[[Mapping[str, Value]], Optional[float]]] = None,
) -> List[Dict[str, float]]:
    """The candidate moves from ``best`` at one step size: each key of ``SEARCH_KEYS``
    (and of ``STIFFENED_KEYS`` where ``best`` has them) up and down (the lead also to and
    from 0, the stiffened model's ``den`` within :attr:`Stack.small_signal_den_range_f`),
    and for each law the moves that trade ``K_u`` against ``C`` or ``D`` at a constant
    integral gain ``K_u C D``.

    With ``lag`` (the design's analysed compensation lag, :func:`compensation_lag_s`, None where
    there is none): the lead's first move is to that lag (where neither the lead nor another of its
    moves is within 0.5 % of it), the lead that cancels the open-loop compensation's first-order
    residual ``(lag - lead) d'``; its optimum is as narrow as that residual's slope, narrower
    than the factors' steps."""
    moves: List[Dict[str, float]] = []
    den_lo, den_hi = stack.small_signal_den_range_f
    best_lag = lag(best) if lag is not None else None
    for key in SEARCH_KEYS + tuple(k for k in STIFFENED_KEYS if k in best):
        value = float(best[key])  # type: ignore[arg-type]
        if key == "filter.compensation_lead_s":
            values = [stack.sample_time_s] if value <= 0.0 else [value * step, value / step, 0.0]
            if best_lag is not None and all(abs(best_lag - v) > 0.005 * best_lag for v in [value] + values):
                values.insert(0, float(f"{best_lag:.4g}"))
        else:
            values = [value * step, value / step]
            if key.endswith("_hz"):
                values = [_clip_below_nyquist(stack, f) for f in values]
            if key == "observer_model.small_signal_den_f":
                values = [f for f in (min(max(f, den_lo), den_hi) for f in values) if f != value]
        moves.extend({key: v} for v in values)
        if key.endswith(".k_u"):
            law = key[: -len(".k_u")]
            for other in ("c", "d"):
                o = float(best[f"{law}.{other}"])  # type: ignore[arg-type]
                moves.extend({key: value * f, f"{law}.{other}": o / f} for f in (step, 1.0 / step))
    return moves


def _point(values: Mapping[str, Value]) -> Tuple[Tuple[str, str], ...]:
    return tuple(sorted((k, repr(v)) for k, v in values.items()))


def coordinate_search(
    start: Mapping[str, Value],
    start_scored: Tuple[float, Any],
    steps: Sequence[float],
    moves: Callable[[Mapping[str, Value], float], List[Dict[str, Value]]],
    feasible: Callable[[Mapping[str, Value]], bool],
    evaluate: Callable[[Mapping[str, Value]], Tuple[float, Any]],
    budget: Tuple[int, int],
    progress: Optional[Progress] = None,
    label: Tuple[str, int] = ("cost", 1),
    ahead: Optional["_Ahead"] = None,
) -> Tuple[Dict[str, Value], Any, float, int]:
    """The deterministic first-improvement coordinate search of every simulation stage
    (the sliding-mode design, the PID, the learned feed-forward).

    From ``start`` (whose ``(cost, result)`` is ``start_scored``), for each step size of
    ``steps`` in turn: the candidate changes ``moves(best, step)`` are tried in order;
    a change whose point is ``feasible`` (the analysis' margins) is simulated,
    ``evaluate(point) -> (cost, result)``, and the first that lowers the cost by more
    than 1e-3 becomes the best, the moves starting again from it; the next step size
    when no move helps. ``budget = (max_evaluations, evaluations)``: at most
    ``max_evaluations`` candidates in all, ``evaluations`` of them already spent; a point met
    again (the way back from a move) counts against that budget but is not simulated again
    (``evaluate`` is deterministic, its result is remembered). ``label = (what, terms)``:
    progress lines show the change and ``exp(cost / terms)``, the geometric mean of
    ``terms`` ratios, after ``what``. Returns the best point, its result, its cost and the
    evaluations spent.

    ``ahead`` (:class:`_Ahead`): while a candidate's simulations run, the next candidate the
    search would simulate if this one does not improve is checked (``feasible``) and started
    too, so that the checks (``Config.from_toml`` holds the GIL) overlap the runs; where the
    candidate improves, the next one's runs not begun are cancelled. The search's course and
    result are the same as without it (every evaluation is deterministic)."""
    max_evaluations, evaluations = budget
    what, terms = label
    best, (best_cost, best_res) = dict(start), start_scored
    known = {_point(best): start_scored}
    checked: Dict[Tuple[Tuple[str, str], ...], bool] = {}

    def is_feasible(trial: Mapping[str, Value]) -> bool:
        point = _point(trial)
        if point not in checked:
            checked[point] = feasible(trial)
        return checked[point]

    def start_next(changes: List[Dict[str, Value]], spent: int) -> None:
        """Starts the first candidate after ``changes[0]`` that the search would simulate next."""
        for change in changes[1:]:
            if spent >= max_evaluations:
                return
            trial = {**best, **change}
            if not is_feasible(trial):
                continue
            spent += 1
            if _point(trial) not in known:
                ahead.start(trial)  # type: ignore[union-attr]
                return

    for step in steps:
        improved = True
        while improved and evaluations < max_evaluations:
            improved = False
            changes = moves(best, step)
            for i, change in enumerate(changes):
                if evaluations >= max_evaluations:
                    break
                trial = dict(best)
                trial.update(change)
                if not is_feasible(trial):
                    continue
                point = _point(trial)
                if point not in known:
                    if ahead is not None:
                        ahead.start(trial)
                        start_next(changes[i:], evaluations + 1)
                    known[point] = evaluate(trial)
                c, res = known[point]
                evaluations += 1
                if c < best_cost - 1e-3:
                    best, best_res, best_cost, improved = trial, res, c, True
                    if ahead is not None:
                        ahead.cancel()
                    if progress:
                        shown = ", ".join(f"{k} = {v:.4g}" for k, v in change.items())
                        progress(f"  {shown}: {what} (geometric mean of {terms}) x {math.exp(c / max(terms, 1)):.3f}")
                    break
    if ahead is not None:
        ahead.cancel()
    return best, best_res, best_cost, evaluations


class _Ahead:
    """Candidates of :func:`coordinate_search` started before they are evaluated:
    ``start(point)`` queues a candidate's simulations (its handle kept by point), ``take(point)``
    its handle (started now where it was not), ``cancel()`` drops the started candidates whose
    runs have not all begun (``cancel_handle(handle)``: whether any run was cancelled)."""

    def __init__(self, start: Callable[[Mapping[str, Value]], Any], cancel_handle: Callable[[Any], bool]) -> None:
        self._start, self._cancel = start, cancel_handle
        self.handles: Dict[Tuple[Tuple[str, str], ...], Any] = {}

    def start(self, values: Mapping[str, Value]) -> None:
        point = _point(values)
        if point not in self.handles:
            self.handles[point] = self._start(values)

    def take(self, values: Mapping[str, Value]) -> Any:
        point = _point(values)
        return self.handles.pop(point) if point in self.handles else self._start(values)

    def cancel(self) -> None:
        for point, handle in list(self.handles.items()):
            if self._cancel(handle):
                del self.handles[point]


class _SetsAhead(_Ahead):
    """:class:`_Ahead` for stage 2's scenario sets, kept by the evaluator (:func:`_submit_set`)."""

    def __init__(self, ev: "_Evaluator", sim_text: str) -> None:
        super().__init__(lambda v: None, lambda h: False)
        self.ev, self.sim_text = ev, sim_text

    def start(self, values: Mapping[str, Value]) -> None:
        _submit_set(self.ev, self.sim_text, values)

    def cancel(self) -> None:
        _cancel_pending(self.ev)


def _cancel_futures(futures: Any) -> bool:
    """Cancels the futures not started (``futures`` None: nothing started); whether any was."""
    return futures is not None and any([f.cancel() for f in futures])


def weighted_cost(res: Optional[Mapping[str, ScenarioResult]], base: Mapping[str, float]) -> float:
    """Stage 2's cost of a scenario set's results: the sum over scenarios of ``log(error /
    base error)``, each increase counted ``1 + WORSENING_WEIGHT`` times; infinite where a
    scenario faults or the candidate is refused (``res`` None)."""
    if res is None or any(r.fault is not None or not math.isfinite(r.error) for r in res.values()):
        return math.inf
    logs = [math.log(max(r.error, 1e-300) / base[n]) for n, r in res.items()]
    return float(sum(logs) + WORSENING_WEIGHT * sum(max(0.0, x) for x in logs))


#: The simulator's schemes (``[simulator] scheme``, docs/simulator.md) stage 2 runs every
#: candidate with, the i-th at every scenario's noise seed + i (:func:`_search_texts`): a
#: scenario's error in the searches is the geometric mean of its errors under each
#: (:func:`run_with_schemes`). The sliding-mode loops amplify any change of the simulation's
#: rounding (a scheme, a sub-step count) into a trajectory apart by nanometres within about 20 ms,
#: and the errors by a few per cent (docs/tuning.md, "The simulation's noise floor"): more than
#: the search's smallest accepted gain; and a search on one noise draw learns that draw (e2's
#: max error on the reference rig: 1.025 x the default at the searched seed, 1.133 x at the
#: median of seeds 1-6). The mean of two schemes at two seeds halves the variance of both, and
#: the costs do not depend on which scheme the configuration selects.
SEARCH_SCHEMES = ("runge_kutta", "taylor")


@functools.lru_cache(maxsize=None)
def _default_scheme() -> str:
    """The simulator's scheme where a configuration leaves ``simulator.scheme`` out (the
    kernel's default, docs/config.md)."""
    return str(Config.default().replace({"simulator.scheme": None}).to_dict(defaults=True)["simulator"]["scheme"])


def _search_texts(text: str) -> Tuple[List[str], int]:
    """``text`` once for each of :data:`SEARCH_SCHEMES`: that scheme selected and, for the i-th,
    every scenario's noise seed (its ``seed``, default 1) + i (modulo 2**64); and the index of the configured
    scheme's text (0 where the configured scheme is not one of them)."""
    data = tomllib.loads(text)
    configured = data.get("simulator", {}).get("scheme", _default_scheme())
    texts = []
    for i, scheme in enumerate(SEARCH_SCHEMES):
        values: Dict[str, Value] = {} if scheme == configured else {"simulator.scheme": f'"{scheme}"'}
        if i > 0:
            for name, sc in data.get("scenario", {}).items():
                values[f"scenario.{name}.seed"] = (int(sc.get("seed", 1)) + i) % 2**64  # seeds are u64
        texts.append(set_values(text, values) if values else text)
    primary = SEARCH_SCHEMES.index(configured) if configured in SEARCH_SCHEMES else 0
    return texts, primary


#: Stage 2's discrete choices (the stiffened observer or not, the compensation lead at the
#: analysed lag or as searched) are taken on noise draws the searches never saw: a search's result
#: is biased low on the draws it searched (it kept the moves that were lucky there), so a
#: comparison on those draws favours the longer search, by about as much as the differences it
#: decides (the stiffened observer left out at x 1.028 with a kernel whose last bits differ,
#: docs/tuning.md, "Held-out draws"). Each candidate is run once more on each of these offsets of
#: every scenario's seed, under each of :data:`SEARCH_SCHEMES` (the i-th scheme at offset + i):
#: the draws at seeds + 2 ... + 5, while the searches run at + 0 and + 1.
HELD_OUT_SEED_OFFSETS = (2, 4)


def _held_out_texts(sim_text: str) -> List[str]:
    """``sim_text`` with every scenario's noise seed + each of :data:`HELD_OUT_SEED_OFFSETS`
    (modulo 2**64; the seed's default is 1)."""
    data = tomllib.loads(sim_text)
    out = []
    for offset in HELD_OUT_SEED_OFFSETS:
        seeds: Dict[str, Value] = {
            f"scenario.{name}.seed": (int(sc.get("seed", 1)) + offset) % 2**64
            for name, sc in data.get("scenario", {}).items()
        }
        out.append(set_values(sim_text, seeds))
    return out


def _cost_ratio(cost: float, terms: int) -> str:
    """A :func:`weighted_cost` over ``terms`` scenarios as the geometric-mean error ratio it
    stands for (``"x 0.943"``), or ``"faults"`` where it is infinite."""
    return f"x {math.exp(cost / terms):.3f}" if math.isfinite(cost) else "faults"


def held_out_costs(
    ev: "_Evaluator", sim_text: str, reference: Mapping[str, Value], candidates: Sequence[Mapping[str, Value]]
) -> List[float]:
    """Each candidate's :func:`weighted_cost` on the held-out draws (:func:`_held_out_texts`, each
    scenario's error the geometric mean over them, :func:`_combined`), relative to the
    ``reference`` design's errors on the same draws; infinite where a candidate is refused or
    faults, and for all where the reference does."""
    texts = _held_out_texts(sim_text)
    for values in [reference, *candidates]:  # all queued at once
        for t in texts:
            _submit_set(ev, t, values)

    def errors(values: Mapping[str, Value]) -> Optional[Dict[str, ScenarioResult]]:
        sets = [_simulate_set(ev, t, values) for t in texts]
        if any(s is None for s in sets):
            return None
        return _combined(sets, 0)  # type: ignore[arg-type]

    ref = errors(reference)
    if ref is None or any(r.fault is not None or not math.isfinite(r.error) for r in ref.values()):
        return [math.inf for _ in candidates]
    base = {n: max(r.error, 1e-300) for n, r in ref.items()}
    return [weighted_cost(errors(c), base) for c in candidates]


def _combined(sets: Sequence[Mapping[str, ScenarioResult]], primary: int) -> Dict[str, ScenarioResult]:
    """One result per scenario from its runs under each scheme: the geometric mean of the errors
    (infinite where one is), the first fault, the ``primary`` run's sub-steps and all runs' work."""
    out: Dict[str, ScenarioResult] = {}
    for name in sets[0]:
        runs = [s[name] for s in sets]
        errors = [r.error for r in runs]
        error = (
            float(math.exp(sum(math.log(max(e, 1e-300)) for e in errors) / len(errors)))
            if all(math.isfinite(e) for e in errors)
            else math.inf
        )
        fault = next((r.fault for r in runs if r.fault is not None), None)
        out[name] = ScenarioResult(error, fault, runs[primary].substeps, sum(r.work for r in runs))
    return out


class _Pending:
    """The runs of one scenario set under each of :data:`SEARCH_SCHEMES`, queued on the tuner's
    threads (:func:`_pool`); :meth:`result` waits for them and combines them (:func:`_combined`)."""

    def __init__(self, cfgs: List[Config], names: Optional[List[str]], primary: int) -> None:
        self.primary = primary
        self.runs = [
            (i, name, _pool().submit(_run_one, cfg, name))
            for i, cfg in enumerate(cfgs)
            for name in (names if names is not None else cfg.scenario_names())
        ]
        self.nsets = len(cfgs)

    def cancel(self) -> bool:
        """Cancels the runs not started yet; whether any was (the set is then incomplete)."""
        return any([f.cancel() for _, _, f in self.runs])

    def result(self) -> Dict[str, ScenarioResult]:
        sets: List[Dict[str, ScenarioResult]] = [{} for _ in range(self.nsets)]
        for i, name, f in self.runs:
            sets[i][name] = f.result()
        return _combined(sets, self.primary)


def submit_with_schemes(
    ev: "_Evaluator", text: str, values: Mapping[str, Value], names: Optional[List[str]] = None
) -> Optional[_Pending]:
    """:func:`run_with_schemes` started: the runs queued on the tuner's threads (None where the
    configuration refuses the values)."""
    texts, primary = ev.search_texts(text)
    cfgs = []
    for t in texts:
        cfg = ev.config(t, values)
        if cfg is None:
            return None
        cfgs.append(cfg)
    return _Pending(cfgs, names, primary)


def run_with_schemes(
    ev: "_Evaluator", text: str, values: Mapping[str, Value], names: Optional[List[str]] = None
) -> Optional[Dict[str, ScenarioResult]]:
    """The scenarios ``names`` (default: all) of ``text`` with ``values``, run with each of
    :data:`SEARCH_SCHEMES`, combined (:func:`_combined`; the sub-steps reported are the configured
    scheme's, or the first's where it is not one of them, as the default ``exponential``); None
    where the configuration refuses the values."""
    # Each run (a scenario under a scheme) is independent and deterministic: they run on a
    # thread per core (simulate releases the GIL), and the results are the same as one after
    # the other, in the same order.
    pending = submit_with_schemes(ev, text, values, names)
    return pending.result() if pending is not None else None


def _submit_set(ev: "_Evaluator", sim_text: str, values: Mapping[str, Value]) -> None:
    """Starts :func:`_simulate_set` of ``values`` (its runs queued, the result kept pending until
    it is asked for); nothing where it is known or pending already."""
    point = (sim_text, _point(values))
    if point in ev.results or point in ev.pending:
        return
    cfg = ev.config(sim_text, values)
    names = [n for n in cfg.scenario_names() if n not in NOT_SEARCHED] if cfg is not None else []
    ev.pending[point] = submit_with_schemes(ev, sim_text, values, names) if cfg is not None else None


def _cancel_pending(ev: "_Evaluator") -> None:
    """Drops the started sets whose runs have not all begun (a search moved on from them): their
    runs not begun are cancelled. Those running on keep their place (asked for later, they are
    ready)."""
    for point, pending in list(ev.pending.items()):
        if pending is None or pending.cancel():
            del ev.pending[point]


def _simulate_set(ev: "_Evaluator", sim_text: str, values: Mapping[str, Value]) -> Optional[Dict[str, ScenarioResult]]:
    """Stage 2's scenario set (the searched scenarios of ``sim_text``) with ``values``, run with
    each of :data:`SEARCH_SCHEMES` (:func:`run_with_schemes`), each (text, point) simulated once;
    None where the configuration refuses the values."""
    point = (sim_text, _point(values))
    if point not in ev.results:
        _submit_set(ev, sim_text, values)
        pending = ev.pending.pop(point)
        ev.results[point] = pending.result() if pending is not None else None
    return ev.results[point]


def design_by_simulation(
    ev: _Evaluator,
    starts: Sequence[Dict[str, Value]],
    sim_text: str,
    max_evaluations: int,
    progress: Optional[Progress] = None,
    start_index: Optional[int] = None,
) -> Tuple[Dict[str, Value], Dict[str, ScenarioResult], Dict[str, ScenarioResult], int, List[float]]:
    """Stage 2: a coordinate search on the scenarios' errors (sum of log ratios to
    the stage-1 design), each candidate within the margins and fault-free.

    ``starts``: the stage-1 designs (the nominal structure first, then its variants: the
    compensation lead switched, the stiffened observer where it is designed). Each is simulated; the search starts from
    the one of lowest cost relative to the first (a start that faults or is refused
    costs infinity), or from ``starts[start_index]`` where that is given (chosen on other
    draws, :func:`held_out_costs`) and does not fault here. Returns the best point, the chosen start's and the best
    point's results, the simulated sets and each start's cost."""

    def evaluate(values: Mapping[str, Value]) -> Optional[Dict[str, ScenarioResult]]:
        return _simulate_set(ev, sim_text, values)

    for s in starts:  # all queued at once
        _submit_set(ev, sim_text, s)
    firsts = [evaluate(s) for s in starts]
    first = firsts[0]
    if first is None:
        raise TuneError("the stage-1 design is rejected by the configuration's own [plant]")
    faults = {n: r.fault for n, r in first.items() if r.fault is not None}
    if faults and all(f is None or any(r.fault is not None for r in f.values()) for f in firsts):
        raise TuneError(
            "with the gains from the analysis, scenarios fault: "
            + "; ".join(f"{n}: {f}" for n, f in sorted(faults.items()))
        )
    base = {n: max(r.error, 1e-300) if r.fault is None else math.inf for n, r in first.items()}

    def cost(res: Optional[Mapping[str, ScenarioResult]]) -> float:
        return weighted_cost(res, base)

    costs = [cost(f) for f in firsts]
    if faults:  # the nominal structure faults, another start does not: costs relative to that one
        base = {n: max(r.error, 1e-300) for n, r in firsts[costs.index(min(costs))].items()}  # type: ignore[union-attr]
        costs = [cost(f) for f in firsts]
    chosen = min(range(len(starts)), key=lambda i: (costs[i], i))
    if start_index is not None and math.isfinite(costs[start_index]):
        chosen = start_index
    start, first = dict(starts[chosen]), firsts[chosen]
    assert first is not None
    if not base:
        return start, first, first, len(starts), costs

    def scored(values: Mapping[str, Value]) -> Tuple[float, Any]:
        res = evaluate(values)
        return (cost(res) if res is not None else math.inf), res

    # The lead's move to the analysed lag at the last step size only (LAG_MOVE_STEP): tried at every
    # step, the search on the flexure stage went on to another observer with a 4.6 ms lead and e5
    # x 6.9 (docs/tuning.md, "The compensation lead").
    moves = lambda best, step: _search_moves(  # noqa: E731
        best, step, ev.stack, ev.lag if step <= LAG_MOVE_STEP else None
    )
    budget, label = (max_evaluations, len(starts)), ("weighted errors", len(base))
    ahead = _SetsAhead(ev, sim_text)
    best, best_res, _, evaluations = coordinate_search(
        start, (costs[chosen], first), SEARCH_STEPS, moves, ev.feasible, scored, budget, progress, label, ahead
    )
    return best, first, best_res, evaluations, costs


# --- the baselines: the PID and the learned feed-forward ------------------------

#: The PID's keys in the search (the notch's three only where it has one).
PID_KEYS = ("pid.kp_v_per_m", "pid.ki_v_per_m_s", "pid.kd_v_s_per_m", "pid.derivative_cutoff_hz")
#: The first notch's keys.
NOTCH_KEYS = ("pid.notch_1.frequency_hz", "pid.notch_1.damping", "pid.notch_1.depth")
#: The PID's loops, each within the pole radius and the modulus margin.
PID_MODULUS_LOOPS = analysis.PID_LOOPS
#: The PID's shapes in stage 1: proportional and derivative gain relative to the
#: integral gain (normalised, see :func:`_pid_values`), derivative cut-off 0.2 Nyquist.
_PID_P_RATIOS = (0.01, 0.1)
_PID_D_RATIOS = (0.003, 0.03)
_PID_CUTOFF_FRACTION = 0.2
#: The notch's damping and depth tried at each candidate frequency.
_NOTCH_SHAPES = ((0.2, 0.1), (0.2, 0.5), (0.6, 0.1), (0.6, 0.5))
#: Stage 2 of the PID: simulated runs of its scenarios at most ...
PID_EVALUATIONS = 60
#: ... and at most this many sub-steps of the simulator (60 runs of the reference rig's
#: shortened e3_pid_baseline, 6000 periods, at ``SUBSTEPS_PER_PERIOD_BUDGETED``).
PID_SIMULATED_SUBSTEPS = 60 * 6000 * 24
#: The learned feed-forward: every learning scenario's loop keeps
#: ``sup |Q (1 - L e^(jw lead) G)| <= LEARNING_FACTOR_MAX`` on the nominal and the
#: small-signal plant (and on the configuration's own [plant]).
LEARNING_FACTOR_MAX = 0.8
#: Learning gains tried, and leads (loop periods) from 0 to LEARNING_LEAD_MAX.
LEARNING_GAINS = (0.75, 1.0, 1.25)
LEARNING_LEAD_MAX = 10
#: Simulated sets of the learning scenarios (full length, each at LEARNING_SEEDS noise seeds)
#: in its search at most, the laws' starts included.
LEARNING_EVALUATIONS = 80
#: ... and at most this many sub-steps of the simulator (80 points of the reference rig's
#: e3_learned, 42000 periods at two seeds, at ``SUBSTEPS_PER_PERIOD_BUDGETED``).
LEARNING_SIMULATED_SUBSTEPS = 80 * 2 * 42000 * 24
#: Noise seeds each learning candidate is simulated at: the scenario's own and the next ones
#: (the learned error varies by about 10 % from seed to seed; one seed would steer the search).
LEARNING_SEEDS = 2
#: The position law while learning (``[learning.controller]``): the tuned ``[controller]`` law
#: with its manifold slope ``C`` divided by these factors (stage 1, :func:`learning_laws`).
LEARNING_LAW_SLOWDOWN = (1.0, 2.0, 4.0, 8.0)
#: The law's keys in the search.
LEARNING_LAW_KEYS = ("learning.controller.k_u", "learning.controller.c", "learning.controller.d")
#: The loops with the law while learning, each within the pole radius (both plants,
#: uncompensated and compensated), and those that also keep the modulus margin.
LEARNING_LAW_LOOPS = analysis.LEARNING_LOOPS
LEARNING_LAW_MODULUS_LOOPS = ("learning_position", "small_signal_learning_position")
#: The Q-filter's cut-off: scanned down from this fraction of the Nyquist frequency.
_LEARNING_Q_TOP = 0.25
#: The reference rig's learning error window (1 um) as a fraction of its position scale
#: (``T/k`` times the centre-line gain times the 150 V span: 68.4 um).
ERROR_WINDOW_FRACTION = 1.0e-6 / (7.0 / 13.3e6 * 150.0 * 5.0e-5 / (5.0e-5 + 4.0e-6 + 49.0 / 13.3e6))


def _scenarios_where(data: Mapping[str, Any], keep: Callable[[Mapping[str, Any]], bool]) -> List[str]:
    return [name for name, sc in data.get("scenario", {}).items() if keep(sc)]


def pid_scenarios(data: Mapping[str, Any]) -> List[str]:
    """The scenarios of a parsed configuration that run the PID baseline (mode ``position_pid``)."""
    return _scenarios_where(data, lambda sc: sc.get("mode") == "position_pid")


def learning_scenarios(data: Mapping[str, Any]) -> List[str]:
    """The scenarios of a parsed configuration that learn (``learning_cycles > 0``)."""
    return _scenarios_where(data, lambda sc: int(sc.get("learning_cycles", 0)) > 0)


def without_tables(text: str, tables: Any) -> str:
    """``text`` without the tables named in ``tables`` (dotted names, e.g. ``"pid.notch_1"``)."""
    drop = set(tables)
    out, keep = [], True
    for line in text.splitlines(keepends=True):
        m = _HEADER.match(line)
        if m and not line.lstrip().startswith("[["):
            keep = m.group(1).replace(" ", "").replace('"', "") not in drop
        if keep:
            out.append(line)
    return "".join(out)


def _position_scale_m(stack: Stack) -> float:
    """``T/k`` times the centre-line gain times the amplifier's span from ``max(v_min, 0)``
    (68.4 um on the reference rig): what the scaled experiments' positions are fractions of."""
    v0 = max(stack.voltage_min_v, 0.0) if stack.voltage_min_v <= 0.0 < stack.voltage_max_v else stack.voltage_min_v
    span = stack.voltage_max_v - v0
    return stack.transformer_ratio_n_per_v / stack.stiffness_n_per_m * stack.centre_line_gain * span


def _pid_values(
    stack: Stack, i_n: float, rp: float, rd: float, cutoff_frac: float, notch: Optional[Tuple[float, float, float]]
) -> Dict[str, float]:
    """The PID in normalised coordinates: ``i_n = ki Ts T/k`` (the integral's step per
    period on the nominal static gain), ``kp T/k = rp i_n``, ``kd T/(k Ts) = rd i_n``, the
    derivative cut-off a fraction of Nyquist; ``notch``: (frequency Hz, damping, depth)."""
    g = stack.transformer_ratio_n_per_v / stack.stiffness_n_per_m
    ts = stack.sample_time_s
    v = {
        "pid.kp_v_per_m": rp * i_n / g,
        "pid.ki_v_per_m_s": i_n / (g * ts),
        "pid.kd_v_s_per_m": rd * i_n * ts / g,
        "pid.derivative_cutoff_hz": cutoff_frac * stack.nyquist_hz,
    }
    if notch is not None:
        v.update(dict(zip(NOTCH_KEYS, notch)))
    return v


def notch_frequencies(stack: Stack) -> List[float]:
    """Where a notch may help the PID: the nominal first mode and the small-signal
    plant's (``k + T^2/(b + C)``), each where it lies below 0.9 Nyquist, else where the
    sampling aliases it (if that is above 0.02 Nyquist)."""
    nyq = stack.nyquist_hz
    fs = 2.0 * nyq
    h = stack.hysteresis
    k_ss = stack.stiffness_n_per_m + stack.transformer_ratio_n_per_v**2 / (h["b_f"] + stack.capacitance_f)
    out: List[float] = []
    for k in (stack.stiffness_n_per_m, k_ss):
        f = math.sqrt(k / stack.mass_kg) / (2.0 * math.pi)
        if f >= 0.9 * nyq:
            f = abs(f - fs * round(f / fs))
        if 0.02 * nyq <= f <= 0.9 * nyq and all(abs(f / o - 1.0) > 0.05 for o in out):
            out.append(float(f))
    return out


class _PidEvaluator(_Evaluator):
    """The analyses of PID candidates on the tuned sliding-mode design."""

    def pid_ok(self, values: Mapping[str, Value], check: bool = True) -> bool:
        """Both PID loops within the pole radius and the modulus margin on the
        nominal plant, and (``check``) the checked configurations accepted."""
        if not self.meets(self.analysis(values), PID_MODULUS_LOOPS, PID_MODULUS_LOOPS):
            return False
        for text in self.check_texts if check else ():
            try:
                Config.from_toml(set_values(text, values))
            except ConfigError:
                return False
        return True


def design_pid_by_analysis(ev: _PidEvaluator, progress: Optional[Progress] = None) -> List[Dict[str, float]]:
    """Stage 1 of the PID: for each shape (proportional and derivative gain relative
    to the integral gain, derivative cut-off, notch) the largest integral gain within
    the margins. A grid of shapes without a notch, the best of them with a notch at
    each of :func:`notch_frequencies` (damping and depth from ``_NOTCH_SHAPES``), then
    a pattern search (factor 2) on every coordinate of the shape: returns the best
    design without a notch and the best with one (where a notch candidate exists)."""
    stack = ev.stack
    nyq = stack.nyquist_hz
    found: Dict[Tuple[float, ...], float] = {}

    def gain(shape: Tuple[float, ...]) -> float:
        key = tuple(round(math.log(x), 6) if x > 0 else -99.0 for x in shape)
        if key not in found:
            rp, rd, cf = shape[:3]
            notch = (shape[3] * nyq, shape[4], shape[5]) if len(shape) == 6 else None
            if not (0.0 < cf < 0.95) or (notch is not None and not (0.0 < shape[3] < 0.95 and 0.0 <= shape[5] < 1.0)):
                found[key] = 0.0
            else:
                found[key] = _largest_gain(
                    lambda i_n: ev.pid_ok(_pid_values(stack, i_n, rp, rd, cf, notch), check=False), lo=1e-4, hi=3.0
                )
        return found[key]

    shapes: List[Tuple[float, ...]] = [(rp, rd, _PID_CUTOFF_FRACTION) for rp in _PID_P_RATIOS for rd in _PID_D_RATIOS]
    _in_order(gain, shapes)  # the grid's shapes side by side (each its own analyses)
    plain = max(((gain(s), s) for s in shapes), key=lambda x: x[0])
    notched = (0.0, plain[1])
    notches = [plain[1][:3] + (f / nyq, dp, dt) for f in notch_frequencies(stack) for dp, dt in _NOTCH_SHAPES]
    _in_order(gain, notches)
    for s in notches:
        g = gain(s)
        if g > notched[0] * (1.0 + 1e-6):
            notched = (g, s)
    designs = []
    for best in (plain, notched):
        for factor in (2.0,):
            moved = True
            while moved and best[0] > 0.0:
                moved = False
                for i in range(len(best[1])):
                    for f in (factor, 1.0 / factor):
                        s = list(best[1])
                        s[i] *= f
                        g = gain(tuple(s))
                        if g > best[0] * (1.0 + 1e-6):
                            best, moved = (g, tuple(s)), True
                            break
                    if moved:
                        break
        i_n, s = best
        if i_n <= 0.0:
            continue
        notch = (s[3] * nyq, s[4], s[5]) if len(s) == 6 else None
        # The configurations' own check (their [plant]): back off the integral gain if needed.
        while i_n > 1e-4 and not ev.pid_ok(_pid_values(stack, i_n, s[0], s[1], s[2], notch)):
            i_n *= 0.8
        if i_n <= 1e-4:
            continue
        if progress:
            where = f", notch at {notch[0]:.0f} Hz" if notch else ", no notch"
            progress(f"  PID: integral step per period ki Ts T/k = {i_n:.3g}{where}")
        designs.append(_pid_values(stack, i_n, s[0], s[1], s[2], notch))
    if not designs:
        raise TuneError("no PID gains keep the PID baseline's loops within the margins on the nominal model")
    return designs


def _pid_moves(best: Mapping[str, float], step: float, stack: Stack) -> List[Dict[str, float]]:
    moves: List[Dict[str, float]] = []
    for key in PID_KEYS + NOTCH_KEYS:
        if key not in best:
            continue
        value = float(best[key])
        for v in (value * step, value / step):
            if key.endswith("_hz"):
                v = _clip_below_nyquist(stack, v)
            if key.endswith(".depth"):
                v = min(v, 0.95)
            moves.append({key: v})
    return moves


def design_pid_by_simulation(
    ev: _PidEvaluator,
    starts: List[Dict[str, float]],
    sim_text: str,
    scenarios: List[str],
    max_evaluations: int,
    progress: Optional[Progress] = None,
) -> Tuple[Dict[str, float], Dict[str, float], Dict[str, float], int]:
    """Stage 2 of the PID: the better of the stage-1 designs ``starts`` in simulation, then
    a coordinate search (steps x/÷ 1.4, 1.15) on the PID scenarios' errors (sum of log
    ratios to that start), each candidate within the margins and fault-free."""

    def submit(values: Mapping[str, Value]) -> Optional[List[Any]]:
        try:
            cfg = Config.from_toml(set_values(sim_text, values))
        except ConfigError:
            return None
        return [_pool().submit(_run_one, cfg, name) for name in scenarios]

    ahead = _Ahead(submit, _cancel_futures)

    def evaluate(values: Mapping[str, Value]) -> Optional[Dict[str, ScenarioResult]]:
        futures = ahead.take(values)
        return {name: f.result() for name, f in zip(scenarios, futures)} if futures is not None else None

    for design in starts:  # all queued at once
        ahead.start(design)
    first, start_errors = None, math.inf
    for design in starts:
        res = evaluate(design)
        if res is None or any(r.fault is not None or not math.isfinite(r.error) for r in res.values()):
            continue
        total = float(sum(math.log(max(r.error, 1e-300)) for r in res.values()))
        if total < start_errors:
            first, start, start_errors = res, design, total
    if first is None:
        raise TuneError("every PID from the analysis is rejected by the configuration or faults in its scenarios")
    base = {n: max(r.error, 1e-300) for n, r in first.items()}

    def cost(res: Optional[Mapping[str, ScenarioResult]]) -> float:
        if res is None or any(r.fault is not None or not math.isfinite(r.error) for r in res.values()):
            return math.inf
        return float(sum(math.log(max(r.error, 1e-300) / base[n]) for n, r in res.items()))

    def scored(values: Mapping[str, Value]) -> Tuple[float, Any]:
        res = evaluate(values)  # type: ignore[arg-type]
        return cost(res), res

    moves = lambda best, step: _pid_moves(best, step, ev.stack)  # noqa: E731
    budget, label = (max_evaluations, len(starts)), ("PID errors", len(base))
    best, best_res, _, evaluations = coordinate_search(
        start,
        (0.0, first),
        (1.4, 1.15),
        moves,
        ev.pid_ok,
        scored,
        budget,
        progress,
        label,  # type: ignore[arg-type]
        ahead,
    )
    return (
        best,
        {n: r.error for n, r in first.items()},
        {n: r.error for n, r in best_res.items()},
        evaluations,
    )


def _learning_loops(data: Mapping[str, Any]) -> List[Tuple[str, bool, bool]]:
    """The (mode, compensation, feedforward) of each learning scenario; the
    uncompensated position loop when there is none."""
    loops = []
    for name in learning_scenarios(data):
        sc = data["scenario"][name]
        loop = (str(sc.get("mode", "position")), bool(sc.get("compensation", False)), bool(sc.get("feedforward", True)))
        if loop not in loops:
            loops.append(loop)
    return loops or [("position", False, True)]


def learning_factor(
    cfgs: List[Config], loops: List[Tuple[str, bool, bool]], gain: float, lead: int, q_hz: float
) -> float:
    """The largest convergence factor of the learning ``(gain, lead, q_hz)`` over the
    configurations ``cfgs``, the ``loops`` and both plants (inf where the settings are refused)."""
    worst = 0.0
    for cfg in cfgs:
        for mode, comp, ff in loops:
            try:
                r = cfg.learning_convergence(gain, lead, q_hz, mode, comp, ff)
            except ValueError:
                return math.inf
            worst = max(worst, r["rig"]["convergence_factor"], r["small_signal"]["convergence_factor"])
    return worst


#: The frequency grid of the convergence check (``piezo_core::analysis::learning_convergence``):
#: ``w = pi i / 8192``, ``i = 1..8192``.
_LEARNING_GRID = 8192


def _q_response(q_hz: float, ts: float, w: np.ndarray) -> Optional[np.ndarray]:
    """The Q-filter's zero-phase response at ``w`` (rad per sample): the Gaussian taps of
    ``piezo_core::learning::q_taps`` (None where the cut-off needs more than 64 taps a side)."""
    sigma = math.sqrt(math.log(2.0)) / (2.0 * math.pi * q_hz * ts)
    m = max(1, math.ceil(4.0 * sigma))
    if m > 64:
        return None
    k = np.arange(m + 1)
    taps = np.exp(-0.5 * (k / sigma) ** 2)
    taps /= taps[0] + 2.0 * taps[1:].sum()
    return taps[0] + 2.0 * np.cos(np.outer(w, k[1:])) @ taps[1:]


class _LearningModel:
    """The learning loops' closed loops ``G`` on the check's frequency grid (from Rust,
    ``Config.reference_to_position_response``), for scanning many learning settings;
    the chosen one is checked again by ``Config.learning_convergence``."""

    def __init__(self, cfgs: List[Config], loops: List[Tuple[str, bool, bool]], ts: float) -> None:
        self.ts = ts
        i = np.arange(1, _LEARNING_GRID + 1)
        self.w = math.pi * i / _LEARNING_GRID
        f = self.w / (2.0 * math.pi * ts)
        self._q: Dict[float, Optional[np.ndarray]] = {}
        self.g = []
        for cfg in cfgs:
            for mode, comp, ff in loops:
                r = cfg.reference_to_position_response(f, mode, comp, ff)
                self.g += [r["rig"], r["small_signal"]]

    def factor(self, gain: float, lead: int, q_hz: float) -> float:
        """The largest ``sup |Q (1 - L e^(jw lead) G)|`` over the loops and plants."""
        if q_hz not in self._q:
            self._q[q_hz] = _q_response(q_hz, self.ts, self.w)
        q = self._q[q_hz]
        if q is None:
            return math.inf
        rot = np.exp(1j * self.w * lead)
        return float(max(np.max(np.abs(q) * np.abs(1.0 - gain * rot * g)) for g in self.g))


def design_learning_by_analysis(
    cfgs: List[Config], loops: List[Tuple[str, bool, bool]], stack: Stack
) -> List[Tuple[float, int, float, float]]:
    """For each learning gain and lead, the highest Q-filter cut-off whose convergence
    factor stays within :data:`LEARNING_FACTOR_MAX` (a descending scan in factors of
    10^(1/8) from 0.25 Nyquist, then a log bisection): ``[(gain, lead, q_hz, factor)]``,
    the highest cut-off first, each factor confirmed by ``Config.learning_convergence``."""
    ts = stack.sample_time_s
    model = _LearningModel(cfgs, loops, ts)
    q_lo = 0.0084 / ts * 1.001  # the Q-filter's 64 taps a side
    q_hi = _LEARNING_Q_TOP * stack.nyquist_hz
    ratio = 10.0 ** (1.0 / 8.0)
    out = []
    for g in LEARNING_GAINS:
        for lead in range(LEARNING_LEAD_MAX + 1):

            def ok(q: float, g: float = g, lead: int = lead) -> bool:
                return model.factor(g, lead, q) <= LEARNING_FACTOR_MAX

            q = q_hi
            while q >= q_lo and not ok(q):
                q /= ratio
            if q < q_lo:
                continue
            a, b = math.log(q), math.log(min(q * ratio, q_hi))
            for _ in range(3 if b > a else 0):
                m = 0.5 * (a + b)
                if ok(math.exp(m)):
                    a = m
                else:
                    b = m
            q = float(f"{math.exp(a) * 0.999:.3g}")
            out.append((g, lead, q, model.factor(g, lead, q)))
    out.sort(key=lambda c: (-c[2], -c[0], c[1]))
    return out


def _learning_values(stack: Stack, gain: float, lead: int, q_hz: float) -> Dict[str, Value]:
    return {
        "learning.gain": float(gain),
        "learning.lead_periods": int(lead),
        "learning.q_cutoff_hz": float(q_hz),
        "learning.error_window_m": ERROR_WINDOW_FRACTION * _position_scale_m(stack),
    }


def _learning_start(
    cfgs: List[Config], loops: List[Tuple[str, bool, bool]], stack: Stack
) -> Optional[Tuple[Tuple[float, int, float], float]]:
    """The learning's start from the analysis (:func:`design_learning_by_analysis`): the
    middle gain of :data:`LEARNING_GAINS` at its lead with the highest Q cut-off, at half
    that cut-off (the highest learns the sensor noise too), confirmed by the Rust check;
    ``((gain, lead, q_hz), factor)``, None where no setting keeps the margin."""
    candidates = design_learning_by_analysis(cfgs, loops, stack)
    q_max: Dict[Tuple[float, int], float] = {(g, lead): q for g, lead, q, _ in candidates}
    if not q_max:
        return None
    gains = sorted({g for g, _ in q_max})
    g0 = min(gains, key=lambda g: abs(g - LEARNING_GAINS[len(LEARNING_GAINS) // 2]))
    lead0 = max((lead for g, lead in q_max if g == g0), key=lambda lead: (q_max[(g0, lead)], -lead))
    q_lo = _learning_q_min(stack)
    start = (g0, lead0, float(f"{max(q_max[(g0, lead0)] / 2.0, q_lo * 1.01):.3g}"))
    while start[2] > q_lo:
        factor = learning_factor(cfgs, loops, *start)  # the Rust check
        if factor <= LEARNING_FACTOR_MAX:
            return start, factor
        start = (g0, lead0, float(f"{start[2] / 1.25:.3g}"))
    return None


def _learning_q_min(stack: Stack) -> float:
    """The lowest Q cut-off the kernel's filter holds (64 taps a side)."""
    return 0.0084 / stack.sample_time_s * 1.001


def learning_laws(controller: Mapping[str, Value]) -> List[Dict[str, float]]:
    """The candidate position laws while learning (``[learning.controller]``) in stage 1:
    the tuned ``[controller]`` law with its manifold slope ``C`` divided by each factor of
    :data:`LEARNING_LAW_SLOWDOWN` (a lower integral gain ``K_u C D`` and proportional gain
    ``K_u (C + D)``: the learned table carries the repeating error, the feedback need only
    hold what does not repeat, and a slower law passes less sensor noise to the stack)."""
    c, d, k_u = (float(controller[f"controller.{k}"]) for k in ("c", "d", "k_u"))  # type: ignore[arg-type]
    return [
        {"learning.controller.c": c / s, "learning.controller.d": d, "learning.controller.k_u": k_u}
        for s in LEARNING_LAW_SLOWDOWN
    ]


def _learning_moves(best: Mapping[str, Value], step: float) -> List[Dict[str, Value]]:
    """The learning search's moves from ``best``: the Q cut-off x/÷ 1.25, the lead +-1, the
    neighbouring gains of :data:`LEARNING_GAINS`, and (with a law while learning) each of its
    gains x/÷ ``step`` and the trades of its ``K_u`` against ``C`` or ``D`` at a constant ``K_u C D``."""
    g, lead, q = float(best["learning.gain"]), int(best["learning.lead_periods"]), float(best["learning.q_cutoff_hz"])  # type: ignore[arg-type]
    moves: List[Dict[str, Value]] = [
        {"learning.q_cutoff_hz": float(f"{q * 1.25:.3g}")},
        {"learning.q_cutoff_hz": float(f"{q / 1.25:.3g}")},
        {"learning.lead_periods": lead + 1},
    ]
    if lead > 0:
        moves.append({"learning.lead_periods": lead - 1})
    k = min(range(len(LEARNING_GAINS)), key=lambda i: abs(LEARNING_GAINS[i] - g))
    moves += [{"learning.gain": LEARNING_GAINS[i]} for i in (k - 1, k + 1) if 0 <= i < len(LEARNING_GAINS)]
    if "learning.controller.k_u" in best:
        for key in LEARNING_LAW_KEYS:
            value = float(best[key])  # type: ignore[arg-type]
            moves += [{key: value * step}, {key: value / step}]
        k_u = float(best["learning.controller.k_u"])  # type: ignore[arg-type]
        for other in ("learning.controller.c", "learning.controller.d"):
            o = float(best[other])  # type: ignore[arg-type]
            moves += [{"learning.controller.k_u": k_u * f, other: o / f} for f in (step, 1.0 / step)]
    return moves


def design_learning(
    texts: Tuple[str, str],
    ev: _Evaluator,
    controller: Mapping[str, Value],
    loops: List[Tuple[str, bool, bool]],
    sim_text: Optional[str],
    scenarios: List[str],
    max_evaluations: int = LEARNING_EVALUATIONS,
    progress: Optional[Progress] = None,
) -> Tuple[Dict[str, Value], float, Dict[str, float], int]:
    """The learned feed-forward ``[learning]`` and, where a learning scenario runs the
    sliding-mode position loop, the position law while learning ``[learning.controller]``.

    ``texts``: the tuned design on the nominal plant and on the configuration's own
    ``[plant]`` (without the learning scenarios); ``controller``: the tuned ``[controller]``.

    1. Analysis: each law of :func:`learning_laws` whose loops (``analysis.LEARNING_LOOPS``,
       nominal and small-signal plant) keep the pole radius of ``ev`` and whose position
       loops (:data:`LEARNING_LAW_MODULUS_LOOPS`) keep its modulus margin, and which the
       configuration's own ``[plant]`` accepts; for each, the learning's start
       (:func:`_learning_start`: convergence factor within :data:`LEARNING_FACTOR_MAX`).
       Without simulation: the slowest such law.
    2. With ``sim_text`` and learning ``scenarios``: each law at its start in simulation (full
       length, :data:`LEARNING_SEEDS` noise seeds), then :func:`coordinate_search` from the best
       (:func:`_learning_moves`, the law's steps x/÷ 1.4, 1.15) on the sum over scenarios and
       seeds of ``log(error / error at the start)``, each candidate within the margins above
       (the Rust checks) and fault-free, ``max_evaluations`` simulated sets at most.

    Returns the values, the convergence factor, the scenarios' errors (at their own seed)
    and the simulated sets."""
    stack = ev.stack
    with_law = any(mode == "position" for mode, _, _ in loops)
    q_lo = _learning_q_min(stack)
    placeholder = _learning_values(stack, 1.0, 0, max(0.1 * stack.nyquist_hz, q_lo * 1.01))
    configs: Dict[Tuple[Tuple[str, str], ...], Optional[List[Config]]] = {}

    def configs_of(law: Mapping[str, Value]) -> Optional[List[Config]]:
        """The design and the checked configuration with the law (None: refused or out of the margins)."""
        key = _point(law)
        if key not in configs:
            try:
                cfgs = [Config.from_toml(set_values(t, {**placeholder, **law})) for t in texts]
            except ConfigError:
                cfgs = None
            margins = (LEARNING_LAW_LOOPS, LEARNING_LAW_MODULUS_LOOPS)
            if cfgs is not None and law and not ev.meets(cfgs[0].analysis(), *margins):
                cfgs = None
            configs[key] = cfgs
        return configs[key]

    def law_of(point: Mapping[str, Value]) -> Dict[str, Value]:
        return {k: v for k, v in point.items() if k.startswith("learning.controller.")}

    def setting(point: Mapping[str, Value]) -> Tuple[float, int, float]:
        return (
            float(point["learning.gain"]),  # type: ignore[arg-type]
            int(point["learning.lead_periods"]),  # type: ignore[arg-type]
            float(point["learning.q_cutoff_hz"]),  # type: ignore[arg-type]
        )

    def factor_of(point: Mapping[str, Value]) -> float:
        cfgs = configs_of(law_of(point))
        g, lead, q = setting(point)
        if cfgs is None or not (q >= q_lo and 0 <= lead <= LEARNING_LEAD_MAX):
            return math.inf
        return learning_factor(cfgs, loops, g, lead, q)

    starts: List[Tuple[Dict[str, Value], float]] = []
    for law in learning_laws(controller) if with_law else [{}]:
        cfgs = configs_of(law)
        found = _learning_start(cfgs, loops, stack) if cfgs is not None else None
        if found is not None:
            (g, lead, q), factor = found
            starts.append(({**law, **_learning_values(stack, g, lead, q)}, factor))
    if not starts:
        raise TuneError(
            f"no learning gain, lead and Q-filter cut-off keep the learned feed-forward's convergence factor "
            f"within {LEARNING_FACTOR_MAX:g} on the nominal model"
        )
    if progress and with_law:
        progress(f"  laws while learning within the margins: {len(starts)} of {len(LEARNING_LAW_SLOWDOWN)}")
    if sim_text is None or not scenarios:
        best, factor = starts[-1]
        return best, factor, {}, 0
    seed0 = {n: int(tomllib.loads(sim_text)["scenario"][n].get("seed", 1)) for n in scenarios}
    runs = [(n, seed0[n] + j) for n in scenarios for j in range(LEARNING_SEEDS)]

    def one(cfg: Config, run: Tuple[str, int]) -> float:
        name, seed = run
        try:
            r = simulate(cfg, name, seed=seed)
        except SimulationError:
            return math.inf
        err = scenario_error(cfg, name, r)
        return err if r["first_fault"] is None and math.isfinite(err) else math.inf

    def submit(point: Mapping[str, Value]) -> Optional[List[Any]]:
        try:  # one configuration for every run of the point: the seed is the run's, not the text's
            cfg = Config.from_toml(set_values(sim_text, point))  # type: ignore[arg-type]
        except ConfigError:
            return None
        return [_pool().submit(one, cfg, run) for run in runs]  # simulate releases the GIL

    ahead = _Ahead(submit, _cancel_futures)

    def simulate_point(point: Mapping[str, Value]) -> Optional[Dict[Tuple[str, int], float]]:
        futures = ahead.take(point)
        if futures is None:
            return None
        errors = dict(zip(runs, (f.result() for f in futures)))
        return errors if all(math.isfinite(e) for e in errors.values()) else None

    base: Dict[Tuple[str, int], float] = {}

    def scored(point: Mapping[str, Value]) -> Tuple[float, Any]:
        errors = simulate_point(point)
        if errors is None:
            return math.inf, None
        return float(sum(math.log(max(e, 1e-300) / base[r]) for r, e in errors.items())), errors

    for p, _ in starts:  # all queued at once
        ahead.start(p)
    first = [(p, f, simulate_point(p)) for p, f in starts]
    ok = [(p, e) for p, _, e in first if e is not None]
    if not ok:
        raise TuneError("the learned feed-forward from the analysis faults in its scenarios")
    base.update({r: max(e, 1e-300) for r, e in ok[0][1].items()})
    start, start_errors = min(ok, key=lambda pe: sum(math.log(e / base[r]) for r, e in pe[1].items()))
    start_cost = float(sum(math.log(max(e, 1e-300) / base[r]) for r, e in start_errors.items()))
    within = lambda point: factor_of(point) <= LEARNING_FACTOR_MAX  # noqa: E731
    budget, label = (max_evaluations, len(starts)), ("learning errors, runs", len(runs))
    best, errors, _, n = coordinate_search(
        start,
        (start_cost, start_errors),
        (2.0, 1.4, 1.15),
        _learning_moves,
        within,
        scored,
        budget,
        progress,
        label,
        ahead,
    )
    own = {name: errors[(name, seed0[name])] for name in scenarios}
    return best, factor_of(best), own, n


# --- the public entry points ---------------------------------------------------


@dataclass
class TuneReport:
    """What :func:`tune_toml` did and measured."""

    margins: Margins
    #: The largest pole modulus allowed (``Margins.pole_radius`` for this stack).
    pole_radius: float
    #: The tuned keys and values.
    values: Dict[str, float]
    #: The loop analysis of the result on the nominal plant.
    analysis: Dict[str, Dict[str, Any]]
    #: Scenario errors after stage 1 (analysis only) and after stage 2, on the shortened runs.
    stage1_errors: Dict[str, float] = field(default_factory=dict)
    stage2_errors: Dict[str, float] = field(default_factory=dict)
    analyses: int = 0
    #: The keys and values after stage 1 (analysis only).
    stage1_values: Dict[str, float] = field(default_factory=dict)
    #: First fault of each scenario of the result at full length (none expected).
    faults: Dict[str, str] = field(default_factory=dict)
    simulations: int = 0
    #: The PID baseline's errors (its scenarios, shortened) after its stage 1 and stage 2.
    pid_stage1_errors: Dict[str, float] = field(default_factory=dict)
    pid_stage2_errors: Dict[str, float] = field(default_factory=dict)
    #: The learned feed-forward's largest convergence factor, and its scenarios' errors (full length).
    learning_factor: Optional[float] = None
    learning_errors: Dict[str, float] = field(default_factory=dict)
    #: Whether the stiffened observer ``[observer_model]`` is in the result, and why.
    observer_model: str = ""
    #: How the position law was balanced between the compensated and uncompensated closed loops.
    position_balance: str = ""
    #: The compensation lead after the search: kept, or moved to the analysed lag (:func:`_lead_at_lag`).
    compensation_lead: str = ""
    #: The simulator's sub-steps per control period on the stage-1 design's scenario set (the
    #: simulated work the budgets are scaled by; None without simulation).
    substeps_per_period: Optional[float] = None

    def summary(self) -> str:
        """A few lines for the terminal."""
        m = self.margins
        lines = [
            f"margins: modulus >= {m.modulus_margin:g} (phase >= {m.phase_margin_deg:.1f} deg, gain >= "
            f"{m.gain_margin:.2f}), every closed-loop pole |z| <= {self.pole_radius:.4f} "
            f"(slowest loop mode {m.slowest_time_constant_s:g} s)",
            f"{'loop':<36} {'spectral radius':>15} {'modulus margin':>15}",
        ]
        for name, r in self.analysis.items():
            lines.append(f"{name:<36} {r['spectral_radius']:>15.4f} {r['modulus_margin']:>15.4f}")
        if self.stage2_errors:
            lines.append(f"{'scenario (shortened runs)':<36} {'analysis only':>15} {'tuned':>15}")
            for name, e in self.stage2_errors.items():
                lines.append(f"{name:<36} {self.stage1_errors[name]:>15.4g} {e:>15.4g}")
        for name, e in self.pid_stage2_errors.items():
            lines.append(f"{name + ' (PID)':<36} {self.pid_stage1_errors[name]:>15.4g} {e:>15.4g}")
        if self.learning_factor is not None:
            lines.append(
                f"learning: gain {self.values.get('learning.gain', math.nan):g}, lead "
                f"{self.values.get('learning.lead_periods', math.nan):g} periods, Q "
                f"{self.values.get('learning.q_cutoff_hz', math.nan):g} Hz, convergence factor "
                f"{self.learning_factor:.3f} (<= {LEARNING_FACTOR_MAX:g})"
                + (
                    f"; law while learning C {self.values['learning.controller.c']:.4g}, D "
                    f"{self.values['learning.controller.d']:.4g}, K_u {self.values['learning.controller.k_u']:.4g}"
                    if "learning.controller.c" in self.values
                    else ""
                )
                + "".join(f"; {n} {e:.4g}" for n, e in self.learning_errors.items())
            )
        if self.observer_model:
            lines.append(f"stiffened observer [observer_model]: {self.observer_model}")
        if self.position_balance:
            lines.append(f"position law balanced: {self.position_balance}")
        lines.append(f"{self.analyses} analyses, {self.simulations} simulated scenario sets")
        if self.faults:
            lines.append("FAULTS at full length: " + "; ".join(f"{n}: {f}" for n, f in self.faults.items()))
        return "\n".join(lines)


#: Factors on ``Margins.slowest_time_constant_s`` tried in turn when the stack
#: admits no design within it (a mode near the Nyquist frequency, whose
#: small-signal coupled loops cannot be as fast).
RELAXATION = (1.0, 3.0, 10.0)
#: Scenarios the search leaves out (they are still run at full length at the end).
NOT_SEARCHED = (identification.SCENARIO,)
#: Tuned runs simulate each scenario up to this long after its metric start (s).
SEARCH_WINDOW_S = 0.4
#: Extra weight on a scenario's error above its stage-1 value: the search trades
#: one scenario against the others only reluctantly.
WORSENING_WEIGHT = 3.0
#: Stage 2's budget in simulated control periods (all scenario sets together):
#: about 200 sets at 10 kHz, 40 at 50 kHz (this sets the time, see docs/tuning.md).
SIMULATED_PERIODS = 6_000_000
#: Bounds on the number of simulated scenario sets from that budget.
EVALUATIONS_MIN, EVALUATIONS_MAX = 10, 200
#: The simulator's work per control period the budgets in periods are stated for, in
#: sub-steps (``simulate``'s ``substeps`` over the periods run; the reference rig takes
#: 14.6, 19.4 before the simulator's embedded error estimate got its own bound). Where the
#: stage-1 design's scenario set takes more per period (a mode far above the Nyquist
#: frequency: 83.5 for a 40 kHz mode at 10 kHz), every budget of the simulations (stage 2,
#: the PID's and the learning's searches) shrinks in proportion, so that the simulated work,
#: and with it the time, stays bounded for any stack.
SUBSTEPS_PER_PERIOD_BUDGETED = 24
#: Stage 2's budget in sub-steps: :data:`SIMULATED_PERIODS` at that work per period.
SIMULATED_SUBSTEPS = SIMULATED_PERIODS * SUBSTEPS_PER_PERIOD_BUDGETED
#: The fewest runs a budget in sub-steps leaves the PID's and the learning's searches.
WORK_EVALUATIONS_MIN = 4


def substeps_per_period(cfg: Config, results: Mapping[str, ScenarioResult], work: bool = False) -> float:
    """The simulator's sub-steps per control period over a scenario set's runs (deterministic:
    the simulation is): the configured scheme's (the first of :data:`SEARCH_SCHEMES`' where it is
    not one of them, as the default ``exponential``: the budgets are counted in Runge-Kutta
    sub-steps), or with ``work`` those of every run behind the results (stage 2 runs each of
    :data:`SEARCH_SCHEMES`)."""
    periods = sum(int(cfg.scenario_info(n)["periods"]) for n in results)
    return sum(r.work if work else r.substeps for r in results.values()) / max(periods, 1)


def work_evaluations(
    evaluations: int, substeps: float, periods: float, per_period: Optional[float], least: int = WORK_EVALUATIONS_MIN
) -> int:
    """``evaluations`` cut to what a budget of ``substeps`` sub-steps pays for when each
    evaluation simulates ``periods`` control periods at ``per_period`` sub-steps each (at
    least ``least``; unchanged where the work per period is unknown)."""
    if per_period is None or periods <= 0.0:
        return evaluations
    return int(min(evaluations, max(least, substeps // (periods * per_period))))


def _periods(data: Mapping[str, Any], names: Sequence[str]) -> float:
    """Control periods of the scenarios ``names`` of a parsed configuration."""
    ts = float(data["loop"]["sample_time_s"])
    return sum(float(data["scenario"][name]["duration_s"]) / ts for name in names)


def default_evaluations(text: str) -> int:
    """Stage 2's number of simulated scenario sets for a configuration: the
    period budget over the periods of one shortened set, within the bounds."""
    data = tomllib.loads(text)
    ts = float(data["loop"]["sample_time_s"])
    periods = 0.0
    for name, sc in data.get("scenario", {}).items():
        if name in NOT_SEARCHED:
            continue
        start = float(sc.get("metric_from_s", 0.0))
        periods += min(float(sc["duration_s"]), start + SEARCH_WINDOW_S) / ts
    if periods <= 0.0:
        return EVALUATIONS_MIN
    return int(min(EVALUATIONS_MAX, max(EVALUATIONS_MIN, SIMULATED_PERIODS // periods)))


#: Tables whose values come from the reference rig's hand tuning (docs/gains.md): the tuner
#: drops the configuration's own and designs them anew for the stack (the PID and the learned
#: feed-forward where the configuration uses them, the stiffened observer where it gains).
BASELINE_TABLES = ("pid", "pid.notch_1", "pid.notch_2", "learning", "learning.controller", "observer_model")


def without_baselines(text: str) -> str:
    """``text`` without the PID baseline, the learned feed-forward and the stiffened observer
    (``BASELINE_TABLES``) and without the scenarios that use them (mode ``position_pid``, ``learning_cycles``):
    their gains come from the reference rig (docs/gains.md) and are refused on another stack; the
    tuner designs them anew."""
    data = tomllib.loads(text)
    drop = set(BASELINE_TABLES)
    for name, sc in data.get("scenario", {}).items():
        if sc.get("mode") == "position_pid" or sc.get("learning_cycles", 0):
            drop.add(f"scenario.{name}")
    out, keep = [], True
    for line in text.splitlines(keepends=True):
        m = re.match(r"\s*\[\s*([A-Za-z0-9_.\"]+)\s*\]", line)
        if m and not line.lstrip().startswith("[["):
            keep = m.group(1).replace('"', "") not in drop
        if keep:
            out.append(line)
    return "".join(out)


def tune_toml(
    text: str,
    margins: Optional[Margins] = None,
    simulation: bool = True,
    max_evaluations: Optional[int] = None,
    progress: Optional[Progress] = None,
) -> Tuple[str, TuneReport]:
    """Tunes the configuration ``text`` (which may be rejected as it is, e.g. for
    unstable gains); returns the tuned TOML text and the report.

    Raises :class:`TuneError` when no design within the margins exists, or
    ``ConfigError`` when the configuration is invalid for a reason other than its
    gains and filters."""
    try:
        return _tune_toml(text, margins, simulation, max_evaluations, progress)
    except BaseException:
        _drop_pool()  # an error or Ctrl-C: the runs queued and not begun are not run
        raise


def _tune_toml(
    text: str,
    margins: Optional[Margins],
    simulation: bool,
    max_evaluations: Optional[int],
    progress: Optional[Progress],
) -> Tuple[str, TuneReport]:
    margins = margins if margins is not None else Margins()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}") from None
    original, original_data = text, data
    want_pid = "pid" in data or bool(pid_scenarios(data))
    want_learning = "learning" in data or bool(learning_scenarios(data))
    text = without_baselines(text)
    data = tomllib.loads(text)
    try:
        stack = Stack.of(data)
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"missing or invalid key needed for tuning: {e}") from None
    try:
        Config.from_toml(text)
    except ConfigError as e:
        # Unstable gains are what tuning is for; anything else is the user's to fix.
        if "is unstable with these gains" not in str(e):
            raise
    if progress:
        progress(
            f"stage 1: loop analysis on the nominal model (first mode {stack.first_mode_hz:.0f} Hz, "
            f"sampled at {1.0 / stack.sample_time_s:.0f} Hz)"
        )
    design_text = _design_text(text, data)
    # The pole-radius bound relaxes (3 tau, 10 tau) only where the stack allows no
    # design within it; the report and the output state the bound met.
    for i, factor in enumerate(RELAXATION):
        tau = margins.slowest_time_constant_s * factor
        trial_margins = Margins(margins.modulus_margin, tau)
        ev = _Evaluator(design_text, stack, trial_margins, [text])
        try:
            values = design_by_analysis(ev, progress)
            break
        except TuneError:
            if i + 1 == len(RELAXATION):
                raise
            if progress:
                progress(
                    f"  no design with every loop mode faster than {tau:g} s; relaxing the bound to "
                    f"{margins.slowest_time_constant_s * RELAXATION[i + 1]:g} s"
                )
    margins = trial_margins
    report = TuneReport(margins, ev.radius, {}, {})
    if simulation and data.get("scenario"):
        values = _stage_2(ev, values, text, data, max_evaluations, report, progress)
    else:
        report.stage1_values = {k: float(x) for k, x in values.items()}  # type: ignore[arg-type]
        report.observer_model = "left out: without simulation its gain is not measured"
    if progress:
        progress(f"stiffened observer [observer_model]: {report.observer_model}")
    baselines: Dict[str, Value] = {}
    if want_pid or want_learning:
        baselines = _tune_baselines(
            original,
            original_data,
            text,
            design_text,
            values,
            ev,
            report,
            want_pid,
            want_learning,
            simulation,
            max_evaluations if max_evaluations is not None else EVALUATIONS_MAX,
            max_evaluations is None,
            progress,
        )
    note = "piezo tune"
    full = without_tables(original, ("pid.notch_1", "pid.notch_2")) if want_pid else original
    full = without_tables(full, ("observer_model",))  # designed again where it is kept
    tuned = set_values(full, {**values, **baselines}, note=note)
    header = (
        f"# Gains and filters marked `{note}` were chosen by `piezo tune` from [nominal], the amplifier and\n"
        f"# the sample time: modulus margin >= {margins.modulus_margin:g}, every closed-loop pole "
        f"|z| <= {ev.radius:.4f} (slowest loop mode {margins.slowest_time_constant_s:g} s; docs/tuning.md).\n"
    )
    tuned = header + tuned
    cfg = Config.from_toml(tuned)  # the result must pass check-config
    report.values = {k: float(v) for k, v in {**values, **baselines}.items()}  # type: ignore[arg-type]
    # The analysis of the result: the PID's loops and the law while learning's with the rest.
    report.analysis = Config.from_toml(set_values(ev.text, {**values, **baselines})).analysis()
    report.analyses += ev.analyses
    if simulation:
        report.faults = {n: r.fault for n, r in run_scenarios(cfg).items() if r.fault is not None}
    return tuned, report


#: The share of stage 2's budget spent on the nominal structure before the stiffened
#: observer is added; the rest searches on from the better of the two.
NOMINAL_SHARE = 0.5


def _stage_2(
    ev: _Evaluator,
    values: Dict[str, Value],
    text: str,
    data: Mapping[str, Any],
    max_evaluations: Optional[int],
    report: "TuneReport",
    progress: Optional[Progress],
) -> Dict[str, Value]:
    """Stage 2 (:func:`design_by_simulation`): the nominal structure from its stage-1 design
    (:data:`NOMINAL_SHARE` of the budget), then, where the analysis admits one, the stiffened
    observer added to that result (:func:`design_stiffened`); both are simulated and the rest
    of the budget searches on from the better one on the held-out draws (:func:`held_out_costs`;
    with the stiffened observer, over its keys too). The nominal structure's search also goes on
    to the whole budget; the stiffened observer is kept only where its search ends at a lower
    weighted cost on the held-out draws (relative to the stage-1 design there) than that. Then
    the position law is balanced between the compensated and the uncompensated closed loops
    (:func:`balance_position_law`)."""
    budget = max_evaluations if max_evaluations is not None else default_evaluations(text)
    report.stage1_values = {k: float(x) for k, x in values.items()}  # type: ignore[arg-type]
    sim_text = _shortened(text, data, SEARCH_WINDOW_S)
    # The candidates are checked on the text they are simulated with (the scenarios shortened,
    # the same [plant]): one configuration for the check and the runs.
    checked = ev.check_texts
    ev.check_texts = [sim_text if t == text else t for t in checked]
    # The simulated work per period, from the stage-1 design's set (remembered: the search
    # starts from it): where it exceeds SUBSTEPS_PER_PERIOD_BUDGETED, fewer sets.
    first_set, cfg = _simulate_set(ev, sim_text, values), ev.config(sim_text, values)
    if first_set and cfg is not None:
        report.substeps_per_period = substeps_per_period(cfg, first_set)
        if max_evaluations is None:
            periods = sum(int(cfg.scenario_info(n)["periods"]) for n in first_set)
            per_set = substeps_per_period(cfg, first_set, work=True)  # every scheme's runs
            budget = work_evaluations(budget, SIMULATED_SUBSTEPS, periods, per_set, least=EVALUATIONS_MIN)
    if progress:
        searched = [n for n in data["scenario"] if n not in NOT_SEARCHED]
        per = f", {report.substeps_per_period:.1f} simulator sub-steps a period" if report.substeps_per_period else ""
        progress(f"stage 2: simulation of {len(searched)} scenarios (up to {budget} runs{per})")
    first_part = max(1, int(round(NOMINAL_SHARE * budget)))
    stage1 = values
    # The search starts from the stage-1 design and from it with the compensation lead switched
    # (one sample time): a discrete choice the single moves reach only from where the search is.
    starts1 = _with_lead_variants(ev, [stage1])
    nominal, first, half, n, _ = design_by_simulation(ev, starts1, sim_text, first_part, progress)
    own = _simulate_set(ev, sim_text, stage1)  # remembered: the stage-1 design's errors are the base
    if own is not None and all(r.fault is None and math.isfinite(r.error) for r in own.values()):
        first = own
    report.stage1_errors = {k: r.error for k, r in first.items()}
    stiffened = _with_lead_variants(ev, design_stiffened(ev, nominal, progress))
    rest = max(len(stiffened) + 1, budget - n)
    values, last = nominal, half
    terms = max(len(first), 1)
    ratio = lambda cost: _cost_ratio(cost, terms)  # noqa: E731
    # Half way: the nominal structure's result against the stiffened designs added to it, on the
    # held-out draws (the nominal result is biased low on the searched ones); the search goes on
    # with the stiffened observer from the best of them where one is better there.
    held = held_out_costs(ev, sim_text, stage1, [nominal] + stiffened) if stiffened else []
    pick = min(range(len(held)), key=lambda i: (held[i], i)) if held else 0
    if pick > 0:
        values, _, last, _, _ = design_by_simulation(
            ev, [nominal] + stiffened, sim_text, rest, progress, start_index=pick
        )
    # The nominal structure's own search with the whole budget (its first part is the search
    # above, remembered, so only the rest is simulated): where the search with the stiffened
    # observer went on, it must also end better than this on the held-out draws (relative to the
    # stage-1 design there); otherwise the nominal one is kept.
    if progress:
        progress("  the nominal structure searched on to the whole budget")
    alone, _, alone_last, _, _ = design_by_simulation(ev, starts1, sim_text, n + rest, progress)
    report.simulations = len(ev.results)  # the distinct scenario sets simulated
    dropped = ""
    if "observer_model.k_u" in values:
        with_model, without = held_out_costs(ev, sim_text, stage1, [values, alone])
        if without < with_model:
            dropped = (
                f"left out: the nominal structure searched on to the same budget ends lower on held-out noise "
                f"draws (weighted errors {ratio(without)} of the stage-1 design's against {ratio(with_model)} "
                "with it)"
            )
            values, last = alone, alone_last
    else:
        values, last = alone, alone_last
    values, last, report.compensation_lead = _lead_at_lag(ev, values, last, stage1, sim_text)
    report.simulations = len(ev.results)
    if progress:
        progress(f"  compensation lead: {report.compensation_lead}")
    report.stage2_errors = {k: r.error for k, r in last.items()}
    compensated, uncompensated = position_scenarios(data)
    if compensated and uncompensated and budget < BALANCE_MIN_EVALUATIONS:
        report.position_balance = (
            f"left out: stage 2's budget of {budget} sets is under {BALANCE_MIN_EVALUATIONS} (a short search "
            "stops short of the trade it balances)"
        )
    elif compensated and uncompensated:
        values, balanced, k, summary = balance_position_law(ev, values, sim_text, compensated, uncompensated, text)
        report.stage2_errors.update(balanced)
        report.simulations += k
        report.position_balance = summary
        if progress:
            progress(f"  position law balanced: {summary}")
    else:
        report.position_balance = "not needed: no pair of compensated and uncompensated position scenarios"
    if dropped:
        report.observer_model = dropped
    elif not stiffened:
        report.observer_model = "left out: no stiffened observer keeps its loops within the margins"
    else:
        kept = "observer_model.k_u" in values
        report.observer_model = (
            f"{'kept' if kept else 'left out (no gain)'}: added to the nominal structure after "
            f"{n} simulated sets, weighted errors on held-out noise draws {ratio(min(held[1:]))} of the "
            f"stage-1 design's (the best of {len(stiffened)} designs) against {ratio(held[0])} without it"
        )
    ev.check_texts = checked
    return values


def _lead_at_lag(
    ev: _Evaluator,
    values: Dict[str, Value],
    last: Dict[str, ScenarioResult],
    reference: Mapping[str, Value],
    sim_text: str,
) -> Tuple[Dict[str, Value], Dict[str, ScenarioResult], str]:
    """Stage 2's result ``values`` (its set's results ``last``) with the compensation lead at the
    design's analysed lag (:func:`compensation_lag_s`, :meth:`_Evaluator.lag`), kept where that
    keeps the margins, does not fault on the searched draws and lowers the weighted cost on the
    held-out draws (:func:`held_out_costs`, relative to the ``reference`` design, the stage-1 one)
    by more than 1e-3 (a few more simulated sets; none where the lead is within 0.5 % of the lag
    or the design has the stiffened observer). The search's budget may end before its
    last step size, where the lead's moves include the lag (:data:`LAG_MOVE_STEP`): this tries it
    once on the result. Returns the values, their results and what was done."""
    lag = ev.lag(values)
    lead = float(values.get("filter.compensation_lead_s", 0.0))  # type: ignore[arg-type]
    if lag is None:
        return values, last, "as searched (no analysed lag: the stiffened observer, or none)"
    if abs(lag - lead) <= 0.005 * lag:
        return values, last, f"{lead:.4g} s, at the analysed lag {lag:.4g} s"
    trial = {**values, "filter.compensation_lead_s": float(f"{lag:.4g}")}
    if not ev.feasible(trial):
        return values, last, f"{lead:.4g} s as searched (the analysed lag {lag:.4g} s breaks a margin)"
    res = _simulate_set(ev, sim_text, trial)
    was, now = held_out_costs(ev, sim_text, reference, [values, trial])
    terms = max(len(last), 1)
    ratio = f"weighted errors on held-out noise draws {_cost_ratio(now, terms)} against {_cost_ratio(was, terms)}"
    faults = res is None or any(r.fault is not None or not math.isfinite(r.error) for r in res.values())
    if not faults and now < was - 1e-3:
        return trial, res, f"{lag:.4g} s, the analysed lag (the search's {lead:.4g} s): {ratio}"
    return values, last, f"{lead:.4g} s as searched (at the analysed lag {lag:.4g} s: {ratio})"


def _with_lead_variants(ev: _Evaluator, designs: Sequence[Dict[str, Value]]) -> List[Dict[str, Value]]:
    """Each design followed by the same with the compensation lead switched (0 to one sample
    time, or to 0), where that keeps the margins."""
    out: List[Dict[str, Value]] = []
    for d in designs:
        out.append(d)
        lead = float(d.get("filter.compensation_lead_s", 0.0))  # type: ignore[arg-type]
        v = {**d, "filter.compensation_lead_s": ev.stack.sample_time_s if lead <= 0.0 else 0.0}
        if ev.feasible(v):
            out.append(v)
    return out


def position_scenarios(data: Mapping[str, Any]) -> Tuple[List[str], List[str]]:
    """The searched closed-loop position scenarios (mode ``position``, not learning) of a parsed
    configuration: those with the compensation (e3-type) and those without (e4-type)."""
    out: Tuple[List[str], List[str]] = ([], [])
    for name, sc in data.get("scenario", {}).items():
        if name in NOT_SEARCHED or sc.get("mode") != "position" or int(sc.get("learning_cycles", 0)) > 0:
            continue
        out[0 if sc.get("compensation", False) else 1].append(name)
    return out


#: The balance of the position law after stage 2 (:func:`balance_position_law`). Its shapes: the
#: stage-2 law's ``C`` times each of ``BALANCE_SHAPE_FACTORS`` and its ``D`` times each of them
#: (``K_u`` over both: the same integral gain ``K_u C D``, another proportional gain ``K_u (C + D)``
#: and second-difference gain ``K_u``) ...
BALANCE_SHAPE_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0)
#: ... at each, the largest integral gain within the margins (``K_u`` scaled by the scan and
#: bisection of stage 1 between these factors) and ``BALANCE_GAIN_STEPS`` steps of
#: ``BALANCE_GAIN_STEP`` below it ...
BALANCE_GAIN_RANGE = (0.2, 3.0)
BALANCE_GAIN_STEP = 1.05
BALANCE_GAIN_STEPS = 4
#: ... each with the position-mode Q-filter's cut-off times ``BALANCE_Q_STEP ** i`` for
#: ``i`` in ``BALANCE_Q_RANGE`` (a higher position gain couples more with the compensation,
#: which a lower cut-off separates), the one that gives the compensated scenarios the lowest error.
BALANCE_Q_STEP = 1.25
BALANCE_Q_RANGE = range(1, -4, -1)
#: Candidates whose product of the two groups' errors (shortened runs) is within this fraction
#: of the lowest are the finalists, run again at full length: the shortened runs' errors differ
#: from the full-length ones by up to about 5 % (the compensated loop's most).
BALANCE_FINALISTS = 0.05
#: Finalists whose full-length product is within this fraction of the lowest are equally good
#: (a change of the simulator within its accuracy moved e3 by 1.5 %): among them the most even split.
BALANCE_TIE = 0.01
#: The balance runs where stage 2's budget is at least this many scenario sets (the default is
#: 200 at 10 kHz; a shorter search, e.g. ``--max-evaluations 4``, stops short of the trade).
BALANCE_MIN_EVALUATIONS = 50


def _geometric_mean(errors: Sequence[float]) -> float:
    return float(math.exp(sum(math.log(max(e, 1e-300)) for e in errors) / len(errors)))


def balance_position_law(
    ev: _Evaluator,
    values: Dict[str, Value],
    sim_text: str,
    compensated: List[str],
    uncompensated: List[str],
    full_text: str,
) -> Tuple[Dict[str, Value], Dict[str, float], int, str]:
    """The position law balanced between the compensated and the uncompensated closed loop,
    after stage 2.

    The position law's integral gain ``K_u C D`` is what the two trade: a higher one rejects
    more of the hysteresis by feedback alone (the uncompensated scenarios, e4-type) but couples
    more with the compensation (the compensated ones, e3-type), which a lower position-mode
    Q-filter cut-off separates again. Stage 2's single moves change one of the two at a time, and
    its sum of log errors is nearly flat along the law's shapes at one integral gain, so where it
    stops depends on the simulator's last digits. The candidates here do not: for each shape
    (``C`` and ``D`` times each of :data:`BALANCE_SHAPE_FACTORS`, ``K_u`` over both) the largest
    integral gain within the margins (:meth:`_Evaluator.feasible`; the scan and bisection of
    stage 1 on ``K_u`` between the factors :data:`BALANCE_GAIN_RANGE`) and
    :data:`BALANCE_GAIN_STEPS` steps of :data:`BALANCE_GAIN_STEP` below it, each with the
    position-mode Q-filter cut-off (``filter.position_compensation_cutoff_hz``, which only the
    compensated loop has) times ``BALANCE_Q_STEP ** i``, ``i`` in ``BALANCE_Q_RANGE``, that
    gives the compensated scenarios the lowest error; every candidate fault-free on the search's
    (shortened) runs. The stage-2 result is a candidate. Each group's error is the geometric
    mean of its scenarios' errors, and a candidate's score the product of the two groups' (the
    search's equal weights in log; it does not depend on how far the candidates reach along the
    trade). The finalists, whose product is within :data:`BALANCE_FINALISTS` of the lowest, run
    again at full length (``full_text``: the scenarios as configured). Chosen: among the
    finalists whose full-length product is within :data:`BALANCE_TIE` of the lowest (equally
    good), the one whose worse group is closest to the best that group reaches among them,
    ``min max_g (error_g / min error_g)`` (ties: the smaller change). Returns the values, the
    chosen candidate's errors (shortened runs), the simulated runs and a summary line."""
    k0, c0, d0 = (float(values[f"controller.{k}"]) for k in ("k_u", "c", "d"))  # type: ignore[arg-type]
    q0 = float(values["filter.position_compensation_cutoff_hz"])  # type: ignore[arg-type]
    runs = 0

    # Every run is started as soon as its configuration is made (the runs on the tuner's threads,
    # the checks and configurations in this one meanwhile) and its result taken in the order the
    # candidates are compared: the same candidates and choice as one run after the other.
    def submit(trial: Mapping[str, Value], names: List[str], text: str = sim_text) -> Optional[_Pending]:
        nonlocal runs
        if ev.config(text, trial) is None:
            return None
        runs += 1
        return submit_with_schemes(ev, text, trial, names)

    def errors(pending: Optional[_Pending]) -> Optional[Dict[str, float]]:
        res = pending.result() if pending is not None else None
        if res is None or any(r.fault is not None or not math.isfinite(r.error) for r in res.values()):
            return None
        return {n: r.error for n, r in res.items()}

    # The laws in turn (change, each feasible position Q-filter's trial and its compensated runs).
    laws: List[Tuple[float, List[Tuple[Dict[str, Value], Optional[_Pending]]]]] = []

    def add(law: Mapping[str, Value], change: float) -> None:
        trials = []
        for i in BALANCE_Q_RANGE:
            trial = {**values, **law}
            if i:
                q = _clip_below_nyquist(ev.stack, q0 * BALANCE_Q_STEP**i)
                trial["filter.position_compensation_cutoff_hz"] = q
            if not ev.feasible(trial):
                continue
            trials.append((trial, submit(trial, compensated)))
        laws.append((change, trials))

    add({}, 0.0)  # the stage-2 result
    lo, hi = BALANCE_GAIN_RANGE
    for fc in BALANCE_SHAPE_FACTORS:
        for fd in BALANCE_SHAPE_FACTORS:
            c, d, k = c0 * fc, d0 * fd, k0 / (fc * fd)

            def law(g: float, c: float = c, d: float = d, k: float = k) -> Dict[str, Value]:
                return {"controller.k_u": k * g, "controller.c": c, "controller.d": d}

            largest = _largest_gain(
                lambda g: any(ev.feasible({**values, **law(g), **q}) for q in _balance_q(ev.stack, q0)), lo, hi, 4
            )
            if largest <= 0.0:
                continue
            for j in range(BALANCE_GAIN_STEPS + 1):
                add(law(largest * BALANCE_GAIN_STEP**-j), abs(math.log(fc)) + abs(math.log(fd)))
    # Each law's best position Q-filter (the compensated scenarios' lowest error), and its
    # uncompensated runs (the uncompensated loop has no position Q-filter).
    bests: List[Tuple[float, Tuple[float, Dict[str, Value], Dict[str, float]], Optional[_Pending]]] = []
    for change, trials in laws:
        best: Optional[Tuple[float, Dict[str, Value], Dict[str, float]]] = None
        for trial, pending in trials:
            e = errors(pending)
            if e is not None and (best is None or _geometric_mean(list(e.values())) < best[0]):
                best = (_geometric_mean(list(e.values())), trial, e)
        if best is not None:
            bests.append((change, best, submit(best[1], uncompensated)))
    # (change key, values, errors, compensated mean, uncompensated mean)
    candidates: List[Tuple[Tuple[float, float], Dict[str, Value], Dict[str, float], float, float]] = []
    for change, best, pending in bests:
        e_u = errors(pending)
        if e_u is not None:
            mean_u = _geometric_mean(list(e_u.values()))
            k, c, d = (float(best[1][f"controller.{x}"]) for x in ("k_u", "c", "d"))  # type: ignore[arg-type]
            moved = (change, abs(math.log(k * c * d / (k0 * c0 * d0))))
            candidates.append((moved, best[1], {**best[2], **e_u}, best[0], mean_u))
    if not candidates:  # cannot happen: the stage-2 result is feasible and fault-free
        return values, {}, runs, "kept the search's law (no candidate)"
    lowest = min(c[3] * c[4] for c in candidates)
    started = [
        (cand, submit(cand[1], compensated, full_text), submit(cand[1], uncompensated, full_text))
        for cand in candidates
        if cand[3] * cand[4] <= lowest * (1.0 + BALANCE_FINALISTS)
    ]
    finalists = []  # (candidate, full-length compensated mean, uncompensated mean)
    for cand, pending_c, pending_u in started:
        full_c, full_u = errors(pending_c), errors(pending_u)
        if full_c is not None and full_u is not None:
            finalists.append((cand, _geometric_mean(list(full_c.values())), _geometric_mean(list(full_u.values()))))
    if not finalists:  # every finalist faults at full length: the search's law, as it was
        return values, {}, runs, "kept the search's law (no finalist runs at full length without a fault)"
    lowest_full = min(f[1] * f[2] for f in finalists)
    tied = [f for f in finalists if f[1] * f[2] <= lowest_full * (1.0 + BALANCE_TIE)]
    best_c = min(f[1] for f in tied)
    best_u = min(f[2] for f in tied)
    cand, f_c, f_u = min(tied, key=lambda f: (max(f[1] / best_c, f[2] / best_u), f[0][0]))
    _, chosen, errs, e_c, e_u = cand
    k, c, d = (float(chosen[k]) for k in ("controller.k_u", "controller.c", "controller.d"))  # type: ignore[arg-type]
    q = float(chosen["filter.position_compensation_cutoff_hz"])  # type: ignore[arg-type]
    e_c0, e_u0 = candidates[0][3], candidates[0][4]
    summary = (
        f"K_u C D x {k * c * d / (k0 * c0 * d0):.3g}, C x {c / c0:g}, D x {d / d0:g}, position Q-filter "
        f"{q:.4g} Hz (was {q0:.4g}): compensated x {e_c / e_c0:.3f}, uncompensated x {e_u / e_u0:.3f} of "
        f"the search's law (shortened runs); {len(finalists)} finalists of {len(candidates)} candidates, "
        f"{len(tied)} within {BALANCE_TIE:.0%} of the lowest product at full length ({f_c:.4g} and {f_u:.4g})"
    )
    return chosen, errs, runs, summary


def _balance_q(stack: Stack, q0: float) -> List[Dict[str, Value]]:
    """The position-mode Q-filter cut-offs the balance tries (:data:`BALANCE_Q_RANGE`)."""
    return [
        {"filter.position_compensation_cutoff_hz": _clip_below_nyquist(stack, q0 * BALANCE_Q_STEP**i) if i else q0}
        for i in BALANCE_Q_RANGE
    ]


def _only_scenarios(text: str, data: Mapping[str, Any], keep: List[str]) -> str:
    """``text`` without the baselines' tables and without every scenario not in ``keep``."""
    drop = set(BASELINE_TABLES) | {f"scenario.{n}" for n in data.get("scenario", {}) if n not in keep}
    return without_tables(text, drop)


def _tune_baselines(
    original: str,
    data: Mapping[str, Any],
    text: str,
    design_text: str,
    values: Dict[str, Value],
    ev: _Evaluator,
    report: "TuneReport",
    want_pid: bool,
    want_learning: bool,
    simulation: bool,
    budget: int,
    scaled: bool,
    progress: Optional[Progress],
) -> Dict[str, Value]:
    """The PID baseline (``[pid]``, one notch at most) and the learned feed-forward
    (``[learning]``) for the tuned sliding-mode design ``values``: the PID's loops
    within the same margins as the sliding-mode loops, the learning's convergence
    factor within :data:`LEARNING_FACTOR_MAX`; then their scenarios in simulation, at most
    ``budget`` runs each and, with ``scaled`` (no budget given by the caller), at most
    :data:`PID_SIMULATED_SUBSTEPS` and :data:`LEARNING_SIMULATED_SUBSTEPS` sub-steps at the
    work per period stage 2 measured (:func:`work_evaluations`)."""
    stack, margins = ev.stack, ev.margins
    out: Dict[str, Value] = {}
    smc_text, smc_design = set_values(text, values), set_values(design_text, values)
    if want_pid:
        if progress:
            progress("PID baseline: loop analysis (the same margins)")
        pev = _PidEvaluator(smc_design, stack, margins, [smc_text])
        starts = design_pid_by_analysis(pev, progress)
        pid = starts[-1]
        names = pid_scenarios(data)
        if simulation and names:
            only = set_values(_only_scenarios(original, data, names), values)
            sim = _shortened(only, tomllib.loads(only), SEARCH_WINDOW_S)
            evaluations = min(PID_EVALUATIONS, budget)
            if scaled:
                periods = _periods(tomllib.loads(sim), names)
                evaluations = work_evaluations(evaluations, PID_SIMULATED_SUBSTEPS, periods, report.substeps_per_period)
            pid, first, last, n = design_pid_by_simulation(pev, starts, sim, names, evaluations, progress)
            report.pid_stage1_errors, report.pid_stage2_errors = first, last
            report.simulations += n
        report.analyses += pev.analyses
        out.update(pid)
    if want_learning:
        if progress:
            progress(f"learned feed-forward: convergence factor <= {LEARNING_FACTOR_MAX:g}")
        pid_values = {k: v for k, v in out.items()}
        texts = (set_values(smc_design, pid_values), set_values(smc_text, pid_values))
        names = learning_scenarios(data)
        sim = set_values(_only_scenarios(original, data, names), values) if simulation and names else None
        evaluations = min(LEARNING_EVALUATIONS, budget)
        if scaled and sim is not None:
            periods = LEARNING_SEEDS * _periods(tomllib.loads(sim), names)
            evaluations = work_evaluations(
                evaluations, LEARNING_SIMULATED_SUBSTEPS, periods, report.substeps_per_period
            )
        learning, factor, errors, n = design_learning(
            texts, ev, values, _learning_loops(data), sim, names, evaluations, progress
        )
        report.learning_factor, report.learning_errors = factor, errors
        report.simulations += n
        out.update(learning)
    return out


def tune(
    config: Config,
    margins: Optional[Margins] = None,
    simulation: bool = True,
    max_evaluations: Optional[int] = None,
    progress: Optional[Progress] = None,
) -> Config:
    """The configuration with every loop's gains and filters tuned (see the module
    docstring). For a configuration that does not validate as it is (unstable
    gains), pass its text to :func:`tune_toml`."""
    text, _ = tune_toml(
        config.text, margins=margins, simulation=simulation, max_evaluations=max_evaluations, progress=progress
    )
    return Config.from_toml(text)


# --- the paper's experiments scaled to a stack ---------------------------------

#: The reference rig's centre-line gain ``a / (a + C + T^2/k)`` (Stack.centre_line_gain).
_REFERENCE_CENTRE_LINE = 5.0e-5 / (5.0e-5 + 4.0e-6 + 49.0 / 13.3e6)
#: The reference rig's e3/e4 offset and amplitude (24 um) as a fraction of its
#: nominal stroke on the centre line over the voltage span (T/k 150 V 0.867 = 68.4 um).
POSITION_FRACTION = 24.0e-6 / (7.0 / 13.3e6 * 150.0 * _REFERENCE_CENTRE_LINE)
#: The reference rig's e5 force offset and amplitude (100 N) as a fraction of its
#: nominal blocked force over the voltage span (T 150 V = 1050 N).
FORCE_FRACTION = 100.0 / (7.0 * 150.0)
#: The reference rig's following-error limit (40 um) and force-error limit (300 N), same fractions.
FOLLOWING_FRACTION = 40.0e-6 / (7.0 / 13.3e6 * 150.0 * _REFERENCE_CENTRE_LINE)
FORCE_ERROR_FRACTION = 300.0 / (7.0 * 150.0)


def _inline(d: Mapping[str, Any]) -> str:
    parts = []
    for k, v in d.items():
        parts.append(
            f'{k} = "{v}"' if isinstance(v, str) else f"{k} = {_inline(v) if isinstance(v, dict) else _toml_value(v)}"
        )
    return "{ " + ", ".join(parts) + " }"


#: The scaled e3_learned's reference period in loop periods at most (the learning
#: table holds 4096, ``piezo_core::learning::LEARNING_CAPACITY``), and its learning cycles.
LEARNING_TABLE_PERIODS = 4000
LEARNING_CYCLES = 20


def scaled_experiments(text: str) -> Tuple[Dict[str, Value], Dict[str, float]]:
    """The values that make e1..e5 of ``text`` the paper's experiments scaled to the
    stack (``[nominal]``, amplifier, sensor ranges), and the scale used.

    Voltages span the amplifier's range from ``max(v_min, 0)`` as 0..100 V spans
    0..150 V; positions are the same fraction of the nominal stroke on the
    hysteresis loop's centre line (``T/k`` times ``Stack.centre_line_gain``) times
    that span as the reference rig's 24 um (e3, e4), forces the same fraction of
    the blocked force ``T`` times the span as its 100 N (e5), each reduced to fit
    90 % of the sensor's range. The following- and force-error limits scale alike.
    Also ``e3_pid_baseline`` (e3's reference under the PID baseline) and ``e3_learned``
    (e3's reference with the learned feed-forward, 20 learning periods, at 5 Hz where
    the learning table holds a period, else at the rate of 4000 loop periods)."""
    data = tomllib.loads(text)
    stack = Stack.of(data)
    v0 = max(stack.voltage_min_v, 0.0) if stack.voltage_min_v <= 0.0 < stack.voltage_max_v else stack.voltage_min_v
    span = stack.voltage_max_v - v0
    gain = stack.transformer_ratio_n_per_v / stack.stiffness_n_per_m * stack.centre_line_gain
    x_amp = POSITION_FRACTION * gain * span
    x_max = float(data["sensors"]["position"]["range_m"][1])
    x_amp = min(x_amp, 0.45 * x_max)
    f_amp = FORCE_FRACTION * stack.transformer_ratio_n_per_v * span
    f_max = float(data["sensors"]["force"]["range_n"][1])
    f_amp = min(f_amp, 0.45 * f_max)
    v_high = v0 + span * (100.0 / 150.0)
    v_mid = v0 + span * (50.0 / 150.0)
    half_pi = -math.pi / 2.0
    s = "scenario."
    values: Dict[str, Value] = {
        f"{s}{ex.E1}.mode": '"open_loop"',
        f"{s}{ex.E1}.duration_s": 0.4,
        f"{s}{ex.E1}.metric_from_s": 0.02,
        f"{s}{ex.E1}.reference": _inline(
            {
                "kind": "trapezoid",
                "low": v0,
                "high": v_high,
                "delay_s": 0.01,
                "rise_s": 0.04,
                "hold_s": 0.05,
                "fall_s": 0.04,
                "period_s": 0.2,
            }
        ),
        f"{s}{ex.E2}.mode": '"open_loop"',
        f"{s}{ex.E2}.compensation": True,
        f"{s}{ex.E2}.duration_s": 0.6,
        f"{s}{ex.E2}.metric_from_s": 0.2,
        f"{s}{ex.E2}.reference": _inline(
            {"kind": "sine", "offset": v_mid, "amplitude": v_mid - v0, "frequency_hz": 5.0, "phase_rad": half_pi}
        ),
        f"{s}{ex.E5}.mode": '"open_loop"',
        f"{s}{ex.E5}.duration_s": 1.0,
        f"{s}{ex.E5}.metric_from_s": 0.2,
        f"{s}{ex.E5}.reference": _inline(
            {"kind": "sine", "offset": v_mid, "amplitude": v_mid - v0, "frequency_hz": 3.0, "phase_rad": half_pi}
        ),
        f"{s}{ex.E5}.external_force": _inline(
            {
                "kind": "prescribed",
                "force_n": {
                    "kind": "sine",
                    "offset": f_amp,
                    "amplitude": f_amp,
                    "frequency_hz": 5.0,
                    "phase_rad": half_pi,
                },
            }
        ),
        "limits.following_error_max_m": FOLLOWING_FRACTION * gain * span,
        "limits.force_error_max_n": FORCE_ERROR_FRACTION * stack.transformer_ratio_n_per_v * span,
    }
    for name, comp in ((ex.E3, True), (ex.E4, False)):
        values.update(
            {
                f"{s}{name}.mode": '"position"',
                f"{s}{name}.compensation": comp,
                f"{s}{name}.duration_s": 1.0,
                f"{s}{name}.metric_from_s": 0.2,
                f"{s}{name}.reference": _inline(
                    {"kind": "sine", "offset": x_amp, "amplitude": x_amp, "frequency_hz": 5.0}
                ),
            }
        )
    # e3's reference under the PID baseline, and with the learned feed-forward: a
    # reference period the learning table holds (LEARNING_CAPACITY_PERIODS), a whole
    # number of loop periods (5 Hz where that fits, as on the reference rig).
    values.update(
        {
            f"{s}{ex.E3_PID}.mode": '"position_pid"',
            f"{s}{ex.E3_PID}.duration_s": 1.0,
            f"{s}{ex.E3_PID}.metric_from_s": 0.2,
            f"{s}{ex.E3_PID}.reference": _inline(
                {"kind": "sine", "offset": x_amp, "amplitude": x_amp, "frequency_hz": 5.0}
            ),
        }
    )
    period = min(round(0.2 / stack.sample_time_s), LEARNING_TABLE_PERIODS)
    f_learn = 1.0 / (period * stack.sample_time_s)
    values.update(
        {
            f"{s}{ex.E3_LEARNED}.mode": '"position"',
            f"{s}{ex.E3_LEARNED}.compensation": False,
            f"{s}{ex.E3_LEARNED}.learning_cycles": LEARNING_CYCLES,
            f"{s}{ex.E3_LEARNED}.duration_s": (LEARNING_CYCLES + 1) / f_learn,
            f"{s}{ex.E3_LEARNED}.metric_from_s": LEARNING_CYCLES / f_learn,
            f"{s}{ex.E3_LEARNED}.reference": _inline(
                {"kind": "sine", "offset": x_amp, "amplitude": x_amp, "frequency_hz": f_learn}
            ),
        }
    )
    return values, {
        "voltage_low_v": v0,
        "voltage_span_v": span,
        "position_amplitude_m": x_amp,
        "force_amplitude_n": f_amp,
    }


def scale_experiments(text: str) -> str:
    """``text`` with e1..e5, e3_pid_baseline and e3_learned replaced (or added) as the paper's experiments scaled to
    the stack (:func:`scaled_experiments`), and the scenario ``identification``, if
    present, scaled too (:func:`piezo_smc.identification.with_excitation`); other
    scenarios are kept."""
    values, scale = scaled_experiments(text)
    text = set_values(text, values)
    if identification.SCENARIO in tomllib.loads(text).get("scenario", {}):
        text = identification.with_excitation(text)
    return text
