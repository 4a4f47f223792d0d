"""The vehicle plant against hand-derived physics: force balance, coast-down, kinematic
geometry, the understeer-gradient formula, actuator limits, and a PI speed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from drive.sim.errors import SimConfigError, SimError
from drive.sim.metrics import rise_time_s, settling_time_s, step_overshoot_pct
from drive.sim.plant import (
    GRAVITY_MPS2,
    DisturbanceParams,
    LongitudinalParams,
    PlantCommand,
    PlantParams,
    SteeringParams,
    VehiclePlant,
)

P = PlantParams()
LON = P.longitudinal
LAT = P.lateral


def _resist_n(v: float) -> float:
    # Written out here rather than taken from the plant: the test must not share its formula.
    return 0.5 * 1.2 * 0.30 * 2.3 * v * v + 0.012 * 1650.0 * GRAVITY_MPS2


@pytest.mark.parametrize("speed_mps", [5.0, 15.0, 30.0])
def test_coast_down_decelerates_by_drag_and_rolling(speed_mps: float) -> None:
    plant = VehiclePlant(speed_mps=speed_mps)
    s = plant.step(PlantCommand(), 0.1)
    expected = -_resist_n(speed_mps) / 1650.0
    assert s.accel_lon_mps2 == pytest.approx(expected, rel=0.01)
    assert (s.speed_mps - speed_mps) / 0.1 == pytest.approx(expected, rel=0.01)
    assert s.drive_force_n == 0.0


def test_constant_throttle_converges_to_force_balance_speed() -> None:
    throttle = 0.12
    # Force balance: throttle * min(F_max, P/v) = drag(v) + rolling.
    v_star = brentq(lambda v: throttle * min(5500.0, 110_000.0 / v) - _resist_n(v), 1.0, 80.0)
    assert 20.0 < v_star < 45.0  # a regime where drag matters
    coarse = PlantParams(substep_s=0.005)  # the steady state does not depend on the step
    for v0 in (v_star - 2.0, v_star, v_star + 2.0):
        plant = VehiclePlant(coarse, speed_mps=v0, initial_throttle_pct=100 * throttle)
        for _ in range(200):  # five time constants m / (dF/dv) of about 40 s
            s = plant.step(PlantCommand(throttle_pct=100 * throttle), 1.0)
        assert s.speed_mps == pytest.approx(v_star, abs=0.02)
        assert abs(s.accel_lon_mps2) < 1e-3


def test_steady_state_throttle_holds_speed() -> None:
    plant = VehiclePlant(speed_mps=20.0)
    thr = plant.steady_state_throttle_pct(20.0)
    assert thr == pytest.approx(100 * _resist_n(20.0) / 5500.0)
    plant = VehiclePlant(speed_mps=20.0, initial_throttle_pct=thr)
    for _ in range(50):
        s = plant.step(PlantCommand(throttle_pct=thr), 0.1)
    assert s.speed_mps == pytest.approx(20.0, abs=1e-6)


def test_full_brake_deceleration_and_no_reversing() -> None:
    plant = VehiclePlant(speed_mps=20.0)
    plant.step(PlantCommand(brake_pct=100.0), 1.0)  # past dead time and lag
    v = plant.state.speed_mps
    s = plant.step(PlantCommand(brake_pct=100.0), 0.05)
    expected = -(14_500.0 + _resist_n(v)) / 1650.0
    assert s.accel_lon_mps2 == pytest.approx(expected, rel=0.02)
    for _ in range(40):
        s = plant.step(PlantCommand(brake_pct=100.0), 0.1)
    x_stop = s.x_m
    assert s.speed_mps == 0.0
    # Held at standstill: braking, coasting and throttle below brake never move it backwards.
    for cmd in (PlantCommand(brake_pct=100.0), PlantCommand(), PlantCommand(10.0, 50.0)):
        for _ in range(10):
            s = plant.step(cmd, 0.1)
        assert s.speed_mps == 0.0
        assert s.x_m == x_stop
        assert min(s.wheel_speeds_mps) == 0.0


def test_throttle_dead_time_then_first_order_lag() -> None:
    plant = VehiclePlant()
    while plant.state.t_s < LON.throttle_dead_time_s - 1e-9:
        s = plant.step(PlantCommand(throttle_pct=50.0), 0.001)
        assert s.speed_mps == 0.0 and s.drive_force_n == 0.0
    # One time constant after the dead time the force is at 1 - 1/e of its final value.
    while plant.state.t_s < LON.throttle_dead_time_s + LON.throttle_tau_s - 1e-9:
        s = plant.step(PlantCommand(throttle_pct=50.0), 0.001)
    assert s.drive_force_n == pytest.approx(0.5 * 5500.0 * (1 - math.exp(-1)), rel=0.01)


def test_brake_dead_time() -> None:
    plant = VehiclePlant(speed_mps=10.0)
    while plant.state.t_s < LON.brake_dead_time_s - 1e-9:
        s = plant.step(PlantCommand(brake_pct=80.0), 0.001)
        assert s.brake_force_n == 0.0
    s = plant.step(PlantCommand(brake_pct=80.0), 0.01)
    assert s.brake_force_n > 0.0


def test_kinematic_limit_at_low_speed_matches_geometry() -> None:
    delta = 0.3  # road-wheel angle, rad
    sw = delta * 15.5
    plant = VehiclePlant(speed_mps=1.5, initial_throttle_pct=0.0, steer_wheel_angle_rad=sw)
    thr = plant.steady_state_throttle_pct(1.5)
    plant = VehiclePlant(speed_mps=1.5, initial_throttle_pct=thr, steer_wheel_angle_rad=sw)
    xs, ys = [], []
    for _ in range(200):
        s = plant.step(PlantCommand(throttle_pct=thr, steer_wheel_angle_cmd_rad=sw), 0.05)
        xs.append(s.x_m)
        ys.append(s.y_m)
        assert s.yaw_rate_radps == pytest.approx(s.speed_mps * math.tan(delta) / 2.8, rel=1e-9)
    # The rear axle turns about a centre on its axis line at L / tan(delta); the centre of
    # gravity runs on a circle of radius sqrt(b^2 + (L/tan delta)^2) about the same centre.
    b = 2.8 - 1.25
    r_rear = 2.8 / math.tan(delta)
    expected_radius = math.hypot(b, r_rear)
    # Fit the circle (algebraic least squares) to the CG trace.
    x, y = np.array(xs), np.array(ys)
    a_mat = np.column_stack([x, y, np.ones_like(x)])
    cx2, cy2, c = np.linalg.lstsq(a_mat, x * x + y * y, rcond=None)[0]
    cx, cy = cx2 / 2, cy2 / 2
    radius = math.sqrt(c + cx * cx + cy * cy)
    assert radius == pytest.approx(expected_radius, rel=1e-3)
    # The centre lies on the left of the start pose at the rear axle: (-b, r_rear).
    assert (cx, cy) == pytest.approx((-b, r_rear), abs=0.02)


@pytest.mark.parametrize("speed_mps", [8.0, 15.0, 25.0, 35.0])
def test_step_steer_yaw_rate_matches_understeer_gradient(speed_mps: float) -> None:
    delta = 0.01
    sw = delta * 15.5
    probe = VehiclePlant(speed_mps=speed_mps)
    thr = probe.steady_state_throttle_pct(speed_mps)
    plant = VehiclePlant(speed_mps=speed_mps, initial_throttle_pct=thr)
    for _ in range(60):
        s = plant.step(PlantCommand(throttle_pct=thr, steer_wheel_angle_cmd_rad=sw), 0.1)
    k_us = 1650.0 / 2.8 * (1.55 / 90_000.0 - 1.25 / 110_000.0)
    assert P.understeer_gradient_radpmps2 == pytest.approx(k_us)
    v = s.speed_mps
    expected = v * delta / (2.8 + k_us * v * v)
    assert s.yaw_rate_radps == pytest.approx(expected, rel=2e-3)
    assert s.accel_lat_mps2 == pytest.approx(v * expected, rel=5e-3)
    # Understeer: less yaw than the kinematic bicycle at the same angle.
    assert s.yaw_rate_radps < v * math.tan(delta) / 2.8


def test_steering_actuator_rate_limit_and_lag() -> None:
    plant = VehiclePlant(speed_mps=10.0)
    limit = math.radians(200.0)
    rates = []
    for _ in range(200):  # 3 rad at 3.5 rad/s, then the lag
        s = plant.step(
            PlantCommand(steer_wheel_angle_cmd_rad=3.0, steer_wheel_rate_limit_radps=limit), 0.01
        )
        rates.append(s.steer_wheel_rate_radps)
    assert max(rates) == pytest.approx(limit)
    assert plant.state.steer_wheel_angle_rad == pytest.approx(3.0, abs=1e-3)
    assert plant.state.road_wheel_angle_rad == pytest.approx(3.0 / 15.5, abs=1e-4)
    # The command is clipped to the actuator's travel; its own rate limit caps a larger request.
    big = VehiclePlant(PlantParams(steering=SteeringParams(max_steer_wheel_rate_radps=1.0)))
    for _ in range(2000):
        s = big.step(
            PlantCommand(steer_wheel_angle_cmd_rad=100.0, steer_wheel_rate_limit_radps=50.0), 0.01
        )
        assert s.steer_wheel_rate_radps <= 1.0 + 1e-12
    assert s.steer_wheel_angle_rad == pytest.approx(math.radians(500.0), abs=1e-3)


@settings(max_examples=25, derandomize=True, deadline=None)
@given(
    speed=st.floats(0.0, 45.0),
    sw=st.floats(-8.0, 8.0),
    substep=st.sampled_from([0.0005, 0.001, 0.002, 0.005]),
)
def test_stable_and_bounded_at_all_speeds(speed: float, sw: float, substep: float) -> None:
    params = PlantParams(substep_s=substep)
    plant = VehiclePlant(params, speed_mps=speed, steer_wheel_angle_rad=sw)
    thr = plant.steady_state_throttle_pct(speed)
    plant = VehiclePlant(
        params, speed_mps=speed, initial_throttle_pct=thr, steer_wheel_angle_rad=sw
    )
    for _ in range(20):
        s = plant.step(PlantCommand(throttle_pct=thr, steer_wheel_angle_cmd_rad=sw), 0.1)
        values = (s.x_m, s.y_m, s.heading_rad, s.lateral_speed_mps, s.yaw_rate_radps)
        assert all(math.isfinite(v) for v in values)
        # Never more yaw than the kinematic bicycle (understeering car, linear tyres).
        kin = s.speed_mps * abs(math.tan(s.road_wheel_angle_rad)) / 2.8
        assert abs(s.yaw_rate_radps) <= kin * 1.02 + 1e-9


def test_disturbance_is_reproducible_for_a_seed() -> None:
    params = PlantParams(
        disturbance=DisturbanceParams(longitudinal_force_std_n=300.0, lateral_force_std_n=200.0)
    )

    def run(seed: int) -> tuple[float, float]:
        plant = VehiclePlant(params, speed_mps=15.0, seed=seed)
        for _ in range(30):
            s = plant.step(PlantCommand(throttle_pct=10.0), 0.1)
        return s.speed_mps, s.y_m

    assert run(3) == run(3)
    assert run(3) != run(4)
    assert VehiclePlant(speed_mps=15.0).step(PlantCommand(), 1.0) == VehiclePlant(
        speed_mps=15.0, seed=99
    ).step(PlantCommand(), 1.0)


def test_bad_steps_and_commands_are_errors() -> None:
    plant = VehiclePlant()
    with pytest.raises(SimConfigError):
        plant.step(PlantCommand(), 0.0105)
    with pytest.raises(SimError):
        plant.step(PlantCommand(throttle_pct=math.nan), 0.01)
    with pytest.raises(SimConfigError):
        VehiclePlant(speed_mps=-1.0)
    with pytest.raises(ValueError, match="cg_to_front_axle_m"):
        PlantParams.model_validate({"lateral": {"cg_to_front_axle_m": 3.0}})


def _pi_step(
    params: PlantParams, v0: float = 10.0, v1: float = 15.0, kp: float = 10.0, ki: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """A plain PI speed loop at 50 Hz (pedal % from speed error), trimmed at v0, step to v1."""
    dt = 0.02  # kp in %/(m/s), ki in %/m
    probe = VehiclePlant(params, speed_mps=v0)
    thr0 = probe.steady_state_throttle_pct(v0)
    plant = VehiclePlant(params, speed_mps=v0, initial_throttle_pct=thr0)
    integ = thr0 / ki
    ts, vs = [], []
    for _ in range(int(20.0 / dt)):
        e = v1 - plant.state.speed_mps
        integ += e * dt
        u = min(max(kp * e + ki * integ, -100.0), 100.0)
        s = plant.step(PlantCommand(throttle_pct=max(u, 0.0), brake_pct=max(-u, 0.0)), dt)
        ts.append(s.t_s)
        vs.append(s.speed_mps)
    return np.array(ts), np.array(vs)


INSTANT = PlantParams(
    longitudinal=LongitudinalParams(
        throttle_tau_s=0.001, throttle_dead_time_s=0.0, brake_tau_s=0.001, brake_dead_time_s=0.0
    )
)


@pytest.mark.parametrize(("kp", "ki", "extra_pct"), [(10.0, 2.0, 2.0), (30.0, 10.0, 10.0)])
def test_pi_speed_loop_is_second_order_like_with_overshoot(
    kp: float, ki: float, extra_pct: float
) -> None:
    t, v = _pi_step(P, kp=kp, ki=ki)
    overshoot = step_overshoot_pct(t, v, 0.0, 15.0)
    assert overshoot > 10.0
    assert 1.0 < rise_time_s(t, v, 0.0, 15.0) < 4.0
    # It oscillates: after the peak it dips back below the peak by more than half the overshoot
    # and then settles inside a 2 % band of the step.
    peak = int(np.argmax(v))
    assert v[peak:].min() < 15.0 + 0.5 * (v.max() - 15.0)
    assert settling_time_s(t, v, 0.0, 15.0, band_frac=0.02) < 20.0
    # The pedal actuators' dead time and lag add to it: the same loop on near-instant
    # actuators (the plant reduced to mass and resistances) overshoots less.
    t_fast, v_fast = _pi_step(INSTANT, kp=kp, ki=ki)
    assert step_overshoot_pct(t_fast, v_fast, 0.0, 15.0) < overshoot - extra_pct


def test_blend_from_kinematic_to_dynamic_is_continuous() -> None:
    sw = 0.1 * 15.5
    plant = VehiclePlant(speed_mps=2.0, steer_wheel_angle_rad=sw)
    yaw, speed = [], []
    while plant.state.speed_mps < 7.0:
        s = plant.step(PlantCommand(throttle_pct=30.0, steer_wheel_angle_cmd_rad=sw), 0.01)
        yaw.append(s.yaw_rate_radps)
        speed.append(s.speed_mps)
    yaw_a, speed_a = np.array(yaw), np.array(speed)
    # Through the 3..5 m/s blend the yaw rate changes smoothly: steps stay near what the
    # kinematic relation r = v tan(delta) / L gives for the speed change alone.
    kin_step = np.abs(np.diff(speed_a)).max() * math.tan(0.1) / 2.8
    assert np.abs(np.diff(yaw_a)).max() < 1.5 * kin_step  # a hard switch would step ~10x
    assert np.any((speed_a > 3.0) & (speed_a < 5.0))
