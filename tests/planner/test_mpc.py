"""Receding horizon: the Plan contract, warm start by elapsed time, cold fallback."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG, REACHABLE_GOAL, static_obstacle

from planner import EgoState, Goal, MpcPlanner, Plan, PlannerConfig
from planner.models import rollout
from planner.mpc import shift_inputs
from planner.problem import constant_velocity_obstacle


def test_plan_has_the_contract_fields() -> None:
    plan = MpcPlanner(GOAL_CONFIG).plan(EGO, REACHABLE_GOAL, stamp_s=0.0)
    n = GOAL_CONFIG.horizon_steps
    for name in ("t_s", "x_m", "y_m", "theta_rad", "theta_dot_radps", "v_mps"):
        assert getattr(plan, name).shape == (n + 1,)
    for name in ("theta_ddot_radps2", "v_cmd_mps"):
        assert getattr(plan, name).shape == (n,)
    assert plan.t_s[0] == 0.0
    assert_allclose(np.diff(plan.t_s), GOAL_CONFIG.dt_s)
    assert plan.status == "solved" and plan.ok
    assert plan.iterations_angular >= 1 and plan.iterations_velocity >= 1
    assert plan.solve_time_s > 0.0
    assert plan.max_violation_m == 0.0
    terms = {"yaw_accel", "jerk", "terminal", "following", "edge_margin", "total"}
    assert set(plan.cost_terms) == terms
    assert plan.cost_terms["following"] == 0.0  # the paper's problem: no following distance
    assert plan.cost_terms["edge_margin"] == 0.0  # no road edge
    assert_allclose(
        plan.cost_terms["total"],
        plan.cost_terms["yaw_accel"] + plan.cost_terms["jerk"] + plan.cost_terms["terminal"],
    )


def _fake_plan(theta_ddot: np.ndarray, v_cmd: np.ndarray) -> Plan:
    n = len(v_cmd)
    z = np.zeros(n + 1)
    return Plan(z, z, z, z, z, z, theta_ddot, v_cmd, "solved", 1, 1, 0.0, 0.0, 0.0)


def test_shift_by_elapsed_time() -> None:
    plan = _fake_plan(np.arange(5.0), 10.0 + np.arange(5.0))
    th, vc = shift_inputs(plan, 0.2, 0.1)
    assert_allclose(th, [2.0, 3.0, 4.0, 0.0, 0.0])  # no turning beyond the old horizon
    assert_allclose(vc, [12.0, 13.0, 14.0, 14.0, 14.0])  # the command holds
    th0, vc0 = shift_inputs(plan, 0.0, 0.1)
    assert_allclose(th0, plan.theta_ddot_radps2)
    assert_allclose(vc0, plan.v_cmd_mps)


def _advance(planner: MpcPlanner, ego: EgoState, plan: Plan) -> EgoState:
    traj = rollout(
        ego.as_tuple(), plan.theta_ddot_radps2[:1], plan.v_cmd_mps[:1], planner.actuator, 0.1
    )
    return EgoState(
        x_m=traj.x_m[1],
        y_m=traj.y_m[1],
        theta_rad=traj.theta_rad[1],
        theta_dot_radps=traj.theta_dot_radps[1],
        v_mps=traj.v_mps[1],
    )


def test_warm_start_matches_cold_start_in_fewer_iterations() -> None:
    # receding horizon: the goal 50 m ahead of the car (a fixed goal would make the shifted
    # plan overshoot it, and no guess is then near the new optimum)
    warm = MpcPlanner(GOAL_CONFIG)
    cold = MpcPlanner(GOAL_CONFIG)
    obstacles = [static_obstacle()]
    ego = EGO
    for tick in range(3):
        goal = GOAL_BEHIND_OBSTACLE.model_copy(update={"x_m": ego.x_m + 50.0})
        w = warm.plan(ego, goal, obstacles, stamp_s=0.1 * tick)
        assert w.ok, w.message
        if tick < 2:
            ego = _advance(warm, ego, w)
    c = cold.plan(ego, goal, obstacles, stamp_s=0.2, warm_start=False)
    assert c.ok
    assert w.warm_started and not c.warm_started
    # measured: 2 iterations warm, 12 cold
    assert w.iterations < c.iterations
    # stated tolerance (both stop at a relative cost change of 1e-3, at different points of
    # a non-convex problem; measured 0.3 m in x, 0.07 m in y, 3 % in cost): path 1 m along,
    # 0.3 m across, speed 0.5 m/s, cost 10 %
    assert_allclose(w.x_m, c.x_m, atol=1.0)
    assert_allclose(w.y_m, c.y_m, atol=0.3)
    assert_allclose(w.v_mps, c.v_mps, atol=0.5)
    assert_allclose(w.cost, c.cost, rtol=0.1)


def test_stale_previous_plan_means_cold_start() -> None:
    planner = MpcPlanner(GOAL_CONFIG)
    planner.plan(EGO, REACHABLE_GOAL, stamp_s=0.0)
    late = planner.plan(EGO, REACHABLE_GOAL, stamp_s=100.0)  # older than the horizon
    fresh = MpcPlanner(GOAL_CONFIG).plan(EGO, REACHABLE_GOAL, stamp_s=0.0)
    assert not late.warm_started and not fresh.warm_started
    assert_allclose(late.x_m, fresh.x_m, atol=0.05)
    again = planner.plan(EGO, REACHABLE_GOAL, stamp_s=100.1)
    assert again.warm_started


def test_receding_horizon_drives_past_the_obstacle() -> None:
    planner = MpcPlanner(GOAL_CONFIG)
    obstacles = [static_obstacle()]
    ego = EGO
    for tick in range(40):
        goal = GOAL_BEHIND_OBSTACLE.model_copy(update={"x_m": ego.x_m + 50.0})
        plan = planner.plan(ego, goal, obstacles, stamp_s=0.1 * tick)
        assert plan.ok, (tick, plan.status, plan.message)
        assert plan.max_violation_m <= 1e-3
        ego = _advance(planner, ego, plan)
    assert ego.x_m > 30.0  # past the obstacle at x = 25


def test_a_failed_solve_is_never_the_next_warm_start() -> None:
    # one OSQP iteration a QP: no QP is solved, no step is accepted, the solve fails
    starved = GOAL_CONFIG.model_copy(
        update={
            "solver": GOAL_CONFIG.solver.model_copy(
                update={"qp_solver": "osqp", "osqp_max_iter": 1}
            )
        }
    )
    planner = MpcPlanner(starved)
    first = planner.plan(EGO, GOAL_BEHIND_OBSTACLE, [static_obstacle()], stamp_s=0.0)
    assert not first.ok
    assert planner.last_plan is None
    second = planner.plan(EGO, GOAL_BEHIND_OBSTACLE, [static_obstacle()], stamp_s=0.1)
    assert not second.warm_started


def test_after_a_failure_the_last_good_plan_stays_the_warm_start() -> None:
    planner = MpcPlanner(GOAL_CONFIG)
    good = planner.plan(EGO, REACHABLE_GOAL, stamp_s=0.0)
    assert good.ok
    # the ego put on top of an obstacle that fills the road ahead: no feasible plan
    wall = constant_velocity_obstacle(
        1.0, 0.0, 0.0, 0.0, n_steps=50, dt_s=0.1, circle_offsets_m=(0.0,), radius_m=30.0
    )
    bad = planner.plan(EGO, REACHABLE_GOAL, [wall], stamp_s=0.1)
    assert not bad.ok
    assert planner.last_plan is good
    # the car went on along the good plan: the next tick warm-starts from it, 0.2 s on
    ego = _advance(planner, _advance(planner, EGO, good), good)
    again = planner.plan(ego, REACHABLE_GOAL, stamp_s=0.2)
    assert again.ok and again.warm_started


def test_a_lane_change_guess_moves_the_car_sideways_and_keeps_the_bounds() -> None:
    from planner.scp import lateral_guess, make_scene, roll

    config = PlannerConfig()
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=13.0)
    scene = make_scene(
        config, config.actuator.build(), ego=ego, goal=Goal(x_m=75, y_m=0), obstacles=[]
    )
    lim = config.limits
    for offset in (3.5, -3.5):
        theta_ddot, v_cmd = lateral_guess(scene, offset)
        traj = roll(scene, theta_ddot, v_cmd)
        # measured 3.03 m after the 3 s manoeuvre: the yaw rate lags its target a little
        assert 0.7 * abs(offset) < np.sign(offset) * traj.y_m[30] < 1.1 * abs(offset)
        assert np.all(np.abs(theta_ddot) <= lim.yaw_accel_max_radps2 + 1e-12)
        assert np.max(np.abs(traj.theta_dot_radps)) <= lim.yaw_rate_max_radps
        assert abs(traj.theta_rad[-1]) < 0.05  # straight on again
        assert_allclose(v_cmd, 13.0)


def _with_solver(config: PlannerConfig, **update: Any) -> PlannerConfig:
    return config.model_copy(update={"solver": config.solver.model_copy(update=update)})


def test_extra_guesses_find_the_pass_that_the_shifted_plan_cannot() -> None:
    # a slower car ahead on an open road: from the straight guess the SCP stays behind it (the
    # tangent half-planes face the guess); the lane-change guess finds the pass, far cheaper
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=13.0)
    lead = constant_velocity_obstacle(22.0, 0.0, 0.0, 8.0, n_steps=50, dt_s=0.1)
    goal = Goal(x_m=75.0, y_m=0.0)
    config = _with_solver(PlannerConfig(), head_on_guesses=False)
    one = MpcPlanner(config).plan(ego, goal, [lead], stamp_s=0.0)
    many = MpcPlanner(_with_solver(config, extra_guesses=("left", "right"))).plan(
        ego, goal, [lead], stamp_s=0.0
    )
    assert one.ok and many.ok
    assert many.guesses == one.guesses + 2
    assert many.iterations > one.iterations  # the tick's work: every solve of it
    # measured: cost 369 behind the car, 5.6 past it on its left
    assert many.cost < 0.1 * one.cost
    assert np.max(np.abs(one.y_m)) < 0.5 < np.max(many.y_m)
    assert many.max_violation_m <= config.solver.violation_tolerance_m


@pytest.mark.parametrize("solver", ["am", "joint"])
def test_a_plan_held_back_head_on_is_solved_again_from_both_sides(solver: str) -> None:
    """Behind a slower car in line with it, both SCPs stay behind from the straight guess: the
    linearized rows face the heading and the cost is symmetric (a saddle of the NLP). The
    plan is held head-on, so the tick solves the lane-change guesses too and keeps the pass."""
    from planner.scp import held_head_on, make_scene, roll

    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=13.0)
    lead = constant_velocity_obstacle(22.0, 0.0, 0.0, 8.0, n_steps=50, dt_s=0.1)
    goal = Goal(x_m=75.0, y_m=0.0)
    off = _with_solver(PlannerConfig(), head_on_guesses=False)
    behind = MpcPlanner(off, solver).plan(ego, goal, [lead], stamp_s=0.0)  # type: ignore[arg-type]
    scene = make_scene(off, off.actuator.build(), ego=ego, goal=goal, obstacles=[lead])
    assert held_head_on(scene, roll(scene, behind.theta_ddot_radps2, behind.v_cmd_mps))
    past = MpcPlanner(PlannerConfig(), solver).plan(ego, goal, [lead], stamp_s=0.0)  # type: ignore[arg-type]
    assert behind.ok and past.ok
    assert np.max(np.abs(behind.y_m)) < 0.5 < np.max(np.abs(past.y_m))
    assert past.cost < 0.1 * behind.cost
    assert past.guesses == behind.guesses + 2 and past.iterations > behind.iterations
    assert past.max_violation_m <= PlannerConfig().solver.violation_tolerance_m
    # a free road holds nothing back: one solve
    free = MpcPlanner(PlannerConfig(), solver).plan(ego, goal, [], stamp_s=0.0)  # type: ignore[arg-type]
    assert free.guesses == 1


def test_a_binding_row_at_an_angle_is_not_head_on() -> None:
    """A parked car 1.5 m to the side of the path binds the plan (it swerves round it), but its
    rows face the ego at an angle the SCP can follow: one solve."""
    from planner.scp import collision_rows, held_head_on, make_scene, roll

    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=13.0)
    parked = constant_velocity_obstacle(30.0, 1.5, 0.0, 0.0, n_steps=50, dt_s=0.1)
    goal = Goal(x_m=75.0, y_m=0.0)
    config = PlannerConfig()
    plan = MpcPlanner(config).plan(ego, goal, [parked], stamp_s=0.0)
    scene = make_scene(config, config.actuator.build(), ego=ego, goal=goal, obstacles=[parked])
    traj = roll(scene, plan.theta_ddot_radps2, plan.v_cmd_mps)
    assert plan.ok and plan.guesses == 1
    assert np.any(collision_rows(scene, traj).margin_m <= 0.01)  # it binds
    assert not held_head_on(scene, traj)


def test_head_on_guesses_that_lost_rest_for_extra_guesses_every_ticks() -> None:
    """Behind a slower car on a one-lane road the lane-change plans leave the road and lose:
    they are tried on the first tick, then only every ``extra_guesses_every`` ticks."""
    from planner.problem import RoadEdge

    x = np.array([-50.0, 300.0])
    lane = [
        RoadEdge(x_m=x, y_m=np.full(2, -2.0), road_side="left"),
        RoadEdge(x_m=x, y_m=np.full(2, 2.0), road_side="right"),
    ]
    lead = constant_velocity_obstacle(22.0, 0.0, 0.0, 8.0, n_steps=50, dt_s=0.1)
    mpc = MpcPlanner(_with_solver(PlannerConfig(), extra_guesses_every=3))
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=13.0)
    plans = [
        mpc.plan(ego, Goal(x_m=75.0, y_m=0.0), [lead, *lane], stamp_s=0.1 * k) for k in range(7)
    ]
    assert all(p.ok and np.max(np.abs(p.y_m)) < 0.5 for p in plans)  # behind it, in the lane
    # tick 0: the cold start, its braking retry and both guesses; then warm, rested 3 ticks
    assert [p.guesses for p in plans] == [4, 1, 1, 3, 1, 1, 3]
