"""Planning for the daemon: the request to the planner, its result (or failure) to the core.

:class:`PlanningDriver` runs the planner in ``"process"`` mode (a spawned
:class:`~drive.planner_runner.PlannerRunner`: submit and poll never block) or ``"inline"``
(solved synchronously, for lock-step benches on a simulated clock). A solved plan goes to the
core stamped with the state time it was planned from; an exception, a failure status
(``max_iterations``, ``infeasible``, ``error``), an overrun (the previous solve still running)
or nothing to plan from goes to the core as a planner failure -- fallback on the previous plan,
then a stop -- never as a plan. A dead planner process is counted and restarted in the
background (the loop goes on meanwhile, every plan tick a failure).
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any, Literal

from drive.core import DriveCore
from drive.daemon_support import DaemonCounters, load_factory
from drive.errors import DriveError
from drive.planner_runner import PlannerProcessError, PlannerRunner
from drive.telemetry_builders import plan_msg, solver_msg

log = logging.getLogger(__name__)

Publish = Callable[[str, Any], None]
Warn = Callable[..., None]


class PlanningDriver:
    """The planner side of the loop (see the module docstring)."""

    def __init__(
        self,
        core: DriveCore,
        counters: DaemonCounters,
        *,
        mode: Literal["process", "inline"],
        factory: str,
        section: dict[str, Any],
        publish: Publish,
        warn: Warn,
        wall_clock_ns: Callable[[], int],
        record: bool = False,
    ) -> None:
        self.core = core
        self.counters = counters
        self.mode = mode
        self._factory = factory
        self._section = section
        self._publish = publish
        self._warn = warn
        self._wall = wall_clock_ns
        self._record = record
        self.solve_times_s: list[float] = []
        self._runner: PlannerRunner | None = None
        self._inline: Any = None
        self._restart: threading.Thread | None = None
        self._closed = False
        # called with the pid of every planner process once it is ready (start and restarts)
        self.on_started: Callable[[int], None] | None = None

    def start(self) -> None:
        """Spawn the planner process (or build the inline planner)."""
        if self.mode == "process":
            self._runner = PlannerRunner(self._factory, dict(self._section))
            self._runner.start()
            self._started(self._runner)
        else:
            self._inline = load_factory(self._factory)(dict(self._section))

    def _started(self, runner: PlannerRunner) -> None:
        pid = runner.pid
        if self.on_started is not None and pid is not None:
            self.on_started(pid)

    def close(self) -> None:
        """Stop the planner process (and a restart in progress)."""
        self._closed = True
        if self._runner is not None:
            self._runner.close()
        if self._restart is not None:
            self._restart.join(5.0)

    @property
    def pid(self) -> int | None:
        """Process id of the planner process."""
        return None if self._runner is None else self._runner.pid

    @property
    def busy(self) -> bool:
        """The planner process is solving."""
        return self._runner is not None and self._runner.busy

    def poll(self, now_ns: int) -> None:
        """Take a finished solve, if any (never waits)."""
        runner = self._runner
        if runner is None:
            if self._restart is not None and not self._restart.is_alive():
                self._restart = None
            return
        try:
            result = runner.poll(0.0)
        except PlannerProcessError as e:
            self._died(str(e))
            return
        if result is None:
            return
        first_line = result.error.splitlines()[0] if result.error else ""
        self._on_result(result.plan, first_line, result.stamp_ns, now_ns)

    def plan(self, now_ns: int) -> None:
        """Plan from the core's request now: submit it, or solve it inline."""
        request, reason = self.core.planning_request(now_ns)
        if request is None:
            self.counters.no_request += 1
            self.core.on_planner_failure(f"nothing to plan from: {reason}")
            return
        self.counters.plan_requests += 1
        if self._inline is not None:
            try:
                plan = self._inline.plan(request)
            except Exception as e:  # the planner's failure is a fallback, never a crash
                self._on_result(None, f"{type(e).__name__}: {e}", request.stamp_ns, now_ns)
                return
            self._on_result(plan, "", request.stamp_ns, now_ns)
            return
        runner = self._runner
        if runner is None:
            self.counters.planner_failures += 1
            self.core.on_planner_failure("planner process restarting")
            return
        try:
            sent = runner.submit(request, request.stamp_ns)
        except PlannerProcessError as e:
            self._died(str(e))
            return
        if not sent:
            self.counters.planner_overruns += 1
            self.core.on_planner_failure("planner overrun: previous solve still running")
            self._warn("overrun", "planner overrun: the previous solve is still running")

    def _on_result(self, plan: Any, error: str, stamp_ns: int, now_ns: int) -> None:
        c = self.counters
        if error or plan is None:
            c.planner_failures += 1
            self.core.on_planner_failure(f"planner raised: {error}")
            self._warn("planner", "planner raised: %s", error)
            return
        wall = self._wall()
        if self._record:
            self.solve_times_s.append(float(getattr(plan, "solve_time_s", math.nan)))
        if not bool(getattr(plan, "ok", False)):
            c.planner_failures += 1
            status = getattr(plan, "status", "?")
            self.core.on_planner_failure(f"planner status {status}")
            self._warn("planner", "planner returned %s: %s", status, _failure_detail(plan))
        elif self.core.on_plan(plan, stamp_ns):
            c.plans_accepted += 1
            self._publish(
                "plan", plan_msg(plan, plan_stamp_mono_ns=stamp_ns, mono_to_wall_ns=wall - now_ns)
            )
        else:
            c.planner_failures += 1
        try:
            self._publish(
                "solver",
                solver_msg(plan, overruns=c.planner_overruns, failures=c.planner_failures,
                           wall_ns=wall),
            )  # fmt: skip
        except (AttributeError, TypeError, ValueError) as e:  # a foreign plan type
            self._warn("telemetry", "solver telemetry: %s", e)

    def _died(self, detail: str) -> None:
        self.counters.planner_deaths += 1
        self.counters.planner_failures += 1
        self.core.on_planner_failure(f"planner process died: {detail}")
        log.error("planner process died (%s); restarting it in the background", detail)
        old, self._runner = self._runner, None
        if old is not None:
            old.close(timeout_s=0.0)

        def restart() -> None:
            runner = PlannerRunner(self._factory, dict(self._section))
            try:
                runner.start()
            except DriveError as e:
                log.error("planner restart failed: %s", e)
                return
            if self._closed:
                runner.close()
            else:
                self._started(runner)
                self._runner = runner

        self._restart = threading.Thread(target=restart, name="planner-restart", daemon=True)
        self._restart.start()


def _failure_detail(plan: Any) -> str:
    """What a failed plan says about itself: its message, else iterations, violation, time."""
    message = str(getattr(plan, "message", "") or "")
    if message:
        return message
    parts = []
    for label, name in (
        ("angular it", "iterations_angular"),
        ("velocity it", "iterations_velocity"),
    ):
        value = getattr(plan, name, None)
        if value is not None:
            parts.append(f"{label} {value}")
    violation = getattr(plan, "max_violation_m", None)
    if violation is not None and math.isfinite(violation):
        parts.append(f"largest violation {violation:.3f} m")
    solve_s = getattr(plan, "solve_time_s", None)
    if solve_s is not None and math.isfinite(solve_s):
        parts.append(f"{solve_s * 1e3:.0f} ms")
    return ", ".join(parts) or "no detail"
