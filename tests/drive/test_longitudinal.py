"""drive.longitudinal: calibration maps, PI speed control, dead band, anti-windup."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive.config import CalibrationMap, ControlConfig
from drive.longitudinal import PedalMap, SpeedController

CTRL = ControlConfig()


def controller(**kw: float) -> SpeedController:
    cfg = ControlConfig(**kw) if kw else CTRL  # type: ignore[arg-type]
    return SpeedController(cfg, max_throttle_pct=60.0, max_brake_pct=80.0)


def test_pedal_map_hits_grid_points_interpolates_and_clips() -> None:
    table = CalibrationMap(
        speeds_mps=(0.0, 10.0), accels_mps2=(0.0, 2.0), pedal_pct=((0.0, 20.0), (10.0, 40.0))
    )
    m = PedalMap(table)
    assert m(0.0, 0.0) == 0.0
    assert m(10.0, 2.0) == 40.0
    assert m(5.0, 1.0) == pytest.approx(17.5)  # bilinear centre
    assert m(50.0, 9.0) == 40.0  # clipped to the grid
    assert m(-1.0, -1.0) == 0.0


def test_standstill_hold_brakes_and_never_creeps() -> None:
    c = controller()
    out = c.update(0.0, 0.0, 0.02)
    assert out.throttle_pct == 0.0
    assert out.brake_pct == CTRL.standstill_brake_pct


def test_speed_error_gives_throttle_or_brake() -> None:
    c = controller()
    up = c.update(10.0, 5.0, 0.02)
    assert up.throttle_pct > 0.0 and up.brake_pct == 0.0
    c.reset()
    down = c.update(2.0, 10.0, 0.02)
    assert down.brake_pct > 0.0 and down.throttle_pct == 0.0


def test_dead_band_around_coasting_uses_no_pedal() -> None:
    c = controller(kp_per_s=1.0, ki_per_s2=0.0)
    # demand = kp * error = coast acceleration: inside the dead band
    out = c.update(10.0 + CTRL.coast_accel_mps2, 10.0, 0.02)
    assert out.throttle_pct == 0.0 and out.brake_pct == 0.0
    just_above = c.update(10.0 + CTRL.coast_accel_mps2 + CTRL.dead_band_mps2, 10.0, 0.02)
    assert just_above.throttle_pct > 0.0
    just_below = c.update(10.0 + CTRL.coast_accel_mps2 - CTRL.dead_band_mps2, 10.0, 0.02)
    assert just_below.brake_pct > 0.0


def test_integrator_is_clamped() -> None:
    c = controller(kp_per_s=0.0, ki_per_s2=1.0, integral_limit_mps2=0.5)
    for _ in range(500):
        out = c.update(10.5, 10.0, 0.02)  # small error, pedal not saturated
    assert out.integral_mps2 == pytest.approx(0.5)


def test_anti_windup_while_the_throttle_is_saturated() -> None:
    c = controller(kp_per_s=1.0, ki_per_s2=0.5, integral_limit_mps2=10.0)
    for _ in range(1000):  # 20 s far below the setpoint: throttle saturated
        out = c.update(25.0, 0.5, 0.02)
    # saturated at the top of the throttle map (4 m/s^2) from the first step
    assert out.saturated and out.throttle_pct == pytest.approx(c._throttle_map(0.5, 4.0))
    assert out.integral_mps2 == 0.0  # would be 10 (the clamp) if it had wound up
    # the setpoint drops: brake comes at once, no wound-up integral to unwind first
    out = c.update(0.0, 10.0, 0.02)
    assert out.brake_pct > 0.0


def test_non_finite_inputs_give_no_throttle() -> None:
    c = controller()
    for args in ((math.nan, 5.0), (5.0, math.inf)):
        out = c.update(*args, 0.02)
        assert out.throttle_pct == 0.0 and math.isfinite(out.brake_pct)


def test_brake_for_decel_is_monotonic_and_limited() -> None:
    c = controller()
    pedals = [c.brake_pct_for_decel(10.0, d) for d in np.linspace(0.0, 12.0, 25)]
    assert np.all(np.diff(pedals) >= 0.0)
    assert pedals[0] == 0.0 and max(pedals) <= 80.0


@settings(max_examples=300, derandomize=True)
@given(st.floats(-5.0, 40.0), st.floats(-5.0, 40.0), st.floats(0.0, 0.2), st.floats(-8.0, 8.0))
def test_never_both_pedals_and_always_in_range(
    v_cmd: float, v: float, dt: float, ff: float
) -> None:
    c = controller()
    out = c.update(v_cmd, v, dt, ff)
    assert 0.0 <= out.throttle_pct <= 60.0 and 0.0 <= out.brake_pct <= 80.0
    assert out.throttle_pct == 0.0 or out.brake_pct == 0.0


def test_closed_loop_reaches_the_setpoint_on_a_mismatched_plant() -> None:
    """A plant whose pedal gains and drag differ from the maps: PI removes the error."""
    c = controller()
    v, dt = 0.0, 0.02
    speeds = []
    for _ in range(int(30.0 / dt)):
        out = c.update(10.0, v, dt)
        accel = 0.09 * out.throttle_pct - 0.12 * out.brake_pct - 0.2 - 0.01 * v
        v = max(0.0, v + accel * dt)
        speeds.append(v)
    assert speeds[-1] == pytest.approx(10.0, abs=0.05)
    assert max(speeds) < 11.0  # no large overshoot


def test_no_integration_outside_the_band() -> None:
    c = controller(kp_per_s=1.0, ki_per_s2=0.5, integral_limit_mps2=10.0, integral_band_mps=0.5)
    for _ in range(200):
        out = c.update(10.8, 10.0, 0.02)  # error 0.8: a speed change in progress
    assert out.integral_mps2 == 0.0
    for _ in range(100):
        out = c.update(10.3, 10.0, 0.02)  # error 0.3: integrates
    assert out.integral_mps2 == pytest.approx(0.5 * 0.3 * 2.0)


@settings(max_examples=300, deadline=None, derandomize=True)
@given(
    speed=st.floats(-5.0, 40.0, allow_nan=False),
    accel=st.floats(-8.0, 6.0, allow_nan=False),
)
def test_pedal_map_equals_scipy_bilinear_interpolation(speed: float, accel: float) -> None:
    from scipy.interpolate import RegularGridInterpolator

    for table in (CTRL.throttle_map, CTRL.brake_map):
        ref = RegularGridInterpolator(
            (np.asarray(table.speeds_mps), np.asarray(table.accels_mps2)),
            np.asarray(table.pedal_pct, dtype=float),
        )
        v = float(np.clip(speed, table.speeds_mps[0], table.speeds_mps[-1]))
        a = float(np.clip(accel, table.accels_mps2[0], table.accels_mps2[-1]))
        assert PedalMap(table)(speed, accel) == pytest.approx(float(ref((v, a))), abs=1e-9)
