"""drive.lateral: bicycle geometry, steering ratio, low-speed guard, clamping."""

from __future__ import annotations

import math

import pytest

from drive.config import ControlConfig, VehicleConfig
from drive.lateral import LateralController, road_wheel_angle_rad

VEH = VehicleConfig(wheelbase_m=2.7, steering_ratio=15.0, max_road_wheel_angle_rad=0.5)
CTRL = ControlConfig(low_speed_guard_mps=1.0)
LAT = LateralController(VEH, CTRL)


def test_straight_ahead() -> None:
    assert LAT.steer_wheel_angle_rad(0.0, 10.0) == 0.0


def test_bicycle_geometry_and_steering_ratio() -> None:
    # yaw rate 0.1 rad/s at 10 m/s: curvature 0.01 1/m
    expected = math.atan(2.7 * 0.01) * 15.0
    assert LAT.steer_wheel_angle_rad(0.1, 10.0) == pytest.approx(expected)
    assert LAT.steer_wheel_angle_rad(-0.1, 10.0) == pytest.approx(-expected)


def test_round_trip_through_the_inverse() -> None:
    sw = LAT.steer_wheel_angle_rad(0.3, 8.0)
    assert LAT.yaw_rate_radps(sw, 8.0) == pytest.approx(0.3)


def test_low_speed_guard() -> None:
    at_guard = road_wheel_angle_rad(0.2, 1.0, wheelbase_m=2.7, low_speed_guard_mps=1.0)
    assert road_wheel_angle_rad(0.2, 0.0, wheelbase_m=2.7, low_speed_guard_mps=1.0) == at_guard
    assert road_wheel_angle_rad(0.2, 0.1, wheelbase_m=2.7, low_speed_guard_mps=1.0) == at_guard
    assert math.isfinite(LAT.steer_wheel_angle_rad(0.5, 0.0))


def test_clamped_to_the_road_wheel_range() -> None:
    assert LAT.steer_wheel_angle_rad(5.0, 2.0) == pytest.approx(0.5 * 15.0)
    assert LAT.steer_wheel_angle_rad(-5.0, 2.0) == pytest.approx(-0.5 * 15.0)


def test_non_finite_in_non_finite_out() -> None:
    assert math.isnan(LAT.steer_wheel_angle_rad(math.nan, 5.0))
    assert math.isnan(LAT.steer_wheel_angle_rad(0.1, math.inf))


def test_an_understeering_car_gets_the_extra_angle_its_lateral_acceleration_needs() -> None:
    v, rate, wheelbase, k = 15.0, 0.2, 2.8, 0.0035
    plain = road_wheel_angle_rad(rate, v, wheelbase_m=wheelbase, low_speed_guard_mps=1.0)
    assert plain == math.atan(wheelbase * rate / v)
    under = road_wheel_angle_rad(
        rate, v, wheelbase_m=wheelbase, low_speed_guard_mps=1.0, understeer_gradient_radpmps2=k
    )
    assert under - plain == pytest.approx(k * v * rate)  # K a_y, a_y = v theta_dot
    # the same for a right turn, with its sign
    right = road_wheel_angle_rad(
        -rate, v, wheelbase_m=wheelbase, low_speed_guard_mps=1.0, understeer_gradient_radpmps2=k
    )
    assert right == pytest.approx(-under)
