"""``amdrive bench scenarios``: the paper's scenarios in closed loop through daemon, bus and sim.

Without flags: a short run of every scenario with all three actuator models (seed 0), about a
minute; prints the table and where the frame logs, ``summary.json`` and the plots went.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from drive.config import PRODUCT_ACCEL_BOUND

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "scenarios",
        help="closed-loop scenarios (daemon + simulated car on a virtual bus): gaps, overshoot",
    )
    parser.add_argument("--scenario", default="all", help="a scenario name or 'all' (default)")
    parser.add_argument(
        "--actuator",
        default="all",
        help="the planner's actuator model: linear, first-order, tau-v or all (default)",
    )
    parser.add_argument(
        "--seeds",
        type=int,
        default=1,
        help="K randomized variants per scenario (default 1: the nominal scenario, seed 0)",
    )
    parser.add_argument(
        "--full", action="store_true", help="the scenarios' full durations (default: short)"
    )
    parser.add_argument(
        "--duration", type=float, default=None, help="every scenario's duration (s), overriding"
    )
    parser.add_argument(
        "--latency",
        type=float,
        default=None,
        help="a fixed planner latency in s (deterministic runs); default: each solve's "
        "measured time, in simulated time",
    )
    parser.add_argument(
        "--realtime", action="store_true", help="pace the simulated clock in real time"
    )
    parser.add_argument(
        "--tau-from",
        choices=("sysid", "fixed"),
        default="sysid",
        help="tau of the first-order and tau-v models: fitted by sysid on a simulated step "
        "test (default) or the fixed documented value",
    )
    parser.add_argument(
        "--aeb",
        choices=("on", "off"),
        default="on",
        help="the safety gate's autonomous emergency braking: on (default, the product) or off "
        "(the planner alone: how the paper's claims are measured)",
    )
    parser.add_argument(
        "--accel-bound",
        choices=("command", "body"),
        default=PRODUCT_ACCEL_BOUND,
        help="what the planner's acceleration limits bound: the body speed step v_i - v_{i-1} "
        "(default, the product's) or the command step v_c,i - v_{i-1} (the paper's; for the "
        "first-order model it caps the planned braking at (1 - exp(-dt/tau)) a_min)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="runs at once in a process pool (default 1; the machine's cores are shared)",
    )
    parser.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run every (scenario, model, seed) as a task on this Dask scheduler "
        "(tcp://HOST:8786; workers: pip install 'amdrive[cluster]')",
    )
    parser.add_argument(
        "--cluster",
        default=None,
        metavar="local:N",
        help="the same on a Dask LocalCluster of N single-threaded worker processes started here",
    )
    parser.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if any run collides, leaves the road or fails (for CI and scripts)",
    )
    parser.add_argument(
        "--no-plots", action="store_true", help="skip the PNG figures (summary and logs only)"
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out/scenarios"), help="folder")
    parser.set_defaults(func=_run)


def _choices(value: str, known: tuple[str, ...], flag: str) -> list[str]:
    if value == "all":
        return list(known)
    if value not in known:
        raise ValueError(f"{flag}: unknown {value!r}; choose from {', '.join(known)} or all")
    return [value]


def _run(args: argparse.Namespace) -> int:
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    from drive.bench.actuator_id import fixed_identification, identify_on_sim
    from drive.bench.scenario_summary import format_distribution, format_table, json_clean
    from drive.bench.scenarios import ACTUATOR_NAMES, bench_scenarios
    from drive.sim.scenarios import SCENARIO_NAMES

    names = _choices(args.scenario, SCENARIO_NAMES, "--scenario")
    actuators = _choices(args.actuator, ACTUATOR_NAMES, "--actuator")
    if args.duration is not None and not 0 < args.duration < math.inf:
        raise ValueError(f"--duration: must be a finite number > 0, got {args.duration}")
    if args.latency is not None and not 0 <= args.latency < math.inf:
        raise ValueError(f"--latency: must be a finite number >= 0, got {args.latency}")
    if args.seeds < 1:
        raise ValueError(f"--seeds: must be >= 1, got {args.seeds}")
    if args.jobs < 1:
        raise ValueError(f"--jobs: must be >= 1, got {args.jobs}")
    cluster = None
    if args.scheduler is not None or args.cluster is not None:
        from drive.bench.cluster import parse_target

        if args.jobs > 1:
            raise ValueError("--jobs: the local process pool and a Dask cluster exclude each other")
        cluster = parse_target(args.scheduler, args.cluster)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    bars: list[Any] = []  # the progress bar on the terminal, if any

    def log(message: str) -> None:
        if not bars:
            print(message, file=sys.stderr, flush=True)
        else:
            bars[-1].write(message, file=sys.stderr)

    seen = {"collisions": 0, "failed": 0}

    def on_run(row: Mapping[str, Any]) -> None:
        seen["collisions"] += bool(row.get("collision"))
        seen["failed"] += bool(row.get("error"))
        if bars:
            bars[-1].set_postfix(seen, refresh=False)
            bars[-1].update(1)

    needs_tau = any(a != "linear" for a in actuators)
    if needs_tau and args.tau_from == "sysid":
        log("identifying tau: speed step test on the simulated car, fitted with sysid ...")
        step = _progress(None, unit="s", desc="step test")

        def step_done(done_s: float, total_s: float) -> None:
            if step is not None:
                step.total = round(total_s)
                step.update(round(done_s) - step.n)

        bars += [] if step is None else [step]
        try:
            ident = identify_on_sim(out / "sysid", log=log, progress=step_done)
        finally:
            if step is not None:
                step.close()
                bars.clear()
    else:
        ident = fixed_identification()
    if needs_tau:  # the linear model has no tau
        log(f"tau {ident.tau_s:.3f} s ({ident.source})")
    bar = _progress(len(names) * len(actuators) * args.seeds, unit="run", desc="runs")
    bars += [] if bar is None else [bar]
    try:
        results, doc = bench_scenarios(
            names,
            actuators,
            seeds=args.seeds,
            short=not args.full,
            ident=ident,
            duration_s=args.duration,
            latency_s=args.latency,
            out_dir=out,
            realtime=args.realtime,
            aeb=args.aeb == "on",
            accel_bound=args.accel_bound,
            jobs=args.jobs,
            cluster=cluster,
            log=log,
            on_run=on_run,
        )
    finally:
        if bar is not None:
            bar.close()
    path = out / "summary.json"
    from sysid.files import write_atomic

    write_atomic(path, json.dumps(json_clean(doc), indent=2) + "\n")
    print(format_table(doc["runs"]))
    if doc["distribution"]:
        print()
        print(f"over {args.seeds} randomized seeds per scenario:")
        print(format_distribution(doc["distribution"]))
    print(f"wrote {path} and {len(results)} frame logs (candump) in {out}")
    if not args.no_plots and results:
        from drive.bench.plots import write_plots

        first = [r.trace for r in results if r.row["seed"] == results[0].row["seed"]]
        written = write_plots(first, doc["runs"], out / "plots")
        print(f"plots: {out / 'plots'} ({', '.join(p.name for p in written)})")
    collisions = sum(bool(r["collision"]) for r in doc["runs"])
    if collisions:
        print(f"{collisions} run(s) collided", file=sys.stderr)
    off_road = sum(_below(r.get("min_edge_gap_m"), 0.0) for r in doc["runs"])
    if off_road:
        print(f"{off_road} run(s) left the road", file=sys.stderr)
    failed = sum(bool(r.get("error")) for r in doc["runs"])
    if failed:
        print(f"{failed} run(s) failed (their rows say why)", file=sys.stderr)
    return 1 if args.check and (collisions or off_road or failed) else 0


def _progress(total: int | None, *, unit: str, desc: str) -> Any:
    """A tqdm bar on stderr (done / total, ETA; the runs' bar adds the collisions so far), or
    ``None`` where tqdm is not installed (it comes with the ``bench`` extra) or stderr is no
    terminal."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    if not sys.stderr.isatty():
        return None
    return tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True)


def _below(value: object, limit: float) -> bool:
    return isinstance(value, int | float) and value < limit
