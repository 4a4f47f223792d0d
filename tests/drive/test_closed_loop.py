"""The daemon's pure parts in a closed loop, without CAN and without the MPC.

Estimator -> plan holder/sampler -> command controller -> safety gate -> a small plant, on a
simulated 50 Hz clock, replanning at 10 Hz with a simple lane-keeping planner written here (the
real AM-MPC and the bus are wired by the integrator). Checks that the parts agree on their
interfaces: engage, follow the lane at the set speed, then a planner failure leads to the fallback
on the previous plan, a controlled stop and a disengaged car at standstill.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from numpy.typing import NDArray

from drive.config import DriveConfig
from drive.controller import CommandController
from drive.estimator import StateEstimator
from drive.plan_sampler import PlanHolder, StampedPlan
from drive.safety import GateInputs, SafetyGate, SystemState

CFG = DriveConfig()
PERIOD_NS = 20_000_000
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


def test_engage_follow_the_lane_then_planner_failure_stops_the_car() -> None:
    est = StateEstimator(CFG.estimator)
    holder = PlanHolder()
    ctrl = CommandController(CFG.vehicle, CFG.control, CFG.safety)
    gate = SafetyGate(
        CFG.safety, CFG.vehicle, command_period_s=PERIOD_NS / 1e9,
        brake_pct_for_decel=ctrl.speed.brake_pct_for_decel,
    )  # fmt: skip
    plant = Plant()
    plant.yaw_rate = 0.0
    now = 10**12
    est.reset_pose(plant.x, plant.y, plant.theta, now)
    states, speeds, lane_err = [], [], []
    planner_broken_at_s = 20.0
    for tick in range(int(32.0 * 50)):
        now += PERIOD_NS
        t = tick * PERIOD_NS / 1e9
        # sense: wheel speeds (rear-left sensor broken: reads 0) and IMU, every tick
        est.on_wheel_speeds([plant.v, plant.v, 0.0, plant.v], now)
        est.on_imu(plant.yaw_rate, 0.0, now)
        est.on_steering(plant.steer_rad, now)
        state = est.state(now)
        # plan at 10 Hz; the planner "fails" from t = 20 s
        if tick % 5 == 0:
            if t < planner_broken_at_s:
                plan = lane_plan(state.x_m, state.y_m, state.theta_rad, state.speed_mps, 10.0)
                holder.offer(StampedPlan(plan, now))
            else:
                holder.mark_failed("solver raised")
        sample = holder.sample(now)
        request = None if sample is None else ctrl.update(sample, state.speed_mps, 0.02)
        cmd, _ = gate.update(
            GateInputs(
                input_stamps_ns=dict.fromkeys(CFG.safety.input_timeouts_s, now),
                speed_mps=state.speed_mps,
                steer_wheel_angle_rad=state.steer_wheel_angle_rad,
                engage_button=1.0 <= t < 1.5,
                dbw_enabled=True,
                plan_stamp_ns=holder.stamp_ns,
                planner_ok=holder.planner_ok,
                request=request,
            ),
            now,
        )
        if gate.state not in (SystemState.ENGAGED, SystemState.FALLBACK):
            ctrl.reset()
        plant.step(
            cmd.throttle_pct if cmd.throttle_enable else 0.0,
            cmd.brake_pct if cmd.brake_enable else 0.0,
            cmd.steer_wheel_angle_cmd_rad if cmd.steer_enable else plant.steer_rad,
            PERIOD_NS / 1e9,
        )
        states.append(gate.state)
        speeds.append(plant.v)
        lane_err.append(plant.y)

    ticks = lambda s: int(s * 50)  # noqa: E731
    assert states[ticks(0.5)] is SystemState.DISENGAGED
    assert states[ticks(2.0)] is SystemState.ENGAGED
    # follows the lane at the set speed (the broken wheel is rejected by the estimator)
    assert abs(speeds[ticks(19.0)] - 10.0) < 0.3
    assert max(abs(e) for e in lane_err[ticks(15.0) : ticks(20.0)]) < 0.2
    assert max(speeds[: ticks(20.0)]) < 11.0
    # planner failure: fallback for the horizon, then a controlled stop, then disengaged
    assert states[ticks(20.5)] is SystemState.FALLBACK
    assert SystemState.STOPPING in states[ticks(21.0) : ticks(22.0)]
    assert states[-1] is SystemState.FAULT and "planner_timeout" in gate.faults
    assert speeds[-1] < 0.1
    # stopping distance is bounded by the stop deceleration (3 m/s^2 from 10 m/s: ~17 m)
    stop_start = states.index(SystemState.STOPPING)
    stopped = next(i for i in range(stop_start, len(speeds)) if speeds[i] < 0.1)
    assert (stopped - stop_start) / 50 < 10.0 / CFG.safety.stop_decel_mps2 + 2.5
