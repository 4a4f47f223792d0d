"""Receding-horizon wrapper: one solver set up once, warm-started from the previous plan."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from planner.am import AmSolver, make_plan
from planner.errors import SolverError
from planner.joint import JointSolver
from planner.models import angular_maps
from planner.plan import Plan
from planner.problem import AnyObstacle, EgoState, Goal, PlannerConfig, StaticCircles
from planner.scp import (
    Scene,
    braking_guess,
    cold_guess,
    goal_arc_guess,
    held_head_on,
    lateral_guess,
    make_scene,
    roll,
    straight_guess,
)

FloatArray = NDArray[np.float64]


#: the guesses ``solver.extra_guesses`` can name
EXTRA_GUESSES: dict[str, Callable[[Scene], tuple[FloatArray, FloatArray]]] = {
    "straight": straight_guess,
    "goal_arc": goal_arc_guess,
    "braking": braking_guess,
    "left": lambda scene: lateral_guess(scene, scene.config.solver.lateral_guess_offset_m),
    "right": lambda scene: lateral_guess(scene, -scene.config.solver.lateral_guess_offset_m),
}


#: the guesses a plan held back head-on is solved from again (``solver.head_on_guesses``)
HEAD_ON_GUESSES = ("left", "right")


def shift_inputs(plan: Plan, elapsed_s: float, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """The previous plan's inputs re-sampled on a grid starting ``elapsed_s`` later.

    Input ``k`` of a plan acts over ``(t_k, t_k+1]``; the new input ``j`` takes the old input
    active at the middle of its interval. Past the old horizon ``θ̈`` is 0 and ``v_c`` holds.
    """
    n = len(plan.v_cmd_mps)
    t_mid = elapsed_s + (np.arange(n) + 0.5) * dt_s
    idx = np.floor(t_mid / dt_s).astype(int)
    beyond = idx >= n
    idx = np.clip(idx, 0, n - 1)
    theta_ddot = np.where(beyond, 0.0, plan.theta_ddot_radps2[idx])
    v_cmd = plan.v_cmd_mps[idx]
    return theta_ddot, v_cmd


def realign_heading(
    plan: Plan,
    elapsed_s: float,
    theta_ddot: FloatArray,
    state: tuple[float, float, float, float, float],
    config: PlannerConfig,
) -> FloatArray:
    """The shifted ``θ̈`` re-aligned to the measured heading and yaw rate.

    The guess replays the previous plan's angular accelerations from the state measured now.
    Its heading is a double integrator of ``θ̈``: a yaw-rate error at the start (the car lags
    its plan) stays for the whole horizon and the heading error grows linearly, so a guess
    along a bend runs wide by ``½ Δθ̇ v T`` (5 m at 0.045 rad/s, 10 m/s, 5 s). Here each
    ``θ̈_k`` is the shifted one plus a critically damped feedback
    ``ω²(θ^p_k - θ_k) + 2ω(θ̇^p_k - θ̇_k)`` onto the previous plan's heading ``θ^p`` re-timed
    (``ω = solver.warm_start_heading_bandwidth_radps``; past the old horizon the heading
    goes on at its last yaw rate), kept within ``|θ̈| ≤ θ̈_max`` and
    ``|θ̇| ≤ min(θ̇_max, κ_max v)`` along the previous plan's speeds. With no error the
    guess is the plain shift; ``ω = 0`` returns it unchanged.
    """
    omega = config.solver.warm_start_heading_bandwidth_radps
    theta_ddot = np.asarray(theta_ddot, dtype=float)
    if omega <= 0.0:
        return theta_ddot
    lim, dt = config.limits, config.dt_s
    n = theta_ddot.size
    t = elapsed_s + np.arange(n + 1) * dt
    beyond = np.maximum(t - plan.t_s[-1], 0.0)
    theta_ref = np.interp(t, plan.t_s, plan.theta_rad) + beyond * plan.theta_dot_radps[-1]
    rate_ref = np.interp(t, plan.t_s, plan.theta_dot_radps)
    rate_max = np.minimum(
        lim.yaw_rate_max_radps, lim.curvature_max_1pm * np.interp(t, plan.t_s, plan.v_mps)
    )
    kp, kd = omega**2, 2.0 * omega
    theta, rate = float(state[2]), float(state[3])
    out = [0.0] * n
    # plain floats: a loop over numpy scalars costs several times more
    theta_ref, rate_ref, rate_max = theta_ref.tolist(), rate_ref.tolist(), rate_max.tolist()
    theta_ddot = theta_ddot.tolist()
    for k in range(n):
        # the heading error wrapped: a measured heading wrapped to (-π, π] against a plan's
        # continuous one must not read as a turn of 2π
        error = math.remainder(theta_ref[k] - theta, 2.0 * math.pi)
        a = theta_ddot[k] + kp * error + kd * (rate_ref[k] - rate)
        # the yaw rate into its bound as far as one step of θ̈ can take it: θ̈_max wins (a
        # yaw rate above a bound that fell, e.g. κ_max v as the plan slows to a stop, comes
        # down at θ̈_max, as the angular layer's decay allowance lets it)
        lo, hi = (-rate_max[k + 1] - rate) / dt, (rate_max[k + 1] - rate) / dt
        a = min(max(a, lo), hi)
        a = min(max(a, -lim.yaw_accel_max_radps2), lim.yaw_accel_max_radps2)
        out[k] = a
        theta += dt * rate + 0.5 * dt**2 * a  # the heading recursion of planner.models
        rate += dt * a
    return np.asarray(out, dtype=float)


def still_describes(config: PlannerConfig, prev: Plan, elapsed_s: float, ego: EgoState) -> bool:
    """Whether the car is where ``prev`` has it ``elapsed_s`` in: speed and position within
    ``solver.warm_start_max_speed_error_mps`` and ``..._position_error_m``."""
    settings = config.solver
    t = prev.t_s
    speed = float(np.interp(elapsed_s, t, prev.v_mps))
    dx = float(np.interp(elapsed_s, t, prev.x_m)) - ego.x_m
    dy = float(np.interp(elapsed_s, t, prev.y_m)) - ego.y_m
    return (
        abs(speed - ego.v_mps) <= settings.warm_start_max_speed_error_mps
        and math.hypot(dx, dy) <= settings.warm_start_max_position_error_m
    )


def warm_guess(
    config: PlannerConfig, prev: Plan, prev_stamp_s: float, ego: EgoState, stamp_s: float
) -> tuple[tuple[FloatArray, FloatArray], float] | None:
    """The warm start at ``stamp_s`` from plan ``prev`` made at ``prev_stamp_s``.

    ``((θ̈, v_c), previous command)``: ``prev`` shifted by the elapsed time, its heading
    re-aligned to ``ego`` (:func:`realign_heading`), and its command in force; ``None`` unless
    ``prev`` is finite, not older than its horizon and still describes the car
    (:func:`still_describes`).
    """
    dt = config.dt_s
    elapsed = stamp_s - prev_stamp_s
    usable = (
        math.isfinite(elapsed)
        and 0.0 <= elapsed < config.horizon_steps * dt
        and bool(np.all(np.isfinite(prev.v_cmd_mps)))
        and bool(np.all(np.isfinite(prev.theta_ddot_radps2)))
        and still_describes(config, prev, elapsed, ego)
    )
    if not usable:
        return None
    theta_ddot, v_cmd = shift_inputs(prev, elapsed, dt)
    theta_ddot = realign_heading(prev, elapsed, theta_ddot, ego.as_tuple(), config)
    k = int(np.clip(round(elapsed / dt) - 1, 0, len(prev.v_cmd_mps) - 1))
    return (theta_ddot, v_cmd), float(prev.v_cmd_mps[k])


#: a plan breaks a rule priced by an exact penalty when its shortfall exceeds this (m)
PENALTY_SHORTFALL_M = 1e-3


def penalized(config: PlannerConfig, plan: Plan) -> bool:
    """Whether ``plan`` breaks the following distance or the road-edge margin by more than
    :data:`PENALTY_SHORTFALL_M` (their exact penalties ``w (φ + φ²)`` in its cost)."""
    weights = {
        "following": config.safety.weight,
        "edge_margin": config.solver.edge_margin_weight,
    }
    return any(
        plan.cost_terms.get(name, 0.0) > w * PENALTY_SHORTFALL_M for name, w in weights.items()
    )


def tick_work(chosen: Plan, solves: Sequence[Plan]) -> Plan:
    """``chosen`` (one of ``solves``, the solves of one tick) with the work of them all: its
    guesses, iterations, QP solves and QP times summed over them (each may be such a sum)."""
    return dataclasses.replace(
        chosen,
        guesses=sum(p.guesses for p in solves),
        iterations_angular=sum(p.iterations_angular for p in solves),
        iterations_velocity=sum(p.iterations_velocity for p in solves),
        qp_solves=sum(p.qp_solves for p in solves),
        qp_time_s=sum(p.qp_time_s for p in solves),
        build_time_s=sum(p.build_time_s for p in solves),
    )


def _reason(plan: Plan) -> str:
    """A failed plan's status and message, or its iterations and violation if it has none."""
    detail = plan.message or (
        f"{plan.iterations} iterations, largest violation {plan.max_violation_m:.3f} m"
    )
    return f"{plan.status}: {detail}"


