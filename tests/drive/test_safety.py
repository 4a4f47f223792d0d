"""drive.safety: the engage state machine, every limit, the watchdogs, fallback and stop."""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Any

import numpy as np
import pytest

from drive.config import SafetyConfig, VehicleConfig
from drive.safety import ActuatorRequest, GateCommands, GateInputs, SafetyGate, SystemState

PERIOD_NS = 20_000_000
T0 = 1_000_000_000_000
CFG = SafetyConfig()
VEH = VehicleConfig()
INPUTS = tuple(CFG.input_timeouts_s)


def brake_map(speed_mps: float, decel_mps2: float) -> float:
    return 10.0 * decel_mps2


def make_gate(cfg: SafetyConfig = CFG) -> SafetyGate:
    return SafetyGate(cfg, VEH, command_period_s=PERIOD_NS / 1e9, brake_pct_for_decel=brake_map)


REQ = ActuatorRequest(
    throttle_pct=10.0,
    brake_pct=0.0,
    steer_wheel_angle_rad=0.0,
    speed_setpoint_mps=10.0,
    accel_setpoint_mps2=0.5,
    yaw_rate_setpoint_radps=0.0,
)


def inputs(now_ns: int, **kw: Any) -> GateInputs:
    base: dict[str, Any] = {
        "input_stamps_ns": dict.fromkeys(INPUTS, now_ns),
        "speed_mps": 10.0,
        "steer_wheel_angle_rad": 0.0,
        "dbw_enabled": True,
        "plan_stamp_ns": now_ns,
        "request": REQ,
    }
    base.update(kw)
    return GateInputs(**base)


class Drive:
    """A gate on a 50 Hz clock."""

    def __init__(self, cfg: SafetyConfig = CFG) -> None:
        self.gate = make_gate(cfg)
        self.now = T0
        self.events: list[Any] = []

    def tick(self, **kw: Any) -> GateCommands:
        self.now += PERIOD_NS
        cmd, events = self.gate.update(inputs(self.now, **kw), self.now)
        self.events.extend(events)
        return cmd

    def run(self, n: int, **kw: Any) -> GateCommands:
        cmd = self.tick(**kw)
        for _ in range(n - 1):
            cmd = self.tick(**kw)
        return cmd

    def engage(self, **kw: Any) -> GateCommands:
        self.tick(engage_button=False, **kw)
        cmd = self.tick(engage_button=True, **kw)
        assert self.gate.state is SystemState.ENGAGED, self.events
        return cmd


def assert_neutral(cmd: GateCommands) -> None:
    assert not cmd.throttle_enable and not cmd.brake_enable and not cmd.steer_enable
    assert not cmd.enable_request
    assert cmd.throttle_pct == 0.0 and cmd.brake_pct == 0.0
    assert cmd.speed_setpoint_mps == 0.0 and cmd.accel_setpoint_mps2 == 0.0


# ---------------------------------------------------------------- engage state machine
def test_starts_disengaged_and_commands_nothing() -> None:
    d = Drive()
    cmd = d.tick()
    assert d.gate.state is SystemState.DISENGAGED
    assert cmd.system_state == "DISENGAGED"
    assert_neutral(cmd)


def test_engages_on_a_press_and_commands() -> None:
    d = Drive()
    d.engage()
    cmd = d.tick(engage_button=True)
    assert cmd.enable_request and cmd.steer_enable and cmd.throttle_enable
    assert cmd.throttle_pct > 0.0
    assert [e.reason for e in d.events if e.kind == "transition"] == ["engage_request"]


def test_button_held_at_start_up_does_not_engage() -> None:
    d = Drive()
    d.run(10, engage_button=True)
    assert d.gate.state is SystemState.DISENGAGED


def test_reengage_needs_a_new_press() -> None:
    d = Drive()
    d.engage()
    d.tick(engage_button=True, brake_pressed=True)
    assert d.gate.state is SystemState.DISENGAGED
    d.run(10, engage_button=True)  # still held: no re-engage
    assert d.gate.state is SystemState.DISENGAGED
    d.tick(engage_button=False)
    d.tick(engage_button=True)
    assert d.gate.state is SystemState.ENGAGED


