"""``amdrive bench sysid``: the identification benchmark (``sysid.bench``)."""

from __future__ import annotations

import argparse

from sysid.cli import add_bench_arguments


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    add_bench_arguments(
        subparsers.add_parser(
            "sysid",
            help="tau accuracy, 95 %% CI coverage, model choice, f1tenth data, hour-long log speed",
        )
    )
