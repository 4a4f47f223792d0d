"""The daemon on a simulated clock, with the planner's latency kept honest.

:class:`LockstepDaemon` is :class:`drive.daemon.Daemon` in ``"inline"`` planner mode (the solve
runs synchronously inside :meth:`~drive.daemon.Daemon.step`, so the run is deterministic and
faster than real time) with one difference: the plan is not handed to the core at the instant
it was requested. The simulated clock stands still while the solve runs, so handing it over at
once would give the planner zero latency, which no car has. Instead the result is held and
released to the command path ``latency`` after the request in *simulated* time:

- ``latency_s=None`` (the bench's default): the solve's measured wall-clock time. On the car
  the planner process takes that long while the loop keeps commanding from the previous plan;
  here the same happens in simulated time. The run then depends on the machine's speed (and
  on its load: this machine is shared), which is the honest answer to "would it work on this
  computer";
- ``latency_s=x``: a fixed latency (deterministic runs, e.g. tests with one plan period).

As with the planner process, one solve is in flight at a time: a planning tick that comes due
while a result is still held back is an overrun (counted, and a planner failure for the core,
which falls back on the previous plan exactly as the daemon does when the process is busy).

This replaces the daemon's :class:`~drive.daemon_planning.PlanningDriver` by a subclass whose
``plan``/``poll`` hold the result back, and otherwise uses the daemon unchanged: bus I/O,
monitor, core, gate, encoding, inputs, and the driver's own handling of a result.
"""

from __future__ import annotations

import time
from typing import Any

from drive.config import DriveConfig
from drive.daemon import Daemon
from drive.daemon_planning import PlanningDriver


class LatencyPlanningDriver(PlanningDriver):
    """The daemon's inline planning, with each result held back by its latency.

    ``solve_log`` holds ``(request stamp ns, wall-clock solve time s, status)`` of every solve
    (``status``: the plan's, or ``"raised"``); ``plan_log`` ``(request stamp ns, t_s, x_m,
    y_m, theta_rad)`` of every usable plan (what the car was asked to follow).
    """

    def __init__(self, *args: Any, latency_s: float | None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.latency_s = latency_s
        self.solve_log: list[tuple[int, float, str]] = []
        self.plan_log: list[tuple[int, Any, Any, Any, Any]] = []
        # (release at ns, plan, error, stamp of the request)
        self._held: tuple[int, Any, str, int] | None = None

    def poll(self, now_ns: int) -> None:
        """Release the held result once its latency has elapsed."""
        held = self._held
        if held is None or now_ns < held[0]:
            return
        self._held = None
        _, plan, error, stamp_ns = held
        self._on_result(plan, error, stamp_ns, now_ns)

    def plan(self, now_ns: int) -> None:
        """Solve the core's request now; hold the result back (an overrun while held)."""
        if self._held is not None:
            self.counters.planner_overruns += 1
            self.core.on_planner_failure("planner overrun: previous solve still running")
            return
        request, reason = self.core.planning_request(now_ns)
        if request is None:
            self.counters.no_request += 1
            self.core.on_planner_failure(f"nothing to plan from: {reason}")
            return
        self.counters.plan_requests += 1
        t0 = time.perf_counter()
        plan: Any = None
        error = ""
        try:
            plan = self._inline.plan(request)
        except Exception as e:  # the planner's failure is a fallback, never a crash
            error = f"{type(e).__name__}: {e}"
        solve_s = time.perf_counter() - t0
        status = "raised" if plan is None else str(getattr(plan, "status", "?"))
        self.solve_log.append((request.stamp_ns, solve_s, status))
        if plan is not None and getattr(plan, "ok", False):
            self.plan_log.append((request.stamp_ns, plan.t_s, plan.x_m, plan.y_m, plan.theta_rad))
        delay_s = solve_s if self.latency_s is None else self.latency_s
        self._held = (now_ns + round(delay_s * 1e9), plan, error, request.stamp_ns)
        self.poll(now_ns)  # a zero latency releases at once


class LockstepDaemon(Daemon):
    """The daemon with an inline planner whose plans arrive after their latency
    (:class:`LatencyPlanningDriver`; ``solve_log`` is its log)."""

    def __init__(self, cfg: DriveConfig, *, latency_s: float | None = None, **kwargs: Any) -> None:
        if latency_s is not None and not latency_s >= 0.0:
            raise ValueError(f"latency_s: must be >= 0 or None, got {latency_s}")
        super().__init__(cfg, planner_mode="inline", **kwargs)
        base = self.planning
        self.planning = LatencyPlanningDriver(
            self.core,
            self.counters,
            latency_s=latency_s,
            mode="inline",
            factory=base._factory,
            section=dict(cfg.planner),
            publish=self._publish,
            warn=self._warn,
            wall_clock_ns=base._wall,
        )

    @property
    def solve_log(self) -> list[tuple[int, float, str]]:
        """``(request stamp ns, wall-clock solve time s, status)`` of every solve."""
        planning = self.planning
        return planning.solve_log if isinstance(planning, LatencyPlanningDriver) else []

    @property
    def plan_log(self) -> list[tuple[int, Any, Any, Any, Any]]:
        """``(request stamp ns, t_s, x_m, y_m, theta_rad)`` of every usable plan."""
        planning = self.planning
        return planning.plan_log if isinstance(planning, LatencyPlanningDriver) else []