@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"brake_pressed": True}, "brake pressed"),
        ({"brake_pedal_pct": 20.0}, "brake pressed"),
        ({"accel_pedal_pct": 20.0}, "accelerator pressed"),
        ({"steer_torque_nm": 5.0}, "steering torque"),
        ({"cancel_button": True}, "cancel pressed"),
        ({"plan_stamp_ns": None}, "no fresh plan"),
        ({"planner_ok": False}, "no fresh plan"),
        ({"request": None}, "no usable controller request"),
        ({"steer_wheel_angle_rad": 3.0, "speed_mps": 20.0}, "steering angle beyond"),
    ],
)
def test_engage_refused(kw: dict[str, Any], reason: str) -> None:
    d = Drive()
    d.tick(engage_button=False, **kw)
    # the ready lamp, before any press, says what the press will be told
    assert not d.gate.ready and reason in d.gate.not_ready
    lamp = d.gate.not_ready
    d.tick(engage_button=True, **kw)
    assert d.gate.state is SystemState.DISENGAGED
    refused = [e for e in d.events if e.kind == "engage_refused"]
    assert len(refused) == 1 and reason in refused[0].reason
    assert refused[0].reason == lamp
    assert d.gate.counters.engage_refused == 1


def test_the_ready_lamp_is_lit_exactly_when_a_press_would_engage() -> None:
    d = Drive()
    assert not d.gate.ready and d.gate.not_ready  # before the first tick
    d.tick(engage_button=False)
    assert d.gate.ready and d.gate.not_ready == ""
    d.tick(engage_button=True)
    assert d.gate.state is SystemState.ENGAGED
    assert not d.gate.ready and d.gate.not_ready == "already ENGAGED"
    d.tick(brake_pressed=True)  # the driver takes over: disengaged, and a press is refused
    assert d.gate.state is SystemState.DISENGAGED
    assert not d.gate.ready and "brake pressed" in d.gate.not_ready  # on that very tick
    assert d.gate.ready_once_released  # the foot is the only reason
    d.tick(brake_pressed=False)
    assert d.gate.ready
    d.tick(accel_pedal_pct=20.0)  # a driver who drives: ready once the pedal is released
    assert not d.gate.ready and d.gate.ready_once_released
    d.tick(accel_pedal_pct=20.0, plan_stamp_ns=None)  # not for the driver's foot alone
    assert not d.gate.ready and not d.gate.ready_once_released
    stale = dict.fromkeys(INPUTS, T0)
    d.run(5, input_stamps_ns=stale)
    assert d.gate.state is SystemState.FAULT
    assert not d.gate.ready and "fault input_stale" in d.gate.not_ready
    assert not d.gate.ready_once_released


def test_engage_refused_while_an_input_is_stale_until_the_fault_clears() -> None:
    d = Drive()
    stale = dict.fromkeys(INPUTS, T0)  # everything 1 tick+ old after the first ticks
    d.run(5, input_stamps_ns=stale)
    assert d.gate.state is SystemState.FAULT
    d.tick(engage_button=True)  # inputs fresh again, but the fault is latched
    assert d.gate.state is SystemState.FAULT
    assert any(
        "input_stale:wheel_speeds" in e.reason for e in d.events if e.kind == "engage_refused"
    )
    d.run(int(CFG.fault_clear_s * 50) + 1)
    assert d.gate.state is SystemState.DISENGAGED
    assert d.gate.faults == frozenset()
    d.engage()


def test_never_received_input_is_a_fault() -> None:
    d = Drive()
    stamps: dict[str, int | None] = dict.fromkeys(INPUTS, None)
    d.tick(input_stamps_ns=stamps)
    assert "input_stale:imu" in d.gate.faults


