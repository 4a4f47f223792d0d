"""``Limits.accel_bound``: the acceleration bound on the command step (the paper's) or on the
body speed, in AM, the joint SCP and the IPOPT reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from planner import EgoState, Goal, Plan, PlannerConfig, Weights
from planner.am import AmSolver
from planner.joint import JointSolver
from planner.scp import make_scene

TAU_S = 0.93
DT_S = 0.1
#: 15 m/s and a goal 20 m ahead: a stop needs ~5.6 m/s^2 of the 6 allowed
EGO = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
GOAL = Goal(x_m=20.0, y_m=0.0, theta_rad=0.0)
TOL_MPS2 = 0.05


def _config(bound: str, model: str = "first-order") -> PlannerConfig:
    return PlannerConfig.model_validate(
        {
            "limits": {"accel_bound": bound},
            "weights": Weights(terminal_x=100, terminal_y=100, terminal_theta=100).model_dump(),
            "actuator": {"model": model, "tau_s": TAU_S},
        }
    )


def _plan(solver_cls: type, config: PlannerConfig) -> Plan:
    scene = make_scene(config, config.actuator.build(), ego=EGO, goal=GOAL, obstacles=[])
    return solver_cls(config).solve(scene)


def _body_accel(plan: Plan) -> np.ndarray:
    return np.diff(plan.v_mps) / DT_S


@pytest.mark.parametrize("solver_cls", [AmSolver, JointSolver])
def test_command_bound_caps_the_first_order_body_deceleration(solver_cls: type) -> None:
    plan = _plan(solver_cls, _config("command"))
    cap = (1.0 - math.exp(-DT_S / TAU_S)) * 6.0  # 0.61 m/s^2
    accel = _body_accel(plan)
    assert accel.min() >= -cap - TOL_MPS2
    assert accel.min() <= -cap + TOL_MPS2  # it brakes as hard as the bound lets it
    assert plan.x_m[-1] > 40.0  # so it runs far past the goal


@pytest.mark.parametrize("solver_cls", [AmSolver, JointSolver])
def test_body_bound_lets_the_first_order_plan_brake_as_hard_as_the_limit(
    solver_cls: type,
) -> None:
    config = _config("body")
    plan = _plan(solver_cls, config)
    assert plan.ok, plan.message
    accel = _body_accel(plan)
    assert accel.min() >= config.limits.accel_min_mps2 - TOL_MPS2
    assert accel.min() < -4.0
    assert plan.x_m[-1] < 23.0  # stops near the goal (the jerk cost smooths the stop)
    # the command leads the body speed: below it while braking, never negative
    assert np.all(plan.v_cmd_mps >= -1e-3)
    assert np.any(plan.v_cmd_mps < plan.v_mps[1:] - 1.0)
    assert plan.max_bound_violation <= TOL_MPS2


@pytest.mark.parametrize("solver_cls", [AmSolver, JointSolver])
def test_bounds_coincide_for_the_linear_model(solver_cls: type) -> None:
    command = _plan(solver_cls, _config("command", "linear"))
    body = _plan(solver_cls, _config("body", "linear"))
    # the same constraint written on v_c or on v (= v_c): the same stop, the same cost to the
    # solvers' accuracy (AM with the command row ends at its iteration cap 7 % above)
    assert_allclose(body.x_m[-1], command.x_m[-1], atol=0.05)
    assert_allclose(body.v_mps[-1], command.v_mps[-1], atol=0.05)
    assert_allclose(body.cost, command.cost, rtol=0.1)


def test_ipopt_reference_honours_the_body_bound() -> None:
    pytest.importorskip("casadi")
    from planner.reference import ReferenceSolver

    for bound, floor in (("command", -(1.0 - math.exp(-DT_S / TAU_S)) * 6.0), ("body", -6.0)):
        plan = _plan(ReferenceSolver, _config(bound))
        assert plan.ok, plan.message
        accel = _body_accel(plan)
        assert accel.min() >= floor - TOL_MPS2
        assert accel.min() <= floor + 1.0  # brakes near the bound in both
