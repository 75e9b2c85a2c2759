"""The simulated rig against an independent solution of the model, written from docs alone.

The model is the one docs/simulator.md states (eqs (1)-(7) behind the amplifier):

    m x'' + c x' + k x = T (v - v_h) - F_ext
    v' = (u - v) / tau
    C v' + T x' = v_h' [b + C + alpha sgn(v_h') (a v_h - q)],   q = C (v - v_h) + T x

with ``u`` the command clamped to the amplifier's range, quantised to ``dac_bits`` and held
over the period. Here it is solved by scipy's DOP853 at tight tolerances, with every sign
change of the drive ``r = C v' + T x'`` (a reversal: the branch of the Duhem law switches)
located as an event, on inputs the shipped scenarios never give: steps within one period,
noise to the Nyquist frequency, a closed-loop run's commands, a force ramp. Nothing of the
simulator's own code (its branch inversion, its Runge-Kutta stages, its error control) is
used: only ``piezo_smc.replay``'s output, the true state at every period start, is compared.
The requirement of docs/simulator.md: within 1 nm of position at every period, with every
scheme of the simulator (``simulator.scheme``: "runge_kutta", "taylor", "exponential"); the
independent solution of an input is computed once for all.
"""

from __future__ import annotations

import math
import re

import numpy as np
import piezo_smc as ps
import pytest
from scipy import integrate

TOLERANCE_M = 1e-9


class Model:
    """Eqs (1)-(7) of a config's rig, as docs/simulator.md states them."""

    def __init__(self, cfg: ps.Config, plant=None, sample_time_s=None):
        t = cfg.to_dict()
        p, h, amp = t["plant"], t["plant"]["hysteresis"], dict(t["amplifier"])
        for key, value in (plant or {}).items():  # as ``ps.replay``'s ``plant=``
            (h if key in ("alpha_per_v", "a_f", "b_f") else amp if key == "time_constant_s" else p)[key] = value
        self.m, self.c, self.k = p["mass_kg"], p["damping_n_s_per_m"], p["stiffness_n_per_m"]
        self.T, self.C = p["transformer_ratio_n_per_v"], p["capacitance_f"]
        self.alpha, self.a, self.b = h["alpha_per_v"], h["a_f"], h["b_f"]
        self.tau = amp["time_constant_s"]
        self.v_min, self.v_max, self.bits = amp["voltage_min_v"], amp["voltage_max_v"], amp["dac_bits"]
        self.ts = sample_time_s or cfg.sample_time_s
        self.evaluations = 0

    def dac(self, command_v: float) -> float:
        lsb = (self.v_max - self.v_min) / (2.0**self.bits - 1.0)
        # to the nearest level, halves away from zero (not Python's round-half-to-even)
        return self.v_min + math.floor((min(max(command_v, self.v_min), self.v_max) - self.v_min) / lsb + 0.5) * lsb

    def drive(self, y, u):
        """``r = C v' + T x'``: the charge drive whose sign picks the branch."""
        return self.C * (u - y[2]) / self.tau + self.T * y[1]

    def coefficient(self, y, s):
        """``D = b + C + alpha s (a v_h - q)``: the branch of direction ``s`` exists while D > 0."""
        x, _, v, vh = y
        q = self.C * (v - vh) + self.T * x
        return self.b + self.C + self.alpha * s * (self.a * vh - q)

    def rhs(self, y, u, f, s):
        """The state derivative on the branch of direction ``s`` (+1 or -1)."""
        self.evaluations += 1
        if self.evaluations > 2_000_000:
            raise AssertionError("the independent solution takes too long: a solver problem, not a result")
        x, xd, v, vh = y
        vd = (u - v) / self.tau
        big_d = self.coefficient(y, s)
        if big_d <= 0.0:  # outside the branch's domain: a trial stage there is rejected
            return [np.nan] * 4
        xdd = (self.T * (v - vh) - self.c * xd - self.k * x - f) / self.m
        return [xd, xdd, vd, (self.C * vd + self.T * xd) / big_d]

    def period(self, y, command_v, f0=0.0, f1=0.0):
        """The state one period later under the held command, the force linear from f0 to f1."""
        u = self.dac(command_v)
        t0, t_end = 0.0, self.ts
        scale = np.array([1e-12, 1e-12 / np.sqrt(self.m / self.k), 1e-9, 1e-9])
        s = None  # the branch: from the drive's sign, then switched at every reversal
        for _ in range(1000):
            if t_end - t0 <= 1e-15:
                return np.asarray(y)
            if s is None:
                r0 = self.drive(y, u)
                s = 1.0 if r0 > 0 or (r0 == 0 and u >= y[2]) else -1.0
                if self.coefficient(y, s) <= 0.0:
                    raise IllPosed

            def force(t):
                return f0 + (f1 - f0) * t / self.ts

            def reversal(t, yy, s=s):
                return s * self.drive(yy, u)  # positive while the branch holds

            reversal.terminal = True
            reversal.direction = -1.0
            sol = integrate.solve_ivp(
                lambda t, yy, s=s: self.rhs(yy, u, force(t), s),
                (t0, t_end),
                y,
                method="DOP853",
                rtol=1e-11,
                atol=scale,
                # events are found between steps: short enough that the drive cannot dip
                # through zero and back within one (the mode rings the drive at ~10 kHz)
                max_step=self.ts / 64,
                events=reversal,
            )
            if sol.status == -1:  # the step size went to zero: v_h' unbounded, D -> 0
                raise IllPosed
            y = sol.y[:, -1]
            if sol.status == 1:  # a reversal: the other branch must exist where it starts
                t0, s = sol.t_events[0][0], -s
                if self.coefficient(y, s) <= 0.0:
                    raise IllPosed
            else:
                t0 = t_end
        raise AssertionError("more than 1000 reversals in one period")