# ---------------------------------------------------------------- driver override
@pytest.mark.parametrize(
    ("kw", "reason"),
    [
        ({"brake_pressed": True}, "brake_override"),
        ({"brake_pedal_pct": CFG.brake_pedal_override_pct + 0.1}, "brake_override"),
        ({"override_brake": True}, "brake_override"),
        ({"steer_torque_nm": CFG.steer_torque_override_nm + 0.1}, "steer_override"),
        ({"steer_torque_nm": -CFG.steer_torque_override_nm - 0.1}, "steer_override"),
        ({"override_steer": True}, "steer_override"),
        ({"cancel_button": True}, "cancel"),
    ],
)
def test_override_disengages_at_once(kw: dict[str, Any], reason: str) -> None:
    d = Drive()
    d.engage()
    d.run(5)
    cmd = d.tick(**kw)
    assert d.gate.state is SystemState.DISENGAGED
    assert_neutral(cmd)
    assert d.events[-1].reason == reason


def test_steer_torque_below_threshold_keeps_engaged() -> None:
    d = Drive()
    d.engage()
    d.run(5, steer_torque_nm=CFG.steer_torque_override_nm - 0.1)
    assert d.gate.state is SystemState.ENGAGED


def test_accelerator_blocks_longitudinal_only() -> None:
    d = Drive()
    d.engage()
    d.run(20)
    cmd = d.tick(accel_pedal_pct=30.0, request=dataclasses.replace(REQ, steer_wheel_angle_rad=0.1))
    assert d.gate.state is SystemState.ENGAGED
    assert not cmd.throttle_enable and not cmd.brake_enable
    assert cmd.throttle_pct == 0.0 and cmd.brake_pct == 0.0
    assert cmd.steer_enable and cmd.steer_wheel_angle_cmd_rad > 0.0
    cmd = d.tick()  # released: throttle ramps again from zero
    assert cmd.throttle_enable
    assert cmd.throttle_pct <= CFG.throttle_rate_pct_per_s * PERIOD_NS / 1e9 + 1e-12


def test_dbw_throttle_override_blocks_longitudinal() -> None:
    d = Drive()
    d.engage()
    cmd = d.tick(override_throttle=True)
    assert d.gate.state is SystemState.ENGAGED and not cmd.throttle_enable


def test_dbw_kit_disengaging_on_the_accelerator_disengages_without_a_fault() -> None:
    # a PACMod-like kit drops out on a throttle override: the driver has the car, so the gate
    # follows it (it once latched dbw_not_enabled and ran a controlled stop of a car it no
    # longer drove, found by the fault campaign)
    d = Drive()
    d.engage()
    d.run(50)  # engaged for longer than dbw_enable_timeout_s
    cmd = d.tick(accel_pedal_pct=30.0, override_throttle=True, dbw_enabled=False)
    assert d.gate.state is SystemState.DISENGAGED
    assert not d.gate.faults
    assert_neutral(cmd)
    assert d.events[-1].reason == "throttle_override"
    d.run(50, override_throttle=True, dbw_enabled=False)
    assert d.gate.state is SystemState.DISENGAGED and d.gate.counters.stops == 0


# ---------------------------------------------------------------- limits
def engaged(speed_mps: float = 10.0) -> Drive:
    d = Drive()
    d.engage(speed_mps=speed_mps)
    return d


def test_throttle_range() -> None:
    d = engaged()
    cmd = d.run(100, request=dataclasses.replace(REQ, throttle_pct=150.0))
    assert cmd.throttle_pct == CFG.max_throttle_pct
    cmd = d.tick(request=dataclasses.replace(REQ, throttle_pct=-5.0))
    assert cmd.throttle_pct == 0.0


def test_throttle_rise_rate() -> None:
    d = engaged()
    step = CFG.throttle_rate_pct_per_s * PERIOD_NS / 1e9
    cmd = d.tick(request=dataclasses.replace(REQ, throttle_pct=50.0))
    prev = cmd.throttle_pct
    cmd = d.tick(request=dataclasses.replace(REQ, throttle_pct=50.0))
    assert cmd.throttle_pct == pytest.approx(prev + step)
    cmd = d.tick(request=dataclasses.replace(REQ, throttle_pct=0.0))
    assert cmd.throttle_pct == 0.0  # release is never limited


