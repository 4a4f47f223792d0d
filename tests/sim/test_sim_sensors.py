"""Sensor models (noise, bias, quantization, independence of streams) and the frame schedule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drive.sim.errors import SimConfigError
from drive.sim.plant import PlantCommand, VehiclePlant, VehicleState
from drive.sim.sensors import (
    VEHICLE_FRAME_CYCLES_MS,
    VEHICLE_FRAME_QUANTITIES,
    DriverInputs,
    EmissionScheduler,
    SensorParams,
    SensorSuite,
)


def _state(speed: float = 20.0, yaw_rate: float = 0.1) -> VehicleState:
    s = VehiclePlant(speed_mps=speed).state
    return dataclasses.replace(
        s, yaw_rate_radps=yaw_rate, accel_lat_mps2=2.0, wheel_speeds_mps=(speed,) * 4
    )


def test_wheel_speeds_quantized_biased_and_noisy() -> None:
    suite = SensorSuite(seed=1)
    state = _state()
    samples = np.array([list(suite.wheel_speeds(state).values()) for _ in range(4000)])
    kph = samples * 3.6
    # Every value is a multiple of 0.01 km/h.
    assert np.allclose(kph * 100, np.round(kph * 100), atol=1e-6)
    # Mean reads the wheel's scale bias, spread the white noise.
    assert samples.mean(axis=0) == pytest.approx(20.0 * np.array(suite.wheel_scale), abs=0.002)
    assert samples.std(axis=0) == pytest.approx([0.02] * 4, rel=0.1)
    assert len(set(suite.wheel_scale)) == 4 and all(abs(b - 1) < 0.02 for b in suite.wheel_scale)
    assert list(suite.front_wheel_speeds(state)) == list(
        VEHICLE_FRAME_QUANTITIES["WHEEL_SPEEDS_FRONT"]
    )
    assert list(suite.rear_wheel_speeds(state)) == list(
        VEHICLE_FRAME_QUANTITIES["WHEEL_SPEEDS_REAR"]
    )
    assert list(suite.wheel_speeds(state)) == [
        *VEHICLE_FRAME_QUANTITIES["WHEEL_SPEEDS_FRONT"],
        *VEHICLE_FRAME_QUANTITIES["WHEEL_SPEEDS_REAR"],
    ]


def test_wheel_speeds_zero_at_rest_and_exact_without_noise() -> None:
    suite = SensorSuite(seed=2)
    assert set(suite.wheel_speeds(_state(speed=0.0)).values()) == {0.0}
    exact = SensorSuite(
        SensorParams(wheel_speed_noise_std_mps=0.0, wheel_speed_scale_bias_std=0.0), seed=2
    )
    ws = exact.wheel_speeds(_state(speed=12.3456))
    # 12.3456 m/s = 44.44416 km/h -> 44.44 km/h
    assert ws["wheel_speed_fl_mps"] == pytest.approx(44.44 / 3.6, abs=1e-12)


def test_imu_bias_and_noise() -> None:
    suite = SensorSuite(seed=3)
    state = _state(yaw_rate=0.1)
    yaw = np.array([suite.imu(state)["yaw_rate_radps"] for _ in range(4000)])
    assert yaw.mean() == pytest.approx(0.1 + suite.yaw_rate_bias_radps, abs=1e-4)
    assert yaw.std() == pytest.approx(0.002, rel=0.1)
    lat = np.array([suite.imu(state)["accel_lat_mps2"] for _ in range(4000)])
    assert lat.mean() == pytest.approx(2.0 + suite.accel_bias_mps2[1], abs=0.005)
    assert suite.yaw_rate_bias_radps != 0.0


def test_seeded_and_streams_independent() -> None:
    state = _state()
    a, b = SensorSuite(seed=7), SensorSuite(seed=7)
    assert a.wheel_scale == b.wheel_scale
    for _ in range(5):
        b.imu(state)  # sampling the IMU more often does not change the wheel-speed stream
        b.steering(state)
    assert [a.wheel_speeds(state) for _ in range(3)] == [b.wheel_speeds(state) for _ in range(3)]
    for _ in range(5):
        b.rear_wheel_speeds(state)  # nor does sampling the rear wheels change the front ones
    assert a.front_wheel_speeds(state) == b.front_wheel_speeds(state)
    assert SensorSuite(seed=8).wheel_scale != a.wheel_scale


def test_steering_and_driver() -> None:
    plant = VehiclePlant(speed_mps=10.0)
    for _ in range(30):
        state = plant.step(PlantCommand(steer_wheel_angle_cmd_rad=1.0), 0.01)
    steer = SensorSuite(seed=0).steering(state)
    assert steer["steer_wheel_angle_rad"] == pytest.approx(state.steer_wheel_angle_rad, abs=0.005)
    assert steer["steer_wheel_rate_radps"] == pytest.approx(state.steer_wheel_rate_radps, abs=0.03)
    suite = SensorSuite()
    d = suite.driver(DriverInputs(brake_pedal_pct=1.5, accel_pedal_pct=120.0, engage_button=True))
    assert d["brake_pressed"] is False and d["accel_pedal_pct"] == 100.0
    assert d["engage_button"] is True
    assert suite.driver(DriverInputs(brake_pedal_pct=2.5))["brake_pressed"] is True
    assert list(d) == list(VEHICLE_FRAME_QUANTITIES["DRIVER_INPUT"])


def test_scheduler_rates_over_a_second() -> None:
    sched = EmissionScheduler()
    stamps: dict[str, list[int]] = {name: [] for name in VEHICLE_FRAME_CYCLES_MS}
    for now in range(0, 1_000_000_000, 250_000):  # polled every 0.25 ms
        for name in sched.due(now):
            stamps[name].append(now)
    for name, cycle_ms in VEHICLE_FRAME_CYCLES_MS.items():
        gaps = np.diff(stamps[name])
        assert len(stamps[name]) == 1000 // cycle_ms
        assert set(gaps.tolist()) == {cycle_ms * 1_000_000}
    # Staggered 1 ms apart within the cycle, as separate ECUs would be.
    assert [stamps[n][0] for n in VEHICLE_FRAME_CYCLES_MS] == [0, 1e6, 2e6, 3e6, 4e6, 5e6]
    assert set(sched.skipped.values()) == {0}


def test_scheduler_skips_missed_slots_without_drift() -> None:
    sched = EmissionScheduler({"A": 10}, start_ns=5)
    assert sched.due(0) == []
    assert sched.next_due_ns() == 5
    assert sched.due(5) == ["A"]
    assert sched.due(35_000_010) == ["A"]  # late by 3 slots: one frame, slots skipped
    assert sched.skipped["A"] == 2
    assert sched.next_due_ns() == 40_000_005  # still on the original grid
    with pytest.raises(SimConfigError):
        EmissionScheduler({"A": 0})


def test_frames_match_the_vehicle_dbc_and_its_mapping() -> None:
    """The sim sends exactly the DBC's VEHICLE messages, at their cycle times, with the
    quantities the default mapping reads from each."""
    from can_dbc.codec import Codec
    from can_dbc.mapping import default_mapping

    codec = Codec.default()
    bound = default_mapping().bind(codec)
    vehicle = {s.name: s.cycle_time_ms for s in codec.specs if "VEHICLE" in s.message.senders}
    assert vehicle == VEHICLE_FRAME_CYCLES_MS
    for name, quantities in VEHICLE_FRAME_QUANTITIES.items():
        assert all(bound.input_message(q) == name for q in quantities), name
    mapped = {q for qs in VEHICLE_FRAME_QUANTITIES.values() for q in qs}
    assert mapped == set(default_mapping().inputs)
