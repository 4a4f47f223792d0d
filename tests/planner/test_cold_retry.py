"""A failed cold start solved once more from the braking guess (``solver.cold_retry_braking``).

``tests/data/planner/overtake_cold_start.npz`` is the first planning request of the closed-loop
bench (``amdrive bench scenarios --scenario occluded-overtake --actuator first-order --latency
0.1 --accel-bound body``, seed 6; tau 0.93 s): the ego at 15.6 m/s, the van 26.6 m ahead at 7.2
m/s, no plan before it. From the straight guess at 15.6 m/s AM runs all 30 iterations and ends
1.0 m inside the van; every cold tick of that run failed the same way for 4 s, so amdrive never
engaged and the bench car hit the van (-2.60 m). From the braking guess, which starts behind
the van, the same solver finds the plan that follows it.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from planner_cases import saved_request

from planner import EgoState, Goal, MpcPlanner, Plan, PlannerConfig
from planner.am import AmSolver
from planner.problem import Obstacle
from planner.scp import braking_guess, cold_guess, make_scene, roll

TAU_S = 0.93


def _saved() -> tuple[PlannerConfig, EgoState, Goal, list[Obstacle]]:
    """The captured request, with the braking retry the only second guess: the head-on
    guesses (``solver.head_on_guesses``, tested in ``test_mpc``) would pass the van."""
    _, config, ego, goal, obstacles = saved_request("overtake_cold_start.npz")
    solver = config.solver.model_copy(update={"head_on_guesses": False})
    return config.model_copy(update={"solver": solver}), ego, goal, obstacles


def _without_retry(config: PlannerConfig) -> PlannerConfig:
    solver = config.solver.model_copy(update={"cold_retry_braking": False})
    return config.model_copy(update={"solver": solver})


def test_the_captured_cold_start_fails_from_the_straight_guess() -> None:
    config, ego, goal, obstacles = _saved()
    scene = MpcPlanner(config).scene(ego, goal, obstacles)
    plan = AmSolver(config).solve(scene, cold_guess(scene))
    assert not plan.ok
    assert plan.max_violation_m > 0.5  # stuck in the van, not an ADMM residual
    # and so does the MPC without the retry
    plan = MpcPlanner(_without_retry(config)).plan(ego, goal, obstacles, stamp_s=0.0)
    assert not plan.ok
    assert not plan.braking_retry


def test_the_mpc_retries_a_failed_cold_start_from_the_braking_guess() -> None:
    config, ego, goal, obstacles = _saved()
    mpc = MpcPlanner(config)
    plan = mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    assert plan.ok, plan.message
    assert plan.braking_retry
    assert not plan.warm_started
    assert plan.max_violation_m <= 1e-3
    assert plan.max_bound_violation <= 1e-3
    # it stays behind the van: the ego ends slower than it started and short of the van's end
    van = obstacles[0]
    assert plan.v_mps[-1] < ego.v_mps - 5.0
    assert plan.x_m[-1] < van.x_m[-1]
    # the next tick warm-starts from it: no retry, no cold start
    nxt = mpc.plan(ego, goal, obstacles, stamp_s=0.1)
    assert nxt.warm_started
    assert not nxt.braking_retry


def test_a_cold_start_that_succeeds_is_not_retried() -> None:
    config = PlannerConfig.model_validate({"actuator": {"model": "first-order", "tau_s": TAU_S}})
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    plan = MpcPlanner(config).plan(ego, Goal(x_m=50.0, y_m=0.0), [], stamp_s=0.0)
    assert plan.ok
    assert not plan.braking_retry


def test_both_failures_are_reported_with_both_solves_time() -> None:
    # the captured overtake under the paper's bound: 0.6 m/s^2 of braking leaves no plan
    # behind the van, and the SCP finds none past it, from either guess
    config, ego, goal, obstacles = _saved()
    config = config.model_copy(
        update={"limits": config.limits.model_copy(update={"accel_bound": "command"})}
    )
    mpc = MpcPlanner(config)
    scene = mpc.scene(ego, goal, obstacles)
    first = AmSolver(config).solve(scene, cold_guess(scene))
    retry = AmSolver(config).solve(scene, braking_guess(scene))
    assert not first.ok and not retry.ok
    plan = mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    assert not plan.ok
    assert plan.braking_retry  # tried, and failed too
    assert plan.status == first.status
    # each reason with its detail: the message, else the iterations and the violation
    reasons = plan.message.split("; from the braking guess: ")
    assert len(reasons) == 2
    for reason in reasons:
        status, detail = reason.split(": ", 1)
        assert status in ("max_iterations", "infeasible", "error")
        assert detail
    assert reasons[0] == f"{first.status}: {first.message or _detail(first)}"
    # the tick's time is both solves' (each the same deterministic solve as above)
    assert plan.solve_time_s > 0.5 * (first.solve_time_s + retry.solve_time_s)
    assert mpc.last_plan is None  # nothing to warm-start from


def _detail(plan: Plan) -> str:
    return f"{plan.iterations} iterations, largest violation {plan.max_violation_m:.3f} m"


@pytest.mark.parametrize("yaw_rate", [0.0, 0.002])  # a stationary car's gyro reads noise
def test_no_retry_of_the_same_speeds_at_a_standstill(yaw_rate: float) -> None:
    config, _, goal, obstacles = _saved()
    mpc = MpcPlanner(config)
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, theta_dot_radps=yaw_rate, v_mps=0.0)
    scene = mpc.scene(ego, goal, obstacles)
    assert np.array_equal(braking_guess(scene)[1], cold_guess(scene)[1])
    failed = dataclasses.replace(
        AmSolver(config).solve(scene, cold_guess(scene)), status="max_iterations"
    )
    assert mpc._retry_braking(scene, failed, math.inf) is failed


@pytest.mark.parametrize("bound", ["body", "command"])
def test_the_braking_guess_brakes_as_hard_as_the_bound_allows(bound: str) -> None:
    config = PlannerConfig.model_validate(
        {"limits": {"accel_bound": bound}, "actuator": {"model": "first-order", "tau_s": TAU_S}}
    )
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    scene = make_scene(
        config, config.actuator.build(), ego=ego, goal=Goal(x_m=80.0, y_m=0.0), obstacles=[]
    )
    theta_ddot, v_cmd = braking_guess(scene)
    traj = roll(scene, theta_ddot, v_cmd)
    dt, a_min = config.dt_s, config.limits.accel_min_mps2
    assert np.all(theta_ddot == 0.0)  # the straight cold guess's heading
    assert np.all(v_cmd >= 0.0)
    if bound == "body":
        accel = np.diff(traj.v_mps) / dt
        assert accel.min() >= a_min - 1e-9
        assert accel[0] == pytest.approx(a_min)  # full braking while it is moving
        assert np.all(v_cmd[-20:] == 0.0)  # commanded to a standstill
        assert traj.v_mps[-1] < 0.5  # the first-order lag's tail
    else:
        step = (v_cmd - traj.v_mps[:-1]) / dt
        assert step.min() >= a_min - 1e-9
        assert step[0] == pytest.approx(a_min)
        cap = (1.0 - math.exp(-dt / TAU_S)) * a_min  # what that leaves the body: -0.61 m/s^2
        assert (traj.v_mps[1] - traj.v_mps[0]) / dt == pytest.approx(cap, rel=1e-3)


@pytest.mark.parametrize("cold", ["straight", "goal_arc"])
@pytest.mark.parametrize("model", ["first-order", "tau-v", "linear"])
def test_a_turning_braking_guess_keeps_the_yaw_rate_and_curvature_bounds(
    cold: str, model: str
) -> None:
    actuator: dict[str, object] = {"model": model}
    if model == "first-order":
        actuator["tau_s"] = TAU_S
    elif model == "tau-v":
        actuator |= {"speed_centres_mps": [5.0, 15.0], "tau_weights_s": [0.2, 0.1]}
    config = PlannerConfig.model_validate(
        {"limits": {"accel_bound": "body"}, "actuator": actuator, "solver": {"cold_guess": cold}}
    )
    lim = config.limits
    # turning left at speed, the goal on a bend to the left
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, theta_dot_radps=0.3, v_mps=12.0)
    scene = make_scene(
        config, config.actuator.build(), ego=ego, goal=Goal(x_m=40.0, y_m=15.0), obstacles=[]
    )
    theta_ddot, v_cmd = braking_guess(scene)
    traj = roll(scene, theta_ddot, v_cmd)
    assert traj.v_mps[-1] < 0.5 * ego.v_mps  # it brakes
    rate = traj.theta_dot_radps[1:]
    assert np.all(np.abs(theta_ddot) <= lim.yaw_accel_max_radps2 + 1e-9)
    assert np.all(np.abs(rate) <= lim.yaw_rate_max_radps + 1e-9)
    # |θ̇| <= κ_max v wherever the yaw acceleration bound lets it get there (from 0.3 rad/s
    # at 1 rad/s^2 that is 0.3 s), and the car has stopped turning where it has stopped
    late = slice(5, None)
    assert np.all(np.abs(rate[late]) <= lim.curvature_max_1pm * traj.v_mps[1:][late] + 1e-6)
    assert abs(rate[-1]) < 0.05


def _state_at(plan: Plan, t_s: float) -> EgoState:
    def at(a: np.ndarray) -> float:
        return float(np.interp(t_s, plan.t_s, a))

    return EgoState(
        x_m=at(plan.x_m),
        y_m=at(plan.y_m),
        theta_rad=at(plan.theta_rad),
        theta_dot_radps=at(plan.theta_dot_radps),
        v_mps=at(plan.v_mps),
    )


def test_a_plan_the_car_did_not_follow_is_no_warm_start() -> None:
    # Measured in the bench with the solves' own latency: the braking plan of the first tick
    # reached the car 1.3 s later, before amdrive engaged. The car kept 15 m/s, and each warm
    # start from that plan failed (1.1 m into the van) for 4 s until the idle car hit it.
    config, ego, goal, obstacles = _saved()
    mpc = MpcPlanner(config)
    first = mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    assert first.ok and first.braking_retry
    # the car near where the plan has it 0.1 s later (1.5 m/s and 1.5 m off, inside the
    # tolerances): warm
    there = _state_at(first, 0.1)
    near = there.model_copy(update={"v_mps": there.v_mps + 1.5, "y_m": there.y_m + 1.5})
    assert mpc.plan(near, goal, obstacles, stamp_s=0.1).warm_started
    # the car 1.4 s on at its own speed, not braking: the plan says 7 m/s slower, so cold
    mpc = MpcPlanner(config)
    mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    moved = ego.model_copy(update={"x_m": ego.x_m + 1.4 * ego.v_mps})
    stale = mpc.plan(moved, goal, obstacles, stamp_s=1.4)
    assert not stale.warm_started
    # and off the plan's path at its speed: cold as well
    mpc = MpcPlanner(config)
    mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    there = _state_at(mpc.last_plan, 0.5)  # type: ignore[arg-type]
    aside = there.model_copy(update={"y_m": there.y_m + 2.5})
    assert not mpc.plan(aside, goal, obstacles, stamp_s=0.5).warm_started
    # the configured tolerance is the one used: 3 m lets that car warm-start
    solver = config.solver.model_copy(update={"warm_start_max_position_error_m": 3.0})
    mpc = MpcPlanner(config.model_copy(update={"solver": solver}))
    mpc.plan(ego, goal, obstacles, stamp_s=0.0)
    assert mpc.plan(aside, goal, obstacles, stamp_s=0.5).warm_started


@pytest.mark.parametrize(
    "field", ["warm_start_max_speed_error_mps", "warm_start_max_position_error_m"]
)
def test_the_warm_start_tolerances_must_be_positive(field: str) -> None:
    for bad in (0.0, math.nan):
        with pytest.raises(ValueError, match=field):
            PlannerConfig.model_validate({"solver": {field: bad}})
    # inf switches the check off
    assert getattr(PlannerConfig.model_validate({"solver": {field: math.inf}}).solver, field) == (
        math.inf
    )


EGO_10 = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
GOAL_50 = Goal(x_m=50.0, y_m=0.0)


def _planned_once(**planner: Any) -> tuple[MpcPlanner, Any]:
    """An MPC with one good plan behind it (the next tick warm-starts), and its solver's own
    ``solve`` (to wrap)."""
    config = PlannerConfig.model_validate(
        {"actuator": {"model": "first-order", "tau_s": TAU_S}, **planner}
    )
    mpc = MpcPlanner(config)
    assert mpc.plan(EGO_10, GOAL_50, [], stamp_s=0.0).ok
    return mpc, mpc._solver.solve


def test_a_warm_start_that_fails_is_solved_again_from_the_cold_guess_in_the_same_tick() -> None:
    mpc, solve = _planned_once()
    guesses: list[bool] = []

    def warm_fails(scene, guess=None, **kw):
        guesses.append(guess is not None)
        plan = solve(scene, guess, **kw)
        return dataclasses.replace(plan, status="max_iterations") if guess is not None else plan

    mpc._solver.solve = warm_fails  # type: ignore[method-assign]
    nxt = mpc.plan(EGO_10, GOAL_50, [], stamp_s=0.1)
    assert guesses[:2] == [True, False]  # the shifted plan first, then the cold guess
    assert nxt.ok and not nxt.warm_started
    assert nxt.guesses >= 2


@pytest.mark.parametrize(
    ("term", "penalty", "cold_cheaper", "retried", "kept"),
    [
        ("following", 500.0, True, True, "cold"),
        ("following", 500.0, False, True, "warm"),
        ("edge_margin", 500.0, True, True, "cold"),
        ("following", 5.0, True, False, "warm"),  # 0.5 mm short of the distance: not retried
    ],
)
def test_a_warm_plan_that_breaks_a_penalized_rule_is_solved_cold_and_the_cheaper_kept(
    term: str, penalty: float, cold_cheaper: bool, retried: bool, kept: str
) -> None:
    mpc, solve = _planned_once(safety={"following": True})
    guesses: list[bool] = []

    def warm_penalized(scene, guess=None, **kw):
        guesses.append(guess is not None)
        plan = solve(scene, guess, **kw)
        if guess is not None:  # the warm basin broke the rule (an exact penalty's shortfall)
            terms = {**plan.cost_terms, term: penalty, "total": plan.cost + penalty}
            return dataclasses.replace(plan, cost_terms=terms)
        extra = 0.0 if cold_cheaper else 1e6
        return dataclasses.replace(plan, cost_terms={**plan.cost_terms, "total": plan.cost + extra})

    mpc._solver.solve = warm_penalized  # type: ignore[method-assign]
    nxt = mpc.plan(EGO_10, GOAL_50, [], stamp_s=0.1)
    assert nxt.ok
    assert guesses[:2] == ([True, False] if retried else [True])
    assert nxt.guesses == (2 if retried else 1)
    assert nxt.warm_started is (kept == "warm")
    if kept == "cold":
        assert nxt.cost_terms.get(term, 0.0) == 0.0
