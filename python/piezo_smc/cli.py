"""The ``piezo`` command line.

Exit codes: 0 success (for ``experiments``: every paper bound met), 1 some
paper bound not met (for ``tune``: no gains within the margins), 2 usage or configuration
error, 3 a simulation failed (the simulated rig stopped, e.g. an ill-posed hysteresis
state; ``experiments`` still runs and writes the others), 4 the kernel latched a fault
during a ``simulate`` run (the run is complete and saved), 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

from . import experiments as ex
from ._native import Config, ConfigError, SimulationError, simulate

EXIT_OK, EXIT_BOUND_FAILED, EXIT_USAGE, EXIT_SIMULATION_FAILED, EXIT_FAULT = 0, 1, 2, 3, 4
EXIT_INTERRUPTED = 130


def _seed(text: str) -> int:
    k = int(text)
    if not 0 <= k < 2**64:
        raise argparse.ArgumentTypeError(f"must be in [0, 2**64), got {k}")
    return k


def _load(path: Optional[str]) -> Config:
    return Config.default() if path is None else Config.load(path)


def _format_analysis(cfg: Config, poles: bool) -> str:
    lines = [f"{'loop':<24} {'spectral radius':>15} {'modulus margin':>15} {'gain margin':>12}  stable"]
    for name, r in cfg.analysis().items():
        lines.append(
            f"{name:<24} {r['spectral_radius']:>15.4g} {r['modulus_margin']:>15.4g} "
            f"{r['gain_margin']:>12.4g}  {'yes' if r['stable'] else 'NO'}"
        )
        if poles:
            lines.append("    poles: " + ", ".join(f"{p.real:.4f}{p.imag:+.4f}j" for p in r["poles"]))
    return "\n".join(lines)


def cmd_experiments(args: argparse.Namespace) -> int:
    cfg = _load(args.config)
    out = Path(args.out) if args.out else None
    results = ex.run_experiments(cfg, out_dir=out, progress=ex.stderr_progress, seed=args.seed)
    rows = ex.bounds(results)
    sim_failed = ex.failed(results)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
        (out / "bounds.json").write_text(json.dumps(rows, indent=2) + "\n")
    if args.json:
        print(json.dumps(results, indent=2))
    else:
        print(ex.format_table(rows))
        if ex.E3_PID in results:
            pid, smc = results[ex.E3_PID]["rms_error_m"], results[ex.E3]["rms_error_m"]
            print(
                f"\n{ex.E3_PID}: rms {pid:.4g} m, max {results[ex.E3_PID]['max_error_m']:.4g} m "
                f"(e3 with the paper's method: rms {smc:.4g} m, {pid / smc:.3g}x lower)"
            )
        if out is not None:
            print(f"\nfigures and JSON in {out}/")
    if sim_failed:
        print(f"simulation failed: {', '.join(sim_failed)} (results.json has the reasons)", file=sys.stderr)
        return EXIT_SIMULATION_FAILED
    failed = [r["experiment"] for r in rows if not r["pass"]]
    if failed:
        print(f"paper bounds not met: {', '.join(failed)}", file=sys.stderr)
        return EXIT_BOUND_FAILED
    return EXIT_OK


def _summary(mode: str, run: Dict[str, Any]) -> str:
    """The error that matters in ``mode``, in the unit of the reference."""
    if mode == "position":
        return f"max |reference - x| = {abs(run['reference'] - run['x_m']).max():.4g} m"
    if mode == "force":
        return f"max |reference - F_ext| = {abs(run['reference'] - run['f_ext_n']).max():.4g} N"
    # open loop: the reference is the control voltage, not a position
    return (
        f"reference (v_ctr) {run['reference'].min():.4g} .. {run['reference'].max():.4g} V, "
        f"x {run['x_m'].min():.4g} .. {run['x_m'].max():.4g} m, "
        f"max |x - x_hat| = {abs(run['x_m'] - run['x_hat_m']).max():.4g} m"
    )


def _run_path(out: Path, name: Optional[str], several: bool) -> Path:
    """The run file for scenario ``name``: ``out`` itself, or ``out_<name>.npz`` when several run."""
    if not several or name is None:
        return out
    return out.with_name(f"{out.stem}_{name}{out.suffix or '.npz'}")


def cmd_simulate(args: argparse.Namespace) -> int:
    from .runs import load_samples, save_run

    cfg = Config.load(args.config)
    reference = force = None
    if args.reference:
        reference, force = load_samples(args.reference, cfg.sample_time_s)
        names: List[Optional[str]] = [args.scenario]
    else:
        names = [args.scenario] if args.scenario else list(cfg.scenario_names())
        if not names:
            print("error: the configuration has no scenarios (give --scenario or --reference)", file=sys.stderr)
            return EXIT_USAGE
    for name in names:  # an unknown name is a usage error before anything runs
        if name is not None:
            cfg.scenario_info(name)
    several = len(names) > 1
    options = {"mode": args.mode, "compensation": args.compensation, "seed": args.seed}
    faulted: List[str] = []
    sim_failed: List[str] = []
    for i, name in enumerate(names, 1):
        if several:
            ex.stderr_progress(f"[{i}/{len(names)}] {name}")
        label = name or str(args.reference)
        try:
            run = simulate(cfg, name, reference=reference, external_force=force, **options)
        except SimulationError as e:
            print(f"{label}: simulation failed: {e}", file=sys.stderr)
            sim_failed.append(label)
            continue
        if name is None:
            label = f"{args.reference} ({run['mode']}, compensation {'on' if run['compensation'] else 'off'})"
        fault = run["first_fault"]
        if fault is not None:
            faulted.append(label)
            fault = f"{fault} at t = {run['first_fault_time_s']:g} s"
        periods = len(run["time_s"])
        print(
            f"{label}: {periods} periods, mode {run['mode']}, first fault: {fault or 'none'}, "
            f"{_summary(run['mode'], run)}"
        )
        if args.out:
            save_run(_run_path(Path(args.out), name, several), run, cfg)
        if args.plot:
            plot = Path(args.plot)
            if several:
                plot = plot.with_name(f"{plot.stem}_{name}{plot.suffix or '.png'}")
            ex.plot_run(run, plot, title=name or str(args.reference))
    if sim_failed:
        return EXIT_SIMULATION_FAILED
    if faulted:
        print(f"the kernel latched a fault in: {', '.join(faulted)}", file=sys.stderr)
        return EXIT_FAULT
    return EXIT_OK


def _open_loop_peak_v(scenario: dict) -> Optional[float]:
    """The highest command voltage of an open-loop scenario's reference, where the
    reference gives it in closed form; None for other modes and kinds."""
    if scenario.get("mode", "open_loop") != "open_loop":
        return None

    def peak(r: dict) -> Optional[float]:
        kind = r.get("kind")
        if kind == "constant":
            return float(r["value"])
        if kind == "step":
            return max(float(r["initial"]), float(r["final"]))
        if kind == "ramp":
            return max(float(r["from"]), float(r["to"]))
        if kind == "trapezoid":
            return max(float(r["low"]), float(r["high"]))
        if kind in ("sine", "chirp"):
            return float(r["offset"]) + abs(float(r["amplitude"]))
        if kind == "sequence":
            levels = [peak(s) for s in r.get("segments", [])]
            return None if not levels or None in levels else max(levels)  # type: ignore[type-var]
        return None

    ref = scenario.get("reference")
    return peak(ref) if isinstance(ref, dict) else None


def hysteresis_warnings(cfg: Config) -> List[str]:
    """Warnings about where the configuration's Duhem laws (7) are well-posed
    (paper-notes note 10): the simulated rig's with its domain, the slew limit
    against that domain, the nominal model's (the kernel's v_h estimator)."""
    out: List[str] = []
    d = cfg.hysteresis_domain()
    values = cfg.to_dict(defaults=True)
    ts = cfg.sample_time_s
    if not d["globally_well_posed"]:
        inside = []
        step = d["step_from_rest_v"]
        if step is not None:
            inside.append(f"steps from rest of up to {step:.3g} V within one period (and back)")
        if d["quasi_static_sweep_v"] is not None:
            inside.append(f"quasi-static sweeps from rest up to {d['quasi_static_sweep_v']:.3g} V before turning back")
        out.append(
            "the simulated rig's hysteresis is only locally well-posed: "
            f"`plant.hysteresis.a_f` = {d['a_f']:.4g} F >= 2 `plant.hysteresis.b_f` + `plant.capacitance_f` = "
            f"{d['limit_f']:.4g} F (paper-notes note 10). Inside its domain: "
            + ("; ".join(inside) or "the amplifier's whole range, from rest")
            + '; larger fast excursions have no solution and stop a run ("Duhem model ill-posed", exit 3)'
        )
        slew = values["limits"]["slew_rate_v_per_s"]
        if step is not None and slew * ts > step:
            out.append(
                f"`limits.slew_rate_v_per_s` = {slew:.4g} V/s lets the command change by {slew * ts:.4g} V in one "
                f"period, more than the {step:.3g} V step from rest that stays well-posed: a run can leave the "
                f"hysteresis domain (at most {step / ts:.3g} V/s keeps every one-period change inside it)"
            )
        sweep = d["quasi_static_sweep_v"]
        if sweep is not None:
            for name, sc in sorted(values.get("scenario", {}).items()):
                peak = _open_loop_peak_v(sc)
                if peak is not None and peak > sweep:
                    out.append(
                        f"scenario `{name}` drives the stack open loop up to {peak:.4g} V, above the "
                        f"{sweep:.3g} V a quasi-static sweep from rest may reach and still turn back: it stays "
                        "well-posed only where the ringing of each command step moves the hysteresis state "
                        "(docs/simulator.md), so a change of the rig (mass, stiffness, damping, amplifier) can "
                        "stop it at a reversal near the peak"
                    )
    n = values["nominal"]
    nh = n["hysteresis"]
    nominal_limit = 2 * nh["b_f"] + n["capacitance_f"]
    if nh["a_f"] >= nominal_limit:
        out.append(
            "the nominal hysteresis is only locally well-posed: "
            f"`nominal.hysteresis.a_f` = {nh['a_f']:.4g} F >= 2 `nominal.hysteresis.b_f` + `nominal.capacitance_f` "
            f"= {nominal_limit:.4g} F (paper-notes note 10); where it is ill-posed the v_h estimator holds its "
            "value (telemetry `hysteresis_held`) and the force estimate degrades"
        )
    return out


def cmd_check_config(args: argparse.Namespace) -> int:
    cfg = Config.load(args.config)
    print(f"{args.config}: valid; scenarios: {', '.join(cfg.scenario_names()) or 'none'}")
    print(_format_analysis(cfg, poles=False))
    for w in hysteresis_warnings(cfg):
        print(f"warning: {w}", file=sys.stderr)
    return EXIT_OK


def cmd_analyze(args: argparse.Namespace) -> int:
    cfg = _load(args.config)
    print(
        f"configuration: {args.config or 'built-in default (configs/pst150.toml)'}; sample time {cfg.sample_time_s:g} s"
    )
    print(_format_analysis(cfg, poles=True))
    from . import analysis as an

    print("\nmargins (PM phase, GM gain margin, |S| peak = 1/modulus margin, f_c gain crossover, BW -3 dB of L/(1+L)):")
    print(an.format_margins(cfg))
    if args.plot:
        print(f"Bode and sensitivity figure: {an.plot(cfg, Path(args.plot))}")
    for name in cfg.scenario_names():
        info = cfg.scenario_info(name)
        paper = info["paper_value"] if info["paper_value"] is not None else info["paper_claim"]
        print(
            f"  {name}: mode {info['mode']}, compensation {info['compensation']}, "
            f"{info['duration_s']} s, paper: {paper}"
        )
    return EXIT_OK


def cmd_tune(args: argparse.Namespace) -> int:
    from . import tuning as tn

    text = Path(args.config).read_text()
    if args.scale_experiments:
        text = tn.scale_experiments(text)
    margins = tn.Margins(modulus_margin=args.modulus_margin, slowest_time_constant_s=args.slowest_time_constant_s)
    if args.max_evaluations is not None and args.max_evaluations < 1:
        raise ValueError(f"--max-evaluations must be >= 1 (got {args.max_evaluations})")
    try:
        tuned, report = tn.tune_toml(
            text,
            margins=margins,
            simulation=not args.no_simulation,
            max_evaluations=args.max_evaluations,
            progress=ex.stderr_progress,
        )
    except tn.TuneError as e:
        print(f"error: cannot tune {args.config}: {e}", file=sys.stderr)
        return EXIT_BOUND_FAILED
    Path(args.out).write_text(tuned)
    print(report.summary())
    print(f"wrote {args.out}")
    if report.faults:
        print(f"error: scenarios fault with the tuned gains: {', '.join(report.faults)}", file=sys.stderr)
        return EXIT_BOUND_FAILED
    return EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    from . import identification as idn

    prior = Config.load(args.config)
    try:
        data = idn.load_data(args.data, scenario=args.scenario)
        if args.fit_from_s is not None:
            data.fit_from_s = args.fit_from_s
        result = idn.identify(data, prior, progress=ex.stderr_progress)
    except idn.IdentifyError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    Path(args.out).write_text(result.text)
    print(result.table())
    print(
        f"residual {result.residual_rms_m:.4g} m rms; loop area measured {result.loop_area_measured:.4g}, "
        f"model {result.loop_area_model:.4g} V m"
    )
    print(
        f"left out of the fit: {result.excluded_periods} period(s), {result.out_of_contract_periods} out of the "
        "timing contract and the plant's settling after each"
    )
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.report:
        paths = idn.write_report(result, args.report)
        print("report: " + ", ".join(str(p) for p in paths))
    print(f"wrote {args.out}")
    return EXIT_OK


def cmd_robustness(args: argparse.Namespace) -> int:
    from . import robustness as rb

    cfg = _load(args.config)
    if args.nominal_mismatch:
        report = rb.nominal_mismatch(cfg, progress=ex.stderr_progress)
        print(json.dumps(report, indent=2) if args.json else rb.format_nominal_mismatch(report))
        return EXIT_OK
    if args.draws < 1:
        raise ValueError(f"--draws must be >= 1 (got {args.draws})")
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads must be >= 1 (got {args.threads})")
    client = None
    if args.dask:
        try:
            from dask.distributed import Client
        except ImportError:
            print("error: --dask needs dask[distributed] (pip install 'piezo-smc[dask]')", file=sys.stderr)
            return EXIT_USAGE
        client = Client(args.dask)
    try:
        report = rb.rig_spread(
            cfg,
            draws=args.draws,
            spread=args.spread,
            seed=args.seed,
            scenarios=args.scenario or None,
            client=client,
            threads=args.threads,
            progress=ex.stderr_progress,
        )
    finally:
        if client is not None:
            client.close()
    print(json.dumps(report, indent=2) if args.json else rb.format_spread(report))
    failures = sum(r["failures"] for r in report.values())
    if failures:
        print(f"{failures} run(s) failed (see `failed`)", file=sys.stderr)
        return EXIT_BOUND_FAILED
    return EXIT_OK


def cmd_log_recover(args: argparse.Namespace) -> int:
    from . import mcaplog

    if Path(args.out).resolve() == Path(args.log).resolve():
        print("error: --out must be another file than RUN.mcap", file=sys.stderr)
        return EXIT_USAGE
    r = mcaplog.recover(args.log, args.out)
    state = "complete" if r["complete"] else "cut short or damaged; kept every complete message"
    print(f"{args.log}: {state}; {r['messages']} messages written to {args.out}")
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="piezo", description="piezo-smc: sliding-mode control of piezo stacks")
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("experiments", help="run the paper's experiments e1..e5 and compare with its bounds")
    e.add_argument("--config", help="configuration file (default: the built-in configs/pst150.toml)")
    e.add_argument("--out", metavar="DIR", help="write one PNG per experiment and the JSON results here")
    e.add_argument("--json", action="store_true", help="print only the results as a JSON object")
    e.add_argument("--seed", type=_seed, help="noise seed of every experiment (default: each scenario's, else 1)")
    e.set_defaults(func=cmd_experiments)

    s = sub.add_parser(
        "simulate",
        help="run a scenario of a configuration, or a reference of your own",
        description="Runs scenarios of CONFIG on the simulated rig, or a reference sampled at the control "
        "period from FILE (--reference; docs/run-files.md). With several scenarios, --out FILE.npz and "
        "--plot FILE.png write FILE_<scenario>.npz / .png.",
    )
    s.add_argument("config", metavar="CONFIG")
    s.add_argument("--scenario", metavar="NAME", help="scenario to run (default: all; with --reference: its settings)")
    s.add_argument(
        "--reference",
        metavar="FILE",
        help="a .csv or .npz with a `reference` column (and optionally `external_force_n`, `time_s`) "
        "sampled at the control period",
    )
    s.add_argument(
        "--mode",
        choices=["open_loop", "position", "force"],
        help="control mode (default: the scenario's, else position)",
    )
    s.add_argument(
        "--compensation",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="disturbance compensation (default: the scenario's, else on)",
    )
    s.add_argument("--seed", type=_seed, help="noise seed (default: the scenario's, else 1)")
    s.add_argument("--out", metavar="FILE.npz", help="save the run with its configuration and metadata")
    s.add_argument("--plot", metavar="FILE.png", help="save a figure")
    s.set_defaults(func=cmd_simulate)

    c = sub.add_parser("check-config", help="validate a configuration and print its loop analysis")
    c.add_argument("config", metavar="CONFIG")
    c.set_defaults(func=cmd_check_config)

    t = sub.add_parser("tune", help="choose every loop's gains and filters for a configuration's stack")
    t.add_argument("config", metavar="CONFIG", help="configuration file (its gains may be unstable)")
    t.add_argument("--out", metavar="TUNED.toml", required=True, help="write the tuned configuration here")
    t.add_argument(
        "--scale-experiments",
        action="store_true",
        help="replace e1..e5 by the paper's experiments scaled to the stack's stroke and force range",
    )
    t.add_argument("--no-simulation", action="store_true", help="loop analysis only (skip the scenario search)")
    t.add_argument(
        "--max-evaluations",
        type=int,
        help="simulated scenario sets in the search at most (default: from a budget of simulated periods, "
        "about 200 at 10 kHz)",
    )
    t.add_argument("--modulus-margin", type=float, default=0.5, help="smallest |1 + L| of every loop (default 0.5)")
    t.add_argument(
        "--slowest-time-constant-s",
        type=float,
        default=1e-3,
        help="slowest closed-loop mode allowed, s (default 1e-3; see docs/tuning.md)",
    )
    t.set_defaults(func=cmd_tune)

    i = sub.add_parser("identify", help="identify a stack from measured data (docs/identify.md)")
    i.add_argument(
        "data", metavar="DATA", help="piezo-rt MCAP log, npz from piezo simulate, or CSV/npz (docs/identify.md)"
    )
    i.add_argument("--config", required=True, metavar="PRIOR.toml", help="configuration with the prior stack")
    i.add_argument("--out", required=True, metavar="STACK.toml", help="write the identified configuration here")
    i.add_argument("--report", metavar="DIR", help="write report.json, fit.png and loop.png here")
    i.add_argument("--scenario", metavar="NAME", help="the scenario in an npz of several")
    i.add_argument(
        "--fit-from-s", type=float, metavar="S", help="fit from this time (default: the log's metric_from_s, else 0)"
    )
    i.set_defaults(func=cmd_identify)

    r = sub.add_parser(
        "robustness",
        help="every scenario on drawn true rigs (the kernel keeps its nominal model)",
        description="Draws true rigs with every parameter (m, c, k, T, C, a, b, alpha, amplifier lag) "
        "within +/- SPREAD of the configured value and runs every scenario on each; prints per scenario the "
        "nominal value and the p50/p95/max of its metric, the ill-posed draws and the failures "
        "(docs/robustness.md). Exit 1 if any run failed. --nominal-mismatch instead runs e1..e5 with the "
        "kernel's nominal model off by -/+10 %%, one parameter at a time.",
    )
    r.add_argument("--config", help="configuration file (default: the built-in configs/pst150.toml)")
    r.add_argument("--draws", type=int, default=200, help="number of drawn rigs (default 200)")
    r.add_argument("--spread", type=float, default=0.1, help="relative half-width S of the draws (default 0.1)")
    r.add_argument("--seed", type=int, default=1, help="seed of the draws (default 1)")
    r.add_argument("--scenario", action="append", metavar="NAME", help="only this scenario (repeatable)")
    r.add_argument("--threads", type=int, help="Rust threads (default: the available cores)")
    r.add_argument("--dask", metavar="ADDRESS", help="run the draws on this Dask scheduler (dask[distributed])")
    r.add_argument("--json", action="store_true", help="print only the report as a JSON object")
    r.add_argument(
        "--nominal-mismatch",
        action="store_true",
        help="instead: the configured rig, the kernel's nominal model off by -/+10 %% one parameter at a time",
    )
    r.set_defaults(func=cmd_robustness)

    a = sub.add_parser("analyze", help="loop analysis (poles, margins, crossover, bandwidth) of a configuration")
    a.add_argument("config", metavar="CONFIG", nargs="?")
    a.add_argument("--plot", metavar="FILE", help="draw the Bode and sensitivity figure (docs/analysis.md)")
    a.set_defaults(func=cmd_analyze)

    lg = sub.add_parser("log", help="piezo-rt MCAP logs (docs/mcap-log.md)")
    lsub = lg.add_subparsers(dest="log_command", required=True)
    lr = lsub.add_parser("recover", help="copy the complete messages of a killed run's log into a complete MCAP file")
    lr.add_argument("log", metavar="RUN.mcap")
    lr.add_argument("--out", metavar="FIXED.mcap", required=True)
    lr.set_defaults(func=cmd_log_recover)
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ConfigError as e:
        print(f"error: invalid configuration: {e}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError as e:
        print(f"error: out of memory: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except SimulationError as e:
        print(f"error: simulation failed: {e}", file=sys.stderr)
        return EXIT_SIMULATION_FAILED
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
