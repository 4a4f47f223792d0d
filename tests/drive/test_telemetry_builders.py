"""drive.telemetry_builders: messages from the daemon's objects; obstacles on the plan grid."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from drive.config import DriveConfig
from drive.estimator import StateEstimator
from drive.messages import Obstacle, SafetyStateMsg, StateMsg
from drive.safety import GateInputs, SafetyGate
from drive.telemetry_builders import (
    obstacle_arrays,
    plan_msg,
    safety_event_msg,
    safety_state_msg,
    solver_msg,
    state_msg,
)

CFG = DriveConfig()


def test_state_message_carries_ages_and_null_for_unknown() -> None:
    est = StateEstimator(CFG.estimator)
    est.on_wheel_speeds([5.0] * 4, 1_000_000_000)
    msg = state_msg(est.state(1_100_000_000), now_mono_ns=1_100_000_000, wall_ns=42)
    assert msg.speed_mps == 5.0 and msg.speed_age_s == pytest.approx(0.1)
    assert msg.yaw_rate_radps is None and msg.yaw_rate_age_s is None
    assert StateMsg.model_validate_json(msg.model_dump_json()) == msg


def test_safety_messages() -> None:
    gate = SafetyGate(CFG.safety, CFG.vehicle, command_period_s=0.02,
                      brake_pct_for_decel=lambda v, d: 10 * d)  # fmt: skip
    cmd, events = gate.update(
        GateInputs(input_stamps_ns={}, speed_mps=0.0, steer_wheel_angle_rad=0.0), 10**9
    )
    msg = safety_state_msg(gate, cmd, wall_ns=7)
    assert msg.state == "FAULT" and "input_stale:imu" in msg.faults
    assert msg.commands.enable_request is False and msg.counters["ticks"] == 1
    assert SafetyStateMsg.model_validate_json(msg.model_dump_json()) == msg
    ev = safety_event_msg(events[0], mono_to_wall_ns=5)
    assert ev.stamp_ns == 10**9 + 5 and ev.kind == "fault"


def test_plan_and_solver_messages() -> None:
    n = 4
    plan = SimpleNamespace(
        t_s=np.arange(n + 1) * 0.1, x_m=np.zeros(n + 1), y_m=np.zeros(n + 1),
        theta_rad=np.zeros(n + 1), v_mps=np.ones(n + 1), v_cmd_mps=np.ones(n),
        status="solved", ok=True, iterations_angular=3, iterations_velocity=2,
        solve_time_s=0.012, max_violation_m=math.nan, cost_terms={"jerk": 1.5, "goal": math.inf},
    )  # fmt: skip
    pm = plan_msg(plan, plan_stamp_mono_ns=100, mono_to_wall_ns=1000)
    assert pm.plan_stamp_ns == 1100 and len(pm.v_cmd_mps) == n and pm.status == "solved"
    sm = solver_msg(plan, overruns=1, failures=0, wall_ns=5)
    assert sm.iterations_angular == 3 and sm.max_violation_m is None
    assert sm.cost_terms == {"jerk": 1.5, "goal": None}
    assert sm.start == "cold"  # a plan that does not say otherwise
    for flags, start in (
        ({"warm_started": True}, "warm"),
        ({"braking_retry": True}, "braking_retry"),
        ({"warm_started": False, "braking_retry": False}, "cold"),
    ):
        msg = solver_msg(SimpleNamespace(**vars(plan), **flags), overruns=0, failures=0, wall_ns=5)
        assert msg.start == start


def test_obstacle_resampled_on_the_plan_grid_with_its_age() -> None:
    obs = Obstacle.model_validate(
        {"id": "lead", "radius_m": 1.0, "circle_offsets_m": [-1.0, 1.0],
         "trajectory": [{"t_s": 0.0, "x_m": 0.0, "y_m": 0.0, "theta_rad": 3.1},
                        {"t_s": 2.0, "x_m": 20.0, "y_m": 0.0, "theta_rad": -3.1}]}
    )  # fmt: skip
    grid = np.arange(6) * 0.5
    arrays = obstacle_arrays(obs, age_s=0.5, t_grid_s=grid)
    np.testing.assert_allclose(arrays["x_m"], [5.0, 10.0, 15.0, 20.0, 20.0, 20.0])
    assert arrays["circle_offsets_m"] == (-1.0, 1.0) and arrays["radius_m"] == 1.0
    # the heading goes the short way round through pi, not through 0
    assert np.all(np.abs(np.cos(arrays["theta_rad"])) > 0.99)


def test_static_obstacle() -> None:
    obs = Obstacle.model_validate(
        {"id": "cone", "radius_m": 0.3, "trajectory": [{"t_s": 0.0, "x_m": 3.0, "y_m": 1.0}]}
    )
    arrays = obstacle_arrays(obs, age_s=0.2, t_grid_s=np.arange(51) * 0.1)
    assert np.all(arrays["x_m"] == 3.0) and np.all(arrays["y_m"] == 1.0)
