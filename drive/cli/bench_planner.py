"""``amdrive bench planner``: the planner benchmark (AM vs joint SCP vs IPOPT)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

# single-threaded numerics (BLAS, MUMPS/OpenMP): set before numpy/casadi are imported
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "planner",
        help="solve-time, iterations, cost gap and violations of AM, joint SCP and IPOPT",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.add_argument(
        "--quick", action="store_true", help="a short run (2 scenarios, 8 ticks) to check the setup"
    )
    parser.add_argument("--ticks", type=int, default=None, help="ticks per scenario (default 50)")
    parser.add_argument(
        "--qp-solvers",
        action="store_true",
        help="instead: the QPs of AM's warm runs solved by DAQP and by OSQP, time per layer and"
        " their difference (writes planner_qp.json)",
    )
    parser.add_argument(
        "--scaling",
        action="store_true",
        help="instead: warm solve times of AM and the joint SCP for 0, 1, 3, 10 vehicles and"
        " N = 25, 50, 100, with the fitted growth (writes planner_scaling.json)",
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    from drive.bench.planner_suite import format_scenes, format_table, run_suite
    from sysid.files import write_atomic

    ticks = args.ticks if args.ticks is not None else (8 if args.quick else 50)
    if ticks < 2:
        raise ValueError(f"--ticks: must be >= 2, got {ticks}")
    if args.qp_solvers:
        from drive.bench.planner_suite import compare_qp_solvers

        ticks = args.ticks if args.ticks is not None else (4 if args.quick else 20)
        names = ("straight_1", "lane_change_slow") if args.quick else None
        result = compare_qp_solvers(
            ticks=ticks, names=names, log=lambda m: print(m, file=sys.stderr)
        )
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "planner_qp.json"
        write_atomic(path, json.dumps(result, indent=2, allow_nan=True) + "\n")
        for layer, r in result.items():
            print(
                f"{layer:<9} {r['qps']} QPs, {r['rows_mean']:.0f} rows: DAQP p50 "
                f"{r['daqp_ms_p50']:.3f} ms ({r['daqp_solved']} solved), OSQP p50 "
                f"{r['osqp_ms_p50']:.3f} ms ({r['osqp_solved']} solved); largest difference "
                f"{r['max_abs_difference']:.2e}, objective {100 * r['objective_gap_max']:.3f} %"
            )
        print(f"wrote {path}")
        return 0
    if args.scaling:
        from drive.bench.planner_suite import format_scaling, run_scaling

        ticks = args.ticks if args.ticks is not None else (6 if args.quick else 30)
        print(f"planner scaling: {ticks} ticks per scene, single thread", file=sys.stderr)
        scaling = run_scaling(ticks=ticks, log=lambda m: print(m, file=sys.stderr))
        args.out.mkdir(parents=True, exist_ok=True)
        path = args.out / "planner_scaling.json"
        write_atomic(path, json.dumps(scaling, indent=2, allow_nan=True) + "\n")
        print(format_scaling(scaling))
        print(f"wrote {path}")
        return 0
    names = ("straight_1", "lane_change_slow") if args.quick else None
    print(f"planner benchmark: {ticks} ticks per scenario, single thread", file=sys.stderr)
    doc = run_suite(ticks=ticks, names=names, log=lambda m: print(m, file=sys.stderr))
    doc["quick"] = bool(args.quick)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "planner.json"
    write_atomic(path, json.dumps(doc, indent=2, allow_nan=True) + "\n")
    print(format_scenes(doc))
    print()
    print(format_table(doc))
    print(f"wrote {path}")
    return 0
