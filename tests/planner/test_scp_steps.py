"""The SCP machinery shared by AM and joint: step acceptance, ε rule, per-trajectory cache."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG, static_obstacle

from planner import PlannerConfig
from planner.am import AmSolver
from planner.problem import SolverSettings
from planner.scp import (
    _CACHE_ENTRIES,
    Scene,
    circle_clearance,
    cost_terms,
    cost_tolerance,
    make_scene,
    merit,
    nearest_per_group,
    roll,
    straight_guess,
    take_step,
)


def _scene(config: PlannerConfig = GOAL_CONFIG) -> Scene:
    return make_scene(
        config,
        config.actuator.build(),
        ego=EGO,
        goal=GOAL_BEHIND_OBSTACLE,
        obstacles=[static_obstacle()],
    )


def test_cost_tolerance_is_relative_with_an_absolute_floor() -> None:
    s = SolverSettings(cost_tolerance=1e-3, cost_tolerance_abs=1e-5)
    assert cost_tolerance(s, 200.0) == 0.2
    assert cost_tolerance(s, -200.0) == 0.2
    assert cost_tolerance(s, 1e-3) == 1e-5
    # the default floor is far below the smallest per-tick costs (~0.006): relative there too
    d = SolverSettings()
    for j in (6e-3, 0.5, 1.0, 7.0, 3e3):
        assert cost_tolerance(d, j) == pytest.approx(d.cost_tolerance * j)


def _fresh_clearance(scene: Scene, traj: object) -> np.ndarray:
    """The per-step smallest clearance from the uncached nearest-circle search."""
    return nearest_per_group(scene, traj)[0].min(axis=(1, 2, 3))  # type: ignore[arg-type]


def test_circle_clearance_is_computed_once_per_trajectory() -> None:
    scene = _scene()
    traj = roll(scene, *straight_guess(scene))
    first = circle_clearance(scene, traj)
    assert circle_clearance(scene, traj) is first
    np.testing.assert_allclose(first, _fresh_clearance(scene, traj), rtol=1e-12)
    # a different trajectory (even of equal values) is looked up anew and gets its own answer
    moved = dataclasses.replace(traj, y_m=traj.y_m + 0.5)
    np.testing.assert_allclose(
        circle_clearance(scene, moved), _fresh_clearance(scene, moved), rtol=1e-12
    )
    assert not np.array_equal(circle_clearance(scene, moved), first)


def test_the_per_trajectory_cache_stays_small() -> None:
    scene = _scene()
    traj = roll(scene, *straight_guess(scene))
    for k in range(20):
        t = dataclasses.replace(traj, y_m=traj.y_m + 0.01 * k)
        np.testing.assert_allclose(circle_clearance(scene, t), _fresh_clearance(scene, t))
        cost_terms(scene, t)  # fills the cache with its cost entries too
    assert len(scene._cache) <= _CACHE_ENTRIES


def test_take_step_keeps_a_better_candidate_and_rejects_a_worse_one() -> None:
    scene = _scene()
    guess = roll(scene, *straight_guess(scene))  # drives through the obstacle
    plan = AmSolver(scene.config).solve(scene)
    better = roll(scene, plan.theta_ddot_radps2, plan.v_cmd_mps)
    w = 100.0
    assert merit(scene, better, w) < merit(scene, guess, w)
    up = take_step(scene, guess, better, w)
    assert up.accepted and up.traj is better and not up.stationary
    down = take_step(scene, better, guess, w)
    assert not down.accepted and down.traj is better and not down.stationary


def test_take_step_is_stationary_when_the_cost_does_not_move() -> None:
    scene = _scene()
    traj = roll(scene, *straight_guess(scene))
    same = roll(scene, traj.theta_ddot_radps2.copy(), traj.v_cmd_mps.copy())
    step = take_step(scene, traj, same, 100.0)
    assert step.accepted and step.stationary
    # a candidate of lower merit whose cost differs by more than ε is taken, not stationary
    plan = AmSolver(scene.config).solve(scene)
    better = roll(scene, plan.theta_ddot_radps2, plan.v_cmd_mps)
    j = cost_terms(scene, traj)["total"]
    assert abs(cost_terms(scene, better)["total"] - j) > cost_tolerance(scene.config.solver, j)
    step = take_step(scene, traj, better, 100.0)
    assert step.accepted and not step.stationary
