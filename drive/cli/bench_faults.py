"""``amdrive bench faults``: the fault campaign, every fault with its expected outcome.

Runs the closed-loop faults (sensor loss, corrupted frames, planner trouble, Zenoh input,
driver overrides) in lock-step bench scenarios, and the process, bus-load, log and bad-input
groups of their own modules when those are installed; prints the table and writes
``DIR/faults.json``. Exit status 1 when any fault's outcome differs from its expectation, or a
selected group could not run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "faults",
        help="fault campaign: injected faults, expected vs seen outcome, time to safe",
        description="Inject every fault of the campaign (closed loop in lock-step; processes, "
        "bus load and logs with real amdrive run / amdrive sim processes on udp_multicast; bad "
        "input through the real entry points), print fault / expected / seen / time to safe "
        "state / min gap / frames lost, write DIR/faults.json. Exit 1 if any outcome differs.",
    )
    parser.add_argument(
        "--out", type=Path, default=Path("bench-out/faults"), help="folder (bench-out/faults)"
    )
    parser.add_argument(
        "--group",
        action="append",
        default=None,
        metavar="G",
        help="run only this group (repeatable): sensor, corrupt, planner, zenoh, override, "
        "integrity, process, bus-load, logs, input (default: all)",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="a test-sized subset: one fault per closed-loop group, the short process "
        "campaign, the fixed bad-input set",
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    for var in _THREAD_VARS:
        os.environ.setdefault(var, "1")
    from drive.bench.fault_types import FaultOutcome
    from drive.bench.faults.campaign import format_table, run_campaign

    def progress(row: FaultOutcome) -> None:
        mark = "ok" if row.passed else "FAILED"
        print(f"{row.group}: {row.fault}: {row.seen} ({mark})", file=sys.stderr, flush=True)

    rows, doc = run_campaign(args.out, groups=args.group, quick=args.quick, log=progress)
    print(format_table(rows))
    path = args.out / "faults.json"
    from drive.bench.scenario_summary import json_clean
    from sysid.files import write_atomic

    # a figure a row could not measure (NaN) is written as null, never a lost campaign
    write_atomic(path, json.dumps(json_clean(doc), indent=2, allow_nan=False) + "\n")
    print(
        f"\n{doc['passed']} passed, {doc['failed']} failed ({doc['not_run']} not run) in "
        f"{doc['wall_s']:.0f} s wall; wrote {path}"
    )
    return 0 if doc["failed"] == 0 else 1