def test_brake_range_and_rate() -> None:
    d = engaged()
    step = CFG.brake_rate_pct_per_s * PERIOD_NS / 1e9
    req = dataclasses.replace(REQ, throttle_pct=0.0, brake_pct=100.0)
    cmd = d.tick(request=req)
    assert cmd.brake_pct == pytest.approx(step)
    cmd = d.run(100, request=req)
    assert cmd.brake_pct == CFG.max_brake_pct
    cmd = d.tick(request=dataclasses.replace(req, brake_pct=0.0))
    assert cmd.brake_pct == pytest.approx(CFG.max_brake_pct - step)


def test_never_both_pedals() -> None:
    d = engaged()
    cmd = d.run(10, request=dataclasses.replace(REQ, throttle_pct=30.0, brake_pct=10.0))
    assert cmd.throttle_pct == 0.0 and cmd.brake_pct > 0.0


def test_accel_setpoint_range_and_jerk() -> None:
    d = Drive()
    first = d.engage()
    jerk_step = CFG.max_jerk_mps3 * PERIOD_NS / 1e9
    assert first.accel_setpoint_mps2 == pytest.approx(jerk_step)  # from 0 at engage
    cmd = d.tick(request=dataclasses.replace(REQ, accel_setpoint_mps2=50.0))
    assert cmd.accel_setpoint_mps2 == pytest.approx(2 * jerk_step)
    cmd = d.run(200, request=dataclasses.replace(REQ, accel_setpoint_mps2=50.0))
    assert cmd.accel_setpoint_mps2 == CFG.max_accel_mps2
    cmd = d.run(300, request=dataclasses.replace(REQ, accel_setpoint_mps2=-50.0))
    assert cmd.accel_setpoint_mps2 == CFG.min_accel_mps2


def test_speed_and_yaw_rate_setpoints_limited() -> None:
    d = engaged()
    cmd = d.tick(
        request=dataclasses.replace(REQ, speed_setpoint_mps=99.0, yaw_rate_setpoint_radps=5.0)
    )
    assert cmd.speed_setpoint_mps == VEH.max_speed_mps
    assert cmd.yaw_rate_setpoint_radps == pytest.approx(CFG.max_lat_accel_mps2 / 10.0)


def test_steering_angle_limit_at_low_speed() -> None:
    d = engaged(speed_mps=0.5)
    cmd = d.run(400, speed_mps=0.5, request=dataclasses.replace(REQ, steer_wheel_angle_rad=50.0))
    assert cmd.steer_wheel_angle_cmd_rad == CFG.max_steer_wheel_angle_rad
    cmd = d.run(800, speed_mps=0.5, request=dataclasses.replace(REQ, steer_wheel_angle_rad=-50.0))
    assert cmd.steer_wheel_angle_cmd_rad == -CFG.max_steer_wheel_angle_rad


def test_lateral_acceleration_limit_at_speed() -> None:
    v = 20.0
    d = engaged(speed_mps=v)
    cmd = d.run(400, speed_mps=v, request=dataclasses.replace(REQ, steer_wheel_angle_rad=5.0))
    road_wheel = cmd.steer_wheel_angle_cmd_rad / VEH.steering_ratio
    lat_accel = v * v * math.tan(road_wheel) / VEH.wheelbase_m
    assert lat_accel == pytest.approx(CFG.max_lat_accel_mps2)


@pytest.mark.parametrize("speed_mps", [0.0, 5.0, 10.0, 25.0])
def test_steering_rate_limit_depends_on_speed(speed_mps: float) -> None:
    d = engaged(speed_mps=speed_mps)
    cmd = d.tick(speed_mps=speed_mps, request=dataclasses.replace(REQ, steer_wheel_angle_rad=1.0))
    rate = float(np.interp(speed_mps, CFG.steer_rate_speeds_mps, CFG.steer_rate_limits_radps))
    assert cmd.steer_wheel_rate_limit_radps == pytest.approx(rate)
    expected = min(rate * PERIOD_NS / 1e9, d.gate.steer_angle_limit_rad(speed_mps))
    assert cmd.steer_wheel_angle_cmd_rad == pytest.approx(expected)


