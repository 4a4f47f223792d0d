"""The exact NLP (CasADi + IPOPT) against the SCP solvers on problems with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG, REACHABLE_GOAL, static_obstacle

pytest.importorskip("casadi")

from planner import EgoState, Goal, PlannerConfig, RoadEdge
from planner.am import AmSolver
from planner.reference import ReferenceSolver
from planner.scp import edge_margin_depth_m, make_scene, roll


@pytest.fixture(scope="module")
def reference() -> ReferenceSolver:
    return ReferenceSolver(GOAL_CONFIG)


def test_reference_reaches_the_free_goal(reference: ReferenceSolver) -> None:
    scene = make_scene(
        GOAL_CONFIG, GOAL_CONFIG.actuator.build(), ego=EGO, goal=REACHABLE_GOAL, obstacles=[]
    )
    plan = reference.solve(scene)
    assert plan.status == "solved", plan.message
    assert_allclose([plan.x_m[-1], plan.y_m[-1]], [52.0, 1.5], atol=0.01)
    assert plan.max_bound_violation <= 1e-6


def test_am_is_close_to_the_exact_nlp(reference: ReferenceSolver) -> None:
    """Stated tolerance: AM's cost within 10 % of IPOPT's, path within 0.15 m."""
    scene = make_scene(
        GOAL_CONFIG,
        GOAL_CONFIG.actuator.build(),
        ego=EGO,
        goal=GOAL_BEHIND_OBSTACLE,
        obstacles=[static_obstacle()],
    )
    exact = reference.solve(scene)
    am = AmSolver(GOAL_CONFIG).solve(scene)
    assert exact.ok and am.ok
    assert exact.max_violation_m <= 1e-6
    assert am.cost >= exact.cost * 0.97  # IPOPT's optimum is not beaten by more than tolerance
    assert_allclose(am.cost, exact.cost, rtol=0.10)
    assert_allclose(am.y_m, exact.y_m, atol=0.15)
    assert np.sign(am.y_m[25]) == np.sign(exact.y_m[25])  # same side of the obstacle


def _left_curve(radius_m: float = 80.0) -> list[RoadEdge]:
    """A two-lane left curve's edges, 3.5 m lanes, the ego's lane centre on the radius."""
    phi = np.linspace(-0.25, 3.25, 200)
    return [
        RoadEdge(
            x_m=(radius_m - offset) * np.sin(phi),
            y_m=radius_m - (radius_m - offset) * np.cos(phi),
            road_side=side,
        )
        for offset, side in ((-1.75, "left"), (5.25, "right"))
    ]


def test_reference_keeps_the_edge_band_along_a_curve() -> None:
    """On a curve the edge half-planes chosen around the guess are others than those nearest
    to the solution: IPOPT re-selects them and solves again, so its plan keeps the band the
    SCPs' rows keep (back-off and margin) and is no costlier than AM's from the same guess."""
    base = PlannerConfig()
    config = base.model_copy(
        update={"solver": base.solver.model_copy(update={"cold_guess": "goal_arc"})}
    )
    phi = 60.0 / 80.0
    goal = Goal(x_m=80.0 * np.sin(phi), y_m=80.0 - 80.0 * np.cos(phi), theta_rad=phi)
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
    scene = make_scene(config, config.actuator.build(), ego=ego, goal=goal, obstacles=_left_curve())
    exact = ReferenceSolver(config).solve(scene)
    am = AmSolver(config).solve(scene)
    assert exact.ok and am.ok
    assert edge_margin_depth_m(scene, roll(scene, exact.theta_ddot_radps2, exact.v_cmd_mps)) <= 1e-4
    assert exact.cost <= 1.05 * am.cost
