"""The scenario bench's pedal calibration against the simulated car, measured as a calibration
drive would: hold the map's pedal for a demanded acceleration at a speed, measure the car's
acceleration once the pedal actuator has settled."""

from __future__ import annotations

import pytest

from drive.bench.loop_vehicle import sim_calibration, sim_steer_lookahead_s
from drive.bench.scenarios import bench_config
from drive.config import CalibrationMap, ControlConfig
from drive.longitudinal import PedalMap
from drive.sim.plant import PlantCommand, PlantParams, SteeringParams, VehiclePlant
from drive.sim.scenarios import build_scenario
from drive.sim.world import WorldParams

PLANT = PlantParams()
CAL = sim_calibration(PLANT)


def measured_accel(speed_mps: float, *, throttle_pct: float = 0.0, brake_pct: float = 0.0) -> float:
    """Acceleration at ``speed_mps`` with a pedal held, its actuator settled.

    Throttle: the plant starts trimmed at the pedal. Brake: the car starts 5 m/s faster with
    the brake held and is measured as it passes ``speed_mps`` (> 0.6 s later: settled).
    """
    if brake_pct <= 0.0:
        plant = VehiclePlant(PLANT, speed_mps=speed_mps, initial_throttle_pct=throttle_pct)
        return plant.step(PlantCommand(throttle_pct=throttle_pct), 0.1).accel_lon_mps2
    plant = VehiclePlant(PLANT, speed_mps=speed_mps + 5.0)
    command = PlantCommand(brake_pct=brake_pct)
    state = plant.step(command, 0.01)
    while state.speed_mps > speed_mps:
        state = plant.step(command, 0.01)
    return state.accel_lon_mps2


@pytest.mark.parametrize("speed", [5.0, 10.0, 15.0])
@pytest.mark.parametrize("accel", [0.5, 1.0, 1.5])
def test_sim_throttle_map_gives_the_demanded_acceleration(speed: float, accel: float) -> None:
    pedal = PedalMap(CalibrationMap(**CAL["throttle_map"]))(speed, accel)
    assert measured_accel(speed, throttle_pct=pedal) == pytest.approx(accel, abs=0.05)


@pytest.mark.parametrize("speed", [5.0, 15.0])
def test_sim_brake_map_gives_the_demanded_deceleration(speed: float) -> None:
    decel = 4.0
    pedal = PedalMap(CalibrationMap(**CAL["brake_map"]))(speed, decel)
    # the map is total deceleration (brake + resistances) at the speed; the controller asks it
    # for the deceleration beyond coasting, off by the coast acceleration (0.1-0.3 m/s^2)
    assert -measured_accel(speed, brake_pct=pedal) == pytest.approx(decel, abs=0.1)


def test_the_car_default_throttle_map_is_a_different_car() -> None:
    # what made the closed speed loop slow on the bench (τ 2.5 s instead of 0.9 s on 1 m/s
    # steps): the car defaults ask for a third of the throttle this plant needs
    default = PedalMap(ControlConfig().throttle_map)
    got = measured_accel(10.0, throttle_pct=default(10.0, 1.0))
    assert got < 0.5


def test_scenario_bench_config_uses_the_sim_calibration() -> None:
    sc = build_scenario("sudden-braking")
    world = WorldParams()
    cfg = bench_config("chan-cal", {"model": "linear"}, sc, world)
    cal = sim_calibration(world.vehicle.plant)
    assert cfg.control.throttle_map == CalibrationMap(**cal["throttle_map"])
    assert cfg.control.brake_map == CalibrationMap(**cal["brake_map"])
    assert cfg.control.coast_accel_mps2 == pytest.approx(cal["coast_accel_mps2"])


def test_the_steer_lookahead_is_the_yaw_responses_rise_time_and_a_command_period() -> None:
    base = sim_steer_lookahead_s()
    # the default plant: t63 of the yaw rate 0.15-0.2 s at 15 m/s, plus 20 ms at 50 Hz
    assert 0.15 < base < 0.25
    assert sim_steer_lookahead_s(command_rate_hz=25.0) == pytest.approx(base + 0.02)
    # a slower steering actuator lags more
    slow = PlantParams(steering=SteeringParams(steer_tau_s=0.3))
    assert sim_steer_lookahead_s(slow) > base + 0.1
