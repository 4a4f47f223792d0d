"""The simulated vehicle and world in closed loop with a small stand-in for the daemon (PI speed
control, pure-pursuit steering, the enable request), at the level of the contract's SI
quantities: frame rates, engagement, the DBW timeout braking the car when the commands stop,
lane keeping on the curve, reproducibility."""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import pytest

from drive.sim.dbw import DbwMode
from drive.sim.errors import SimError
from drive.sim.scenarios import build_scenario
from drive.sim.sensors import VEHICLE_FRAME_CYCLES_MS, VEHICLE_FRAME_QUANTITIES
from drive.sim.vehicle import DriverEvent, DriverScript, SimulatedVehicle
from drive.sim.world import SimWorld, WorldOutput, WorldParams

MS = 1_000_000


@dataclass
class StandIn:
    """A minimal daemon: commands at 50 Hz from the ground truth (it is the sim under test)."""

    world: SimWorld
    kp: float = 10.0
    ki: float = 2.0
    integ: float = 0.0
    out: WorldOutput = field(default_factory=WorldOutput)

    def __post_init__(self) -> None:
        v0 = self.world.scenario.ego_start.speed_mps
        self.integ = self.world.vehicle.plant.steady_state_throttle_pct(v0) / self.ki

    def run(self, t_end_s: float, *, stop_sending_at_s: float = math.inf) -> None:
        world = self.world
        route = world.scenario.route_path()
        while world.t_s(world.now_ns) < t_end_s - 1e-9:
            now = world.now_ns + 20 * MS
            step = world.advance(now)
            self.out.frames += step.frames
            self.out.object_lists += step.object_lists
            if world.t_s(now) >= stop_sending_at_s:
                continue
            s = world.vehicle.state
            s_route, _ = route.project(s.x_m, s.y_m)
            e = world.scenario.desired_speed_mps(s_route) - s.speed_mps
            self.integ += e * 0.02
            u = min(max(self.kp * e + self.ki * self.integ, -100.0), 100.0)
            # Pure pursuit on the route, 1 s of look-ahead (at least 8 m).
            look = max(8.0, s.speed_mps)
            gx, gy, _ = route.to_xy(s_route + look)
            alpha = math.atan2(gy - s.y_m, gx - s.x_m) - s.heading_rad
            delta = math.atan2(2 * 2.8 * math.sin(alpha), look)
            signals = {
                "THROTTLE_CMD": {"throttle_pct": max(u, 0.0), "throttle_enable": True},
                "BRAKE_CMD": {"brake_pct": max(-u, 0.0), "brake_enable": True},
                "STEERING_CMD": {
                    "steer_wheel_angle_cmd_rad": delta * 15.5,
                    "steer_wheel_rate_limit_radps": 6.0,
                    "steer_enable": True,
                },
                "AMD_HEARTBEAT": {"enable_request": True, "system_state": 1},
            }
            for name, sig in signals.items():
                world.vehicle.receive(name, sig, valid=True, now_ns=now)


def test_frames_at_their_cycle_times_and_engagement() -> None:
    world = SimWorld(build_scenario("sudden-braking"))
    daemon = StandIn(world)
    daemon.run(2.0)
    counts = Counter(f.name for f in daemon.out.frames)
    for name, cycle in VEHICLE_FRAME_CYCLES_MS.items():
        assert counts[name] == pytest.approx(2000 / cycle, abs=1)
        stamps = np.array([f.stamp_ns for f in daemon.out.frames if f.name == name])
        assert set(np.diff(stamps).tolist()) == {cycle * MS}
    for f in daemon.out.frames:
        assert list(f.signals) == list(VEHICLE_FRAME_QUANTITIES[f.name])
    # Engaged shortly after the driver's press at 50 ms, and reported so.
    status = [f for f in daemon.out.frames if f.name == "DBW_STATUS"]
    first_on = next(f.stamp_ns for f in status if f.signals["dbw_enabled"])
    assert 50 * MS <= first_on <= 100 * MS
    assert all(f.signals["dbw_enabled"] for f in status if f.stamp_ns > 100 * MS)
    presses = [
        f for f in daemon.out.frames if f.name == "DRIVER_INPUT" and f.signals["engage_button"]
    ]
    assert presses and presses[0].stamp_ns >= 50 * MS
    # Perception at 10 Hz (0, 0.1, ..., 2.0 s) sees the lead car.
    assert [ol.stamp_ns for ol in daemon.out.object_lists] == [k * 100 * MS for k in range(21)]
    assert all([o.id for o in ol.objects] == [1] for ol in daemon.out.object_lists)
    # Speed held near 15 m/s until the lead brakes at 3 s.
    assert world.vehicle.state.speed_mps == pytest.approx(15.0, abs=0.5)


