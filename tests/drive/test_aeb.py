"""Autonomous emergency braking: the check (drive.aeb), the gate's reaction (drive.safety) and
the closed loop through DriveCore (a stopped car ahead, one in the next lane, one moving away).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from drive_toy_car import Plant, ToyPlan, lane_plan
from hypothesis import given, settings
from hypothesis import strategies as st

from drive.aeb import AebObstacle, AebVerdict, EmergencyBrakeCheck
from drive.config import AebConfig, DriveConfig, SafetyConfig, validate_config
from drive.core import DriveCore
from drive.errors import ConfigError
from drive.safety import ActuatorRequest, SystemState
from drive.zenoh_inputs import InputStore

DATA = Path(__file__).resolve().parents[1] / "data"

AEB = AebConfig()
EGO_OFFSETS = (-1.0, 1.0, 3.0)
EGO_RADIUS = 1.1
CAR_OFFSETS = (-1.5, 0.0, 1.5)
CAR_RADIUS = 1.0


def check() -> EmergencyBrakeCheck:
    return EmergencyBrakeCheck(
        AEB, ego_circle_offsets_m=EGO_OFFSETS, ego_circle_radius_m=EGO_RADIUS
    )


def car(c: EmergencyBrakeCheck, x: float, y: float, speed: float = 0.0) -> AebObstacle:
    t = c.t_grid_s
    return AebObstacle(
        "car", x + speed * t, np.full(t.shape, y), np.zeros(t.shape), CAR_OFFSETS, CAR_RADIUS
    )


def verdict(c: EmergencyBrakeCheck, obstacles: list[AebObstacle], **kw: Any) -> AebVerdict:
    args: dict[str, Any] = {
        "x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0, "speed_mps": 15.0, "yaw_rate_radps": 0.0,
        "plan_xy_m": None, "obstacles": obstacles,
    }  # fmt: skip
    args.update(kw)
    return c.check(**args)


def stopping_gap_m(c: EmergencyBrakeCheck, x: float, speed: float) -> float:
    """Gap between the ego's front and the car's rear once stopped under the hypothesis."""
    front = max(EGO_OFFSETS) + EGO_RADIUS + float(c.travel_m(speed)[-1])
    return x + min(CAR_OFFSETS) - CAR_RADIUS - front


# ---------------------------------------------------------------- the check
@pytest.mark.parametrize("speed", [8.0, 15.0, 25.0])
def test_a_stopped_car_triggers_exactly_when_braking_now_stops_within_the_margin(
    speed: float,
) -> None:
    c = check()
    stop = AEB.response_time_s * speed + speed * speed / (2.0 * AEB.decel_mps2)
    assert float(c.travel_m(speed)[-1]) == pytest.approx(stop, rel=0.01)
    xs = np.arange(10.0, 120.0, 0.25)
    fired = [verdict(c, [car(c, x, 0.0)], speed_mps=speed).imminent for x in xs]
    last = xs[np.flatnonzero(fired)].max()  # the farthest car that triggers
    assert all(fired[: int(np.flatnonzero(fired).max()) + 1])  # every nearer one too
    # the farthest trigger leaves the margin (within the grid's resolution), no more
    gap = stopping_gap_m(c, last, speed)
    assert (
        AEB.longitudinal_margin_m - 0.6 <= gap <= AEB.longitudinal_margin_m + AEB.lateral_margin_m
    )


def test_no_trigger_for_the_next_lane_moving_away_behind_or_too_slow() -> None:
    c = check()
    assert verdict(c, [car(c, 25.0, 0.0)]).imminent
    assert not verdict(c, [car(c, 25.0, 3.5)]).imminent  # next lane, alongside the path
    assert not verdict(c, [car(c, 12.0, 0.0, speed=20.0)]).imminent  # faster, pulling away
    assert not verdict(c, [car(c, -8.0, 0.0, speed=25.0)]).imminent  # closing from behind
    assert not verdict(c, [car(c, 8.0, 0.0)], speed_mps=AEB.min_speed_mps * 0.5).imminent
    assert not verdict(c, []).imminent
    assert not verdict(c, [car(c, 25.0, 0.0)], speed_mps=math.nan).imminent


def test_obstacles_off_the_time_grid_are_refused() -> None:
    c = check()
    short = AebObstacle("car", np.zeros(3), np.zeros(3), np.zeros(3), CAR_OFFSETS, CAR_RADIUS)
    with pytest.raises(ValueError, match="time grid"):
        verdict(c, [car(c, 25.0, 0.0), short])


def test_a_slower_car_ahead_triggers_later_than_a_stopped_one() -> None:
    c = check()
    stopped = max(x for x in range(10, 80) if verdict(c, [car(c, x, 0.0)]).imminent)
    slower = max(x for x in range(10, 80) if verdict(c, [car(c, x, 0.0, speed=10.0)]).imminent)
    assert slower < stopped


def test_the_plan_path_is_used_when_given_and_the_yaw_rate_arc_otherwise() -> None:
    c = check()
    ahead = car(c, 22.0, 0.0)
    # the plan swerves into the left lane: the car straight ahead is not on its path
    s = np.linspace(1.0, 60.0, 60)
    swerve = np.column_stack([s, np.clip((s - 2.0) * 0.6, 0.0, 4.0)])
    v = verdict(c, [ahead], plan_xy_m=swerve)
    assert not v.imminent and v.path == "plan"
    # a plan straight ahead hits it
    straight = np.column_stack([s, np.zeros_like(s)])
    assert verdict(c, [ahead], plan_xy_m=straight).imminent
    # no plan, turning left at 0.375 rad/s: the arc leaves the lane before reaching the car
    v = verdict(c, [car(c, 30.0, 0.0)], yaw_rate_radps=0.375)
    assert not v.imminent and v.path == "constant_yaw_rate"
    # the same car with no yaw rate is hit
    assert verdict(c, [car(c, 30.0, 0.0)]).imminent


def test_with_arc_both_paths_are_checked_and_the_earlier_contact_named() -> None:
    c = check()
    s = np.linspace(1.0, 60.0, 60)
    swerve = np.column_stack([s, np.clip((s - 2.0) * 0.6, 0.0, 4.0)])
    # the swerve passes the car the arc runs into
    v = verdict(c, [car(c, 22.0, 0.0)], plan_xy_m=swerve, with_arc=True)
    assert v.imminent and v.path == "constant_yaw_rate" and v.obstacle_id == "car"
    # a car in the left lane: the arc passes it, the swerve runs into it
    left = car(c, 22.0, 4.0)
    assert not verdict(c, [left]).imminent
    v = verdict(c, [left], plan_xy_m=swerve, with_arc=True)
    assert v.imminent and v.path == "plan"
    # both clear: clear, named after the plan
    v = verdict(c, [car(c, 25.0, -3.5)], plan_xy_m=swerve, with_arc=True)
    assert not v.imminent and v.path == "plan"

    # both hit, each a different car: the earlier contact wins, whichever path it is on
    def named(name: str, x: float, y: float) -> AebObstacle:
        return dataclasses.replace(car(c, x, y), id=name)

    near_arc = [named("on-arc", 16.0, 0.0), named("on-plan", 34.0, 4.0)]
    v = verdict(c, near_arc, plan_xy_m=swerve, with_arc=True)
    assert v.imminent and v.path == "constant_yaw_rate" and v.obstacle_id == "on-arc"
    near_plan = [named("on-arc", 34.0, 0.0), named("on-plan", 18.0, 4.0)]
    v = verdict(c, near_plan, plan_xy_m=swerve, with_arc=True)
    assert v.imminent and v.path == "plan" and v.obstacle_id == "on-plan"
    # the release test (constant speed): clear only if both are
    v = verdict(c, [named("on-arc", 40.0, 0.0)], plan_xy_m=swerve, with_arc=True, braking=False)
    assert v.imminent and v.path == "constant_yaw_rate"
    assert not verdict(c, [named("on-arc", 40.0, 0.0)], plan_xy_m=swerve, braking=False).imminent


def test_the_scene_of_a_missed_emergency_the_car_leaving_a_stale_plan() -> None:
    """Bench, sudden braking, seed 30, AEB on (``amdrive bench scenarios --scenario
    sudden-braking --seeds 100 --latency 0.1``): 4.31 s, the planner failing since 4.09 s, the
    gate following its last plan (a swerve into the left lane around the braking lead) for the
    rest of the fallback second before a controlled stop with the steering held. The car is
    0.1 m left of the lane centre at 14.5 m/s, the lead 27 m ahead at 6 m/s and braking. The
    check along the plan alone said "clear" to the contact at 6.13 s (-0.48 m); the arc says
    brake now (in the run: stopped 4.2 m short)."""
    d = np.load(DATA / "aeb" / "sudden_braking_seed30.npz")
    c = EmergencyBrakeCheck(
        AebConfig(),
        ego_circle_offsets_m=tuple(d["ego_circle_offsets_m"]),
        ego_circle_radius_m=float(d["ego_circle_radius_m"]),
    )
    assert len(c.t_grid_s) == len(d["lead_x_m"])
    lead = AebObstacle(
        "lead",
        d["lead_x_m"],
        d["lead_y_m"],
        d["lead_theta_rad"],
        tuple(d["lead_circle_offsets_m"]),
        float(d["lead_radius_m"]),
    )
    ego: dict[str, Any] = {
        "x_m": float(d["x_m"]),
        "y_m": float(d["y_m"]),
        "theta_rad": float(d["theta_rad"]),
        "speed_mps": float(d["speed_mps"]),
        "yaw_rate_radps": float(d["yaw_rate_radps"]),
    }
    # the check as it was in FALLBACK, the plan's path alone: clear
    plan_only = c.check(**ego, plan_xy_m=d["plan_xy_m"], obstacles=[lead])
    assert not plan_only.imminent and plan_only.path == "plan"
    # with the arc (FALLBACK now): brake
    v = c.check(**ego, plan_xy_m=d["plan_xy_m"], obstacles=[lead], with_arc=True)
    assert v.imminent and v.path == "constant_yaw_rate" and v.obstacle_id == "lead"
    assert v.time_to_collision_s == pytest.approx(2.5)


def test_config_is_validated_and_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"safety\.aeb\.decel_mps2"):
        validate_config({"safety": {"aeb": {"decel_mps2": 0.0}}})
    with pytest.raises(ConfigError, match="time_step_s must be <= horizon_s"):
        validate_config({"safety": {"aeb": {"horizon_s": 0.1, "time_step_s": 0.2}}})
    with pytest.raises(ConfigError, match=r"safety\.aeb\.bogus"):
        validate_config({"safety": {"aeb": {"bogus": 1}}})
    assert DriveConfig().safety.aeb.enabled  # on by default: it is the product
    # the gate brakes at max_brake_pct: the map must reach the assumed decel below that pedal
    with pytest.raises(ConfigError, match=r"needs 54 % brake at 0 m/s.*max_brake_pct \(50 %\)"):
        validate_config({"safety": {"max_brake_pct": 50.0}})
    with pytest.raises(ConfigError, match=r"beyond control\.brake_map \(up to 8 m/s\^2\)"):
        validate_config({"safety": {"aeb": {"decel_mps2": 9.0}}})
    off = validate_config({"safety": {"max_brake_pct": 50.0, "aeb": {"enabled": False}}})
    assert off.safety.max_brake_pct == 50.0


# ---------------------------------------------------------------- the gate
def _gate_drive(cfg: SafetyConfig | None = None) -> Any:
    from test_safety import Drive

    d = Drive(cfg or SafetyConfig())
    d.engage()
    return d


IMMINENT = AebVerdict(True, "lead", 1.2, 20.0, "plan", 1)
REQ_FULL = ActuatorRequest(throttle_pct=40.0, brake_pct=0.0, steer_wheel_angle_rad=0.0)
CLEAR = AebVerdict(False, None, math.inf, 20.0, "plan", 1)


def test_gate_brakes_at_full_authority_and_counts_it() -> None:
    d = _gate_drive()
    cmd = d.tick(aeb=IMMINENT, speed_mps=15.0)
    assert d.gate.state is SystemState.STOPPING and d.gate.aeb_active
    assert d.gate.counters.aeb_activations == 1
    assert cmd.throttle_pct == 0.0 and cmd.system_state == "STOPPING"
    assert any(e.reason == "aeb" and "lead" in e.detail for e in d.events)
    # the brake rises at the gate's brake rate (not the controlled stop's ramp) to the brake
    # limit: the check assumes aeb.decel_mps2, which the map (test map: 10 %/(m/s^2)) reaches
    # below it; a lead that brakes harder than assumed, or a brake weaker than the map, is what
    # the rest is for
    cfg = SafetyConfig()
    assert 10.0 * AEB.decel_mps2 < cfg.max_brake_pct
    cmd = d.run(50, aeb=IMMINENT, speed_mps=15.0)
    assert cmd.brake_pct == cfg.max_brake_pct
    assert cmd.accel_setpoint_mps2 <= -AEB.decel_mps2 + 1e-9
    assert d.gate.counters.aeb_activations == 1  # one activation, held


def test_gate_brake_ramp_is_faster_than_the_controlled_stop() -> None:
    cfg = SafetyConfig()
    d = _gate_drive(cfg)
    aeb = d.tick(aeb=IMMINENT, speed_mps=15.0).brake_pct
    d2 = _gate_drive(cfg)
    stop = d2.tick(dbw_fault_code=3, speed_mps=15.0)
    stop = d2.tick(dbw_fault_code=3, speed_mps=15.0).brake_pct
    assert aeb > stop  # first AEB tick vs second stop tick


def test_gate_aeb_holds_until_standstill_then_hands_back() -> None:
    d = _gate_drive()
    d.run(10, aeb=IMMINENT, speed_mps=10.0)
    d.run(10, aeb=IMMINENT, speed_mps=0.0)
    d.run(40, aeb=IMMINENT, speed_mps=0.0)
    assert d.gate.state is SystemState.DISENGAGED and not d.gate.aeb_active
    assert any(e.reason == "aeb_stop_complete" for e in d.events)


def test_gate_aeb_releases_after_the_obstacle_cleared_for_a_while() -> None:
    d = _gate_drive()
    d.run(5, aeb=IMMINENT, speed_mps=12.0)
    n_clear = round(AEB.release_clear_s / 0.02)
    d.run(n_clear - 5, aeb=CLEAR, speed_mps=12.0)
    assert d.gate.aeb_active  # not yet: clear for less than release_clear_s
    d.run(10, aeb=CLEAR, speed_mps=12.0)
    assert d.gate.state is SystemState.ENGAGED and not d.gate.aeb_active
    # a new threat is a new activation
    d.tick(aeb=IMMINENT, speed_mps=12.0)
    assert d.gate.counters.aeb_activations == 2


def test_gate_aeb_off_or_not_engaged_does_nothing_and_the_driver_wins() -> None:
    off = SafetyConfig(aeb=AebConfig(enabled=False))
    d = _gate_drive(off)
    d.run(20, aeb=IMMINENT, speed_mps=15.0)
    assert d.gate.state is SystemState.ENGAGED and d.gate.counters.aeb_activations == 0
    from test_safety import Drive

    idle = Drive()
    idle.run(5, aeb=IMMINENT, speed_mps=15.0)
    assert idle.gate.state is SystemState.DISENGAGED and not idle.gate.aeb_active
    d = _gate_drive()
    d.tick(aeb=IMMINENT, speed_mps=15.0)
    d.tick(aeb=IMMINENT, speed_mps=15.0, brake_pressed=True)
    assert d.gate.state is SystemState.DISENGAGED and not d.gate.aeb_active


def test_gate_refuses_to_engage_into_a_collision_the_aeb_would_brake_for() -> None:
    from test_safety import Drive

    d = Drive()
    d.tick(engage_button=False, aeb=IMMINENT, speed_mps=15.0)
    d.tick(engage_button=True, aeb=IMMINENT, speed_mps=15.0)
    assert d.gate.state is SystemState.DISENGAGED and d.gate.counters.aeb_activations == 0
    refused = [e for e in d.events if e.kind == "engage_refused"]
    assert len(refused) == 1
    assert "collision imminent: lead in 1.20 s on the plan path" in refused[0].reason
    # the driver braked, the check is clear: the next press engages
    d.tick(engage_button=False, aeb=CLEAR, speed_mps=12.0)
    d.tick(engage_button=True, aeb=CLEAR, speed_mps=12.0)
    assert d.gate.state is SystemState.ENGAGED


@pytest.mark.parametrize(
    ("cfg", "speed"),
    [(SafetyConfig(aeb=AebConfig(enabled=False)), 15.0), (SafetyConfig(), 0.5 * AEB.min_speed_mps)],
    ids=["aeb-off", "below-aeb-speed"],
)
def test_an_imminent_verdict_refuses_only_where_the_aeb_would_brake(
    cfg: SafetyConfig, speed: float
) -> None:
    from test_safety import Drive

    d = Drive(cfg)
    d.tick(engage_button=False, aeb=IMMINENT, speed_mps=speed)
    d.tick(engage_button=True, aeb=IMMINENT, speed_mps=speed)
    assert d.gate.state is SystemState.ENGAGED


@settings(max_examples=60, derandomize=True, deadline=None)
@given(
    st.lists(
        st.tuples(st.booleans(), st.floats(0.0, 30.0), st.floats(0.0, 100.0)),
        min_size=1,
        max_size=80,
    )
)
def test_gate_aeb_never_throttles_and_never_exceeds_the_brake_limit(
    ticks: list[tuple[bool, float, float]],
) -> None:
    # a gate limit below the map's pedal for the AEB decel (a DriveConfig would refuse it;
    # the gate alone must still never exceed it)
    cfg = SafetyConfig(max_brake_pct=55.0)
    d = _gate_drive(cfg)
    for imminent, speed, throttle in ticks:
        req = dataclasses.replace(REQ_FULL, throttle_pct=throttle)
        cmd = d.tick(aeb=IMMINENT if imminent else CLEAR, speed_mps=speed, request=req)
        if d.gate.aeb_active:
            assert cmd.throttle_pct == 0.0 and cmd.system_state == "STOPPING"
        assert cmd.brake_pct <= cfg.max_brake_pct
        assert not (cmd.throttle_pct > 0.0 and cmd.brake_pct > 0.0)


# ---------------------------------------------------------------- closed loop through the core
PERIOD_NS = 20_000_000
T0 = 10**12
WALL0 = 1_700_000_000_000_000_000


def _lane_keeping(road: Road, ego: dict[str, float]) -> ToyPlan | None:
    return lane_plan(ego["x_m"], ego["y_m"], ego["theta_rad"], ego["v_mps"], 12.0)


class Road:
    """DriveCore + the toy plant + a plan every 0.1 s from ``planner`` (default: the lane at
    12 m/s, ignoring obstacles: the planner "missed" the car; ``None``: the planner failed to
    deliver), and one other car published as an obstacle every tick."""

    def __init__(
        self,
        cfg: DriveConfig,
        *,
        other_y_m: float,
        other_x_m: float,
        other_v: float,
        planner: Callable[[Road, dict[str, float]], ToyPlan | None] = _lane_keeping,
    ):
        self.planner = planner
        self.planner_failed = False
        self.now = T0
        self.store = InputStore(
            max_age_s=cfg.zenoh.input_max_age_s,
            wall_clock_ns=lambda: self.now - T0 + WALL0,
            mono_clock_ns=lambda: self.now,
        )
        self.core = DriveCore(cfg, inputs=self.store)
        self.core.estimator.reset_pose(0.0, 0.0, 0.0, T0)
        self.plant = Plant(y=0.0, theta=0.0)
        self.other = [other_x_m, other_y_m, other_v]
        self.tick = 0
        self.states: list[str] = []
        self.gaps: list[float] = []
        self.events: list[Any] = []
        self.put("input/goal", {"x_m": 5000.0, "y_m": 0.0, "theta_rad": 0.0})

    def put(self, topic: str, data: dict[str, Any]) -> None:
        data = {"stamp_ns": self.now - T0 + WALL0, **data}
        assert self.store.offer(topic, json.dumps(data).encode())

    def step(self, engage: bool = False) -> None:
        self.now += PERIOD_NS
        dt = PERIOD_NS / 1e9
        p = self.plant
        self.other[0] += self.other[2] * dt
        x, y, v = self.other
        self.put("input/obstacles", {"obstacles": [{
            "id": "other", "radius_m": CAR_RADIUS, "circle_offsets_m": list(CAR_OFFSETS),
            "trajectory": [{"t_s": 0.0, "x_m": x, "y_m": y},
                           {"t_s": 6.0, "x_m": x + 6.0 * v, "y_m": y}]}]})  # fmt: skip
        frames = {
            "wheel_speeds": dict.fromkeys(
                (
                    "wheel_speed_fl_mps",
                    "wheel_speed_fr_mps",
                    "wheel_speed_rl_mps",
                    "wheel_speed_rr_mps",
                ),
                p.v,
            ),
            "imu": {"yaw_rate_radps": p.yaw_rate, "accel_lon_mps2": 0.0, "accel_lat_mps2": 0.0},
            "steering": {"steer_wheel_angle_rad": p.steer_rad, "steer_wheel_rate_radps": 0.0},
            "driver_input": {
                "brake_pressed": 0.0,
                "brake_pedal_pct": 0.0,
                "accel_pedal_pct": 0.0,
                "steer_torque_nm": 0.0,
                "engage_button": float(engage),
                "cancel_button": 0.0,
            },
            "dbw_status": {
                "dbw_enabled": 1.0,
                "override_brake": 0.0,
                "override_throttle": 0.0,
                "override_steer": 0.0,
                "dbw_fault_code": 0.0,
                "dbw_cmd_timeout": 0.0,
            },
        }
        for group, values in frames.items():
            self.core.on_frame(group, values, self.now)
        if self.tick % 5 == 0:
            request, _ = self.core.planning_request(self.now)
            assert request is not None
            plan = self.planner(self, request.ego)
            if plan is not None:
                self.core.on_plan(plan, request.stamp_ns)
        out = self.core.tick(self.now)
        self.events.extend(out.events)
        q = out.quantities
        p.step(
            float(q["throttle_pct"]) if q["throttle_enable"] else 0.0,
            float(q["brake_pct"]) if q["brake_enable"] else 0.0,
            float(q["steer_wheel_angle_cmd_rad"]) if q["steer_enable"] else p.steer_rad,
            dt,
        )
        self.tick += 1
        self.states.append(str(q["system_state"]))
        # surface gap between the footprints (the circles the check uses)
        ex = p.x + np.asarray(EGO_OFFSETS) * math.cos(p.theta)
        ey = p.y + np.asarray(EGO_OFFSETS) * math.sin(p.theta)
        ox = x + np.asarray(CAR_OFFSETS)
        dist = np.hypot(ex[:, None] - ox[None, :], ey[:, None] - y)
        self.gaps.append(float(dist.min()) - EGO_RADIUS - CAR_RADIUS)

    def drive(self, seconds: float) -> None:
        for _ in range(25):
            self.step()
        self.step(engage=True)
        assert self.core.gate.state is SystemState.ENGAGED, self.core.gate.faults
        for _ in range(int(seconds * 50)):
            self.step()


def _cfg(enabled: bool) -> DriveConfig:
    return validate_config({"safety": {"aeb": {"enabled": enabled}}})


def test_closed_loop_aeb_stops_the_car_short_of_a_stopped_car_ahead() -> None:
    r = Road(_cfg(True), other_y_m=0.0, other_x_m=90.0, other_v=0.0)
    r.drive(16.0)
    assert r.plant.v < 0.05
    assert min(r.gaps) > 0.5  # stopped short of it, with most of the margin left
    assert "STOPPING" in r.states
    assert r.core.gate.counters.aeb_activations == 1
    telemetry = dict(r.core.telemetry(r.core.tick(r.now + PERIOD_NS), now_ns=r.now, wall_ns=1))
    assert telemetry["safety/state"].counters["aeb_activations"] == 1


def test_closed_loop_without_aeb_the_same_drive_hits_the_car() -> None:
    r = Road(_cfg(False), other_y_m=0.0, other_x_m=90.0, other_v=0.0)
    r.drive(16.0)
    assert min(r.gaps) < 0.0  # the planner ignored it: only AEB stood between
    assert r.core.gate.counters.aeb_activations == 0 and r.core.aeb is None


def _press_engage(r: Road) -> None:
    r.plant.v = 12.0
    for _ in range(25):
        r.step()
    r.step(engage=True)


def test_closed_loop_no_engagement_while_the_car_ahead_is_within_braking_reach() -> None:
    # 12 m/s: 0.4 s of reaction and 6 m/s^2 take about 17 m; the stopped car starts 14 m ahead
    # and is about 8 m ahead when ENGAGE is pressed half a second later
    r = Road(_cfg(True), other_y_m=0.0, other_x_m=14.0, other_v=0.0)
    _press_engage(r)
    assert r.core.gate.state is SystemState.DISENGAGED
    refused = [e for e in r.events if e.kind == "engage_refused"]
    assert len(refused) == 1 and "collision imminent: other" in refused[0].reason
    # far enough ahead for the check to be clear: the same press engages
    far = Road(_cfg(True), other_y_m=0.0, other_x_m=120.0, other_v=0.0)
    _press_engage(far)
    assert far.core.gate.state is SystemState.ENGAGED


def _swerve_plan(ego: dict[str, float], *, start_m: float, length_m: float) -> ToyPlan:
    """A plan along a path that steps 3.5 m into the left lane (smoothly, from x = ``start_m``
    over ``length_m``), at the lane plan's speeds."""
    p = lane_plan(ego["x_m"], ego["y_m"], ego["theta_rad"], ego["v_mps"], 12.0)
    u = np.clip((p.x_m - start_m) / length_m, 0.0, 1.0)
    y = 3.5 * u * u * (3.0 - 2.0 * u)
    theta = np.arctan2(np.gradient(y), np.gradient(p.x_m))
    return dataclasses.replace(p, y_m=y, theta_rad=theta, theta_dot_radps=np.gradient(theta, p.t_s))


