"""AM and joint SCP against known answers, each other, and their own invariants."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG, REACHABLE_GOAL, static_obstacle

from planner import EgoState, Goal, MpcPlanner, Plan, PlannerConfig, RoadEdge
from planner.am import AmSolver
from planner.joint import JointSolver
from planner.models import TauOfSpeedActuator
from planner.scp import Scene, ego_centres, make_scene, roll

SOLVERS = [AmSolver, JointSolver]
OSQP_TOL = 2e-3  # bounds hold to OSQP's tolerance (eps 1e-4 on scaled data)


def _scene(config: PlannerConfig, goal: Goal, obstacles: list, ego: EgoState = EGO) -> Scene:
    return make_scene(config, config.actuator.build(), ego=ego, goal=goal, obstacles=obstacles)


def _assert_bounds(plan: Plan, config: PlannerConfig) -> None:
    lim, dt = config.limits, config.dt_s
    assert np.all(np.abs(plan.theta_ddot_radps2) <= lim.yaw_accel_max_radps2 + OSQP_TOL)
    assert np.all(np.abs(plan.theta_dot_radps) <= lim.yaw_rate_max_radps + OSQP_TOL)
    assert np.all(plan.v_cmd_mps <= lim.speed_max_mps + OSQP_TOL)
    assert np.all(plan.v_cmd_mps >= -OSQP_TOL)
    accel = (plan.v_cmd_mps - plan.v_mps[:-1]) / dt
    assert np.all(accel <= lim.accel_max_mps2 + OSQP_TOL / dt)
    assert np.all(accel >= lim.accel_min_mps2 - OSQP_TOL / dt)
    curvature = np.abs(plan.theta_dot_radps[1:]) - lim.curvature_max_1pm * plan.v_mps[1:]
    assert np.all(curvature <= OSQP_TOL)
    assert plan.max_bound_violation <= OSQP_TOL / dt


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_free_problem_reaches_the_goal_within_bounds(solver_cls: type) -> None:
    plan = solver_cls(GOAL_CONFIG).solve(_scene(GOAL_CONFIG, REACHABLE_GOAL, []))
    assert plan.status == "solved", plan.message
    assert plan.ok
    assert_allclose([plan.x_m[-1], plan.y_m[-1]], [52.0, 1.5], atol=0.01)
    assert abs(plan.theta_rad[-1]) < 0.03
    _assert_bounds(plan, GOAL_CONFIG)
    assert plan.max_violation_m == 0.0


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_static_obstacle_is_passed_with_true_clearance(solver_cls: type) -> None:
    scene = _scene(GOAL_CONFIG, GOAL_BEHIND_OBSTACLE, [static_obstacle()])
    plan = solver_cls(GOAL_CONFIG).solve(scene)
    assert plan.ok, plan.message
    # true distance of every ego circle to the obstacle, recomputed here from the plan
    traj = roll(scene, plan.theta_ddot_radps2, plan.v_cmd_mps)
    centres = ego_centres(traj, scene.ego_offsets_m)
    dist = np.hypot(centres[..., 0] - 25.0, centres[..., 1] - 0.3)
    radius = GOAL_CONFIG.ego.circle_radius_m + 1.0
    assert dist.min() >= radius - GOAL_CONFIG.solver.violation_tolerance_m
    assert plan.max_violation_m <= GOAL_CONFIG.solver.violation_tolerance_m
    # the QPs use R + back-off; the (quadratically penalized) slack only eats into the back-off,
    # so the slack on the true radius is zero
    assert plan.max_slack_m <= GOAL_CONFIG.solver.collision_backoff_m
    # it did have to swerve: the straight line would hit the obstacle
    assert np.max(np.abs(plan.y_m)) > 1.0
    _assert_bounds(plan, GOAL_CONFIG)


@pytest.mark.parametrize(
    ("goal", "obstacles"),
    [(REACHABLE_GOAL, []), (GOAL_BEHIND_OBSTACLE, [static_obstacle()])],
    ids=["free", "static-obstacle"],
)
def test_am_and_joint_agree(goal: Goal, obstacles: list) -> None:
    """Stated tolerance: cost within 10 % of each other, path (y) within 0.3 m, final state
    within 0.1 m.

    Around the obstacle the two stop at different points of a non-convex problem (measured:
    cost 7.68 and 7.16, IPOPT's 7.49 from the same guess; up to 0.14 m apart in y and 1.7 m
    in x mid-horizon), so x(t) is compared loosely.
    """
    scene = _scene(GOAL_CONFIG, goal, obstacles)
    am = AmSolver(GOAL_CONFIG).solve(scene)
    joint = JointSolver(GOAL_CONFIG).solve(scene)
    assert am.ok and joint.ok
    assert_allclose(am.cost, joint.cost, rtol=0.1)
    assert_allclose(am.y_m, joint.y_m, atol=0.3)
    assert_allclose([am.x_m[-1], am.y_m[-1]], [joint.x_m[-1], joint.y_m[-1]], atol=0.1)
    assert_allclose(am.x_m, joint.x_m, atol=2.0)


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_warm_start_gives_the_same_plan_in_fewer_iterations(solver_cls: type) -> None:
    scene = _scene(GOAL_CONFIG, GOAL_BEHIND_OBSTACLE, [static_obstacle()])
    solver = solver_cls(GOAL_CONFIG)
    cold = solver.solve(scene)
    warm = solver.solve(scene, (cold.theta_ddot_radps2, cold.v_cmd_mps))
    assert cold.ok and warm.ok
    assert warm.iterations < cold.iterations
    # stated tolerance: the re-solve from the converged plan may move on a little (SCP stop
    # rule: relative cost change 1e-3 per iteration): 0.15 m, cost 2 %
    assert_allclose(warm.x_m, cold.x_m, atol=0.15)
    assert_allclose(warm.y_m, cold.y_m, atol=0.15)
    assert_allclose(warm.cost, cold.cost, rtol=0.02)


def test_the_layers_are_condensed_onto_their_inputs() -> None:
    # the paper's layers optimize θ̈ or v_c alone (the states follow by affine maps): N inputs
    # and one slack; the joint QP both inputs and the slack
    from planner.am import AngularLayer, VelocityLayer
    from planner.joint import JointQP

    scene = _scene(GOAL_CONFIG, GOAL_BEHIND_OBSTACLE, [static_obstacle()])
    traj = roll(scene, np.zeros(50), np.full(50, 10.0))
    n = GOAL_CONFIG.horizon_steps
    assert AngularLayer(GOAL_CONFIG).build(scene, traj, 100.0, 0.2).qp.n == n + 1
    assert VelocityLayer(GOAL_CONFIG).build(scene, traj, 100.0).qp.n == n + 1
    assert JointQP(GOAL_CONFIG).build(scene, traj, 100.0, 1.0).qp.n == 2 * n + 1


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_infeasible_problem_is_reported_not_raised(solver_cls: type) -> None:
    # 30 m/s with v_max 25 and a_min -6: no command is both <= 25 and >= 30 - 0.6
    too_fast = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=30.0)
    plan = solver_cls(GOAL_CONFIG).solve(_scene(GOAL_CONFIG, REACHABLE_GOAL, [], too_fast))
    assert plan.status == "infeasible"
    assert not plan.ok
    assert "QP infeasible" in plan.message


def test_tau_v_model_is_solved_along_the_guess() -> None:
    config = GOAL_CONFIG.model_copy(
        update={
            "actuator": GOAL_CONFIG.actuator.model_copy(
                update={
                    "model": "tau-v",
                    "speed_centres_mps": (0.0, 15.0),
                    "tau_weights_s": (0.3, 0.9),
                    "rbf_width_mps": 8.0,
                }
            )
        }
    )
    scene = _scene(config, REACHABLE_GOAL, [])
    assert isinstance(scene.actuator, TauOfSpeedActuator)
    plan = AmSolver(config).solve(scene)
    assert plan.ok, plan.message
    # the plan's speeds are those of the true tau(v) recursion, not of a frozen tau
    assert_allclose(plan.v_mps, scene.actuator.rollout(10.0, plan.v_cmd_mps, 0.1), atol=1e-9)
    assert_allclose([plan.x_m[-1], plan.y_m[-1]], [52.0, 1.5], atol=0.02)


def test_guess_beyond_a_road_edge_is_pulled_back_towards_the_road() -> None:
    from planner import RoadEdge
    from planner.scp import collision_rows, max_violation_m

    config = PlannerConfig(horizon_steps=20)
    edge = RoadEdge(x_m=[-10.0, 60.0], y_m=[-1.75, -1.75], road_side="left")
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=-0.6, v_mps=10.0)  # heading off the road
    scene = _scene(config, Goal(x_m=50.0, y_m=0.0), [edge], ego)
    traj = roll(scene, np.zeros(20), np.full(20, 10.0))
    assert traj.y_m[-1] < -10.0  # the guess has left the road through the edge
    # the true violation is the depth past the edge, radius included
    deepest = -1.75 - (traj.y_m + np.sin(traj.theta_rad) * 3.0 - 1.1).min()
    assert max_violation_m(scene, traj) == pytest.approx(deepest, rel=1e-9)
    rows = collision_rows(scene, traj)
    last = rows.step == 19
    assert np.any(last)
    # every constraint at the last step points back to the road (+y), none further out
    assert np.all(rows.normal[last, 1] > 0.99)


def test_goal_arc_cold_guess_follows_a_circular_lane() -> None:
    """Known answer: from a pose tangent to a circle, the arc through a goal on it is the circle."""
    from planner.scp import cold_guess, goal_arc_guess, straight_guess

    radius = 80.0
    phi = 0.75
    config = PlannerConfig(solver={"cold_guess": "goal_arc"})
    goal = Goal(x_m=radius * np.sin(phi), y_m=radius * (1 - np.cos(phi)), theta_rad=phi)
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    scene = _scene(config, goal, [], ego)
    theta_ddot, v_cmd = cold_guess(scene)
    assert_allclose(v_cmd, 10.0)
    traj = roll(scene, theta_ddot, v_cmd)
    # the yaw rate ramps at the bound to v / R and stays there; the path stays on the circle
    assert_allclose(traj.theta_dot_radps[-1], 10.0 / radius, rtol=1e-9)
    assert np.all(np.abs(theta_ddot) <= config.limits.yaw_accel_max_radps2 + 1e-12)
    # (within the drift of the model's forward-Euler positions: 0.12 m outwards over 50 m)
    off_lane = np.hypot(traj.x_m, traj.y_m - radius) - radius
    assert np.max(np.abs(off_lane)) < 0.15
    # a goal straight ahead gives the straight line, which is also the default cold guess
    ahead = _scene(config, Goal(x_m=50.0, y_m=0.0), [], ego)
    for got, want in zip(goal_arc_guess(ahead), straight_guess(ahead), strict=True):
        assert_allclose(got, want)
    default = _scene(GOAL_CONFIG, goal, [], ego)
    assert_allclose(cold_guess(default)[0], 0.0)


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_a_usable_plan_keeps_the_bounds_even_from_a_guess_that_does_not(
    solver_cls: type,
) -> None:
    # a slow car turning hard: the straight guess holds θ̇₀ = 0.5 at 0.8 m/s, 3x the
    # curvature bound; a plan reported usable (solved, or the deadline's best) must keep it
    from planner.am import BOUND_TOLERANCE

    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, theta_dot_radps=0.5, v_mps=0.8)
    for deadline in (None, 1e-9):
        config = GOAL_CONFIG.model_copy(
            update={"solver": GOAL_CONFIG.solver.model_copy(update={"deadline_s": deadline})}
        )
        plan = solver_cls(config).solve(_scene(config, Goal(x_m=1.0, y_m=0.0), [], ego))
        # the guess's yaw rate is brought inside the bound first, so it solves (measured), and
        # at a deadline already passed the guess itself is the usable plan
        assert plan.ok, (plan.status, plan.message)
        assert plan.max_bound_violation <= BOUND_TOLERANCE


def test_a_road_edge_the_ego_circles_can_reach_is_kept_in_the_scene() -> None:
    # a wall across the road just beyond where the reference point can get: the front circle
    # (and its margins) still reaches it, so the scene must keep it
    from planner import RoadEdge
    from planner.scp import travel_bound_m

    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    reach = travel_bound_m(GOAL_CONFIG, 10.0) + max(
        abs(o) for o in GOAL_CONFIG.ego.circle_offsets_m
    )
    x = reach + 1.05
    wall = RoadEdge(x_m=[x, x], y_m=[-5.0, 5.0], road_side="right")  # the road is at x < wall
    scene = _scene(GOAL_CONFIG, Goal(x_m=200.0, y_m=0.0), [wall], ego)
    assert len(scene.edge_start) == 1


@pytest.mark.parametrize("solver_cls", SOLVERS)
def test_a_plan_that_cannot_stay_on_the_road_is_reported_infeasible(solver_cls: type) -> None:
    """The car 0.3 m from the edge, heading 0.5 rad off the road at 15 m/s: no plan turns
    back before its front circle crosses, so none is usable (the edge rows' slack never makes
    a plan that leaves the road look usable)."""
    from planner import RoadEdge

    config = PlannerConfig(horizon_steps=20)
    edge = RoadEdge(x_m=[-10.0, 80.0], y_m=[-1.75, -1.75], road_side="left")
    ego = EgoState(x_m=0.0, y_m=-0.35, theta_rad=-0.5, v_mps=15.0)
    plan = solver_cls(config).solve(_scene(config, Goal(x_m=60.0, y_m=0.0), [edge], ego))
    assert not plan.ok
    assert plan.status == "infeasible"
    assert plan.max_violation_m > config.solver.violation_tolerance_m
    # the MPC returns it as failed too (every guess, the retries included)
    mpc_plan = MpcPlanner(config).plan(ego, Goal(x_m=60.0, y_m=0.0), [edge], stamp_s=0.0)
    assert not mpc_plan.ok


def test_the_margin_inside_the_road_edge_is_kept_against_a_goal_beyond_it() -> None:
    """A goal that would put the car over the edge: the plan stops at the back-off and the
    margin (an exact penalty of its own, solver.edge_margin_weight); with the collision
    slack's first weight alone, the terminal cost's pull (weights 100) ate into it."""
    from planner import RoadEdge

    edge = RoadEdge(x_m=[-10.0, 90.0], y_m=[-1.75, -1.75], road_side="left")
    goal = Goal(x_m=50.0, y_m=-1.0)
    solver = GOAL_CONFIG.solver.model_copy(update={"edge_margin_m": 0.3})
    config = GOAL_CONFIG.model_copy(update={"solver": solver})
    inner = -1.75 + config.ego.circle_radius_m + solver.collision_backoff_m + solver.edge_margin_m
    plan = AmSolver(config).solve(_scene(config, goal, [edge]))
    assert plan.ok, plan.message
    assert plan.y_m.min() > inner - 0.01
    shared = config.model_copy(
        update={"solver": solver.model_copy(update={"edge_margin_weight": 0.0})}
    )
    eaten = AmSolver(shared).solve(_scene(shared, goal, [edge]))
    assert eaten.ok and eaten.y_m.min() < inner - 0.05


def _curved_road(radius_m: float = 80.0) -> tuple[RoadEdge, RoadEdge]:
    """A two-lane road bending left round (0, radius_m), the ego's lane centred on the arc."""
    phi = np.linspace(-0.25, 3.2, 200)
    edges = []
    for offset, side in ((-1.75, "left"), (5.25, "right")):
        r = radius_m - offset
        edges.append(RoadEdge(x_m=r * np.sin(phi), y_m=radius_m - r * np.cos(phi), road_side=side))
    return edges[0], edges[1]


