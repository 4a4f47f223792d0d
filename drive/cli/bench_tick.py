"""``amdrive bench tick``: what one command tick of the daemon's pure parts costs.

Measures, on this machine (state whether it was shared when you quote the numbers):

- the command path of one 50 Hz tick: estimator update, plan sampling, speed and lateral
  control, safety gate, building the telemetry messages — per-tick time p50/p99/max;
- ``TelemetryPublisher.publish`` on a real Zenoh session on loopback — per-call time;
- the planner process round trip (``PlannerRunner`` submit -> result) for a plan of N = 50
  steps with a planner that does no work: the IPC overhead a real solve adds to.

Prints a table and writes ``<out>/bench-tick.json``. No CAN and no MPC: ``amdrive bench loop``
(the integration) measures the whole loop.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "tick", help="cost of one command tick, of publishing, of the planner-process round trip"
    )
    parser.add_argument("--ticks", type=int, default=5000, help="command ticks to time")
    parser.add_argument("--round-trips", type=int, default=200, help="planner round trips")
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.set_defaults(func=_run)


@dataclass(frozen=True)
class _EchoPlan:
    t_s: Any
    x_m: Any
    y_m: Any
    theta_rad: Any
    theta_dot_radps: Any
    v_mps: Any
    theta_ddot_radps2: Any
    v_cmd_mps: Any
    ok: bool = True
    status: str = "solved"


class _EchoPlanner:
    """Returns a constant-speed plan of N = 50 steps without solving anything."""

    def __init__(self, config: Any) -> None:
        self.n = int(config.get("horizon_steps", 50))

    def plan(self, request: Any) -> _EchoPlan:
        n = self.n
        t = np.arange(n + 1) * 0.1
        v = np.full(n + 1, float(request))
        return _EchoPlan(t, v * t, np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1), v,
                         np.zeros(n), v[1:].copy())  # fmt: skip


def echo_planner(config: Any) -> _EchoPlanner:
    """Factory of the no-work planner (``drive.cli.bench_tick:echo_planner``)."""
    return _EchoPlanner(config)


def _percentiles(samples_ns: list[int]) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=float) / 1e3
    return {
        "p50_us": float(np.percentile(a, 50)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "n": int(a.size),
    }


def _bench_command_path(ticks: int) -> dict[str, float]:
    from drive.config import DriveConfig
    from drive.controller import CommandController
    from drive.estimator import StateEstimator
    from drive.plan_sampler import PlanHolder, StampedPlan
    from drive.safety import GateInputs, SafetyGate
    from drive.telemetry_builders import safety_state_msg, state_msg

    cfg = DriveConfig()
    est = StateEstimator(cfg.estimator)
    holder = PlanHolder()
    ctrl = CommandController(cfg.vehicle, cfg.control, cfg.safety)
    gate = SafetyGate(cfg.safety, cfg.vehicle, command_period_s=0.02,
                      brake_pct_for_decel=ctrl.speed.brake_pct_for_decel)  # fmt: skip
    planner = _EchoPlanner({})
    now = 10**12
    samples = []
    for i in range(ticks):
        now += 20_000_000
        if i % 5 == 0:
            holder.offer(StampedPlan(planner.plan(10.0), now))
        t0 = time.perf_counter_ns()
        est.on_wheel_speeds([10.0, 10.0, 10.1, 9.9], now)
        est.on_imu(0.0, 0.0, now)
        est.on_steering(0.0, now)
        state = est.state(now)
        sample = holder.sample(now)
        request = None if sample is None else ctrl.update(sample, state.speed_mps, 0.02)
        cmd, _ = gate.update(
            GateInputs(
                input_stamps_ns=dict.fromkeys(cfg.safety.input_timeouts_s, now),
                speed_mps=state.speed_mps,
                steer_wheel_angle_rad=state.steer_wheel_angle_rad,
                engage_button=10 <= i < 20,
                dbw_enabled=True,
                plan_stamp_ns=holder.stamp_ns,
                planner_ok=holder.planner_ok,
                request=request,
            ),
            now,
        )
        state_msg(state, now_mono_ns=now, wall_ns=now)
        safety_state_msg(gate, cmd, wall_ns=now)
        samples.append(time.perf_counter_ns() - t0)
    return _percentiles(samples[100:])


def _bench_publish(ticks: int) -> dict[str, float]:
    import socket

    from drive.config import ZenohConfig
    from drive.messages import SafetyEventMsg
    from drive.telemetry import TelemetryPublisher, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = ZenohConfig(listen=(f"tcp/127.0.0.1:{port}",))
    samples = []
    with open_session(cfg) as session:
        pub = TelemetryPublisher(session, "bench", queue_size=256)
        try:
            for i in range(ticks):
                msg = SafetyEventMsg(stamp_ns=i, kind="transition", state_from="A",
                                     state_to="B", reason="bench", detail="")  # fmt: skip
                t0 = time.perf_counter_ns()
                pub.publish("safety/event", msg)
                samples.append(time.perf_counter_ns() - t0)
                if i % 50 == 0:
                    time.sleep(0.001)  # let the worker run as it would between ticks
        finally:
            pub.close()
        stats = pub.stats()
    out = _percentiles(samples)
    out["dropped"] = stats.dropped
    out["published"] = stats.published
    return out


def _bench_planner_ipc(round_trips: int) -> dict[str, float]:
    from drive.planner_runner import PlannerRunner

    samples = []
    with PlannerRunner("drive.cli.bench_tick:echo_planner", {"horizon_steps": 50}) as runner:
        for i in range(round_trips):
            t0 = time.perf_counter_ns()
            runner.submit(10.0, stamp_ns=i)
            result = runner.poll(timeout_s=10.0)
            samples.append(time.perf_counter_ns() - t0)
            if result is None or not result.ok:
                raise RuntimeError("the echo planner did not answer")
    return _percentiles(samples[5:])


def _run(args: argparse.Namespace) -> int:
    if args.ticks < 200 or args.round_trips < 10:
        raise ValueError("--ticks must be >= 200 and --round-trips >= 10")
    results = {
        "command_path": _bench_command_path(args.ticks),
        "publish": _bench_publish(args.ticks),
        "planner_ipc_round_trip": _bench_planner_ipc(args.round_trips),
    }
    report = {
        "benchmark": "amdrive bench tick",
        "machine": {"python": platform.python_version(), "processor": platform.processor()},
        "note": "wall-clock timings on this machine; say whether it was shared",
        "results": results,
    }
    print(f"{'what':<26} {'p50 us':>9} {'p99 us':>9} {'max us':>9} {'n':>7}")
    for name, r in results.items():
        print(f"{name:<26} {r['p50_us']:9.1f} {r['p99_us']:9.1f} {r['max_us']:9.1f} {r['n']:7d}")
    print(f"publish: dropped {results['publish']['dropped']} of {args.ticks}")
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bench-tick.json"
    from sysid.files import write_atomic

    write_atomic(path, json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")
    return 0