def test_engaged_steering_starts_from_the_measured_angle() -> None:
    d = Drive()
    d.tick(steer_wheel_angle_rad=0.5)
    cmd = d.tick(engage_button=True, steer_wheel_angle_rad=0.5)
    step = d.gate.steer_rate_limit_radps(10.0) * PERIOD_NS / 1e9
    assert cmd.steer_wheel_angle_cmd_rad == pytest.approx(0.5 - step)


def test_stalled_loop_does_not_buy_a_large_step() -> None:
    d = engaged()
    d.now += 1_000_000_000  # one second without a tick (inputs stay fresh: stamped at now)
    cmd = d.tick(request=dataclasses.replace(REQ, steer_wheel_angle_rad=5.0))
    max_step = d.gate.steer_rate_limit_radps(10.0) * 2 * PERIOD_NS / 1e9
    assert abs(cmd.steer_wheel_angle_cmd_rad) <= max_step + 1e-12


# ---------------------------------------------------------------- faults and controlled stop
@pytest.mark.parametrize(
    ("kw", "fault"),
    [
        ({"request": dataclasses.replace(REQ, throttle_pct=math.nan)}, "nonfinite_request"),
        (
            {"request": dataclasses.replace(REQ, steer_wheel_angle_rad=math.inf)},
            "nonfinite_request",
        ),
        ({"request": dataclasses.replace(REQ, accel_setpoint_mps2=-math.inf)}, "nonfinite_request"),
        ({"request": None}, "no_request"),
        ({"speed_mps": math.nan}, "nonfinite_input"),
        ({"steer_wheel_angle_rad": math.inf}, "nonfinite_input"),
        ({"dbw_fault_code": 3}, "dbw_fault"),
        ({"dbw_cmd_timeout": True}, "dbw_cmd_timeout"),
        ({"foreign_sender": "THROTTLE_CMD (0x100#...) from another sender"}, "command_id_seen"),
    ],
)
def test_fault_starts_a_controlled_stop(kw: dict[str, Any], fault: str) -> None:
    d = engaged()
    d.run(10)
    cmd = d.tick(**kw)
    assert d.gate.state is SystemState.STOPPING
    assert fault in d.gate.faults
    assert all(
        math.isfinite(v)
        for v in (
            cmd.throttle_pct,
            cmd.brake_pct,
            cmd.steer_wheel_angle_cmd_rad,
            cmd.accel_setpoint_mps2,
        )
    )
    assert cmd.throttle_pct == 0.0 and cmd.brake_enable


def test_dbw_not_enabled_after_engage_is_a_fault() -> None:
    d = Drive()
    d.engage(dbw_enabled=False)
    d.run(int(CFG.dbw_enable_timeout_s * 50) - 2, dbw_enabled=False)
    assert d.gate.state is SystemState.ENGAGED
    d.run(3, dbw_enabled=False)
    assert "dbw_not_enabled" in d.gate.faults
    assert d.gate.state is SystemState.STOPPING


