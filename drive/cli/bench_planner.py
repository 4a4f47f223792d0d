"""``amdrive bench planner``: the planner benchmark (AM vs joint SCP vs IPOPT)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "planner",
        help="solve-time, iterations, cost gap and violations of AM, joint SCP and IPOPT",
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    raise NotImplementedError("the planner benchmark is not built yet")
