"""The exact NLP (CasADi + IPOPT) against the SCP solvers on problems with known answers."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG, REACHABLE_GOAL, static_obstacle

pytest.importorskip("casadi")

from planner.am import AmSolver
from planner.reference import ReferenceSolver
from planner.scp import make_scene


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