def test_dbw_timeout_brakes_the_car_when_the_commands_stop() -> None:
    world = SimWorld(build_scenario("curve"))
    daemon = StandIn(world)
    daemon.run(8.0, stop_sending_at_s=2.0)
    status = [f for f in daemon.out.frames if f.name == "DBW_STATUS"]
    off = [f for f in status if not f.signals["dbw_enabled"] and f.stamp_ns > 1000 * MS]
    # The last frames went out at 1.98 s; 200 ms later the kit gives up.
    assert off and 2180 * MS <= off[0].stamp_ns <= 2220 * MS
    assert off[0].signals["dbw_cmd_timeout"]
    assert world.vehicle.mode is DbwMode.STOPPING
    arrays = world.log.arrays()
    speed = arrays["ego"][:, 3]
    t = arrays["t_s"]
    # 40 % brake (3.5 m/s^2 plus resistances, after a 0.4 s ramp) stops it from 15 m/s in
    # about 4.3 s: by 6.5 s it stands, and stays.
    stop_t = t[np.argmax(speed == 0.0)]
    assert 6.0 < stop_t < 7.0
    assert speed[t > stop_t].max() == 0.0
    assert speed[(t > 2.0) & (t < 2.2)].min() > 13.0  # no braking before the timeout
    # Wheel speeds say so too.
    for name in ("WHEEL_SPEEDS_FRONT", "WHEEL_SPEEDS_REAR"):
        ws = [f for f in daemon.out.frames if f.name == name][-1]
        assert set(ws.signals.values()) == {0.0}


def test_curve_is_driven_inside_the_road_edges() -> None:
    world = SimWorld(build_scenario("curve"))
    daemon = StandIn(world)
    daemon.run(world.scenario.duration_s)
    m = world.metrics()
    assert m.min_edge_gap_m > 0.3
    assert not m.collision and m.min_gap_m == math.inf
    assert math.isnan(m.overshoot_pct)
    assert 0.0 < m.rms_theta_ddot_radps2 < 1.0 and 0.0 < m.rms_jerk_mps3 < 5.0
    arrays = world.log.arrays()
    # It slowed down for the arc (10 m/s) and sped up after it.
    s_route = [world.scenario.route_path().project(x, y)[0] for x, y in arrays["ego"][:, :2]]
    v = arrays["ego"][:, 3]
    in_arc = (np.array(s_route) > 80) & (np.array(s_route) < 160)
    assert v[in_arc].mean() == pytest.approx(10.0, abs=1.0)


def test_sudden_braking_metrics_with_the_stand_in() -> None:
    world = SimWorld(build_scenario("sudden-braking"))
    StandIn(world).run(world.scenario.duration_s)
    m = world.metrics()
    # The stand-in keeps 15 m/s regardless of the lead car: it must run into it.
    assert m.collision and m.min_gap_m < 0
    assert m.min_gap_t_s > 3.0


def test_reproducible_for_a_seed() -> None:
    def run(seed: int) -> list[tuple[str, int, tuple[float, ...]]]:
        world = SimWorld(build_scenario("lane-change", seed=seed, randomize=True))
        daemon = StandIn(world)
        daemon.run(0.5)
        return [
            (f.name, f.stamp_ns, tuple(float(v) for v in f.signals.values()))
            for f in daemon.out.frames
        ]

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_no_engagement_without_the_driver() -> None:
    world = SimWorld(build_scenario("sudden-braking"), WorldParams(engage_at_s=None))
    daemon = StandIn(world)
    daemon.run(1.0)
    assert world.vehicle.mode is DbwMode.DISABLED
    # The car coasts: drag and rolling resistance slow it.
    assert world.vehicle.state.speed_mps < 15.0 - 0.1


def test_driver_brake_override_in_the_loop() -> None:
    vehicle = SimulatedVehicle(
        speed_mps=10.0,
        driver=DriverScript(
            [
                DriverEvent(t_s=0.0, engage_button=True),
                DriverEvent(t_s=0.1),
                DriverEvent(t_s=1.0, brake_pedal_pct=30.0),
            ]
        ),
    )
    frames = []
    for k in range(1, 100):
        now = k * 20 * MS
        frames += vehicle.advance(now)
        for name, sig in {
            "THROTTLE_CMD": {"throttle_pct": 5.0, "throttle_enable": True},
            "BRAKE_CMD": {"brake_pct": 0.0, "brake_enable": True},
            "STEERING_CMD": {
                "steer_wheel_angle_cmd_rad": 0.0,
                "steer_wheel_rate_limit_radps": 1.0,
                "steer_enable": True,
            },
            "AMD_HEARTBEAT": {"enable_request": True, "system_state": 1},
        }.items():
            vehicle.receive(name, sig, valid=True, now_ns=now)
    assert vehicle.mode is DbwMode.DISABLED
    status = [f for f in frames if f.name == "DBW_STATUS"]
    assert any(f.signals["dbw_enabled"] for f in status)
    assert status[-1].signals["override_brake"] and not status[-1].signals["dbw_enabled"]
    driver = [f for f in frames if f.name == "DRIVER_INPUT"][-1].signals
    assert driver["brake_pressed"] and driver["brake_pedal_pct"] == 30.0
    assert vehicle.state.speed_mps < 8.5  # 30 % brake, about 2.6 m/s^2, for 1 s from 10 m/s
    with pytest.raises(SimError):
        vehicle.receive("BRAKE_CMD", {"brake_pct": 0.0, "brake_enable": True}, valid=True, now_ns=0)
    with pytest.raises(SimError):
        vehicle.advance(0)
