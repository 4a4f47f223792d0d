"""A warm guess whose first commands break the acceleration bound after the speed moved."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import GOAL_CONFIG, REACHABLE_GOAL

from planner import EgoState, PlannerConfig
from planner.joint import JointSolver
from planner.scp import Scene, make_scene, reachable_guess, roll

N = GOAL_CONFIG.horizon_steps


def _config(model: str, bound: str, trust_v: float = 3.0) -> PlannerConfig:
    return GOAL_CONFIG.model_copy(
        update={
            "actuator": GOAL_CONFIG.actuator.model_copy(update={"model": model, "tau_s": 0.9}),
            "limits": GOAL_CONFIG.limits.model_copy(update={"accel_bound": bound}),
            "solver": GOAL_CONFIG.solver.model_copy(update={"trust_region_v_mps": trust_v}),
        }
    )


def _scene(config: PlannerConfig, v0: float) -> Scene:
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=v0)
    return make_scene(config, config.actuator.build(), ego=ego, goal=REACHABLE_GOAL, obstacles=[])


@pytest.mark.parametrize("model", ["linear", "first-order"])
@pytest.mark.parametrize("bound", ["command", "body"])
def test_the_guess_keeps_every_acceleration_bound_and_a_feasible_guess_is_unchanged(
    model: str, bound: str
) -> None:
    config = _config(model, bound)
    lim, dt = config.limits, config.dt_s
    scene = _scene(config, 9.0)  # the previous plan was made at 10 m/s
    theta_ddot, v_cmd = reachable_guess(scene, np.zeros(N), np.full(N, 10.0))
    traj = roll(scene, theta_ddot, v_cmd)
    bounded = traj.v_cmd_mps if bound == "command" else traj.v_mps[1:]
    accel = (bounded - traj.v_mps[:-1]) / dt
    assert accel.max() <= lim.accel_max_mps2 + 1e-9
    assert accel.min() >= lim.accel_min_mps2 - 1e-9
    assert v_cmd[-1] == pytest.approx(10.0)  # reaches the guess's speed again and keeps it
    # a guess inside its bounds comes back as it was
    same = reachable_guess(_scene(config, 10.0), np.zeros(N), np.full(N, 10.0))
    assert_allclose(same[1], 10.0)


def test_joint_qp_around_a_warm_guess_made_at_another_speed_is_feasible() -> None:
    # the joint SCP's trust region on v_c (0.05 m/s here) is centred on the guess: around a
    # guess 0.6 m/s outside the first step's acceleration bound its first QP was primal
    # infeasible and the solve ended there
    config = _config("linear", "command", trust_v=0.05)
    plan = JointSolver(config).solve(_scene(config, 9.0), (np.zeros(N), np.full(N, 10.0)))
    assert plan.status != "infeasible", plan.message
    assert plan.iterations > 1
    assert plan.max_bound_violation <= 2e-3 / config.dt_s
