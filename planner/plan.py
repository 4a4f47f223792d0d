"""The planner's result object."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: statuses of a plan; only the first three are usable (``Plan.ok``): ``deadline`` is the best
#: iterate that keeps every true constraint when the solve ran out of time
STATUSES = ("solved", "solved_inaccurate", "deadline", "max_iterations", "infeasible", "error")


#: the statuses of a plan that may be executed (:attr:`Plan.ok`)
USABLE_STATUSES = ("solved", "solved_inaccurate", "deadline")


@dataclass(frozen=True)
class Plan:
    """A planned trajectory with how it was obtained.

    Attributes
    ----------
    t_s
        ``(N+1,)`` time grid relative to the plan's stamp, ``t_s[0] == 0``.
    x_m, y_m, theta_rad, theta_dot_radps, v_mps
        ``(N+1,)`` states; ``[0]`` is the state the plan started from.
    theta_ddot_radps2, v_cmd_mps
        ``(N,)`` inputs; input ``k`` acts over ``(t_s[k], t_s[k+1]]``.
    status
        ``"solved" | "solved_inaccurate" | "deadline" | "max_iterations" | "infeasible" |
        "error"``.
    iterations_angular, iterations_velocity
        QP solves of each layer (the joint solver counts its QPs in both). A plan of
        :class:`~planner.mpc.MpcPlanner` counts every solve of its tick (its retries and extra
        guesses too), as do ``qp_solves``, ``qp_time_s``, ``build_time_s`` and ``guesses``.
    solve_time_s
        Wall time of the solve (``time.perf_counter``; the whole tick for an MPC plan).
    max_violation_m
        Largest penetration of the true (nonlinear) collision constraints, ``>= 0``.
    max_bound_violation
        Largest violation of the box, acceleration and curvature bounds (their own units).
    cost_terms
        The true cost split into ``yaw_accel``, ``jerk``, ``terminal`` (and ``total``).
    message
        Why a plan is not ``ok`` (OSQP status text, exception), empty otherwise.
    max_slack_m
        Largest collision slack of the last QP(s) (0 for IPOPT, which has none).
    warm_started
        Whether the solve started from the previous plan (else from ``solver.cold_guess``).
    braking_retry
        A cold start solved again from the braking guess because the cold guess failed
        (``solver.cold_retry_braking``): this is that solve's plan if ``ok``, else both
        failed (``message`` gives both reasons). ``solve_time_s`` is then both solves' time.
    """

    t_s: FloatArray
    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    theta_dot_radps: FloatArray
    v_mps: FloatArray
    theta_ddot_radps2: FloatArray
    v_cmd_mps: FloatArray
    status: str
    iterations_angular: int
    iterations_velocity: int
    solve_time_s: float
    max_violation_m: float
    max_bound_violation: float
    cost_terms: dict[str, float] = field(default_factory=dict)
    solver: str = ""
    message: str = ""
    max_slack_m: float = 0.0
    warm_started: bool = False
    braking_retry: bool = False
    qp_solves: int = 0
    qp_time_s: float = 0.0
    build_time_s: float = 0.0
    guesses: int = 1

    @property
    def ok(self) -> bool:
        """Whether the plan may be executed (a status of :data:`USABLE_STATUSES`)."""
        return self.status in USABLE_STATUSES

    @property
    def iterations(self) -> int:
        """Total SCP iterations (outer loop passes)."""
        return max(self.iterations_angular, self.iterations_velocity)

    @property
    def cost(self) -> float:
        """The true total cost."""
        return self.cost_terms.get("total", float("nan"))