class MpcPlanner:
    """The planner the daemon calls every tick.

    Parameters
    ----------
    config
        The validated ``[planner]`` section; fixes the horizon and thus the QP patterns.
    solver
        ``"am"`` (alternating minimization, the default) or ``"joint"`` (the SCP baseline).
    """

    def __init__(self, config: PlannerConfig, solver: Literal["am", "joint"] = "am") -> None:
        self.config = config
        self.actuator = config.actuator.build()
        self._maps = angular_maps(config.horizon_steps, config.dt_s)
        if solver == "am":
            self._solver: AmSolver | JointSolver = AmSolver(config)
        elif solver == "joint":
            self._solver = JointSolver(config)
        else:
            raise ValueError(f"solver: must be 'am' or 'joint', got {solver!r}")
        self.solver_name = solver
        self._last: Plan | None = None
        self._last_stamp_s = 0.0
        self._ticks = 0
        self._head_on_lost_at: int | None = None  # the tick the head-on guesses last lost
        self._trees: dict[int, tuple[StaticCircles, Any]] = {}

    def reset(self) -> None:
        """Forget the previous plan: the next tick is a cold start."""
        self._last = None
        self._head_on_lost_at = None

    @property
    def last_plan(self) -> Plan | None:
        """The most recent successful plan, the one the next tick warm-starts from (``None``
        before the first success or after :meth:`reset`)."""
        return self._last

    def scene(
        self,
        ego: EgoState,
        goal: Goal,
        obstacles: Sequence[AnyObstacle] = (),
        v_cmd_prev_mps: float | None = None,
    ) -> Scene:
        """The arrays one solve works on (validates the obstacles' horizon)."""
        return make_scene(
            self.config,
            self.actuator,
            ego=ego,
            goal=goal,
            obstacles=obstacles,
            v_cmd_prev_mps=v_cmd_prev_mps,
            maps=self._maps,
            tree_cache=self._trees,
        )

    def _solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None,
        deadline_at: float | None = None,
        shift_steps: int = 0,
    ) -> Plan:
        """One solve; a :class:`SolverError` becomes a plan with status ``error``."""
        t0 = time.perf_counter()  # an error plan's time includes the solve that raised
        try:
            return self._solver.solve(
                scene, guess, deadline_at=deadline_at, shift_steps=shift_steps
            )
        except SolverError as e:
            fallback = guess if guess is not None else cold_guess(scene)
            return make_plan(
                scene,
                roll(scene, *fallback),
                status="error",
                it_ang=0,
                it_vel=0,
                t_start=t0,
                solver=self.solver_name,
                message=str(e),
            )

    def _retry_braking(self, scene: Scene, failed: Plan, deadline_at: float) -> Plan:
        """The failed cold start solved again from :func:`planner.scp.braking_guess`.

        Its plan if that succeeds, else the first failure with both reasons; either way marked
        ``braking_retry`` and with the time of both solves and the guess, which is what the
        tick took. Not retried where both guesses command the same speeds (at a standstill),
        nor once the tick's deadline has passed.
        """
        t0 = time.perf_counter()
        guess = braking_guess(scene)
        if np.array_equal(guess[1], cold_guess(scene)[1]) or t0 >= deadline_at:
            return failed
        retry = self._solve(scene, guess, deadline_at)
        took_s = failed.solve_time_s + (time.perf_counter() - t0)
        if retry.ok:
            return dataclasses.replace(
                tick_work(retry, (failed, retry)), solve_time_s=took_s, braking_retry=True
            )
        message = f"{_reason(failed)}; from the braking guess: {_reason(retry)}"
        return dataclasses.replace(
            tick_work(failed, (failed, retry)),
            solve_time_s=took_s,
            message=message,
            braking_retry=True,
        )

    def _extra_guesses(
        self,
        scene: Scene,
        first: Plan,
        t0: float,
        deadline_at: float,
        *,
        names: Sequence[str],
        tried: set[str],
    ) -> tuple[Plan, bool]:
        """``names`` solved while the tick has time (those in ``tried``, solved earlier in the
        tick, are not solved again; the others are added); the best feasible plan, and whether
        it came from one of them.

        Each guess is a basin the SCP may settle in (behind a slow lead, or past it); the plan
        of lowest true cost among those that are ``ok`` is kept, else the first plan. A guess is
        not started unless a solve as long as the longest of the tick so far still fits.
        """
        best = first
        solves = [first]
        longest = first.solve_time_s / max(first.guesses, 1)
        for name in names:
            if name in tried:
                continue
            if time.perf_counter() + longest >= deadline_at:
                break
            tried.add(name)
            guess = EXTRA_GUESSES[name](scene)
            plan = self._solve(scene, guess, deadline_at)
            longest = max(longest, plan.solve_time_s)
            solves.append(plan)
            if plan.ok and (not best.ok or plan.cost < best.cost):
                best = plan
        # a plan from an extra guess is a cold start, whatever the first one was
        warm = first.warm_started if best is first else False
        plan = dataclasses.replace(
            tick_work(best, solves), solve_time_s=time.perf_counter() - t0, warm_started=warm
        )
        return plan, best is not first

    @staticmethod
    def _held_head_on(scene: Scene, plan: Plan) -> bool:
        """:func:`planner.scp.held_head_on` of a plan of ``scene``."""
        return held_head_on(scene, roll(scene, plan.theta_ddot_radps2, plan.v_cmd_mps))

    def warm_guess(
        self, ego: EgoState, stamp_s: float
    ) -> tuple[tuple[FloatArray, FloatArray], float] | None:
        """The warm start at ``stamp_s`` from the last good plan (see :func:`warm_guess`)."""
        if self._last is None:
            return None
        return warm_guess(self.config, self._last, self._last_stamp_s, ego, stamp_s)

    def plan(
        self,
        ego: EgoState,
        goal: Goal,
        obstacles: Sequence[AnyObstacle] = (),
        *,
        stamp_s: float,
        warm_start: bool = True,
        v_cmd_prev_mps: float | None = None,
    ) -> Plan:
        """Plan from ``ego`` at time ``stamp_s`` (any monotonic clock, seconds).

        Warm start: the previous successful plan shifted by ``stamp_s - previous stamp``, used
        when it is finite, not older than its horizon and still describes the car (its speed
        and position then within ``solver.warm_start_max_*`` of ``ego``); otherwise the cold guess
        (``solver.cold_guess``, by default a straight line at the current speed); a warm start
        that fails, or that keeps a shortfall of a penalized rule (:func:`penalized`), is solved
        again from the cold guess (the cheaper plan kept), and a cold start that fails once more
        from the braking guess (``solver.cold_retry_braking``,
        :func:`planner.scp.braking_guess`), all within the deadline; a tick whose plan failed
        also tries ``solver.extra_guesses``. A failed solve
        is never a warm start: its iterate is what failed (an infeasible or unconverged guess
        would make every later tick fail from it too).
        The previous command (for the jerk cost) defaults to the previous plan's command now
        in force, else the current speed. Bad inputs raise (``ValueError`` subclasses); a failed
        solve is *returned* with ``ok == False`` and the reason in ``status``/``message``.

        Deadline: the tick (scene, every guess, every solve) never runs past
        ``solver.deadline_s``; a solve stopped there returns its best iterate that keeps every
        true constraint (status ``deadline``, usable) or fails. ``solver.extra_guesses`` are
        solved (on a cold start and every ``solver.extra_guesses_every`` ticks) while a solve
        as long as the longest of the tick still fits, and the feasible plan of lowest cost is
        kept. A plan an obstacle ahead holds back head-on (:func:`planner.scp.held_head_on`)
        is solved from both lane-change guesses as well (``solver.head_on_guesses``; after
        they lost, again every ``solver.extra_guesses_every`` ticks). The plan's
        ``solve_time_s`` is the whole tick's, and its iterations and QPs all its solves'.
        """
        t0 = time.perf_counter()
        guess = None
        shift = 0
        if warm_start:
            warm = self.warm_guess(ego, stamp_s)
            if warm is not None:
                guess, v_prev = warm
                v_cmd_prev_mps = v_prev if v_cmd_prev_mps is None else v_cmd_prev_mps
                shift = round((stamp_s - self._last_stamp_s) / self.config.dt_s)
        own = self.config.solver.deadline_s
        deadline_at = math.inf if own is None else t0 + own
        scene = self.scene(ego, goal, obstacles, v_cmd_prev_mps)
        plan = dataclasses.replace(
            self._solve(scene, guess, deadline_at, shift), warm_started=guess is not None
        )
        settings = self.config.solver
        retry = (
            guess is not None
            and (not plan.ok or penalized(self.config, plan))
            and settings.warm_retry_cold
        )
        if retry and time.perf_counter() < deadline_at:
            # a warm start that failed: its basin is gone (the car left the shifted plan, or
            # the scene changed); the tick starts over from the cold guess. One that kept a
            # penalty's shortfall keeps its plan unless the cold start does better.
            failed = not plan.ok
            cold = self._solve(scene, None, deadline_at)
            better = cold.ok and (failed or cold.cost < plan.cost)
            if failed:
                message = cold.message if cold.ok else f"{_reason(plan)}; cold: {_reason(cold)}"
            else:
                message = cold.message if better else plan.message
            chosen = cold if better else plan
            plan = dataclasses.replace(
                tick_work(chosen, (plan, cold)),
                message=message,
                warm_started=chosen is plan and plan.warm_started,
            )
            if failed and not cold.ok:
                guess = None  # the braking retry below, as for a cold start
        if guess is None and not plan.ok and settings.cold_retry_braking:
            plan = self._retry_braking(scene, plan, deadline_at)
        # the other basins on their ticks, and on every tick whose plan failed
        due = guess is None or self._ticks % settings.extra_guesses_every == 0 or not plan.ok
        tried: set[str] = set()
        if settings.extra_guesses and due:
            plan, _ = self._extra_guesses(
                scene, plan, t0, deadline_at, names=settings.extra_guesses, tried=tried
            )
        # behind a car in line with it: a saddle the SCP does not leave by itself. Once the
        # lane-change plans lost to the held one, they are tried again every
        # extra_guesses_every ticks (the basins change slowly)
        rested = (
            self._head_on_lost_at is None
            or self._ticks - self._head_on_lost_at >= settings.extra_guesses_every
        )
        if settings.head_on_guesses and plan.ok and rested and self._held_head_on(scene, plan):
            plan, left_it = self._extra_guesses(
                scene, plan, t0, deadline_at, names=HEAD_ON_GUESSES, tried=tried
            )
            self._head_on_lost_at = None if left_it else self._ticks
        self._ticks += 1
        plan = dataclasses.replace(plan, solve_time_s=time.perf_counter() - t0)
        if plan.ok:
            self._last = plan
            self._last_stamp_s = stamp_s
        return plan
