"""drive.core: the loop's pure core on quantity names, closed around a small plant.

Frames arrive as SI quantities (the CAN mapping's names), the goal and obstacles through the
input store (as from Zenoh), plans from a toy lane-keeping planner; commands leave as command
quantities. Covers engage, lane following, driver override, sensor dropout and planning inputs.
"""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from drive_toy_car import Plant, lane_plan

from drive.config import DriveConfig
from drive.core import INPUT_GROUPS, DriveCore
from drive.safety import SystemState
from drive.zenoh_inputs import InputStore

PERIOD_NS = 20_000_000
T0 = 10**12
WALL0 = 1_700_000_000_000_000_000
CFG = DriveConfig()


class Bench:
    """DriveCore + plant + toy planner on a simulated clock (wall = mono + offset)."""

    def __init__(self, *, goal: bool = True) -> None:
        self.now = T0
        self.store = InputStore(
            max_age_s=CFG.zenoh.input_max_age_s,
            wall_clock_ns=lambda: self.now - T0 + WALL0,
            mono_clock_ns=lambda: self.now,
        )
        self.core = DriveCore(CFG, inputs=self.store)
        self.core.estimator.reset_pose(0.0, 1.0, 0.05, T0)
        self.plant = Plant()
        self.plant.yaw_rate = 0.0
        self.tick_no = 0
        self.driver: dict[str, float] = {}
        self.drop: set[str] = set()
        self.outputs: list[Any] = []
        if goal:
            self.put("input/goal", {"x_m": 1000.0, "y_m": 0.0, "theta_rad": 0.0})

    def put(self, topic: str, data: dict[str, Any]) -> bool:
        data = {"stamp_ns": self.now - T0 + WALL0, **data}
        return self.store.offer(topic, json.dumps(data).encode())

    def frames(self) -> None:
        p = self.plant
        frames = {
            "wheel_speeds": {
                "wheel_speed_fl_mps": p.v, "wheel_speed_fr_mps": p.v,
                "wheel_speed_rl_mps": p.v + 5.0, "wheel_speed_rr_mps": p.v,  # one bad wheel
            },
            "imu": {"yaw_rate_radps": p.yaw_rate, "accel_lon_mps2": 0.0, "accel_lat_mps2": 0.0},
            "steering": {"steer_wheel_angle_rad": p.steer_rad, "steer_wheel_rate_radps": 0.0},
            "driver_input": {
                "brake_pressed": 0.0, "brake_pedal_pct": 0.0, "accel_pedal_pct": 0.0,
                "steer_torque_nm": 0.0, "engage_button": 0.0, "cancel_button": 0.0,
                **self.driver,
            },
            "dbw_status": {
                "dbw_enabled": 1.0, "override_brake": 0.0, "override_throttle": 0.0,
                "override_steer": 0.0, "dbw_fault_code": 0.0, "dbw_cmd_timeout": 0.0,
            },
        }  # fmt: skip
        for group, values in frames.items():
            if group not in self.drop:
                self.core.on_frame(group, values, self.now)

    def step(self) -> Any:
        self.now += PERIOD_NS
        self.frames()
        if self.tick_no % 5 == 0:
            request, reason = self.core.planning_request(self.now)
            if request is None:
                self.core.on_planner_failure(reason)
            else:
                e = request.ego
                plan = lane_plan(e["x_m"], e["y_m"], e["theta_rad"], e["v_mps"], 10.0)
                self.core.on_plan(plan, request.stamp_ns)
        out = self.core.tick(self.now)
        q = out.quantities
        self.plant.step(
            float(q["throttle_pct"]) if q["throttle_enable"] else 0.0,
            float(q["brake_pct"]) if q["brake_enable"] else 0.0,
            float(q["steer_wheel_angle_cmd_rad"]) if q["steer_enable"] else self.plant.steer_rad,
            PERIOD_NS / 1e9,
        )
        self.tick_no += 1
        self.outputs.append(out)
        return out

    def run(self, seconds: float) -> Any:
        out = None
        for _ in range(int(seconds * 50)):
            out = self.step()
        return out

    def engage(self) -> None:
        self.run(1.5)
        self.driver["engage_button"] = 1.0
        self.step()
        self.driver["engage_button"] = 0.0
        assert self.core.gate.state is SystemState.ENGAGED, self.core.gate.faults


def test_input_groups_cover_the_contract_inputs() -> None:
    assert set(INPUT_GROUPS.values()) == set(CFG.safety.input_timeouts_s)
    assert len(INPUT_GROUPS) == 21


