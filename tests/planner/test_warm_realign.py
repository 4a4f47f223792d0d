"""The MPC warm start re-aligned to the measured heading and yaw rate (planner.mpc.realign_heading).

``tests/data/planner/curve_warm_start.npz`` is one planning request of the closed-loop bench
(``amdrive bench scenarios --scenario curve --actuator first-order --latency 0.1 --accel-bound
body``, seed 0, the tick at 5.5 s, in the bend of radius 76 m at 10.7 m/s): the previous plan
(0.1 s old) and the state measured now, whose yaw rate is 0.045 rad/s behind the plan's. The
plain shift replays the plan's ``θ̈`` from that yaw rate: its guess runs wide into the outer road
edge (2.8 m), the AM solve from it ends ``infeasible`` (collision unavoidable near this guess),
and the daemon fell back on the stale plan, then braked in the bend.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from planner_cases import saved_request

from planner import EgoState, Goal, MpcPlanner, PlannerConfig
from planner.am import AmSolver
from planner.models import rollout_heading
from planner.mpc import realign_heading, shift_inputs
from planner.plan import Plan
from planner.problem import Obstacle
from planner.scp import max_violation_m, roll

DT = 0.1
N = 50


def _plan(**arrays: Any) -> Plan:
    """A solved plan with the given arrays (bookkeeping fields zero)."""
    return Plan(
        **arrays,
        status="solved",
        iterations_angular=0,
        iterations_velocity=0,
        solve_time_s=0.0,
        max_violation_m=0.0,
        max_bound_violation=0.0,
        cost_terms={},
    )


def _saved() -> tuple[PlannerConfig, Plan, float, EgoState, Goal, list[Obstacle]]:
    d, config, ego, goal, obstacles = saved_request("curve_warm_start.npz")
    names = ("t_s", "x_m", "y_m", "theta_rad", "theta_dot_radps", "v_mps")
    plan = _plan(
        **{n: d[f"plan_{n}"] for n in names},
        theta_ddot_radps2=d["plan_theta_ddot_radps2"],
        v_cmd_mps=d["plan_v_cmd_mps"],
    )
    return config, plan, float(d["elapsed_s"]), ego, goal, obstacles


def _bend_plan(rate_radps: float = 0.15, speed_mps: float = 10.0, theta0: float = 0.0) -> Plan:
    """A plan driving a constant-yaw-rate bend at constant speed."""
    t = np.arange(N + 1) * DT
    theta = theta0 + rate_radps * t
    x = np.concatenate(([0.0], np.cumsum(speed_mps * np.cos(theta[1:]) * DT)))
    y = np.concatenate(([0.0], np.cumsum(speed_mps * np.sin(theta[1:]) * DT)))
    return _plan(
        t_s=t,
        x_m=x,
        y_m=y,
        theta_rad=theta,
        theta_dot_radps=np.full(N + 1, rate_radps),
        v_mps=np.full(N + 1, speed_mps),
        theta_ddot_radps2=np.zeros(N),
        v_cmd_mps=np.full(N, speed_mps),
    )


def _state_on(plan: Plan, t_s: float, rate_error: float = 0.0) -> tuple[Any, ...]:
    at = (np.interp(t_s, plan.t_s, a) for a in (plan.x_m, plan.y_m, plan.theta_rad))
    x, y, th = at
    rate = float(np.interp(t_s, plan.t_s, plan.theta_dot_radps)) + rate_error
    return (x, y, th, rate, float(np.interp(t_s, plan.t_s, plan.v_mps)))


def test_on_its_plan_the_guess_is_the_plain_shift() -> None:
    config = PlannerConfig()
    plan = _bend_plan()
    shifted, _ = shift_inputs(plan, DT, DT)
    out = realign_heading(plan, DT, shifted, _state_on(plan, DT), config)
    np.testing.assert_allclose(out, shifted, atol=1e-9)


def test_a_yaw_rate_lag_no_longer_carries_over_the_horizon() -> None:
    config = PlannerConfig()
    plan = _bend_plan()
    shifted, _ = shift_inputs(plan, DT, DT)
    state = _state_on(plan, DT, rate_error=-0.045)  # the car 0.045 rad/s behind its plan
    realigned = realign_heading(plan, DT, shifted, state, config)
    target = np.interp(DT + np.arange(N + 1) * DT, plan.t_s, plan.theta_rad)
    target[-1] = plan.theta_rad[-1] + DT * plan.theta_dot_radps[-1]  # past the old horizon
    plain, _ = rollout_heading(state[2], state[3], shifted, DT)
    fixed, rate = rollout_heading(state[2], state[3], realigned, DT)
    # the plain shift ends 0.045 rad/s x 5 s behind; the feedback takes the error out in ~1 s
    assert plain[-1] - target[-1] == pytest.approx(-0.045 * N * DT, rel=1e-6)
    assert abs(fixed[-1] - target[-1]) < 1e-3
    assert np.max(np.abs(fixed[20:] - target[20:])) < 2e-3
    lim = config.limits
    assert np.max(np.abs(realigned)) <= lim.yaw_accel_max_radps2 + 1e-12
    assert np.max(np.abs(rate)) <= lim.yaw_rate_max_radps + 1e-12


def test_the_bounds_hold_for_a_large_error() -> None:
    config = PlannerConfig()
    lim = config.limits
    plan = _bend_plan(rate_radps=0.5, speed_mps=3.0)  # κ_max v = 0.6 rad/s: near the bound
    shifted, _ = shift_inputs(plan, DT, DT)
    state = _state_on(plan, DT, rate_error=-0.5)  # heading still, plan turning hard
    out = realign_heading(plan, DT, shifted, state, config)
    _, rate = rollout_heading(state[2], state[3], out, DT)
    assert np.max(np.abs(out)) <= lim.yaw_accel_max_radps2 + 1e-12
    assert np.max(np.abs(rate)) <= min(lim.yaw_rate_max_radps, lim.curvature_max_1pm * 3.0) + 1e-9


def test_a_plan_slowing_to_a_stop_keeps_the_yaw_acceleration_bound() -> None:
    # κ_max v falls to 0 with the plan's speed: the yaw rate must come down, at θ̈_max at most
    config = PlannerConfig()
    lim = config.limits
    plan = _bend_plan(rate_radps=0.3, speed_mps=2.0)
    plan = dataclasses.replace(plan, v_mps=np.where(plan.t_s < 1.0, 2.0, 0.0))  # a hard stop
    shifted, _ = shift_inputs(plan, DT, DT)
    out = realign_heading(plan, DT, shifted, _state_on(plan, DT), config)
    _, rate = rollout_heading(plan.theta_rad[1], 0.3, out, DT)
    assert np.all(np.isfinite(out))
    assert np.max(np.abs(out)) <= lim.yaw_accel_max_radps2 + 1e-12
    assert abs(rate[-1]) < 1e-9  # stopped turning by the standstill


def test_a_wrapped_heading_is_not_a_turn_of_two_pi() -> None:
    config = PlannerConfig()
    plan = _bend_plan(rate_radps=0.0, theta0=math.pi - 0.01)
    shifted, _ = shift_inputs(plan, DT, DT)
    x, y, th, rate, v = _state_on(plan, DT)
    wrapped = (x, y, th - 2.0 * math.pi, rate, v)  # the same heading, as (-π, π] reports it
    out = realign_heading(plan, DT, shifted, wrapped, config)
    np.testing.assert_allclose(out, shifted, atol=1e-9)


def test_bandwidth_zero_is_the_plain_shift() -> None:
    config = PlannerConfig.model_validate({"solver": {"warm_start_heading_bandwidth_radps": 0.0}})
    plan = _bend_plan()
    shifted, _ = shift_inputs(plan, DT, DT)
    out = realign_heading(plan, DT, shifted, _state_on(plan, DT, rate_error=-0.1), config)
    np.testing.assert_array_equal(out, shifted)


def test_the_bench_curve_tick_solves_from_the_realigned_and_the_plain_guess() -> None:
    config, plan, elapsed, ego, goal, obstacles = _saved()
    scene = MpcPlanner(config).scene(ego, goal, obstacles)
    theta_ddot, v_cmd = shift_inputs(plan, elapsed, config.dt_s)
    realigned = realign_heading(plan, elapsed, theta_ddot, ego.as_tuple(), config)
    # the plain shift runs wide into the outer edge; the realigned guess stays near the lane
    assert max_violation_m(scene, roll(scene, theta_ddot, v_cmd)) > 2.0
    assert max_violation_m(scene, roll(scene, realigned, v_cmd)) < 1.0
    # with the road edges as half-planes the SCP pulls even the plain shift back onto the
    # road (when edges were rows of circles it stopped 1.1 m into the outer edge, stuck)
    plain = AmSolver(config).solve(scene, (theta_ddot, v_cmd))
    fixed = AmSolver(config).solve(scene, (realigned, v_cmd))
    for plan in (plain, fixed):
        assert plan.ok, plan.message
        assert plan.max_violation_m <= config.solver.violation_tolerance_m


def test_a_bandwidth_that_would_ring_is_refused() -> None:
    with pytest.raises(ValueError, match="warm_start_heading_bandwidth_radps"):
        PlannerConfig.model_validate({"solver": {"warm_start_heading_bandwidth_radps": 6.0}})
    PlannerConfig.model_validate({"solver": {"warm_start_heading_bandwidth_radps": 5.0}})


def test_the_mpc_warm_start_goes_through_the_realignment(monkeypatch: pytest.MonkeyPatch) -> None:
    from planner import mpc

    calls: list[tuple[float, tuple[float, ...]]] = []
    real = mpc.realign_heading

    def spy(plan: Plan, elapsed_s: float, theta_ddot: Any, state: Any, config: Any) -> Any:
        calls.append((elapsed_s, tuple(state)))
        return real(plan, elapsed_s, theta_ddot, state, config)

    monkeypatch.setattr(mpc, "realign_heading", spy)
    config = PlannerConfig()
    planner_ = MpcPlanner(config)
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, theta_dot_radps=0.0, v_mps=10.0)
    goal = Goal(x_m=50.0, y_m=5.0, theta_rad=0.2)
    assert planner_.plan(ego, goal, stamp_s=0.0).ok
    assert not calls  # a cold start
    lagging = EgoState(x_m=1.0, y_m=0.0, theta_rad=0.0, theta_dot_radps=0.01, v_mps=10.0)
    assert planner_.plan(lagging, goal, stamp_s=0.1).warm_started
    assert calls == [(pytest.approx(0.1), lagging.as_tuple())]
