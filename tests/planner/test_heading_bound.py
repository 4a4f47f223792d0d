"""limits.heading_deviation_max_rad: the heading kept near the road's direction in every solver.

The scene: slow behind a stopped car in its lane, the goal beyond it, a free lane on the left.
The planner swerves round it; unbounded, at walking speed the swerve turns the car across the
road towards its far edge, from where no plan that keeps the edge may be left.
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
    heading_bounds,
    lateral_guess,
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


def test_a_car_already_turned_past_the_bound_gets_that_side_widened_to_where_it_is() -> None:
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.5, theta_dot_radps=0.2, v_mps=3.0)
    scene = _scene(_config(DEV), ego)
    n = scene.n_steps
    held = roll(scene, np.r_[-1.0, -1.0, np.zeros(n - 2)], np.full(n, 3.0))  # yaw rate stopped
    lower, upper = heading_bounds(scene, held)
    reach = 0.5 + 0.2**2 / (2 * Limits().yaw_accel_max_radps2)  # where the yaw rate takes it
    assert np.allclose(upper, reach, atol=1e-5)  # not further out than that
    assert np.allclose(lower, -DEV, atol=1e-5)  # the other side is not widened


def test_steps_off_the_edges_or_on_a_side_streets_edge_are_unbounded() -> None:
    # the edges start 8 m ahead (the car before them), and a side street's edge runs across
    # the road's right edge at x = 20 m
    right = RoadEdge(x_m=(8.0, 250.0), y_m=(-LANE / 2, -LANE / 2), road_side="left")
    left = RoadEdge(x_m=(8.0, 250.0), y_m=(1.5 * LANE, 1.5 * LANE), road_side="right")
    side = RoadEdge(x_m=(20.0, 20.0), y_m=(-LANE / 2 - 0.5, -LANE / 2 - 30.0), road_side="left")
    planner = MpcPlanner(_config(DEV), "am")
    scene = planner.scene(EGO, GOAL, [right, left, side])
    traj = _straight(scene)
    lower, upper = heading_bounds(scene, traj)
    x = traj.x_m[1:]
    bounded = np.isfinite(upper)
    assert not bounded[x < 8.0 - 2.5 - 1.0].any()  # before the edges (and their reach)
    assert np.allclose(upper[bounded], DEV, atol=1e-5)  # the first bounded step is the road's
    assert np.allclose(lower[bounded], -DEV, atol=1e-5)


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
    dev = 0.25
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=5.0)
    car = constant_velocity_obstacle(
        15.0, 0.0, 0.0, 0.0, n_steps=50, dt_s=0.1, circle_offsets_m=(-1.5, 0.0, 1.5),
        radius_m=1.2,
    )  # fmt: skip
    plans = []
    for bound in (None, dev):
        config = _config(bound)
        scene = MpcPlanner(config, "am").scene(ego, GOAL, [car, *_edges()])
        plans.append(ReferenceSolver(config).solve(scene, lateral_guess(scene, LANE)))
    free, bounded = plans
    assert free.ok and bounded.ok, (free.message, bounded.message)
    assert np.max(np.abs(free.theta_rad)) > dev + 0.02  # it binds: unbounded, 0.29 rad
    assert np.max(np.abs(bounded.theta_rad)) <= dev + 1e-4


def _plan(solver: str, config: PlannerConfig):
    """A cold tick of the receding-horizon planner with the lane-change guesses tried."""
    config = config.model_copy(
        update={"solver": config.solver.model_copy(update={"extra_guesses": ("left", "right")})}
    )
    planner = MpcPlanner(config, "am" if solver == "am" else "joint")
    return planner.plan(EGO, GOAL, [_stopped_car(), *_edges()], stamp_s=0.0)