def _swerve_then_fail(road: Road, ego: dict[str, float]) -> ToyPlan | None:
    """Plans that swerve round the car stopped at 110 m from x = 85 m (over 20 m), until the
    planner fails for good at x = 70 m."""
    if road.planner_failed or ego["x_m"] >= 70.0:
        road.planner_failed = True
        return None
    return _swerve_plan(ego, start_m=85.0, length_m=20.0)


def test_closed_loop_a_fresh_plan_round_a_car_is_not_braked_for() -> None:
    """Engaged on fresh plans, only the plan's path counts: the arc runs straight into the car
    the plan swerves round (as it runs into the road edge entering every bend)."""
    r = Road(
        _cfg(True),
        other_y_m=-0.5,  # a car parked half a metre right of the lane centre
        other_x_m=110.0,
        other_v=0.0,
        planner=lambda road, ego: _swerve_plan(ego, start_m=55.0, length_m=40.0),
    )
    r.drive(18.0)
    assert r.plant.x > 120.0 and r.plant.y > 1.5  # past it, to its left
    assert min(r.gaps) > 0.4  # 0.54 m (with the arc checked too: AEB stops it at 100.9 m)
    assert r.core.gate.counters.aeb_activations == 0
    assert set(r.states[30:]) == {"ENGAGED"}


