"""A lock-step bench for the daemon's tests: Daemon + the simulated car on one virtual bus.

Both are stepped every 1 ms of a simulated clock; the goal is published at 10 Hz through the
daemon's input validation, as a route planner would over Zenoh. Planner factories that fail on
purpose live here too (importable by the spawned planner process).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import can

from drive.bench.loop_vehicle import BusVehicle, bench_config
from drive.daemon import Daemon, PlannerMode
from drive.planner_adapter import MpcAdapter, planner_config
from drive.sim.vehicle import DriverScript, SimulatedVehicle

WALL0_NS = 1_800_000_000_000_000_000
MS = 1_000_000
_channels = itertools.count()

#: How many plans the failing planners solve before they fail.
GOOD_PLANS = 40


@dataclass
class Trace:
    """What happened, sampled every command period (20 ms)."""

    t_s: list[float] = field(default_factory=list)
    gate: list[str] = field(default_factory=list)
    dbw: list[str] = field(default_factory=list)
    x_m: list[float] = field(default_factory=list)
    y_m: list[float] = field(default_factory=list)
    speed_mps: list[float] = field(default_factory=list)

    def first(self, state: str, after_s: float = 0.0) -> float | None:
        """The first time the gate was in ``state`` at or after ``after_s``."""
        for t, s in zip(self.t_s, self.gate, strict=True):
            if t >= after_s and s == state:
                return t
        return None

    def entered_last(self, state: str, before_s: float) -> float | None:
        """When the gate last entered ``state`` before ``before_s``."""
        entered = None
        prev = None
        for t, s in zip(self.t_s, self.gate, strict=True):
            if t >= before_s:
                break
            if s == state and prev != state:
                entered = t
            prev = s
        return entered

    def at(self, t_s: float) -> int:
        """Index of the sample at ``t_s``."""
        return min(range(len(self.t_s)), key=lambda i: abs(self.t_s[i] - t_s))


class Bench:
    """Daemon and car in lock-step on a fresh virtual channel."""

    def __init__(
        self,
        sections: dict[str, Any] | None = None,
        *,
        driver: DriverScript | None = None,
        planner_mode: PlannerMode = "inline",
        planner_factory: str = "drive.planner_adapter:make_planner",
        y0_m: float = 0.5,
        publisher: Any = None,
    ) -> None:
        channel = f"daemon-test-{next(_channels)}"
        self.car = SimulatedVehicle(y_m=y0_m, driver=driver or DriverScript.engage_at(1.0))
        self.cfg = bench_config(self.car, **(sections or {}))
        self.daemon_bus = can.Bus(interface="virtual", channel=channel)
        self.car_bus = can.Bus(interface="virtual", channel=channel)
        self.vehicle = BusVehicle(self.car_bus, self.car)
        self.now_ns = 0
        kwargs: dict[str, Any] = {} if publisher is None else {"publisher": publisher}
        self.daemon = Daemon(
            self.cfg, bus=self.daemon_bus, planner_mode=planner_mode,
            clock_ns=lambda: self.now_ns, wall_clock_ns=lambda: WALL0_NS + self.now_ns,
            planner_factory=planner_factory, **kwargs,
        )  # fmt: skip
        self.trace = Trace()
        # goal: a point 40 m ahead on the lane y = 0, until a stop point is set
        self.stop_at_x_m: float | None = None

    def goal(self) -> dict[str, float | int]:
        x = self.car.state.x_m + 40.0 if self.stop_at_x_m is None else self.stop_at_x_m
        return {"stamp_ns": WALL0_NS + self.now_ns, "x_m": x, "y_m": 0.0, "theta_rad": 0.0}

    def run(
        self,
        until_s: float,
        *,
        each_ms: Callable[[Bench], None] | None = None,
        real_time: bool = False,
    ) -> Trace:
        """Step both to ``until_s`` (``real_time``: never ahead of the wall clock)."""
        start = time.monotonic_ns() - self.now_ns
        while self.now_ns < until_s * 1e9:
            self.now_ns += MS
            now = self.now_ns
            if real_time:
                lead = now - (time.monotonic_ns() - start)
                if lead > 0:
                    time.sleep(lead / 1e9)
            if each_ms is not None:
                each_ms(self)
            self.vehicle.step(now)
            if now % (100 * MS) == 0:
                self.daemon.submit_input("input/goal", json.dumps(self.goal()).encode(), now)
            if now % (50 * MS) == 0 and self.cfg.zenoh.external_pose:
                st = self.car.state
                pose = {"stamp_ns": WALL0_NS + now, "x_m": st.x_m, "y_m": st.y_m,
                        "theta_rad": st.heading_rad}  # fmt: skip
                self.daemon.submit_input("input/pose", json.dumps(pose).encode(), now)
            self.daemon.step(now)
            if now % (20 * MS) == 0:
                st = self.car.state
                tr = self.trace
                tr.t_s.append(now / 1e9)
                tr.gate.append(self.daemon.core.gate.state.value)
                tr.dbw.append(self.car.mode.value)
                tr.x_m.append(st.x_m)
                tr.y_m.append(st.y_m)
                tr.speed_mps.append(st.speed_mps)
        return self.trace

    def __enter__(self) -> Bench:
        self.daemon.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.daemon.close()
        self.daemon_bus.shutdown()
        self.car_bus.shutdown()


def frames_on(bus: can.BusABC) -> Iterator[can.Message]:
    """Every frame waiting on ``bus``."""
    while (msg := bus.recv(timeout=0.0)) is not None:
        yield msg


class _FailingAfter:
    def __init__(self, section: dict[str, Any], failure: Callable[[], Any]) -> None:
        self.inner = MpcAdapter(planner_config(section))
        self.calls = 0
        self.failure = failure

    def plan(self, request: Any) -> Any:
        self.calls += 1
        if self.calls > GOOD_PLANS:
            return self.failure()
        return self.inner.plan(request)


def _raise() -> Any:
    raise RuntimeError("solver blew up")


def raising_planner(section: dict[str, Any]) -> _FailingAfter:
    """Solves :data:`GOOD_PLANS` requests, then raises on every one."""
    return _FailingAfter(section, _raise)


def infeasible_planner(section: dict[str, Any]) -> _FailingAfter:
    """Solves :data:`GOOD_PLANS` requests, then returns its plans marked ``infeasible``."""
    holder: dict[str, Any] = {}

    def infeasible() -> Any:
        return dataclasses.replace(holder["last"], status="infeasible")

    planner = _FailingAfter(section, infeasible)
    inner_plan = planner.inner.plan

    def plan(request: Any) -> Any:
        holder["last"] = inner_plan(request)
        return holder["last"]

    planner.inner.plan = plan  # type: ignore[method-assign]
    return planner


def hanging_planner(section: dict[str, Any]) -> _FailingAfter:
    """Solves :data:`GOOD_PLANS` requests, then never returns (every later request overruns)."""
    return _FailingAfter(section, lambda: time.sleep(3600.0))


def dying_planner(section: dict[str, Any]) -> _FailingAfter:
    """Solves :data:`GOOD_PLANS` / 2 requests, then its process exits (each instance anew)."""
    planner = _FailingAfter(section, lambda: os._exit(3))
    planner.calls = GOOD_PLANS // 2
    return planner
