"""``amdrive bench sysid``: the identification benchmark (``sysid.bench``)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sysid",
        help="tau accuracy, 95 %% CI coverage, model choice, f1tenth data, hour-long log speed",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.add_argument("--quick", action="store_true", help="small batches (a smoke run)")
    parser.add_argument("--data", type=Path, help="shared data folder (default ../shared/data)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from sysid.bench import run_bench

    return run_bench(args.out, quick=args.quick, data_dir=args.data)