def test_watchdog_stop_ramps_brake_holds_steering_then_disengages() -> None:
    d = Drive()
    d.engage(steer_wheel_angle_rad=0.2, request=dataclasses.replace(REQ, steer_wheel_angle_rad=0.2))
    d.run(10, request=dataclasses.replace(REQ, steer_wheel_angle_rad=0.2))
    held = 0.2
    imu_stale = lambda now: {**dict.fromkeys(INPUTS, now), "imu": T0}  # noqa: E731
    step = CFG.stop_brake_rate_pct_per_s * PERIOD_NS / 1e9
    target = brake_map(10.0, CFG.stop_decel_mps2)
    speed = 10.0
    brakes = []
    while d.gate.state is not SystemState.FAULT:
        cmd = d.tick(
            input_stamps_ns=imu_stale(d.now + PERIOD_NS),
            speed_mps=speed,
            request=dataclasses.replace(REQ, steer_wheel_angle_rad=-1.0),
        )
        if d.gate.state is SystemState.STOPPING:
            assert cmd.steer_wheel_angle_cmd_rad == pytest.approx(held)
            assert cmd.throttle_pct == 0.0 and cmd.brake_enable and cmd.steer_enable
            brakes.append(cmd.brake_pct)
            speed = max(0.0, speed - CFG.stop_decel_mps2 * PERIOD_NS / 1e9)
        assert d.now < T0 + 10_000_000_000
    assert np.all(np.diff(brakes) <= step + 1e-9)
    assert max(brakes) == pytest.approx(target)
    assert brakes[0] == pytest.approx(step)
    assert_neutral(cmd)
    assert "input_stale:imu" in d.gate.faults
    reasons = [e.reason for e in d.events if e.kind == "transition"]
    assert reasons[-2:] == ["input_stale:imu", "stop_complete"]


def test_stop_without_speed_ends_at_its_deadline() -> None:
    d = engaged()
    stale = {**dict.fromkeys(INPUTS, 0), "wheel_speeds": T0}
    n = 0
    while d.gate.state is not SystemState.FAULT:
        stale = {**dict.fromkeys(INPUTS, d.now + PERIOD_NS), "wheel_speeds": T0}
        d.tick(input_stamps_ns=stale, speed_mps=10.0)
        n += 1
        assert n < 1000
    expected_s = 1.5 * 10.0 / CFG.stop_decel_mps2 + CFG.standstill_hold_s + 1.0
    assert n * PERIOD_NS / 1e9 == pytest.approx(expected_s, abs=0.1)


def test_a_kit_fault_is_named_by_the_dbcs_value_table() -> None:
    from can_dbc.codec import Codec
    from can_dbc.mapping import default_mapping

    names = default_mapping().bind(Codec.default()).value_labels("dbw_fault_code")
    assert names[5] == "COMMAND_INTEGRITY" and names[0] == "NONE"
    d = engaged()
    d.tick(dbw_fault_code=5, dbw_fault_name=names[5])
    (fault,) = [e for e in d.events if e.kind == "fault" and e.reason == "dbw_fault"]
    assert fault.detail == "code 5 (COMMAND_INTEGRITY)"


def test_brake_override_during_a_stop_disengages() -> None:
    d = engaged()
    d.tick(dbw_fault_code=1)
    assert d.gate.state is SystemState.STOPPING
    cmd = d.tick(brake_pressed=True)
    assert d.gate.state is SystemState.FAULT
    assert_neutral(cmd)


# ---------------------------------------------------------------- planner fallback
def test_late_plan_falls_back_then_recovers() -> None:
    d = engaged()
    stamp = d.now
    late_ticks = int(CFG.plan_timeout_s * 50) + 1
    cmd = d.run(late_ticks, plan_stamp_ns=stamp)
    assert d.gate.state is SystemState.FALLBACK
    assert cmd.enable_request and cmd.throttle_enable  # still following the (shifted) plan
    d.tick()
    assert d.gate.state is SystemState.ENGAGED
    assert [e.reason for e in d.events if e.kind == "transition"][-2:] == [
        "plan_late_or_failed",
        "plan_recovered",
    ]


def test_planner_failure_falls_back() -> None:
    d = engaged()
    d.tick(planner_ok=False)
    assert d.gate.state is SystemState.FALLBACK


def test_fallback_is_bounded_by_the_horizon_then_stops() -> None:
    d = engaged()
    d.tick(planner_ok=False)
    assert d.gate.state is SystemState.FALLBACK
    while d.gate.state is SystemState.FALLBACK:
        d.tick(planner_ok=False)
    assert d.gate.state is SystemState.STOPPING
    assert "planner_timeout" in d.gate.faults
    entered = next(e.stamp_ns for e in d.events if e.state_to == "FALLBACK")
    stopped = next(e.stamp_ns for e in d.events if e.state_to == "STOPPING")
    assert (stopped - entered) / 1e9 == pytest.approx(CFG.fallback_horizon_s)