def test_engage_follow_then_brake_override() -> None:
    b = Bench()
    out = b.run(1.0)
    assert out.quantities["system_state"] == "DISENGAGED"
    assert not out.quantities["enable_request"]
    b.engage()
    b.run(12.0)
    assert b.plant.v == pytest.approx(10.0, abs=0.3)
    assert abs(b.plant.y) < 0.2
    b.driver["brake_pressed"] = 1.0
    out = b.step()
    assert out.quantities["system_state"] == "DISENGAGED"
    assert not (out.quantities["throttle_enable"] or out.quantities["steer_enable"])
    telemetry = dict(b.core.telemetry(out, now_ns=b.now, wall_ns=1))
    assert telemetry["safety/state"].state == "DISENGAGED"
    assert telemetry["state"].speed_age_s == 0.0
    assert telemetry["inputs/stats"].accepted["input/goal"] == 1


def test_imu_dropout_stops_the_car() -> None:
    b = Bench()
    b.engage()
    b.run(8.0)
    assert b.plant.v > 5.0
    b.drop.add("imu")
    b.run(10.0)
    assert b.plant.v < 0.1
    states = [o.quantities["system_state"] for o in b.outputs]
    assert "STOPPING" in states
    assert states[-1] == "FAULT" and "input_stale:imu" in b.core.gate.faults


def test_no_goal_means_no_plan_and_no_engage() -> None:
    b = Bench(goal=False)
    b.run(1.0)
    request, reason = b.core.planning_request(b.now)
    assert request is None and reason == "no goal"
    b.driver["engage_button"] = 1.0
    b.step()
    assert b.core.gate.state is not SystemState.ENGAGED
    assert any(e.kind == "engage_refused" and "no fresh plan" in e.reason
               for o in b.outputs for e in o.events)  # fmt: skip


def test_planning_request_carries_obstacles_on_the_plan_grid_and_refuses_stale_ones() -> None:
    b = Bench()
    b.run(0.5)
    assert b.put("input/obstacles", {"obstacles": [
        {"id": "lead", "radius_m": 1.0, "circle_offsets_m": [-1.0, 1.0],
         "trajectory": [{"t_s": 0.0, "x_m": 30.0, "y_m": 0.0},
                        {"t_s": 5.0, "x_m": 80.0, "y_m": 0.0}]}]})  # fmt: skip
    b.run(0.2)  # the obstacle message is 0.2 s old at planning time
    request, _ = b.core.planning_request(b.now)
    assert request is not None and len(request.obstacles) == 1
    obs = request.obstacles[0]
    assert len(obs["x_m"]) == 51 and obs["x_m"][0] == pytest.approx(32.0)
    assert request.goal == {"x_m": 1000.0, "y_m": 0.0, "theta_rad": 0.0}
    assert math.isfinite(request.ego["v_mps"]) and request.ego["v_mps"] >= 0.0
    b.run(1.0)  # no new obstacle message: it goes stale, planning stops
    request, reason = b.core.planning_request(b.now)
    assert request is None and reason == "obstacles stale"


def test_an_obstacle_message_is_read_once_however_many_ticks_resample_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The AEB resamples the obstacles every command tick and the planner at every request:
    each message's trajectories are read into arrays once (that reading was half of a tick's
    time with the road edges' rows), and a new message is read afresh."""
    from drive import telemetry_builders

    reads: list[str] = []
    of = telemetry_builders.ObstacleTrack.of.__func__  # type: ignore[attr-defined]

    def counting(cls: Any, obstacle: Any) -> Any:
        reads.append(obstacle.id)
        return of(cls, obstacle)

    monkeypatch.setattr(telemetry_builders.ObstacleTrack, "of", classmethod(counting))
    b = Bench()
    b.engage()
    lead = {"id": "lead", "radius_m": 1.0, "circle_offsets_m": [-1.0, 1.0],
            "trajectory": [{"t_s": 0.0, "x_m": b.plant.x + 60.0, "y_m": 1.0},
                           {"t_s": 5.0, "x_m": b.plant.x + 110.0, "y_m": 1.0}]}  # fmt: skip
    assert b.put("input/obstacles", {"obstacles": [lead]})
    verdicts = []
    for _ in range(10):  # two planning requests and ten AEB checks on the one message
        b.step()
        verdicts.append(b.core.aeb_check(b.core.estimator.state(b.now), b.now))
    assert reads == ["lead"]
    assert all(v is not None and v.obstacles_checked == 1 for v in verdicts)
    assert b.put("input/obstacles", {"obstacles": [lead, {**lead, "id": "second"}]})
    b.step()
    assert reads == ["lead", "lead", "second"]


def test_unknown_quantities_are_counted_not_used() -> None:
    core = DriveCore(CFG)
    core.on_frame("imu", {"yaw_rate_radps": 0.1, "bogus": 1.0}, T0)
    assert core.counters.unknown_quantities == 1 and core.counters.frames["imu"] == 1
