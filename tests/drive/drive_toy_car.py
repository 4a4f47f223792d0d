"""A toy lane-keeping planner and a small plant for the closed-loop tests of the daemon."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from drive.config import DriveConfig

CFG = DriveConfig()
N, DT = 50, 0.1
TAU_S = 0.45


@dataclasses.dataclass(frozen=True)
class ToyPlan:
    t_s: NDArray[np.float64]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    theta_rad: NDArray[np.float64]
    theta_dot_radps: NDArray[np.float64]
    v_mps: NDArray[np.float64]
    theta_ddot_radps2: NDArray[np.float64]
    v_cmd_mps: NDArray[np.float64]
    ok: bool = True
    status: str = "solved"


def lane_plan(x: float, y: float, theta: float, v: float, target_mps: float) -> ToyPlan:
    """Accelerate at <= 1.5 m/s^2 to the target on the first-order actuator; steer to y = 0."""
    m = math.exp(-DT / TAU_S)
    xs, ys, ths, vs, ws, vcs = [x], [y], [theta], [v], [], []
    for i in range(N):
        # on a first-order actuator, v_cmd = v + a * tau accelerates at a
        v_cmd = min(target_mps, v + 1.5 * (TAU_S + DT * (i + 1)))
        w = float(np.clip(-0.15 * ys[-1] - 0.8 * ths[-1], -0.3, 0.3)) * min(vs[-1] / 5.0, 1.0)
        vn = m * vs[-1] + (1 - m) * v_cmd
        th = ths[-1] + w * DT
        xs.append(xs[-1] + vs[-1] * math.cos(ths[-1]) * DT)
        ys.append(ys[-1] + vs[-1] * math.sin(ths[-1]) * DT)
        ths.append(th)
        vs.append(vn)
        ws.append(w)
        vcs.append(v_cmd)
    ws.append(ws[-1])
    return ToyPlan(
        t_s=np.arange(N + 1) * DT,
        x_m=np.array(xs),
        y_m=np.array(ys),
        theta_rad=np.array(ths),
        theta_dot_radps=np.array(ws),
        v_mps=np.array(vs),
        theta_ddot_radps2=np.diff(np.array(ws)),
        v_cmd_mps=np.array(vcs),
    )


@dataclasses.dataclass
class Plant:
    """Kinematic car; pedal gains and drag deliberately unlike the calibration maps."""

    x: float = 0.0
    y: float = 1.0  # start 1 m off the lane centre
    theta: float = 0.05
    v: float = 0.0
    steer_rad: float = 0.0
    yaw_rate: float = 0.0

    def step(self, throttle: float, brake: float, steer_cmd: float, dt: float) -> None:
        accel = 0.09 * throttle - 0.12 * brake - 0.2 * (self.v > 0.05) - 0.01 * self.v
        # the steering actuator follows its command with a lag
        self.steer_rad += (steer_cmd - self.steer_rad) * min(dt / 0.1, 1.0)
        delta = self.steer_rad / CFG.vehicle.steering_ratio
        yaw_rate = self.v * math.tan(delta) / CFG.vehicle.wheelbase_m
        self.x += self.v * math.cos(self.theta) * dt
        self.y += self.v * math.sin(self.theta) * dt
        self.theta += yaw_rate * dt
        self.v = max(0.0, self.v + accel * dt)
        self.yaw_rate = yaw_rate