# ---------------------------------------------------------------- events and interface
def test_every_transition_is_logged_with_its_reason(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO, logger="drive.safety")
    d = engaged()
    d.tick(brake_pressed=True)
    text = caplog.text
    assert "DISENGAGED -> ENGAGED: engage_request" in text
    assert "ENGAGED -> DISENGAGED: brake_override" in text


def test_commands_are_named_as_the_contract_command_quantities() -> None:
    cmd = Drive().tick()
    assert set(cmd.as_quantities()) == {
        "throttle_pct", "throttle_enable", "brake_pct", "brake_enable",
        "steer_wheel_angle_cmd_rad", "steer_wheel_rate_limit_radps", "steer_enable",
        "enable_request", "system_state", "speed_setpoint_mps", "accel_setpoint_mps2",
        "yaw_rate_setpoint_radps",
    }  # fmt: skip


def test_bad_command_period_is_rejected() -> None:
    with pytest.raises(ValueError, match="command_period_s"):
        SafetyGate(CFG, VEH, command_period_s=0.0, brake_pct_for_decel=brake_map)


def test_planner_timeout_stays_latched_until_plans_are_fresh_again() -> None:
    d = engaged()
    while "planner_timeout" not in d.gate.faults:
        d.tick(planner_ok=False)
    d.run(500, planner_ok=False, speed_mps=0.0)  # stopped, planner still failing
    assert d.gate.state is SystemState.FAULT and "planner_timeout" in d.gate.faults
    d.run(int(CFG.fault_clear_s * 50) + 1, speed_mps=0.0)  # fresh plans again
    assert d.gate.state is SystemState.DISENGAGED and not d.gate.faults


# ------------------------------------------- re-engaging after an override (latched kit flags)
@pytest.mark.parametrize("flag", ["override_brake", "override_steer", "override_throttle"])
def test_a_kit_override_flag_latched_from_before_does_not_block_a_new_engagement(
    flag: str,
) -> None:
    # A PACMod-like kit keeps its override flag until it is enabled again, and it enables only
    # when amdrive asks: refusing to engage on that flag locked the car out for ever after a
    # driver override (found by the fault campaign).
    d = Drive()
    d.engage()
    d.run(10)
    d.tick(**{flag: True, "dbw_enabled": False, "brake_pressed": flag == "override_brake"})
    assert d.gate.state is SystemState.DISENGAGED
    d.run(60, **{flag: True, "dbw_enabled": False})  # driver let go; the kit still shows it
    d.tick(**{flag: True, "dbw_enabled": False, "engage_button": False})
    cmd = d.tick(**{flag: True, "dbw_enabled": False, "engage_button": True})
    assert d.gate.state is SystemState.ENGAGED, d.events[-3:]
    # until the kit is enabled the stale flag keeps us engaged (a throttle flag keeps the
    # throttle off, as any throttle override does); then it clears and all is normal
    cmd = d.run(3, **{flag: True, "dbw_enabled": False})
    assert d.gate.state is SystemState.ENGAGED
    assert cmd.throttle_enable is (flag != "override_throttle")
    cmd = d.run(3)
    assert d.gate.state is SystemState.ENGAGED and cmd.throttle_enable
    assert not d.gate.faults


@pytest.mark.parametrize(
    ("flag", "reason"), [("override_brake", "brake_override"), ("override_steer", "steer_override")]
)
def test_a_kit_override_flag_raised_after_the_kit_engaged_disengages(
    flag: str, reason: str
) -> None:
    d = Drive()
    d.run(3, **{flag: True, "dbw_enabled": False})  # stale from a previous drive
    d.engage(**{flag: True, "dbw_enabled": False})
    d.run(3)  # the kit enabled and cleared its flags
    d.tick(**{flag: True})
    assert d.gate.state is SystemState.DISENGAGED
    assert d.events[-1].reason == reason


