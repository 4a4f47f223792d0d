"""drive.controller: plan sample + speed -> request; bad values reach the gate as NaN."""

from __future__ import annotations

import math

import pytest

from drive.config import DriveConfig
from drive.controller import CommandController
from drive.plan_sampler import PlanSample

CFG = DriveConfig()


def sample(**kw: float) -> PlanSample:
    base = {
        "age_s": 0.0, "t_s": 0.0, "beyond_horizon": False, "remaining_s": 5.0, "x_m": 0.0,
        "y_m": 0.0, "theta_rad": 0.0, "yaw_rate_radps": 0.1, "speed_mps": 10.0,
        "speed_cmd_mps": 11.0, "accel_mps2": 0.5, "theta_ddot_radps2": 0.0,
    }  # fmt: skip
    base.update(kw)
    return PlanSample(**base)  # type: ignore[arg-type]


def test_request_follows_the_plan() -> None:
    ctrl = CommandController(CFG.vehicle, CFG.control, CFG.safety)
    req = ctrl.update(sample(), 10.0, 0.02)
    assert req.throttle_pct > 0.0 and req.brake_pct == 0.0
    assert req.speed_setpoint_mps == 11.0 and req.accel_setpoint_mps2 == 0.5
    expected = ctrl.lateral.steer_wheel_angle_rad(0.1, 10.0)
    assert req.steer_wheel_angle_rad == pytest.approx(expected) and expected > 0.0


def test_non_finite_speed_reaches_the_gate() -> None:
    ctrl = CommandController(CFG.vehicle, CFG.control, CFG.safety)
    req = ctrl.update(sample(), math.nan, 0.02)
    assert req.throttle_pct == 0.0
    assert math.isnan(req.steer_wheel_angle_rad)


def test_the_steering_follows_the_sample_ahead_the_speed_the_sample_now() -> None:
    ctrl = CommandController(CFG.vehicle, CFG.control, CFG.safety)
    now, ahead = sample(), sample(yaw_rate_radps=-0.2, speed_mps=9.0, speed_cmd_mps=3.0)
    req = ctrl.update(now, 10.0, 0.02, steer_sample=ahead)
    assert req.speed_setpoint_mps == 11.0  # the speed loop keeps the sample now
    expected = ctrl.lateral.steer_wheel_angle_rad(-0.2, 9.0)
    assert req.steer_wheel_angle_rad == pytest.approx(expected) and expected < 0.0
