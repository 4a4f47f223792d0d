"""limits.heading_deviation_max_rad: the heading kept near the road's direction in every solver.

The scene is the one that took the car off the road in full-length sudden-braking runs: slow
behind a stopped car in its lane, the goal beyond it, a free lane on the left. The planner
swerves round it; unbounded, at low speed the swerve turns the car across the road towards
its edge, from where no plan that keeps the edge is left.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner import EgoState, Goal, PlannerConfig, constant_velocity_obstacle
from planner.models import Trajectory
from planner.mpc import MpcPlanner
from planner.problem import Limits, RoadEdge
from planner.reference import ReferenceSolver
from planner.scp import (
    bound_violation,
    braking_guess,
    heading_bounds,
    lateral_guess,
    make_scene,
    roll,
)

DEV = 0.3
LANE = 3.5


def _edges() -> list[RoadEdge]:
    xs = (-50.0, 250.0)
    right = RoadEdge(x_m=xs, y_m=(-LANE / 2, -LANE / 2), road_side="left")
    left = RoadEdge(x_m=xs, y_m=(1.5 * LANE, 1.5 * LANE), road_side="right")
    return [right, left]


def _config(dev: float | None) -> PlannerConfig:
    return PlannerConfig(limits=Limits(accel_bound="body", heading_deviation_max_rad=dev))


def _stopped_car() -> object:
    return constant_velocity_obstacle(
        9.0, 0.0, 0.0, 0.0, n_steps=50, dt_s=0.1, circle_offsets_m=(-1.5, 0.0, 1.5),
        radius_m=1.2,
    )  # fmt: skip


#: 4 m/s, 9 m behind the stopped car (centres)
EGO = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=4.0)
GOAL = Goal(x_m=40.0, y_m=0.0, theta_rad=0.0)


def _scene(config: PlannerConfig, ego: EgoState = EGO):
    planner = MpcPlanner(config, "am")
    return planner.scene(ego, GOAL, [_stopped_car(), *_edges()])


def test_the_library_has_no_heading_bound_and_a_scene_without_edges_none() -> None:
    assert Limits().heading_deviation_max_rad is None
    assert heading_bounds(_scene(_config(None)), _straight(_scene(_config(None)))) is None
    planner = MpcPlanner(_config(DEV), "am")
    bare = planner.scene(EGO, GOAL, [_stopped_car()])
    assert heading_bounds(bare, _straight(bare)) is None


def _straight(scene) -> Trajectory:
    n = scene.n_steps
    return roll(scene, np.zeros(n), np.full(n, scene.state[4]))


def test_the_bound_is_about_the_roads_direction_whichever_way_its_edges_run() -> None:
    scene = _scene(_config(DEV))
    lower, upper = heading_bounds(scene, _straight(scene))
    assert np.allclose(lower, -DEV, atol=1e-5) and np.allclose(upper, DEV, atol=1e-5)
    # the same road drawn the other way, the car driving along -x
    flipped = [
        RoadEdge(x_m=tuple(e.x_m[::-1]), y_m=tuple(e.y_m[::-1]),
                 road_side="left" if e.road_side == "right" else "right")
        for e in _edges()
    ]  # fmt: skip
    ego = EgoState(x_m=100.0, y_m=0.0, theta_rad=math.pi, v_mps=3.0)
    planner = MpcPlanner(_config(DEV), "am")
    scene = planner.scene(ego, Goal(x_m=60.0, y_m=0.0, theta_rad=math.pi), flipped)
    lower, upper = heading_bounds(scene, _straight(scene))
    assert np.allclose(lower, math.pi - DEV, atol=1e-5)
    assert np.allclose(upper, math.pi + DEV, atol=1e-5)


def test_a_car_already_turned_past_the_bound_gets_what_it_can_keep() -> None:
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.5, theta_dot_radps=0.2, v_mps=3.0)
    scene = _scene(_config(DEV), ego)
    lower, upper = heading_bounds(scene, _straight(scene))
    carry = 0.2**2 / (2 * Limits().yaw_accel_max_radps2)
    assert upper[0] == pytest.approx(0.5 + carry, abs=1e-4)
    assert lower[0] == pytest.approx(-(0.5 + carry), abs=1e-4)


def test_bound_violation_counts_a_heading_beyond_the_bound() -> None:
    scene = _scene(_config(DEV))
    n = scene.n_steps
    # turn left and straighten within the yaw-rate limit: the heading rises to 0.36 rad
    turn = np.r_[np.full(6, 1.0), np.full(6, -1.0), np.zeros(n - 12)]
    turning = roll(scene, turn, np.full(n, 4.0))
    top = float(turning.theta_rad.max())
    assert top == pytest.approx(0.36, abs=0.01)
    assert bound_violation(scene, turning) == pytest.approx(top - DEV, abs=1e-4)
    assert bound_violation(_scene(_config(None)), turning) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("solver", ["am", "joint"])
def test_round_a_stopped_car_the_plan_keeps_the_bound_where_unbounded_it_turns_further(
    solver: str,
) -> None:
    free = _plan(solver, _config(None))
    bounded = _plan(solver, _config(DEV))
    assert free.ok and bounded.ok, (free.message, bounded.message)
    # unbounded the plan swerves round the car at 0.45-0.5 rad, into the left lane
    assert np.max(np.abs(free.theta_rad)) > DEV + 0.1
    assert np.max(np.abs(bounded.theta_rad)) <= DEV + 1e-3
    assert bounded.max_violation_m <= 1e-3


def test_the_reference_nlp_keeps_the_same_bound() -> None:
    scene_free, scene = _scene(_config(None)), _scene(_config(DEV))
    swerve = lateral_guess(scene, LANE)
    free = ReferenceSolver(_config(None)).solve(scene_free, swerve)
    assert free.ok and np.max(np.abs(free.theta_rad)) > DEV + 0.1
    ref = ReferenceSolver(_config(DEV))
    from_swerve = ref.solve(scene, swerve)
    assert not from_swerve.ok or np.max(np.abs(from_swerve.theta_rad)) <= DEV + 1e-4
    stop = ref.solve(scene, braking_guess(scene))
    assert stop.ok, stop.message
    assert np.max(np.abs(stop.theta_rad)) <= DEV + 1e-4


def _plan(solver: str, config: PlannerConfig):
    """A cold tick of the receding-horizon planner with the lane-change guesses tried."""
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"extra_guesses": ("left", "right")})}
    )
    planner = MpcPlanner(config, "am" if solver == "am" else "joint")
    return planner.plan(EGO, GOAL, [_stopped_car(), *_edges()], stamp_s=0.0)


def test_make_scene_is_unchanged_by_the_bound() -> None:
    """The bound is a limit of the solvers, not of the scene they share."""
    a, b = _scene(_config(None)), _scene(_config(DEV))
    assert np.array_equal(a.edge_start, b.edge_start) and a.state == b.state
    assert make_scene is not None