class IllPosed(Exception):
    """The Duhem law has no solution on the branch: ``b + C + alpha s (a v_h - q) <= 0``."""


def independent(model: Model, commands, force=None):
    """Positions at every period start from rest, and the period in which the model was
    found ill-posed (None if it never was)."""
    y = np.zeros(4)
    xs = []
    for k, u in enumerate(commands):
        xs.append(y[0])
        f0 = 0.0 if force is None else force[k]
        f1 = f0 if force is None or k + 1 == len(force) else force[k + 1]
        try:
            y = model.period(y, u, f0, f1)
        except IllPosed:
            return np.asarray(xs), k
    return np.asarray(xs), None


def replayed(cfg, commands, force=None, **rig):
    """``ps.replay``'s positions, and the period in which it stopped as ill-posed (its
    message gives the time); the periods before it replayed again to get their states."""
    force = None if force is None else np.asarray(force, dtype=float)
    ts = rig.get("sample_time_s") or cfg.sample_time_s
    try:
        return ps.replay(cfg, commands, force, **rig)["x_m"], None
    except ps.SimulationError as e:
        assert re.search("(?i)ill-posed", str(e)), str(e)
        k = int(round(float(re.search(r"t = ([0-9.eE+-]+) s", str(e)).group(1)) / ts))
        return ps.replay(cfg, commands[:k], None if force is None else force[:k], **rig)["x_m"], k


# The independent solutions by input (the schemes share the model's parameters).
_INDEPENDENT: dict = {}


def compare(cfg, commands, force=None, plant=None, sample_time_s=None):
    """Largest position difference over the periods both ran, and both ill-posed periods."""
    commands = np.asarray(commands, dtype=float)
    ours, ours_ill = replayed(cfg, commands, force, plant=plant, sample_time_s=sample_time_s)
    key = (commands.tobytes(), None if force is None else np.asarray(force, float).tobytes())
    key += (repr(sorted((plant or {}).items())), sample_time_s)
    if key not in _INDEPENDENT:
        _INDEPENDENT[key] = independent(Model(cfg, plant, sample_time_s), commands, force)
    theirs, theirs_ill = _INDEPENDENT[key]
    n = min(len(ours), len(theirs))
    return float(np.max(np.abs(ours[:n] - theirs[:n]))), ours_ill, theirs_ill