def test_the_drivers_own_pedal_still_refuses_an_engagement_with_stale_flags() -> None:
    d = Drive()
    d.run(3, override_brake=True, dbw_enabled=False, brake_pressed=True)
    d.tick(override_brake=True, dbw_enabled=False, brake_pressed=True, engage_button=False)
    d.tick(override_brake=True, dbw_enabled=False, brake_pressed=True, engage_button=True)
    assert d.gate.state is not SystemState.ENGAGED
    assert d.events[-1].kind == "engage_refused" and "brake pressed" in d.events[-1].reason


def test_a_kit_that_never_enables_after_engaging_is_still_a_fault() -> None:
    d = Drive()
    d.run(3, override_steer=True, dbw_enabled=False)
    d.engage(override_steer=True, dbw_enabled=False)
    d.run(int(CFG.dbw_enable_timeout_s / (PERIOD_NS / 1e9)) + 5, override_steer=True,
          dbw_enabled=False)  # fmt: skip
    assert "dbw_not_enabled" in d.gate.faults


# ---------------------------------------------------------------- perception
def _with_obstacles(now_ns: int, seen_ns: int | None) -> dict[str, int | None]:
    stamps: dict[str, int | None] = dict.fromkeys(INPUTS, now_ns)
    if seen_ns is not None:
        stamps["obstacles"] = seen_ns
    return stamps


def test_obstacles_gone_stale_start_the_controlled_stop_at_once_without_fallback() -> None:
    # found by the fault campaign: a lead braking during a 3 s perception outage was hit while
    # the gate followed the last plan for the 1 s fallback horizon before stopping
    d = engaged()
    seen = d.now
    limit_ns = int(CFG.perception_timeout_s * 1e9)  # type: ignore[operator]
    while d.now + PERIOD_NS - seen <= limit_ns:
        d.tick(input_stamps_ns=_with_obstacles(d.now + PERIOD_NS, seen))
        assert d.gate.state is SystemState.ENGAGED  # plans still fresh: nothing else is wrong
    cmd = d.tick(input_stamps_ns=_with_obstacles(d.now + PERIOD_NS, seen))
    assert d.gate.state is SystemState.STOPPING
    assert "input_stale:obstacles" in d.gate.faults
    assert d.gate.counters.fallbacks == 0
    assert cmd.throttle_pct == 0.0 and cmd.brake_enable


def test_obstacles_never_received_or_the_check_off_do_not_stop() -> None:
    d = engaged()
    d.run(100)  # no perception on a clear test track: plans are still followed
    assert d.gate.state is SystemState.ENGAGED
    off = Drive(CFG.model_copy(update={"perception_timeout_s": None}))
    off.engage()
    seen = off.now
    for _ in range(100):
        off.tick(input_stamps_ns=_with_obstacles(off.now + PERIOD_NS, seen))
    assert off.gate.state is SystemState.ENGAGED
    assert not off.gate.faults


def test_another_sender_of_our_frames_refuses_every_engagement_until_a_restart() -> None:
    # the gate's part: while the condition lasts the fault never clears (the core keeps it for
    # the process's life: tests/drive/test_foreign_sender.py refuses a press without new frames)
    other = "THROTTLE_CMD (0x100#0000000000000000) from another sender"
    d = Drive()
    d.tick(foreign_sender=other)
    assert d.gate.state is SystemState.FAULT and "command_id_seen" in d.gate.faults
    clear_ticks = round(CFG.fault_clear_s * 1e9 / PERIOD_NS) + 5
    d.run(clear_ticks, foreign_sender=other)
    d.tick(engage_button=True, foreign_sender=other)
    assert d.gate.state is SystemState.FAULT
    refused = [e for e in d.events if e.kind == "engage_refused"]
    assert refused and "command_id_seen" in refused[-1].reason
    faults = [e for e in d.events if e.kind == "fault" and e.reason == "command_id_seen"]
    assert len(faults) == 1 and faults[0].detail == other  # latched once, with the frame
