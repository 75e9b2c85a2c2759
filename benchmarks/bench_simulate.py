"""Timing of the bindings (a plain script, not a test):

    python benchmarks/bench_simulate.py [--repeats N]

* ``simulate`` of e3 (10 000 periods, the whole run in Rust, GIL released), against
  the same run driven from Rust (``examples/bench_e3.rs``, built with cargo);
* the same run as a Python loop of ``Simulation.step()`` (one call per period);
* the cost of one ``Kernel.step`` call from Python;
* a pure NumPy/Python loop of a comparable model (mass-spring-damper with Duhem
  hysteresis, RK4 with the same sub-steps) and control law (incremental
  sliding-mode position controller, eq. 14, same gains), for comparison.

Prints medians over the repeats and the ratios.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
from piezo_smc import Config, Kernel, Simulation, simulate

E3 = "e3_closed_loop_compensated"


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def python_loop(periods: int, ts: float = 100e-6, substeps: int = 8) -> float:
    """Pure Python/NumPy closed loop of comparable work; returns rms error."""
    m, c, k, T, C = 3.4e-3, 21.3, 13.3e6, 7.0, 4.0e-6
    alpha, a, b = 0.012, 5.0e-5, 6.0e-6
    gc, gd, ku = 10000.0, 100000.0, 0.00126
    rng = np.random.default_rng(1)
    x = xd = vh = q = 0.0
    u = 0.0
    sigma_prev = 0.0
    x_prev = 0.0
    vel = 0.0
    fg = 1.0 - math.exp(-2 * math.pi * 1000.0 * ts)
    err2 = 0.0
    h = ts / substeps
    for n in range(periods):
        t = n * ts
        ref = 24e-6 + 24e-6 * math.sin(2 * math.pi * 5 * t)
        ref_d = 24e-6 * 2 * math.pi * 5 * math.cos(2 * math.pi * 5 * t)
        xm = x + 3e-9 * rng.standard_normal()
        vel += fg * ((xm - x_prev) / ts - vel)
        x_prev = xm
        e = ref - xm
        sigma = (ref_d - vel) + gc * e
        u = min(max(u + ku * (gd * sigma + (sigma - sigma_prev) / ts), 0.0), 150.0)
        sigma_prev = sigma
        v = u
        for _ in range(substeps):  # RK4 on (x, x') with v_h from the Duhem law (Euler)

            def f(s):
                return np.array([s[1], (T * (v - vh) - c * s[1] - k * s[0]) / m])  # noqa: B023 (called in this iteration)

            s = np.array([x, xd])
            k1 = f(s)
            k2 = f(s + 0.5 * h * k1)
            k3 = f(s + 0.5 * h * k2)
            k4 = f(s + h * k3)
            s = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            x, xd = float(s[0]), float(s[1])
            # q = C (v - v_h) + T x with the Duhem law between v_h and q; v held over the period
            drive = T * xd
            sgn = 1.0 if drive >= 0 else -1.0
            dvh = drive / (C + b + alpha * sgn * (a * vh - q))
            vh += h * dvh
            q += h * (alpha * abs(dvh) * (a * vh - q) + b * dvh)
        err2 += e * e
    return math.sqrt(err2 / periods)


def rust_run_seconds(repeats: int) -> float | None:
    """Median seconds of e3 run from Rust (`examples/bench_e3.rs`), or None without cargo."""
    import pathlib
    import shutil
    import subprocess

    root = pathlib.Path(__file__).resolve().parent.parent
    if shutil.which("cargo") is None:
        return None
    cmd = ["cargo", "run", "-q", "--release", "-p", "piezo-core", "--example", "bench_e3", "--", str(max(repeats, 5))]
    out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        print(f"(Rust baseline unavailable: {out.stderr.strip()[:200]})")
        return None
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    cfg = Config.default()
    n = cfg.scenario_info(E3)["periods"]

    t_sim = median_time(lambda: simulate(cfg, E3), args.repeats)

    def step_loop():
        s = Simulation(cfg, E3)
        for _ in range(n):
            s.step()

    t_step = median_time(step_loop, args.repeats)

    kern = Kernel(cfg, "position", True)
    calls = 20000

    def kernel_calls():
        kern.reset()
        step = kern.step
        for i in range(calls):
            step(i, 24e-6, 0.0, 40.0, 24e-6)

    t_kernel = median_time(kernel_calls, args.repeats) / calls

    py_periods = 2000
    t_py = median_time(lambda: python_loop(py_periods), max(1, args.repeats // 2)) / py_periods * n

    t_rust = rust_run_seconds(args.repeats)

    print(f"e3: {n} periods, medians of {args.repeats} repeats")
    if t_rust is not None:
        print(f"  same run driven from Rust          {t_rust * 1e3:9.2f} ms  ({t_rust / n * 1e9:8.0f} ns/period)")
    print(f"  simulate (whole run in Rust)      {t_sim * 1e3:9.2f} ms  ({t_sim / n * 1e9:8.0f} ns/period)")
    print(f"  Simulation.step() Python loop      {t_step * 1e3:9.2f} ms  ({t_step / n * 1e9:8.0f} ns/period)")
    print(f"  Kernel.step() call from Python     {t_kernel * 1e9:9.0f} ns/call")
    print(f"  pure NumPy/Python loop (extrap.)   {t_py * 1e3:9.2f} ms  ({t_py / n * 1e9:8.0f} ns/period)")
    print("ratios:")
    if t_rust is not None:
        print(f"  simulate / Rust-driven run         {t_sim / t_rust:9.2f}x  (target <= 1.2x)")
    print(f"  Simulation.step loop / simulate    {t_step / t_sim:9.1f}x")
    print(f"  pure Python loop / simulate        {t_py / t_sim:9.1f}x")
    print(f"  Kernel.step call / simulate period {t_kernel / (t_sim / n):9.1f}x")


if __name__ == "__main__":
    main()
