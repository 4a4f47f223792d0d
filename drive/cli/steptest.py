"""``amdrive steptest --config FILE``: a scripted sequence of velocity steps for sysid.

The daemon drives the steps of the config's ``[steptest]`` (default 5 → 10 → 15 → 10 → 5 m/s,
12 s each) with the safety gate active and every frame logged (candump ``.log``); an override or
a fault ends the test, says why and exits 1, the log kept. ``amdrive-sysid fit`` on the log
writes the ``actuator.toml`` the daemon's config includes. ``--sim`` runs against the simulated
car in this process (real time, or ``--lockstep`` on the simulated clock, faster).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "steptest",
        help="drive a sequence of velocity steps and log every frame (data for amdrive-sysid)",
    )
    parser.add_argument(
        "--config", type=Path, default=None, help="step-test config (TOML; default: defaults)"
    )
    parser.add_argument(
        "--sim",
        action="store_true",
        help="against the simulated car in this process (virtual bus)",
    )
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="with --sim: on the simulated clock, faster than real time",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (overrides log.out_dir)"
    )
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from drive.steptest import StepTestFile, load_steptest_config, run_sim, summary_json

    cfg = StepTestFile() if args.config is None else load_steptest_config(args.config)
    if args.out is not None:
        cfg = cfg.with_out_dir(args.out)
    if args.lockstep and not args.sim:
        raise ValueError("--lockstep: only with --sim")
    if not args.sim:
        raise ValueError(
            "steptest on a car's bus is not supported yet: run it against the simulator (--sim)"
        )
    seq = cfg.steptest
    steps = " -> ".join(f"{v:g}" for v in seq.steps_mps)
    clock = "simulated clock" if args.lockstep else "real time"
    print(
        f"steptest: {steps} m/s, {seq.hold_s:g} s each, against the simulated car ({clock})",
        file=sys.stderr,
    )
    result = run_sim(cfg, lockstep=args.lockstep)
    cfg.log.out_dir.mkdir(parents=True, exist_ok=True)
    summary = cfg.log.out_dir / f"{cfg.log.stem}.json"
    summary.write_text(summary_json(cfg, result))
    status = "completed" if result.completed else "ABORTED"
    print(
        f"steptest {status}: {result.reason}; {result.frames_logged} frames in "
        f"{result.log_path} ({result.end_s:.1f} s simulated, {result.engaged_s:.1f} s engaged, "
        f"{result.wall_s:.1f} s wall); summary {summary}",
        file=sys.stderr,
    )
    if result.completed:
        print(f"next: amdrive-sysid fit {result.log_path} --out {cfg.log.out_dir / 'sysid'}")
        return 0
    return 1
