"""Sampling a stamped plan at the current time, and keeping the last good plan for fallback.

A plan (``planner.Plan``, fields in CONTRACT.md) starts at the state estimate it was solved
from; the daemon stamps it with that estimate's monotonic time. Sampling at ``now`` uses
``t = (now - stamp) + lookahead`` on the plan's own grid ``t_s``, so the age of the plan is
compensated on every use: states are interpolated linearly, the inputs (``v_cmd_mps``,
``theta_ddot_radps2``) are held over their step (the planner's zero-order hold).

Fallback: :class:`PlanHolder` keeps the newest *good* plan. When the planner fails or is late,
sampling the held plan at the current time is exactly "the previous plan shifted in time"; the
safety gate bounds how long that goes on (``safety.fallback_horizon_s``).

This module only needs the plan's arrays, so it does not import ``planner``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

_STATE_FIELDS = ("x_m", "y_m", "theta_rad", "theta_dot_radps", "v_mps")
_INPUT_FIELDS = ("theta_ddot_radps2", "v_cmd_mps")


class PlanLike(Protocol):
    """The fields of ``planner.Plan`` the sampler reads."""

    @property
    def t_s(self) -> NDArray[np.float64]: ...
    @property
    def x_m(self) -> NDArray[np.float64]: ...
    @property
    def y_m(self) -> NDArray[np.float64]: ...
    @property
    def theta_rad(self) -> NDArray[np.float64]: ...
    @property
    def theta_dot_radps(self) -> NDArray[np.float64]: ...
    @property
    def v_mps(self) -> NDArray[np.float64]: ...
    @property
    def theta_ddot_radps2(self) -> NDArray[np.float64]: ...
    @property
    def v_cmd_mps(self) -> NDArray[np.float64]: ...
    @property
    def ok(self) -> bool: ...


def plan_problem(plan: Any) -> str | None:
    """Why a plan cannot be followed (``None`` if it can): shapes, grid, non-finite values."""
    try:
        t = np.asarray(plan.t_s, dtype=float)
        if t.ndim != 1 or t.size < 2:
            return "t_s must have at least 2 points"
        if t[0] != 0.0 or not np.all(np.diff(t) > 0.0):
            return "t_s must start at 0 and increase"
        for name in _STATE_FIELDS:
            if np.asarray(getattr(plan, name)).shape != t.shape:
                return f"{name} must have {t.size} points"
        for name in _INPUT_FIELDS:
            if np.asarray(getattr(plan, name)).shape != (t.size - 1,):
                return f"{name} must have {t.size - 1} points"
        for name in ("t_s", *_STATE_FIELDS, *_INPUT_FIELDS):
            if not np.all(np.isfinite(np.asarray(getattr(plan, name), dtype=float))):
                return f"{name} has a non-finite value"
    except (AttributeError, TypeError, ValueError) as e:
        return f"not a plan: {e}"
    return None


@dataclass(frozen=True, slots=True)
class StampedPlan:
    """A plan and the monotonic time (ns) of the state it starts from."""

    plan: PlanLike
    stamp_ns: int


@dataclass(frozen=True, slots=True)
class PlanSample:
    """The plan at one time."""

    age_s: float  # now - stamp
    t_s: float  # where on the plan's grid (age + lookahead, clipped to the grid)
    beyond_horizon: bool  # the time asked for is past the plan's end: last point held
    remaining_s: float  # plan time left after t_s
    x_m: float
    y_m: float
    theta_rad: float
    yaw_rate_radps: float
    speed_mps: float  # the planned body velocity
    speed_cmd_mps: float  # the planned commanded velocity (the speed controller's setpoint)
    accel_mps2: float  # the planned body acceleration over the current step
    theta_ddot_radps2: float


def sample_plan(stamped: StampedPlan, now_ns: int, *, lookahead_s: float = 0.0) -> PlanSample:
    """Sample a plan at ``now_ns`` (+ ``lookahead_s``), compensating its age."""
    plan = stamped.plan
    t = np.asarray(plan.t_s, dtype=float)
    age_s = (now_ns - stamped.stamp_ns) / 1e9
    query = age_s + lookahead_s
    beyond = query > t[-1]
    q = min(max(query, 0.0), float(t[-1]))
    # the step holding q: t[i] <= q < t[i+1]; the last point belongs to the last step
    # (1 us of slack: a stamp in ns and a grid of k * dt_s disagree in the last bits)
    i = min(max(int(np.searchsorted(t, q + 1e-6, side="right")) - 1, 0), t.size - 2)
    v = np.asarray(plan.v_mps, dtype=float)

    def at(name: str) -> float:
        return float(np.interp(q, t, np.asarray(getattr(plan, name), dtype=float)))

    return PlanSample(
        age_s=age_s,
        t_s=q,
        beyond_horizon=bool(beyond),
        remaining_s=max(float(t[-1]) - query, 0.0),
        x_m=at("x_m"),
        y_m=at("y_m"),
        theta_rad=at("theta_rad"),
        yaw_rate_radps=at("theta_dot_radps"),
        speed_mps=at("v_mps"),
        speed_cmd_mps=float(np.asarray(plan.v_cmd_mps, dtype=float)[i]),
        accel_mps2=float((v[i + 1] - v[i]) / (t[i + 1] - t[i])),
        theta_ddot_radps2=float(np.asarray(plan.theta_ddot_radps2, dtype=float)[i]),
    )


@dataclass(slots=True)
class PlanHolderCounters:
    """Plans offered, accepted and rejected (by reason)."""

    offered: int = 0
    accepted: int = 0
    rejected_not_ok: int = 0
    rejected_invalid: int = 0
    rejected_old: int = 0


class PlanHolder:
    """Keeps the newest good plan; a failed or malformed plan leaves the previous one in place.

    ``planner_ok`` is false after a rejected plan until the next good one: the safety gate
    starts the fallback on it (and on a plan that gets too old).
    """

    def __init__(self) -> None:
        self._current: StampedPlan | None = None
        self.planner_ok = True
        self.last_problem = ""
        self.counters = PlanHolderCounters()

    @property
    def current(self) -> StampedPlan | None:
        """The plan being followed, or ``None`` before the first good one."""
        return self._current

    @property
    def stamp_ns(self) -> int | None:
        """Stamp of the plan being followed (for the gate's plan-age check)."""
        return None if self._current is None else self._current.stamp_ns

    def offer(self, stamped: StampedPlan) -> bool:
        """Offer a new plan; return whether it is now the plan being followed."""
        self.counters.offered += 1
        problem = None
        if not bool(getattr(stamped.plan, "ok", False)):
            self.counters.rejected_not_ok += 1
            problem = f"planner status {getattr(stamped.plan, 'status', '?')}"
        elif (p := plan_problem(stamped.plan)) is not None:
            self.counters.rejected_invalid += 1
            problem = p
        elif self._current is not None and stamped.stamp_ns < self._current.stamp_ns:
            self.counters.rejected_old += 1
            problem = "older than the plan being followed"
        if problem is not None:
            self.planner_ok = False
            self.last_problem = problem
            return False
        self._current = stamped
        self.planner_ok = True
        self.last_problem = ""
        self.counters.accepted += 1
        return True

    def mark_failed(self, reason: str) -> None:
        """The planner raised or overran: keep the previous plan, report not ok."""
        self.planner_ok = False
        self.last_problem = reason

    def sample(self, now_ns: int, *, lookahead_s: float = 0.0) -> PlanSample | None:
        """Sample the plan being followed (``None`` before the first good plan)."""
        if self._current is None:
            return None
        return sample_plan(self._current, now_ns, lookahead_s=lookahead_s)
