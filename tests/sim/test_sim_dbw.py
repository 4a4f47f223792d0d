"""The DBW kit: enable handshake, overrides, command timeout, faults; and a property test of
its invariants over arbitrary input sequences."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drive.sim.dbw import DbwKit, DbwMode, DbwParams, FaultCode
from drive.sim.errors import SimConfigError, SimError
from drive.sim.plant import VehiclePlant
from drive.sim.sensors import DriverInputs

MS = 1_000_000
IDLE = DriverInputs()
PRESS = DriverInputs(engage_button=True)


def send(
    kit: DbwKit,
    now_ns: int,
    *,
    throttle: float = 20.0,
    brake: float = 0.0,
    steer: float = 0.1,
    enable: bool = True,
    valid: bool = True,
    skip: tuple[str, ...] = (),
) -> None:
    frames: dict[str, dict[str, float | bool]] = {
        "THROTTLE_CMD": {"throttle_pct": throttle, "throttle_enable": enable},
        "BRAKE_CMD": {"brake_pct": brake, "brake_enable": enable},
        "STEERING_CMD": {
            "steer_wheel_angle_cmd_rad": steer,
            "steer_wheel_rate_limit_radps": 2.0,
            "steer_enable": enable,
        },
        "AMD_HEARTBEAT": {"enable_request": enable, "system_state": 1},
    }
    for name, signals in frames.items():
        if name not in skip:
            kit.receive(name, signals, valid=valid, now_ns=now_ns)


def engaged_kit() -> tuple[DbwKit, int]:
    kit = DbwKit()
    send(kit, 0)
    out = kit.update(0, PRESS, 10.0)
    assert out.mode is DbwMode.ENABLED
    return kit, 0


def test_request_alone_does_not_engage() -> None:
    kit = DbwKit()
    for k in range(50):
        send(kit, k * 20 * MS)
        out = kit.update(k * 20 * MS, IDLE, 10.0)
        assert not out.status.dbw_enabled
        # Disengaged: the driver's pedals reach the actuators, amdrive's do not.
        assert out.command.throttle_pct == 0.0


def test_button_then_request_within_window_engages() -> None:
    kit = DbwKit()
    kit.update(0, PRESS, 0.0)  # pressed before amdrive asks
    kit.update(20 * MS, IDLE, 0.0)
    send(kit, 1500 * MS)
    out = kit.update(1500 * MS, IDLE, 0.0)
    assert out.status.dbw_enabled and out.mode is DbwMode.ENABLED
    assert out.command.throttle_pct == 20.0
    assert out.command.steer_wheel_angle_cmd_rad == 0.1
    assert out.command.steer_wheel_rate_limit_radps == 2.0
    assert kit.transitions[-1].reason == "engaged"


def test_button_press_expires() -> None:
    kit = DbwKit()
    kit.update(0, PRESS, 0.0)
    kit.update(20 * MS, IDLE, 0.0)
    send(kit, 2100 * MS)
    assert not kit.update(2100 * MS, IDLE, 0.0).status.dbw_enabled


def test_held_button_is_one_press() -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS)
    kit.update(20 * MS, DriverInputs(engage_button=True, cancel_button=True), 10.0)
    assert kit.mode is DbwMode.DISABLED
    send(kit, 40 * MS)
    # Still holding the same press: no re-engagement without releasing and pressing again.
    assert kit.update(40 * MS, PRESS, 10.0).mode is DbwMode.DISABLED
    kit.update(60 * MS, IDLE, 10.0)
    send(kit, 80 * MS)
    assert kit.update(80 * MS, PRESS, 10.0).mode is DbwMode.ENABLED


def test_press_while_enabled_does_not_re_engage_after_an_override() -> None:
    kit, _ = engaged_kit()
    kit.update(10 * MS, IDLE, 10.0)
    send(kit, 20 * MS)
    assert kit.update(20 * MS, PRESS, 10.0).mode is DbwMode.ENABLED  # pressed again, engaged
    send(kit, 40 * MS)
    kit.update(40 * MS, IDLE, 10.0)
    send(kit, 60 * MS)
    assert kit.update(60 * MS, DriverInputs(brake_pedal_pct=30.0), 10.0).mode is DbwMode.DISABLED
    for t in (80, 100, 120):
        send(kit, t * MS)
        assert kit.update(t * MS, IDLE, 10.0).mode is DbwMode.DISABLED


def test_press_while_braking_does_not_count() -> None:
    kit = DbwKit()
    send(kit, 0)
    assert (
        kit.update(0, DriverInputs(brake_pedal_pct=30.0, engage_button=True), 0.0).mode
        is DbwMode.DISABLED
    )
    send(kit, 20 * MS)
    assert kit.update(20 * MS, IDLE, 0.0).mode is DbwMode.DISABLED  # pedal released: still off
    send(kit, 40 * MS)
    assert kit.update(40 * MS, PRESS, 0.0).mode is DbwMode.ENABLED


def test_enable_bits_off_give_neutral_commands() -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS, throttle=50.0, brake=30.0, steer=0.5, enable=False)
    out = kit.update(20 * MS, IDLE, 10.0)
    # enable_request false in the heartbeat too: the kit disengages, holding the wheel.
    assert out.mode is DbwMode.DISABLED
    assert out.command.throttle_pct == 0.0 and out.command.brake_pct == 0.0
    assert out.command.steer_wheel_angle_cmd_rad == 0.1


def test_per_system_enable_bit() -> None:
    kit, _ = engaged_kit()
    for name, signals in (
        ("THROTTLE_CMD", {"throttle_pct": 50.0, "throttle_enable": 0}),
        (
            "STEERING_CMD",
            {
                "steer_wheel_angle_cmd_rad": 0.7,
                "steer_wheel_rate_limit_radps": 1.0,
                "steer_enable": 0,
            },
        ),
    ):
        kit.receive(name, signals, valid=True, now_ns=20 * MS)
    out = kit.update(20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.ENABLED
    assert out.command.throttle_pct == 0.0
    assert out.command.steer_wheel_angle_cmd_rad == 0.1  # held


@pytest.mark.parametrize("missing", ["THROTTLE_CMD", "BRAKE_CMD", "STEERING_CMD", "AMD_HEARTBEAT"])
def test_command_timeout_disengages_and_brakes(missing: str) -> None:
    kit, _ = engaged_kit()
    t = 0
    while t < 200 * MS:  # 10 frames sent every 20 ms, the last at 180 ms
        t += 20 * MS
        send(kit, t - 20 * MS, skip=(missing,) if t > 20 * MS else ())
        out = kit.update(t, IDLE, 10.0)
    assert t == 200 * MS and out.status.dbw_enabled  # exactly 200 ms since the last: still fresh
    send(kit, 210 * MS, skip=(missing,))
    out = kit.update(210 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.STOPPING
    assert not out.status.dbw_enabled
    assert out.status.dbw_cmd_timeout
    assert out.command.throttle_pct == 0.0
    assert missing in kit.transitions[-1].reason


def test_command_timeout_brakes_the_car_to_a_stop_and_holds_it() -> None:
    kit, _ = engaged_kit()
    plant = VehiclePlant(speed_mps=15.0, initial_throttle_pct=10.0)
    brakes = []
    for k in range(1, 1000):  # the daemon dies at t = 0: no frame after the first
        now = k * 10 * MS
        out = kit.update(now, IDLE, plant.state.speed_mps)
        s = plant.step(out.command, 0.01)
        brakes.append(out.command.brake_pct)
    assert kit.mode is DbwMode.STOPPING
    assert s.speed_mps == 0.0
    # The brake ramps at 100 %/s to 40 % and stays there at standstill.
    # brakes[i] is at (i + 1) * 10 ms: the timeout trips at 210 ms (> 200 ms after t = 0).
    assert brakes[19] == 0.0 and kit.transitions[1].now_ns == 210 * MS
    assert brakes[40] == pytest.approx(20.0)
    assert brakes[-1] == 40.0
    assert max(brakes) == 40.0
    # A stale command frame arriving later is not enough to take over: a new handshake is.
    send(kit, 10_000 * MS)
    assert kit.update(10_000 * MS, IDLE, 0.0).mode is DbwMode.STOPPING
    assert kit.update(10_010 * MS, PRESS, 0.0).mode is DbwMode.ENABLED


def test_driver_takes_over_from_stopping() -> None:
    kit, _ = engaged_kit()
    kit.update(300 * MS, IDLE, 10.0)
    assert kit.mode is DbwMode.STOPPING
    out = kit.update(320 * MS, DriverInputs(accel_pedal_pct=30.0), 10.0)
    assert out.mode is DbwMode.DISABLED and out.command.throttle_pct == 30.0


def test_invalid_frames_do_not_refresh_and_latch_a_fault() -> None:
    kit, _ = engaged_kit()
    for k in range(1, 4):
        send(kit, k * 20 * MS, valid=False)
        assert kit.update(k * 20 * MS, IDLE, 10.0).mode is DbwMode.ENABLED
    send(kit, 80 * MS)  # a good frame resets the consecutive count
    for k in range(5, 9):
        send(kit, k * 20 * MS, valid=False)
    assert kit.fault is FaultCode.NONE
    out = kit.update(9 * 20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.ENABLED
    send(kit, 200 * MS, valid=False)
    assert kit.fault is FaultCode.COMMAND_INTEGRITY
    out = kit.update(200 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.STOPPING
    assert out.status.dbw_fault_code == 5  # the DBC's COMMAND_INTEGRITY
    assert kit.invalid_frames["THROTTLE_CMD"] == 8


def test_invalid_frames_alone_time_out() -> None:
    kit, _ = engaged_kit()
    params = DbwParams(invalid_frames_to_fault=100)
    kit.params = params
    for k in range(1, 12):
        send(kit, k * 20 * MS, valid=False)
        out = kit.update(k * 20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.STOPPING and out.status.dbw_cmd_timeout
    assert out.status.dbw_fault_code == 0


@pytest.mark.parametrize("bad", [math.nan, -1.0, 100.5, math.inf])
def test_out_of_range_command_is_a_fault(bad: float) -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS, throttle=bad)
    assert kit.fault is FaultCode.COMMAND_INTEGRITY
    out = kit.update(20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.STOPPING
    assert out.command.throttle_pct == 0.0
    # A fault blocks engagement until cleared by CANCEL at standstill.
    send(kit, 40 * MS)
    assert kit.update(40 * MS, PRESS, 0.0).mode is DbwMode.STOPPING
    kit.update(60 * MS, DriverInputs(cancel_button=True), 5.0)
    assert kit.fault is FaultCode.COMMAND_INTEGRITY  # not at standstill
    kit.update(80 * MS, IDLE, 0.0)
    kit.update(100 * MS, DriverInputs(cancel_button=True), 0.0)
    assert kit.fault is FaultCode.NONE
    send(kit, 120 * MS)
    assert kit.update(120 * MS, PRESS, 0.0).mode is DbwMode.ENABLED


@pytest.mark.parametrize(
    ("driver", "flag"),
    [
        (DriverInputs(brake_pedal_pct=10.0), "override_brake"),
        (DriverInputs(accel_pedal_pct=10.0), "override_throttle"),
    ],
)
def test_pedal_override_disengages(driver: DriverInputs, flag: str) -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS)
    out = kit.update(20 * MS, driver, 10.0)
    assert out.mode is DbwMode.DISABLED
    flags = {k: v for k, v in out.status.as_signals().items() if k.startswith("override_")}
    assert flags == {k: k == flag for k in flags}
    assert out.command.throttle_pct == driver.accel_pedal_pct
    assert out.command.brake_pct == driver.brake_pedal_pct
    # The flag stays readable after the pedal is released, and clears on re-engagement.
    send(kit, 40 * MS)
    assert kit.update(40 * MS, IDLE, 10.0).status.as_signals()[flag]
    send(kit, 60 * MS)
    assert not kit.update(60 * MS, PRESS, 10.0).status.as_signals()[flag]


def test_pedal_below_threshold_is_no_override() -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS)
    out = kit.update(20 * MS, DriverInputs(brake_pedal_pct=4.0, accel_pedal_pct=4.0), 10.0)
    assert out.mode is DbwMode.ENABLED and out.command.throttle_pct == 20.0


def test_steering_torque_override_needs_to_last() -> None:
    kit, _ = engaged_kit()
    torque = DriverInputs(steer_torque_nm=-4.0)
    for t in (10, 20, 30, 40, 50):  # 40 ms above threshold: a bump, not an override
        send(kit, t * MS)
        assert kit.update(t * MS, torque, 10.0).mode is DbwMode.ENABLED
    send(kit, 60 * MS)
    assert kit.update(60 * MS, IDLE, 10.0).mode is DbwMode.ENABLED
    for t in (70, 80, 90, 100, 110):
        send(kit, t * MS)
        out = kit.update(t * MS, torque, 10.0)
    assert t == 110 and out.mode is DbwMode.ENABLED  # 40 ms
    send(kit, 120 * MS)
    out = kit.update(120 * MS, torque, 10.0)  # 50 ms
    assert out.mode is DbwMode.DISABLED and out.status.override_steer
    # Override input still active: engagement is refused.
    send(kit, 140 * MS)
    kit.update(140 * MS, IDLE, 10.0)
    assert (
        kit.update(160 * MS, DriverInputs(steer_torque_nm=5.0, engage_button=True), 10.0).mode
        is DbwMode.DISABLED
    )


@pytest.mark.parametrize("code", [FaultCode.BRAKE, FaultCode.STEER, FaultCode.SENSOR])
def test_injected_fault_brakes_to_stop(code: FaultCode) -> None:
    kit, _ = engaged_kit()
    kit.inject_fault(code)
    send(kit, 20 * MS)
    out = kit.update(20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.STOPPING and out.status.dbw_fault_code == int(code)
    assert not out.status.dbw_cmd_timeout


def test_cancel_and_withdrawn_request_disengage() -> None:
    kit, _ = engaged_kit()
    send(kit, 20 * MS)
    assert kit.update(20 * MS, DriverInputs(cancel_button=True), 10.0).mode is DbwMode.DISABLED
    kit, _ = engaged_kit()
    kit.receive(
        "AMD_HEARTBEAT", {"enable_request": 0, "system_state": 0}, valid=True, now_ns=20 * MS
    )
    out = kit.update(20 * MS, IDLE, 10.0)
    assert out.mode is DbwMode.DISABLED
    assert kit.transitions[-1].reason == "enable request withdrawn"


def test_bad_calls_are_errors() -> None:
    kit = DbwKit()
    with pytest.raises(SimConfigError):
        kit.receive("GEAR_CMD", {}, valid=True, now_ns=0)
    with pytest.raises(SimConfigError, match="brake_enable"):
        kit.receive("BRAKE_CMD", {"brake_pct": 1.0}, valid=True, now_ns=0)
    kit.update(10 * MS, IDLE, 0.0)
    with pytest.raises(SimError, match="backwards"):
        kit.update(5 * MS, IDLE, 0.0)


ALL_FRAMES = ("THROTTLE_CMD", "BRAKE_CMD", "STEERING_CMD", "AMD_HEARTBEAT")
# One step of the property test: (gap ms, frames sent, driver action, fault injected). The
# weights make engagement common (all four frames valid, a press now and then) so that the
# enabled branch of the property is exercised, not only the disengaged one.
_step = st.tuples(
    st.integers(1, 120),
    st.sampled_from(["all", "all", "all", "all", "all", "invalid", "some", "none"]),
    st.sets(st.sampled_from(ALL_FRAMES), min_size=1, max_size=3),
    st.sampled_from(
        ["keep"] * 8 + ["press", "press", "idle", "idle", "brake", "accel", "torque", "cancel"]
    ),
    st.sampled_from([False] * 30 + [True]),
)


@settings(max_examples=150, derandomize=True, deadline=None)
@given(
    steps=st.lists(_step, min_size=5, max_size=80),
    request=st.sampled_from([True, True, True, False]),
)
def test_enabled_only_when_handshake_fresh_and_no_override(
    steps: list[tuple[int, str, set[str], str, bool]], request: bool
) -> None:
    drivers = {
        "idle": IDLE,
        "press": PRESS,
        "brake": DriverInputs(brake_pedal_pct=20.0),
        "accel": DriverInputs(accel_pedal_pct=20.0),
        "torque": DriverInputs(steer_torque_nm=6.0),
        "cancel": DriverInputs(cancel_button=True),
    }
    kit = DbwKit()
    now = 0
    driver = IDLE
    last_valid: dict[str, int] = {}
    last_press_ns: int | None = None
    press_used = True
    prev_press = False
    last_disengage_ns: int | None = None
    for gap_ms, frames, subset, action, fault in steps:
        now += gap_ms * MS
        if frames != "none":
            skip = tuple(subset) if frames == "some" else ()
            valid = frames != "invalid"
            send(kit, now, throttle=33.0, valid=valid, skip=skip, enable=request)
            for name in ALL_FRAMES:
                if valid and name not in skip:
                    last_valid[name] = now
        if action != "keep":
            driver = drivers[action]
        if fault:
            kit.inject_fault(FaultCode.STEER)
        was_enabled = kit.mode is DbwMode.ENABLED
        if driver.engage_button and not prev_press and not was_enabled:
            last_press_ns, press_used = now, False  # a press while engaged does not count
        prev_press = driver.engage_button
        out = kit.update(now, driver, 5.0)
        if was_enabled and not out.status.dbw_enabled:
            last_disengage_ns = now
        if out.status.dbw_enabled:
            assert request
            assert len(last_valid) == 4 and all(now - t <= 200 * MS for t in last_valid.values())
            assert out.status.dbw_fault_code == 0
            assert driver.brake_pedal_pct <= 5.0 and driver.accel_pedal_pct <= 5.0
            assert out.command.throttle_pct == 33.0
            if not was_enabled:  # a fresh engagement consumes a press from the last 2 s
                assert last_press_ns is not None and not press_used
                assert now - last_press_ns <= 2000 * MS
                assert last_disengage_ns is None or last_press_ns > last_disengage_ns
                press_used = True
        elif out.mode is DbwMode.STOPPING:
            assert out.command.throttle_pct == 0.0 and out.command.brake_pct >= 0.0
        else:  # disengaged: only the driver's pedals reach the actuators, never amdrive's
            assert out.command.throttle_pct == driver.accel_pedal_pct
            assert out.command.brake_pct == driver.brake_pedal_pct


def _brake(kit: DbwKit, now_ns: int, pct: float, *, broke: bool) -> None:
    signals = {"brake_pct": pct, "brake_enable": True}
    kit.receive("BRAKE_CMD", {} if broke else signals, valid=not broke, now_ns=now_ns,
                counter_break=broke)  # fmt: skip


def test_two_breaks_of_the_counter_sequence_are_lost_frames_three_a_second_sender() -> None:
    kit, _ = engaged_kit()
    window = kit.params.counter_window_frames
    # two frames lost close together: the sequence breaks twice, no fault
    for k, broke in enumerate([True, False, True] + [False] * window):
        _brake(kit, (k + 1) * 20 * MS, 10.0, broke=broke)
    assert kit.fault is FaultCode.NONE
    assert kit._frames["BRAKE_CMD"].signals["brake_pct"] == pytest.approx(10.0)  # taken again
    # an interleaved second sender breaks it at every other frame at least
    for k, broke in enumerate([True, False, True, False, True]):
        _brake(kit, (window + 5 + k) * 20 * MS, 80.0, broke=broke)
    assert kit.fault is FaultCode.COMMAND_INTEGRITY
    assert "second sender" in kit.fault_detail
    # the other sender's in-sequence frames among the breaks were held, never taken
    assert kit._frames["BRAKE_CMD"].signals["brake_pct"] == pytest.approx(10.0)


def test_a_fault_threshold_beyond_its_window_is_refused() -> None:
    with pytest.raises(ValueError, match="counter_breaks_to_fault"):
        DbwParams(counter_window_frames=4, counter_breaks_to_fault=5)
