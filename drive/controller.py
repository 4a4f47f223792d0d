"""The command controller: a plan sample and the state estimate -> an actuator request.

Pure composition of :mod:`drive.longitudinal` and :mod:`drive.lateral`: the speed controller
tracks the plan's commanded velocity ``v_cmd`` (the input of the planner's actuator model, whose
closed-loop response the identification tool measures), the lateral controller turns the planned
yaw rate at the planned speed into a steering-wheel angle. The result goes to the safety gate,
which limits it; nothing here is trusted to be safe.
"""

from __future__ import annotations

import math

from drive.config import ControlConfig, SafetyConfig, VehicleConfig
from drive.lateral import LateralController
from drive.longitudinal import LongitudinalOutput, SpeedController
from drive.plan_sampler import PlanSample
from drive.safety import ActuatorRequest


class CommandController:
    """Longitudinal and lateral control of one command tick."""

    def __init__(self, vehicle: VehicleConfig, control: ControlConfig, safety: SafetyConfig):
        self.speed = SpeedController(
            control, max_throttle_pct=safety.max_throttle_pct, max_brake_pct=safety.max_brake_pct
        )
        self.lateral = LateralController(vehicle, control)
        self.last: LongitudinalOutput | None = None

    def reset(self) -> None:
        """Forget the integrator (while not engaged, or the driver has the accelerator)."""
        self.speed.reset()

    def update(
        self,
        sample: PlanSample,
        speed_mps: float,
        dt_s: float,
        steer_sample: PlanSample | None = None,
    ) -> ActuatorRequest:
        """The request for a plan sample at the estimated speed; the steering from
        ``steer_sample`` (the plan ``control.steer_lookahead_s`` further ahead) if given.

        Non-finite values propagate (the gate faults on them) rather than being hidden here.
        """
        lon = self.speed.update(sample.speed_cmd_mps, speed_mps, dt_s)
        self.last = lon
        lat = sample if steer_sample is None else steer_sample
        steer = self.lateral.steer_wheel_angle_rad(lat.yaw_rate_radps, lat.speed_mps)
        if not math.isfinite(speed_mps):
            # the speed controller returned its safe output; make the fault visible to the gate
            steer = math.nan
        return ActuatorRequest(
            throttle_pct=lon.throttle_pct,
            brake_pct=lon.brake_pct,
            steer_wheel_angle_rad=steer,
            speed_setpoint_mps=sample.speed_cmd_mps,
            accel_setpoint_mps2=sample.accel_mps2,
            yaw_rate_setpoint_radps=sample.yaw_rate_radps,
        )
