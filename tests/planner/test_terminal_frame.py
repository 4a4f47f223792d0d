"""The terminal position cost in the goal's frame: the plan does not depend on the map's axes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from planner import EgoState, Goal, PlannerConfig, Weights
from planner.am import AmSolver
from planner.joint import JointSolver
from planner.reference import ReferenceSolver
from planner.scp import cost_terms, make_scene, roll, terminal_terms

#: a lane change's weights: the lateral error counts far more than the distance along the lane
LANE = {"terminal_x": 0.2, "terminal_y": 5.0}


def config(frame: str) -> PlannerConfig:
    return PlannerConfig(weights=Weights(**LANE, terminal_frame=frame))


def rotated(angle: float, x: float, y: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y


def lane_change(angle: float) -> tuple[EgoState, Goal]:
    """A car at 12 m/s with its goal 50 m ahead one lane to the left, the road at ``angle``."""
    gx, gy = rotated(angle, 50.0, 3.5)
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=angle, v_mps=12.0)
    return ego, Goal(x_m=gx, y_m=gy, theta_rad=angle)


def test_the_goal_frame_matrix_rotates_the_weights() -> None:
    w = Weights(**LANE, terminal_frame="goal")
    assert_allclose(w.terminal_matrix(0.0), np.diag([0.2, 5.0]), atol=1e-12)
    assert_allclose(w.terminal_matrix(math.pi / 2), np.diag([5.0, 0.2]), atol=1e-12)
    assert_allclose(Weights(**LANE).terminal_matrix(math.pi / 2), np.diag([0.2, 5.0]))
    # equal weights: the two frames are one cost
    equal = Weights(terminal_frame="goal").terminal_matrix(0.7)
    assert_allclose(equal, Weights().terminal_matrix(0.7), atol=1e-12)


def test_the_qp_terms_are_the_terminal_costs_expansion() -> None:
    cfg = config("goal")
    ego, goal = lane_change(math.pi / 3)
    scene = make_scene(cfg, cfg.actuator.build(), ego=ego, goal=goal, obstacles=[])
    rng = np.random.default_rng(7)
    ex, ey = 1.3, -0.7
    ax, ay, z = rng.normal(size=4), rng.normal(size=4), rng.normal(size=4)
    h, f = terminal_terms(scene, ex, ey, ax, ay)

    def cost(step: np.ndarray) -> float:
        e = np.array([ex + ax @ step, ey + ay @ step])
        return float(e @ scene.terminal_w @ e)

    # a quadratic: its value is the expansion exactly
    assert cost(z) == pytest.approx(cost(0 * z) + f @ z + 0.5 * z @ h @ z, rel=1e-12)
    # an error along the goal's heading costs terminal_x, one across it terminal_y
    c, sn = math.cos(math.pi / 3), math.sin(math.pi / 3)
    w = scene.terminal_w
    assert np.array([c, sn]) @ w @ np.array([c, sn]) == pytest.approx(LANE["terminal_x"])
    assert np.array([-sn, c]) @ w @ np.array([-sn, c]) == pytest.approx(LANE["terminal_y"])


@pytest.mark.parametrize("angle", [math.pi / 2, math.pi / 3], ids=["north", "oblique"])
@pytest.mark.parametrize("solver", [AmSolver, JointSolver])
def test_a_lane_change_on_a_road_running_north_is_the_one_running_east(
    solver: type, angle: float
) -> None:
    plans = {}
    for frame in ("goal", "world"):
        cfg = config(frame)
        for a in (0.0, angle):
            ego, goal = lane_change(a)
            scene = make_scene(cfg, cfg.actuator.build(), ego=ego, goal=goal, obstacles=[])
            plan = solver(cfg).solve(scene)
            assert plan.ok, plan.message
            # back into the road's frame
            c, s = math.cos(-a), math.sin(-a)
            plans[frame, a] = np.array(
                [c * plan.x_m - s * plan.y_m, s * plan.x_m + c * plan.y_m, plan.v_mps]
            )
    assert_allclose(plans["goal", 0.0], plans["goal", angle], atol=1e-4)
    # in the map's axes, a rotated road weighs its lateral error by a mix of the two weights
    lateral_end = {a: plans["world", a][1, -1] for a in (0.0, angle)}
    assert abs(lateral_end[0.0] - lateral_end[angle]) > 0.1  # measured 0.43 m (north)


def test_every_solver_and_the_exact_nlp_price_the_terminal_error_alike() -> None:
    cfg = config("goal")
    ego, goal = lane_change(math.pi / 3)
    scene = make_scene(cfg, cfg.actuator.build(), ego=ego, goal=goal, obstacles=[])
    exact = ReferenceSolver(cfg).solve(scene)
    am = AmSolver(cfg).solve(scene)
    assert exact.ok and am.ok
    # IPOPT's own objective is the scene's true cost of its plan
    traj = roll(scene, exact.theta_ddot_radps2, exact.v_cmd_mps)
    assert cost_terms(scene, traj)["total"] == pytest.approx(exact.cost, rel=1e-6)
    assert am.cost == pytest.approx(exact.cost, rel=0.05)
    # the lateral error at the end is what the cross weight buys: small against the along one
    along, across = rotated(-math.pi / 3, exact.x_m[-1] - goal.x_m, exact.y_m[-1] - goal.y_m)
    assert abs(across) < 0.2 * max(abs(along), 0.5)


def test_a_bad_frame_is_refused() -> None:
    with pytest.raises(ValueError, match="terminal_frame"):
        Weights(terminal_frame="road")  # type: ignore[arg-type]