@pytest.mark.parametrize("enabled", [True, False], ids=["aeb", "no-aeb"])
def test_closed_loop_planner_fails_before_a_swerve_aeb_catches_the_held_steering(
    enabled: bool,
) -> None:
    """The mechanism of the bench's sudden-braking misses: the last plan swerves round the car,
    the gate follows it for the fallback second, then stops with the steering held -- straight
    at the car, which the plan's path passes. The arc sees it."""
    r = Road(_cfg(enabled), other_y_m=0.0, other_x_m=110.0, other_v=0.0, planner=_swerve_then_fail)
    r.drive(25.0)
    assert r.planner_failed and r.plant.v < 0.05
    assert "FALLBACK" in r.states and "STOPPING" in r.states
    if enabled:
        assert min(r.gaps) > 0.5
        assert r.core.gate.counters.aeb_activations == 1
        (start,) = [e for e in r.events if e.reason == "aeb"]
        assert "constant_yaw_rate path" in start.detail
    else:
        assert min(r.gaps) < 0.0  # the controlled stop alone does not make it


@pytest.mark.parametrize(("y", "v"), [(3.5, 0.0), (0.0, 16.0)], ids=["next-lane", "moving-away"])
def test_closed_loop_no_false_trigger(y: float, v: float) -> None:
    r = Road(_cfg(True), other_y_m=y, other_x_m=30.0, other_v=v)
    r.drive(12.0)
    assert r.core.gate.counters.aeb_activations == 0
    assert set(r.states[30:]) == {"ENGAGED"}
    assert r.plant.v > 10.0


def test_a_lead_moving_our_way_is_assumed_to_brake_hard() -> None:
    as_sent = EmergencyBrakeCheck(
        AebConfig(obstacle_decel_mps2=0.0),
        ego_circle_offsets_m=EGO_OFFSETS,
        ego_circle_radius_m=EGO_RADIUS,
    )
    braking = check()
    # following a 15 m/s lead at 15 m/s, 10-40 m centre to centre (beyond the margin): close
    # behind it only the braking assumption triggers
    gap = [
        x
        for x in np.arange(10.0, 40.0, 0.5)
        if verdict(braking, [car(braking, x, 0.0, 15.0)]).imminent
    ]
    assert gap and not any(
        verdict(as_sent, [car(as_sent, x, 0.0, 15.0)]).imminent for x in np.arange(10.0, 40.0, 0.5)
    )
    # at a normal following distance (2 s) neither does
    assert not verdict(braking, [car(braking, 30.0, 0.0, 15.0)]).imminent
