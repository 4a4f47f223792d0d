"""``amdrive steptest --config FILE``: drive a sequence of velocity steps, log every frame.

The daemon (:mod:`drive.steptest`) on the car's bus of the config, in real time with the
safety gate active, drives the speeds of ``[steptest]`` once the driver presses ENGAGE; any
override, fault or disengage aborts (the car brought to rest by the gate or the planner, the
log kept). Prints a per-step summary; writes ``OUT/steptest.log`` (candump, every frame) and
``OUT/steptest.json``. Exit status 0 completed, 1 aborted or never engaged, 2 bad input.
``--sim`` puts the simulated car on a ``virtual`` bus in this process instead of the car.
"""

from __future__ import annotations

import argparse
import sys
from datetime import UTC, datetime
from pathlib import Path

_DESCRIPTION = """\
Drive a scripted sequence of velocity steps and log every CAN frame: the data
for `amdrive-sysid fit`, which fits the actuator time constant tau and writes
the planner's [planner.actuator] (actuator.toml).

The config is the daemon's (as for `amdrive run`: [bus], [vehicle], [safety],
includes, AMDRIVE__ overrides) plus a [steptest] section with the speeds
(deploy/steptest.toml). The daemon runs on the configured bus in real time with
the safety gate active. Once the safety driver presses ENGAGE it holds the
first speed for lead_in_s + hold_s, then each further speed for hold_s, then
brakes to a standstill and disengages. The planner drives straight along the
current heading (dead reckoning, or the Zenoh pose with zenoh.external_pose)
and does not avoid obstacles: use a clear track.

Abort: a brake or steering override, cancel, a fault, the accelerator pressed,
or a speed above max_speed_mps ends the test; the gate brings the car to rest
(or the driver has it) and the log is kept.

Exit status: 0 completed, 1 aborted (or never engaged), 2 bad input."""

_EPILOG = """\
example:
  amdrive steptest --config deploy/car.toml --out runs/steptest-1
  amdrive-sysid fit runs/steptest-1/steptest.log --out runs/steptest-1/sysid
  # then include runs/steptest-1/sysid/actuator.toml in the car config"""


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "steptest",
        help="drive a sequence of velocity steps and log every frame (data for amdrive-sysid)",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--config", type=Path, default=None, metavar="FILE",
        help="daemon config TOML with a [steptest] section (required on a car; with --sim "
        "the defaults are used without one)",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None, metavar="DIR",
        help="output folder for steptest.log and steptest.json (default: "
        "./steptest-<UTC time>); an existing log there is never overwritten",
    )  # fmt: skip
    parser.add_argument(
        "--sim", action="store_true",
        help="bench: the simulated car on a virtual bus in this process instead of [bus] "
        "(its safety driver presses ENGAGE)",
    )  # fmt: skip
    parser.add_argument(
        "--sim-brake-after", type=float, default=None, metavar="SECONDS",
        help="with --sim: the simulated driver brakes this long after engaging (tries the abort)",
    )  # fmt: skip
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import logging

    from drive.config import load_config
    from drive.errors import ConfigError
    from drive.steptest import SUMMARY_NAME, run_steptest, steptest_config, summary_json
    from drive.steptest_config import StepTestConfig
    from drive.steptest_sim import simulated
    from drive.steptest_watch import steps_table

    if args.sim_brake_after is not None and not (args.sim and args.sim_brake_after >= 0):
        raise ValueError("--sim-brake-after: only with --sim, and >= 0")
    cfg = load_config(args.config)
    source = str(args.config or "defaults")
    if cfg.steptest is None and not args.sim:
        raise ConfigError(
            f"{source}: steptest: missing: on a car the speeds must be stated in a [steptest] "
            "section (see deploy/steptest.toml)"
        )
    from drive.planner_adapter import planner_config

    planner_config(cfg.planner, source=source)
    out_dir = args.out
    if out_dir is None:
        out_dir = Path(f"steptest-{datetime.now(UTC).strftime('%Y%m%dT%H%M%SZ')}")
    steptest_config(cfg, out_dir)  # refuses an existing log before anything runs
    logging.basicConfig(
        level=getattr(logging, cfg.logging.level),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    seq = cfg.steptest or StepTestConfig()
    speeds = " -> ".join(f"{v:g}" for v in seq.speeds_mps)
    where = "the simulated car (virtual bus)" if args.sim else (
        f"{cfg.bus.interface}:{cfg.bus.channel}"
    )  # fmt: skip
    print(
        f"steptest: {speeds} m/s, {seq.hold_s:g} s each (lead-in {seq.lead_in_s:g} s), then "
        f"stop; on {where}; about {seq.duration_s:.0f} s after ENGAGE. "
        f"Waiting up to {seq.engage_timeout_s:g} s for ENGAGE.",
        file=sys.stderr,
        flush=True,
    )
    if args.sim:
        with simulated(cfg, brake_after_engaged_s=args.sim_brake_after) as (sim_cfg, car):
            result = run_steptest(sim_cfg, out_dir)
        cfg = sim_cfg
        if car.error is not None:
            print(f"steptest: the simulated car failed: {car.error}", file=sys.stderr)
    else:
        result = run_steptest(cfg, out_dir)
    summary = out_dir / SUMMARY_NAME
    from sysid.files import write_atomic

    write_atomic(summary, summary_json(cfg, result))  # never a half-written summary
    if result.steps:
        print(steps_table(result.steps), file=sys.stderr)
    status = "completed" if result.completed else "ABORTED"
    print(
        f"steptest {status}: {result.reason}. {result.frames_logged} frames in "
        f"{result.log_path} ({result.driven_s:.1f} s after ENGAGE, {result.wall_s:.1f} s in "
        f"all); summary {summary}",
        file=sys.stderr,
    )
    if result.completed:
        print(f"next: amdrive-sysid fit {result.log_path} --out {out_dir / 'sysid'}")
        return 0
    return 1
