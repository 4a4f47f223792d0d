"""The safe following distance (planner.problem.Safety): RSS's longitudinal rule in the plan."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from planner import EgoState, Goal, PlannerConfig, constant_velocity_obstacle
from planner.am import AmSolver
from planner.joint import JointSolver
from planner.mpc import MpcPlanner
from planner.problem import Limits, RoadEdge, Safety
from planner.scp import following, following_shortfall_m, roll, straight_guess

#: the car's problem: the bound on the body speed, the rule on
CONFIG = PlannerConfig(limits=Limits(accel_bound="body"), safety=Safety(following=True))
SAFETY = CONFIG.safety


def _lead(gap_m: float, speed_mps: float, y_m: float = 0.0, theta: float = 0.0):
    return constant_velocity_obstacle(
        gap_m, y_m, theta, speed_mps, n_steps=CONFIG.horizon_steps, dt_s=CONFIG.dt_s
    )


def _required(v_ego: float, v_lead: float) -> float:
    d = (
        SAFETY.response_time_s * v_ego
        + v_ego**2 / (2 * SAFETY.ego_brake_mps2)
        - v_lead**2 / (2 * SAFETY.lead_brake_mps2)
    )
    return max(d, 0.0) + SAFETY.distance_margin_m


def _bumper_gap(plan, lead_x: np.ndarray) -> np.ndarray:
    ego_front = max(CONFIG.ego.circle_offsets_m) + CONFIG.ego.circle_radius_m
    lead_rear = -1.0 - 1.1  # constant_velocity_obstacle's default circles
    return lead_x + lead_rear - (plan.x_m + ego_front)


def test_the_library_default_is_the_papers_problem_without_it() -> None:
    assert PlannerConfig().safety.following is False


def test_a_gap_kept_at_the_distance_has_no_shortfall_and_one_metre_less_has_one() -> None:
    v = 15.0
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=v)
    lead_rear, ego_front = -2.1, 4.1
    # a lead at the same speed exactly the required distance ahead, bumper to bumper
    x_at = _required(v, v) - lead_rear + ego_front
    for x_lead, expected in ((x_at, 0.0), (x_at - 1.0, 1.0)):
        scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=100.0, y_m=0.0), [_lead(x_lead, v)])
        traj = roll(scene, *straight_guess(scene))
        # braking from now would open the gap: nothing of this shortfall is allowed
        assert following_shortfall_m(scene, traj) == pytest.approx(expected, abs=1e-9)


def test_a_lead_in_the_next_lane_or_oncoming_does_not_count() -> None:
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    for lead in (_lead(10.0, 5.0, y_m=3.5), _lead(30.0, 10.0, theta=math.pi)):
        scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=100.0, y_m=0.0), [lead])
        traj = roll(scene, *straight_guess(scene))
        assert following_shortfall_m(scene, traj) == 0.0


def _one_lane(half_width_m: float = 2.0) -> list[RoadEdge]:
    x = np.array([-50.0, 300.0])
    return [
        RoadEdge(x_m=x, y_m=np.full(2, -half_width_m), road_side="left"),
        RoadEdge(x_m=x, y_m=np.full(2, half_width_m), road_side="right"),
    ]


@pytest.mark.parametrize("solver", [AmSolver, JointSolver])
def test_the_plan_keeps_the_distance_to_a_slower_lead(solver: type) -> None:
    """One lane, a lead 40 m ahead at 8 m/s, the ego at 15 m/s and the goal beyond the lead:
    without the rule the plan closes in on the lead; with it, it stays the required distance
    behind at every step."""
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    lead = _lead(40.0, 8.0)
    goal = Goal(x_m=150.0, y_m=0.0)
    obstacles = [lead, *_one_lane()]
    with_rule = solver(CONFIG).solve(MpcPlanner(CONFIG).scene(ego, goal, obstacles))
    loose = CONFIG.model_copy(update={"safety": Safety(following=False)})
    without = solver(loose).solve(MpcPlanner(loose).scene(ego, goal, obstacles))
    assert with_rule.ok and without.ok
    gap_with = _bumper_gap(with_rule, lead.x_m)
    required = np.array([_required(v, 8.0) for v in with_rule.v_mps])
    assert np.all(gap_with[1:] >= required[1:] - 0.05)
    assert with_rule.cost_terms["following"] < 1.0
    # without it the plan ends well inside that distance
    gap_without = _bumper_gap(without, lead.x_m)
    assert gap_without[-1] < _required(without.v_mps[-1], 8.0) - 5.0


def test_a_lead_that_braked_too_close_leaves_a_usable_braking_plan() -> None:
    """One lane, a lead 12 m ahead at 5 m/s with the ego at 15 m/s: no plan keeps the
    distance now; the plan is usable (the rule is no hard constraint) and brakes at least as
    hard as the braking profile of Safety.ego_brake_mps2."""
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    obstacles = [_lead(12.0 + 6.2, 5.0), *_one_lane()]
    scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=150.0, y_m=0.0), obstacles)
    plan = AmSolver(CONFIG).solve(scene)
    assert plan.ok, plan.message
    assert plan.max_violation_m <= CONFIG.solver.violation_tolerance_m
    assert following_shortfall_m(scene, roll(scene, *straight_guess(scene))) > 10.0
    # the first second: at least the profile's deceleration (the actuator's lag aside)
    assert plan.v_mps[10] <= scene.brake_speed[9] + 0.5


def test_merging_in_front_of_a_fast_car_behind_counts_and_a_car_already_behind_does_not() -> None:
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    # 12 m behind at 15 m/s, in the lane to the left
    rear_left = _lead(-12.0, 15.0, y_m=3.5)
    scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=100.0, y_m=3.5), [rear_left])
    # a plan that moves into that lane at once: a straight line 3.5 m to the left
    traj = roll(scene, *straight_guess(scene))
    later = np.arange(traj.y_m.size) > 0
    shifted = dataclasses.replace(traj, y_m=np.where(later, traj.y_m + 3.5, traj.y_m))
    rule = following(scene, shifted)
    assert np.any(~rule.ahead) and following_shortfall_m(scene, shifted) > 1.0
    # the same car already behind in the ego's lane: its own distance to keep, not the plan's
    rear_same = _lead(-12.0, 10.0)
    scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=100.0, y_m=0.0), [rear_same])
    assert following_shortfall_m(scene, roll(scene, *straight_guess(scene))) == 0.0


def test_leaving_the_leads_lane_keeps_the_rule() -> None:
    """Beside a slower lead, a lane's width to the side, there is no shortfall (the lateral
    face of the box): passing it is as safe as following it."""
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    scene = MpcPlanner(CONFIG).scene(ego, Goal(x_m=100.0, y_m=0.0), [_lead(15.0, 10.0, y_m=0.5)])
    traj = roll(scene, *straight_guess(scene))
    # behind its body the way out is the gap, however near the side is
    assert following_shortfall_m(scene, traj) > 5.0
    beside = dataclasses.replace(traj, y_m=traj.y_m - 3.0)
    assert following_shortfall_m(scene, beside) == 0.0


def test_a_gap_a_little_short_behind_the_lead_being_merged_behind_is_opened_by_the_speed() -> None:
    """Half into the lane of a faster lead, heading in, a warm start a few centimetres inside
    its distance: the plan drops back. With the speed fixed a heading change can lengthen the
    gap only by a swerve (a turn shortens the distance travelled), so the angular layer leaves
    the gap to the velocity layer, and the plan does not dodge back out of the lane."""
    theta = 0.04
    ego = EgoState(x_m=0.0, y_m=2.0, theta_rad=theta, v_mps=13.4)
    edges = [
        RoadEdge(x_m=[-50.0, 200.0], y_m=[-1.75, -1.75], road_side="left"),
        RoadEdge(x_m=[-50.0, 200.0], y_m=[5.25, 5.25], road_side="right"),
    ]
    lead = _lead(24.2, 15.8, y_m=3.5)
    planner = MpcPlanner(CONFIG)
    scene = planner.scene(ego, Goal(x_m=75.0, y_m=3.5), [lead, *edges])
    good = AmSolver(CONFIG).solve(scene)

    def short(theta_ddot: np.ndarray, v_cmd: np.ndarray) -> float:
        return following_shortfall_m(scene, roll(scene, theta_ddot, v_cmd))

    # the plan sits on the distance (an exact penalty's optimum is on its face)
    assert good.ok and short(good.theta_ddot_radps2, good.v_cmd_mps) <= 1e-6
    # the same plan, a little faster: inside the lead's distance by centimetres
    guess = (good.theta_ddot_radps2, good.v_cmd_mps + 0.02)
    assert 0.01 < short(*guess) < 0.5
    plan = AmSolver(CONFIG).solve(scene, guess)
    assert plan.ok, plan.message
    assert short(plan.theta_ddot_radps2, plan.v_cmd_mps) <= 1e-6
    # on into the lane all the way, never back towards the one it left
    assert np.min(np.diff(plan.y_m)) > -0.02
    assert plan.cost < 2.0 * good.cost + 0.1
