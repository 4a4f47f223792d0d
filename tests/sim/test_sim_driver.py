"""drive.sim.driver: the safety driver who drives the bench car until amdrive engages."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from drive.sim.dbw import DbwMode
from drive.sim.driver import DriverModel, DriverModelParams, EngagePress
from drive.sim.metrics import gap_series_m
from drive.sim.plant import PlantCommand, PlantParams, VehiclePlant
from drive.sim.scenarios import build_scenario
from drive.sim.sensors import DriverInputs
from drive.sim.world import SimWorld, WorldParams

PARAMS = DriverModelParams()
STATE_15 = VehiclePlant(PlantParams(), speed_mps=15.0).state
TICK_NS = 10_000_000


def drive_alone(name: str, seconds: float, seed: int = 0) -> tuple[SimWorld, np.ndarray]:
    """The scenario with the driver and nobody pressing ENGAGE; ``(world, min gap per
    vehicle)``."""
    scenario = build_scenario(name, seed=seed, randomize=seed > 0)
    world = SimWorld(scenario, WorldParams(engage_at_s=None, driver_model=PARAMS))
    for k in range(1, round(seconds * 1e9 / TICK_NS) + 1):
        world.advance(k * TICK_NS)
    a = world.log.arrays()
    feet = [v.footprint for v in scenario.traffic]
    gaps = gap_series_m(a["ego"][:, :3], scenario.ego_footprint, a["traffic"], feet)
    return world, gaps.min(axis=1)


def model(speed_mps: float = 15.0) -> DriverModel:
    return DriverModel(
        PARAMS,
        PlantParams().longitudinal,
        desired_speed_mps=speed_mps,
        lane_width_m=3.5,
        ego_front_m=2.35,
    )


def test_on_a_free_lane_the_driver_holds_the_starting_speed() -> None:
    world, _ = drive_alone("lane-change", 8.0, seed=3)
    speeds = world.log.arrays()["ego"][:, 3]
    start = world.scenario.ego_start.speed_mps
    assert np.abs(speeds - start).max() < 0.3
    assert world.vehicle.mode is DbwMode.DISABLED


@pytest.mark.parametrize("seed", [0, 1, 4])
def test_behind_a_lead_that_brakes_to_a_stop_the_driver_stops_behind_it(seed: int) -> None:
    world, gaps = drive_alone("sudden-braking", 12.0, seed=seed)
    # the IDM's jam gap is 2 m: it stops there, well clear of the lead
    assert gaps.min() > 0.5 * PARAMS.min_gap_m
    assert world.vehicle.state.speed_mps < 0.1


def test_closing_on_a_slower_van_the_driver_brakes_to_its_speed_and_calms_down() -> None:
    scenario = build_scenario("occluded-overtake")
    world = SimWorld(scenario, WorldParams(engage_at_s=None, driver_model=PARAMS))
    driver = world.driver_model
    assert driver is not None
    calm_at = None
    for k in range(1, 601):
        world.advance(k * TICK_NS)
        if calm_at is None and driver.calm and k > 10:
            calm_at = k * TICK_NS / 1e9
    speeds = world.log.arrays()["ego"][:, 3]
    van = scenario.params["van_speed_mps"]
    assert calm_at is not None and calm_at < 4.0
    assert abs(speeds[-1] - van) < 1.0
    assert speeds.min() > van - 1.0  # braked to the van's speed, not below it


def test_the_pedals_give_the_acceleration_asked_for_on_the_plant() -> None:
    d = model()
    for accel in (1.0, 0.0, -1.0, -4.0):
        plant = VehiclePlant(PlantParams(), speed_mps=12.0)
        v = []
        for _ in range(200):  # 2 s: past the pedal's dead time and lag
            throttle, brake = d.pedals(accel, plant.state.speed_mps)
            plant.step(PlantCommand(throttle_pct=throttle, brake_pct=brake), 0.01)
            v.append(plant.state.speed_mps)
        measured = (v[-1] - v[-51]) / 0.5
        assert measured == pytest.approx(accel, abs=0.15), accel


def test_a_hand_over_lifts_off_the_pedals_then_drives_on_if_it_did_not_take() -> None:
    d = model(speed_mps=20.0)  # asks for throttle at 15 m/s
    state = STATE_15
    idle = DriverInputs()

    def pedal(t_s: float) -> float:
        return d.inputs(t_s, idle, state, lambda: (), enabled=False).accel_pedal_pct

    assert pedal(0.0) > 0.0 and d.calm
    press_at = d.lift_off(1.0)
    assert press_at == pytest.approx(1.0 + PARAMS.lift_off_s)
    assert pedal(1.0) == 0.0 and pedal(press_at + 0.1) == 0.0
    assert pedal(press_at + PARAMS.retake_after_s + 0.01) > 0.0  # not enabled: drives again


def test_once_the_kit_was_enabled_the_driver_never_drives_again() -> None:
    d = model(speed_mps=20.0)
    state = STATE_15
    idle = DriverInputs()
    d.inputs(0.0, idle, state, lambda: (), enabled=True)
    assert d.handed_over and not d.calm
    out = d.inputs(5.0, idle, state, lambda: (), enabled=False)
    assert out == idle


def test_only_a_vehicle_ahead_in_the_lane_is_followed() -> None:
    from drive.sim.traffic import TrafficState

    def car(x: float, y: float) -> TrafficState:
        circles = np.array([[x - 1.5, y, 1.0], [x, y, 1.0], [x + 1.5, y, 1.0]])
        return TrafficState(1, 0.0, x, y, 0.0, 8.0, circles)

    d = model()
    assert d.gap_ahead(0.0, 0.0, 0.0, [car(30.0, 0.0)]) == pytest.approx((30.0 - 2.5 - 2.35, 8.0))
    assert d.gap_ahead(0.0, 0.0, 0.0, [car(30.0, 3.5)]) is None  # the next lane
    assert d.gap_ahead(0.0, 0.0, 0.0, [car(-20.0, 0.0)]) is None  # behind
    # along the car's heading: a car ahead on a road that runs north
    gap = d.gap_ahead(0.0, 0.0, math.pi / 2, [car(0.0, 30.0)])
    assert gap is not None and gap[0] == pytest.approx(30.0 - 1.0 - 2.35)


def test_parameters_are_checked() -> None:
    with pytest.raises(ValueError, match="desired_speed_mps"):
        DriverModel(
            PARAMS,
            PlantParams().longitudinal,
            desired_speed_mps=math.nan,
            lane_width_m=3.5,
            ego_front_m=2.0,
        )
    with pytest.raises(ValueError, match="time_headway_s"):
        DriverModelParams(time_headway_s=0.0)


def test_a_hazard_during_the_hand_over_gives_the_driver_the_pedals_back_at_once() -> None:
    from drive.sim.traffic import TrafficState

    d = model(speed_mps=15.0)
    idle = DriverInputs()
    d.lift_off(1.0)
    stopped = np.array([[9.0, 0.0, 1.0], [10.0, 0.0, 1.0], [11.0, 0.0, 1.0]])
    ahead = [TrafficState(1, 1.1, 10.0, 0.0, 0.0, 0.0, stopped)]  # a stopped car 7 m ahead
    out = d.inputs(1.1, idle, STATE_15, lambda: ahead, enabled=False)
    assert not d.calm and out.brake_pedal_pct > 0.0  # braking, not lifted off


def test_a_car_held_at_rest_is_braked_not_crept() -> None:
    d = model(speed_mps=0.0)
    assert d.idm_accel(0.0, None) < 0.0
    assert d.pedals(d.idm_accel(0.0, None), 0.0)[0] == 0.0


MS = 1_000_000


def _press_times(press: EngagePress, ready: Callable[[int], bool], until_ms: int) -> list[int]:
    """The milliseconds at which ``press`` presses ENGAGE on a 1 ms clock (world t = now)."""
    return [t for t in range(1, until_ms) if press.due(t * MS, t / 1e3, lambda t=t: ready(t))]


def test_without_a_driver_model_engage_is_pressed_when_ready_and_again_after_the_retry() -> None:
    press = EngagePress(None, retry_ns=1000 * MS, world_ns=lambda t_s: round(t_s * 1e9))
    # not ready until 300 ms, then ready for ever (the press did not take)
    assert _press_times(press, lambda t: t >= 300, 2500) == [300, 1300, 2300]


def test_a_driver_who_drives_lifts_off_first_and_waits_for_calm_traffic() -> None:
    d = model(speed_mps=15.0)
    press = EngagePress(d, retry_ns=1000 * MS, world_ns=lambda t_s: round(t_s * 1e9))
    lift_ms = round(PARAMS.lift_off_s * 1e3)
    hand_over_ms = round(d.hand_over_s * 1e3)
    assert d.calm
    times = _press_times(press, lambda t: t >= 200, 200 + lift_ms + max(1000, hand_over_ms) + 5)
    assert times[0] == 200 + lift_ms  # the lift-off's moment after the lamp lit
    assert times[1] == 200 + max(1000, hand_over_ms) + lift_ms  # not before the pedals are back
    d.demand_mps2 = -5.0  # the traffic is no longer calm: no press at all
    press = EngagePress(d, retry_ns=1000 * MS, world_ns=lambda t_s: round(t_s * 1e9))
    assert _press_times(press, lambda t: True, 3000) == []