def test_am_stops_after_a_full_cycle_of_stationary_layers(monkeypatch: pytest.MonkeyPatch) -> None:
    # block-coordinate convergence: once the velocity layer was stationary and the angular
    # layer after it is too, no layer has anything left to change and no further QP is
    # solved. Round a bend heading and speed trade along the road, the layers converge one
    # after the other, and the stop falls after an angular layer on some ticks.
    from planner import am
    from planner.models import rollout

    config = PlannerConfig(solver={"cold_guess": "goal_arc"})
    solves: list[list[object]] = []  # per layer QP: [layer, done as the solver judges it]
    for layer_cls in (am.AngularLayer, am.VelocityLayer):
        build = layer_cls.build

        def recording_build(self, *args, _build=build, _name=layer_cls.__name__):  # type: ignore[no-untyped-def]
            solves.append([_name, False, 0])
            return _build(self, *args)

        monkeypatch.setattr(layer_cls, "build", recording_build)
    take_step = am.take_step

    def recording_step(*args):  # type: ignore[no-untyped-def]
        step = take_step(*args)
        if solves[-1][0] == "AngularLayer":  # the angular layer: a kept stationary step
            solves[-1][1] = step.stationary
            solves[-1][2] = int(not step.accepted)
        else:  # the velocity layer: its last trial step stationary, or none kept
            solves[-1][1] = step.stationary or not step.accepted
        return step

    monkeypatch.setattr(am, "take_step", recording_step)
    planner = MpcPlanner(config, "am")
    edges = _curved_road()
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    ended_on_angular = 0
    ticks = 10
    for tick in range(ticks):
        phi = math.atan2(ego.x_m, 80.0 - ego.y_m) + 12.0 * 5.0 / 80.0
        goal = Goal(x_m=80.0 * math.sin(phi), y_m=80.0 - 80.0 * math.cos(phi), theta_rad=phi)
        solves.clear()
        plan = planner.plan(ego, goal, list(edges), stamp_s=0.1 * tick)
        assert plan.status == "solved", plan.message
        # no trust region collapse (it takes 6 rejections) stands in for a stationary layer
        assert sum(int(r[2]) for r in solves) < 6
        cycles = [bool(a[1] and b[1]) for a, b in itertools.pairwise(solves)]
        assert cycles and cycles[-1], solves  # it ends on a stationary cycle
        assert not any(cycles[:-1]), solves  # and on the first
        ended_on_angular += solves[-1][0] == "AngularLayer"
        traj = rollout(ego.as_tuple(), plan.theta_ddot_radps2[:1], plan.v_cmd_mps[:1],
                       planner.actuator, config.dt_s)  # fmt: skip
        ego = EgoState(
            x_m=float(traj.x_m[1]), y_m=float(traj.y_m[1]), theta_rad=float(traj.theta_rad[1]),
            theta_dot_radps=float(traj.theta_dot_radps[1]), v_mps=float(traj.v_mps[1]),
        )  # fmt: skip
    assert ended_on_angular >= ticks // 2, ended_on_angular
