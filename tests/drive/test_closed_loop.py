"""The daemon's pure parts in a closed loop, without CAN and without the MPC.

Estimator -> plan holder/sampler -> command controller -> safety gate -> a small plant, on a
simulated 50 Hz clock, replanning at 10 Hz with a simple lane-keeping planner written here (the
real AM-MPC and the bus are wired by the integrator). Checks that the parts agree on their
interfaces: engage, follow the lane at the set speed, then a planner failure leads to the fallback
on the previous plan, a controlled stop and a disengaged car at standstill.
"""

from __future__ import annotations

from drive_toy_car import Plant, lane_plan

from drive.config import DriveConfig
from drive.controller import CommandController
from drive.estimator import StateEstimator
from drive.plan_sampler import PlanHolder, StampedPlan
from drive.safety import GateInputs, SafetyGate, SystemState

CFG = DriveConfig()
PERIOD_NS = 20_000_000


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