# Stacks that are not the reference rig, each globally well-posed (a < 2 b + C):
# a slow flexure stage (100 g on 2 N/um, first mode ~710 Hz) at 20 kHz, and a light,
# stiff stack (2 g on 100 N/um, ~36 kHz, above Nyquist) at 25 kHz.
OTHER_STACKS = {
    "flexure_stage": (
        {"mass_kg": 0.1, "stiffness_n_per_m": 2e6, "damping_n_s_per_m": 45.0, "transformer_ratio_n_per_v": 1.33,
         "capacitance_f": 1e-5, "a_f": 1.5e-5, "b_f": 6e-6, "alpha_per_v": 0.01, "time_constant_s": 3e-5},
        50e-6,
    ),
    "light_stiff_stack": (
        {"mass_kg": 2e-3, "stiffness_n_per_m": 1e8, "damping_n_s_per_m": 45.0, "transformer_ratio_n_per_v": 12.0,
         "capacitance_f": 2e-6, "a_f": 3e-6, "b_f": 1e-6, "alpha_per_v": 0.02, "time_constant_s": 1e-5},
        40e-6,
    ),
}


@pytest.fixture(scope="module", params=["runge_kutta", "taylor", "exponential"])
def cfg(request):
    return ps.Config.default().replace({"simulator.scheme": request.param})


def test_steps_within_one_period(cfg):
    commands = [0.0] * 5 + [40.0] * 60 + [25.0] * 60 + [35.0] * 60 + [15.0] * 60 + [45.0] * 30 + [-5.0] * 30
    worst, ours_ill, theirs_ill = compare(cfg, commands)
    assert (ours_ill, theirs_ill) == (None, None)
    assert worst <= TOLERANCE_M


def test_noise_to_nyquist(cfg):
    rng = np.random.default_rng(3)
    commands = np.concatenate([np.linspace(0.0, 50.0, 100), 50.0 + rng.uniform(-10.0, 10.0, 200)])
    worst, ours_ill, theirs_ill = compare(cfg, commands)
    assert (ours_ill, theirs_ill) == (None, None)
    assert worst <= TOLERANCE_M


def test_closed_loop_commands_of_e3(cfg):
    run = ps.simulate(cfg, "e3_closed_loop_compensated")
    worst, ours_ill, theirs_ill = compare(cfg, run["voltage_command_v"][:500])
    assert (ours_ill, theirs_ill) == (None, None)
    assert worst <= TOLERANCE_M


def test_force_ramps(cfg):
    commands = [30.0] * 200
    force = [0.0] * 50 + [200.0] * 50 + list(np.linspace(200.0, -100.0, 50)) + [0.0] * 50
    worst, ours_ill, theirs_ill = compare(cfg, commands, force)
    assert (ours_ill, theirs_ill) == (None, None)
    assert worst <= TOLERANCE_M


@pytest.mark.parametrize(
    "commands",
    [
        [0.0] * 3 + [150.0] * 20,  # a full-range step from rest
        [0.0] * 5 + [40.0] * 60 + [10.0] * 60 + [-30.0] * 60 + [20.0] * 10,  # up from the floor
    ],
    ids=["full_range_step", "up_from_the_floor"],
)
def test_ill_posed_only_where_the_independent_solution_is(cfg, commands):
    """On the reference rig (a >= 2 b + C) the Duhem law has a solution only on a domain of
    excitations: both solutions must leave it in the same period, and agree before it."""
    worst, ours_ill, theirs_ill = compare(cfg, commands)
    assert ours_ill is not None and theirs_ill is not None
    assert abs(ours_ill - theirs_ill) <= 1, (ours_ill, theirs_ill)
    assert worst <= TOLERANCE_M


@pytest.mark.parametrize("stack", sorted(OTHER_STACKS))
def test_other_stacks_steps_and_noise(cfg, stack):
    plant, ts = OTHER_STACKS[stack]
    rng = np.random.default_rng(5)
    commands = np.concatenate([[0.0] * 5, [150.0] * 40, [-30.0] * 40, [60.0] * 20, rng.uniform(-30.0, 150.0, 100)])
    worst, ours_ill, theirs_ill = compare(cfg, commands, plant=plant, sample_time_s=ts)
    assert (ours_ill, theirs_ill) == (None, None)
    assert worst <= TOLERANCE_M
