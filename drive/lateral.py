"""Lateral control: planned yaw rate and speed -> road-wheel angle -> steering-wheel angle.

Kinematic bicycle geometry: curvature ``kappa = yaw_rate / v`` and road-wheel angle
``delta = atan(L * kappa)`` with the wheelbase ``L``; the steering-wheel angle is
``delta * steering_ratio``. Low-speed guard: below ``control.low_speed_guard_mps`` the curvature
is computed at that speed, so a yaw rate at walking pace never asks for full lock (the planner's
curvature bound ``|theta_dot| <= kappa_max * v`` keeps it small there anyway). An
understeering car (``vehicle.understeer_gradient_radpmps2``, K) needs ``K a_y`` more
road-wheel angle at lateral acceleration ``a_y = v theta_dot`` to yaw at the same rate.
"""

from __future__ import annotations

import math

from drive.config import ControlConfig, VehicleConfig


def road_wheel_angle_rad(
    yaw_rate_radps: float,
    speed_mps: float,
    *,
    wheelbase_m: float,
    low_speed_guard_mps: float,
    understeer_gradient_radpmps2: float = 0.0,
) -> float:
    """Road-wheel angle for a yaw rate at a speed (forward only): the kinematic bicycle's,
    plus ``K a_y`` for an understeering car."""
    v = max(abs(speed_mps), low_speed_guard_mps)
    kinematic = math.atan(wheelbase_m * yaw_rate_radps / v)
    return kinematic + understeer_gradient_radpmps2 * abs(speed_mps) * yaw_rate_radps


class LateralController:
    """Yaw rate and speed -> steering-wheel angle, clamped to the road-wheel angle range."""

    def __init__(self, vehicle: VehicleConfig, control: ControlConfig) -> None:
        self._veh = vehicle
        self._guard_mps = control.low_speed_guard_mps

    def steer_wheel_angle_rad(self, yaw_rate_radps: float, speed_mps: float) -> float:
        """Steering-wheel angle for a planned yaw rate and speed (NaN in, NaN out)."""
        if not (math.isfinite(yaw_rate_radps) and math.isfinite(speed_mps)):
            return math.nan  # the safety gate faults on it
        delta = road_wheel_angle_rad(
            yaw_rate_radps,
            speed_mps,
            wheelbase_m=self._veh.wheelbase_m,
            low_speed_guard_mps=self._guard_mps,
            understeer_gradient_radpmps2=self._veh.understeer_gradient_radpmps2,
        )
        limit = self._veh.max_road_wheel_angle_rad
        return min(max(delta, -limit), limit) * self._veh.steering_ratio

    def yaw_rate_radps(self, steer_wheel_angle_rad: float, speed_mps: float) -> float:
        """The inverse: yaw rate of the bicycle at a steering-wheel angle and speed."""
        delta = steer_wheel_angle_rad / self._veh.steering_ratio
        return speed_mps * math.tan(delta) / self._veh.wheelbase_m
