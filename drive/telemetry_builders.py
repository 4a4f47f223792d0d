"""Building the telemetry messages from the daemon's objects, and inputs for the planner.

Pure functions, so the control loop only calls them and hands the result to the publisher:
:func:`state_msg`, :func:`safety_state_msg`, :func:`safety_event_msg`, :func:`plan_msg`,
:func:`solver_msg`; and :func:`obstacle_arrays`, which resamples an :class:`ObstaclesMsg`
obstacle onto the plan's time grid in the shape of ``planner.Obstacle`` (``x_m``, ``y_m``,
``theta_rad`` sampled at ``t = 0..N`` steps, ``circle_offsets_m``, ``radius_m``), compensating
the message's age (and ``road_side`` for a road edge's row of circles).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drive.estimator import VehicleState
from drive.messages import (
    Obstacle,
    PlanMsg,
    SafetyCommandsMsg,
    SafetyEventMsg,
    SafetyStateMsg,
    SolverMsg,
    StateMsg,
    finite_or_none,
)
from drive.safety import GateCommands, SafetyEvent, SafetyGate


def _age(stamp_ns: int | None, now_ns: int) -> float | None:
    return None if stamp_ns is None else (now_ns - stamp_ns) / 1e9


def state_msg(state: VehicleState, *, now_mono_ns: int, wall_ns: int) -> StateMsg:
    """The state estimate with the age of each source at ``now_mono_ns``."""
    return StateMsg(
        stamp_ns=wall_ns,
        x_m=finite_or_none(state.x_m),
        y_m=finite_or_none(state.y_m),
        theta_rad=finite_or_none(state.theta_rad),
        pose_source=state.pose_source,
        pose_age_s=_age(state.pose_stamp_ns, now_mono_ns),
        speed_mps=finite_or_none(state.speed_mps),
        speed_age_s=_age(state.speed_stamp_ns, now_mono_ns),
        yaw_rate_radps=finite_or_none(state.yaw_rate_radps),
        yaw_rate_age_s=_age(state.yaw_rate_stamp_ns, now_mono_ns),
        yaw_rate_bias_radps=finite_or_none(state.yaw_rate_bias_radps),
        accel_lon_mps2=finite_or_none(state.accel_lon_mps2),
        steer_wheel_angle_rad=finite_or_none(state.steer_wheel_angle_rad),
        steer_age_s=_age(state.steer_stamp_ns, now_mono_ns),
    )


def safety_state_msg(gate: SafetyGate, commands: GateCommands, *, wall_ns: int) -> SafetyStateMsg:
    """Gate state, latched faults, counters and the commands of this tick."""
    c = gate.counters
    return SafetyStateMsg(
        stamp_ns=wall_ns,
        state=gate.state.value,
        faults=sorted(gate.faults),
        ready=gate.ready,
        not_ready=gate.not_ready,
        ready_once_released=gate.ready_once_released,
        counters={
            "ticks": c.ticks,
            "engagements": c.engagements,
            "engage_refused": c.engage_refused,
            "overrides": c.overrides,
            "faults": c.faults,
            "fallbacks": c.fallbacks,
            "stops": c.stops,
            "aeb_activations": c.aeb_activations,
        },
        faults_by_name=dict(c.by_fault),
        commands=SafetyCommandsMsg(**commands.as_quantities()),
    )


def safety_event_msg(event: SafetyEvent, *, mono_to_wall_ns: int) -> SafetyEventMsg:
    """A gate event; its monotonic stamp is moved to wall time by ``mono_to_wall_ns``."""
    return SafetyEventMsg(
        stamp_ns=max(event.stamp_ns + mono_to_wall_ns, 0),
        kind=event.kind,
        state_from=event.state_from,
        state_to=event.state_to,
        reason=event.reason,
        detail=event.detail,
    )


def _floats(values: Any) -> list[float]:
    return [float(v) for v in np.asarray(values, dtype=float)]


def plan_msg(plan: Any, *, plan_stamp_mono_ns: int, mono_to_wall_ns: int) -> PlanMsg:
    """The plan being followed (fields of ``planner.Plan``)."""
    return PlanMsg(
        stamp_ns=max(plan_stamp_mono_ns + mono_to_wall_ns, 0),
        plan_stamp_ns=max(plan_stamp_mono_ns + mono_to_wall_ns, 0),
        status=str(getattr(plan, "status", "")),
        t_s=_floats(plan.t_s),
        x_m=_floats(plan.x_m),
        y_m=_floats(plan.y_m),
        theta_rad=_floats(plan.theta_rad),
        v_mps=_floats(plan.v_mps),
        v_cmd_mps=_floats(plan.v_cmd_mps),
    )


def solver_msg(plan: Any, *, overruns: int, failures: int, wall_ns: int) -> SolverMsg:
    """Solver statistics of a plan (``status``, iterations, time, violation, cost terms)."""
    cost_terms = getattr(plan, "cost_terms", {}) or {}
    violation = getattr(plan, "max_violation_m", math.nan)
    return SolverMsg(
        stamp_ns=wall_ns,
        status=str(getattr(plan, "status", "error")),
        ok=bool(getattr(plan, "ok", False)),
        iterations_angular=int(getattr(plan, "iterations_angular", 0)),
        iterations_velocity=int(getattr(plan, "iterations_velocity", 0)),
        solve_time_s=float(getattr(plan, "solve_time_s", 0.0)),
        max_violation_m=finite_or_none(float(violation)),
        cost_terms={str(k): finite_or_none(float(v)) for k, v in cost_terms.items()},
        overruns=overruns,
        failures=failures,
        start=(
            "braking_retry"
            if getattr(plan, "braking_retry", False)
            else "warm"
            if getattr(plan, "warm_started", False)
            else "cold"
        ),
    )


@dataclass(frozen=True, slots=True)
class ObstacleTrack:
    """An obstacle's prediction as arrays, read once per message: times relative to the
    message, positions, and the heading unwrapped (interpolated the short way round)."""

    obstacle: Obstacle
    t_s: NDArray[np.float64]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    theta_rad: NDArray[np.float64]

    @classmethod
    def of(cls, obstacle: Obstacle) -> ObstacleTrack:
        """The arrays of ``obstacle``'s trajectory."""
        points = obstacle.trajectory
        return cls(
            obstacle,
            np.fromiter((p.t_s for p in points), dtype=float, count=len(points)),
            np.fromiter((p.x_m for p in points), dtype=float, count=len(points)),
            np.fromiter((p.y_m for p in points), dtype=float, count=len(points)),
            np.unwrap(np.fromiter((p.theta_rad for p in points), dtype=float, count=len(points))),
        )

    def arrays(self, *, age_s: float, t_grid_s: NDArray[np.float64]) -> dict[str, Any]:
        """:func:`obstacle_arrays` of this track."""
        query = np.asarray(t_grid_s, dtype=float) + age_s
        obstacle = self.obstacle
        arrays: dict[str, Any] = {
            "x_m": np.interp(query, self.t_s, self.x_m),
            "y_m": np.interp(query, self.t_s, self.y_m),
            "theta_rad": np.interp(query, self.t_s, self.theta_rad),
            "circle_offsets_m": tuple(obstacle.circle_offsets_m),
            "radius_m": obstacle.radius_m,
        }
        if obstacle.road_side is not None:
            arrays["road_side"] = obstacle.road_side
        return arrays


def obstacle_arrays(
    obstacle: Obstacle, *, age_s: float, t_grid_s: NDArray[np.float64]
) -> dict[str, Any]:
    """An obstacle's trajectory on the plan's grid, as keyword arguments of ``planner.Obstacle``.

    ``age_s`` is the age of the obstacle message at the plan's stamp: the trajectory's time
    ``t_s`` is relative to the message, so the plan's ``t`` is the message's ``t + age_s``.
    Beyond the last predicted point the obstacle is held there (an obstacle with one point is
    static); the heading is interpolated on the unwrapped angle. The daemon's core keeps each
    message's :class:`ObstacleTrack` instead (it resamples the same message every tick); this
    is the one-off form.
    """
    return ObstacleTrack.of(obstacle).arrays(age_s=age_s, t_grid_s=t_grid_s)
