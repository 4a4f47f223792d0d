"""Quantity mapping: the default DBC, and a second, differently laid-out vehicle DBC."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from can_dbc.codec import Codec
from can_dbc.errors import EncodeError, MappingError
from can_dbc.mapping import COMMANDS, INPUTS, SYSTEM_STATES, VehicleMapping, default_mapping
from can_dbc.monitor import ReceptionMonitor

DATA = Path(__file__).parent.parent / "data"
MPH = 0.44704
G = 9.80665
DEG = math.pi / 180


def _other() -> tuple[VehicleMapping, Codec]:
    with (DATA / "other_vehicle_mapping.toml").open("rb") as f:
        mapping = VehicleMapping.model_validate(tomllib.load(f))
    return mapping, Codec.from_file(DATA / "other_vehicle.dbc", mapping.integrity)


def _commands(**overrides: float) -> dict[str, float | bool | int]:
    base: dict[str, float | bool | int] = {
        "throttle_pct": 20.0,
        "throttle_enable": True,
        "brake_pct": 0.0,
        "brake_enable": False,
        "steer_wheel_angle_cmd_rad": 0.5,
        "steer_wheel_rate_limit_radps": 2.0,
        "steer_enable": True,
        "enable_request": True,
        "system_state": SYSTEM_STATES["ENGAGED"],
        "speed_setpoint_mps": 12.5,
        "accel_setpoint_mps2": -1.5,
        "yaw_rate_setpoint_radps": 0.1,
    }
    base.update(overrides)
    return base


def test_default_mapping_covers_every_quantity() -> None:
    mapping = default_mapping()
    assert set(mapping.inputs) == set(INPUTS)
    assert set(mapping.commands) == set(COMMANDS)
    bound = mapping.bind(Codec.default())
    assert set(bound.input_messages) == {
        "WHEEL_SPEEDS_FRONT",
        "WHEEL_SPEEDS_REAR",
        "IMU",
        "STEERING_FEEDBACK",
        "DRIVER_INPUT",
        "DBW_STATUS",
    }


def test_input_message_of_a_quantity() -> None:
    mapping, codec = _other()
    bound = mapping.bind(codec)
    assert bound.input_message("wheel_speed_rl_mps") == "WHL_SPD_REAR"
    assert default_mapping().bind(Codec.default()).input_message("brake_pressed") == "DRIVER_INPUT"
    partial = VehicleMapping.model_validate(
        {
            "integrity": mapping.integrity,
            "inputs": {"yaw_rate_radps": mapping.inputs["yaw_rate_radps"]},
        }
    )
    with pytest.raises(MappingError, match="not mapped"):
        partial.bind(codec).input_message("wheel_speed_fl_mps")


def test_default_inputs_in_si() -> None:
    codec = Codec.default()
    bound = default_mapping().bind(codec)
    frame = codec.encode("WHEEL_SPEEDS_FRONT", {"WHEEL_SPEED_FL": 36.0, "WHEEL_SPEED_FR": 72.0})
    si = bound.inputs_from(codec.decode(frame.frame_id, frame.data))
    assert si == pytest.approx({"wheel_speed_fl_mps": 10.0, "wheel_speed_fr_mps": 20.0})
    frame = codec.encode("WHEEL_SPEEDS_REAR", {"WHEEL_SPEED_RL": 0, "WHEEL_SPEED_RR": 90.0})
    si = bound.inputs_from(codec.decode(frame.frame_id, frame.data))
    assert si == pytest.approx({"wheel_speed_rl_mps": 0.0, "wheel_speed_rr_mps": 25.0})
    assert bound.input_message("wheel_speed_rr_mps") == "WHEEL_SPEEDS_REAR"
    frame = codec.encode("STEERING_FEEDBACK", {"STEER_ANGLE": 90.0, "STEER_RATE": -180.0})
    si = bound.inputs_from(codec.decode(frame.frame_id, frame.data))
    assert si == pytest.approx(
        {"steer_wheel_angle_rad": math.pi / 2, "steer_wheel_rate_radps": -math.pi}
    )
    frame = codec.encode(
        "DBW_STATUS",
        {
            "DBW_ENABLED": 1,
            "OVERRIDE_BRAKE": 0,
            "OVERRIDE_THROTTLE": 0,
            "OVERRIDE_STEER": 1,
            "CMD_TIMEOUT": 0,
            "FAULT_CODE": "STEER",
        },
    )
    si = bound.inputs_from(codec.decode(frame.frame_id, frame.data))
    assert si["dbw_enabled"] is True and si["override_steer"] is True
    assert si["override_brake"] is False and si["dbw_fault_code"] == 3


def test_not_available_wheel_speed_is_nan_never_a_speed() -> None:
    codec = Codec.default()
    bound = default_mapping().bind(codec)
    frame = codec.encode("WHEEL_SPEEDS_REAR", {"WHEEL_SPEED_RL": "SNA", "WHEEL_SPEED_RR": 36.0})
    decoded = codec.decode(frame.frame_id, frame.data)
    si = bound.inputs_from(decoded)
    assert math.isnan(si["wheel_speed_rl_mps"]) and si["wheel_speed_rr_mps"] == pytest.approx(10.0)
    assert bound.unavailable_inputs(decoded) == ("wheel_speed_rl_mps",)
    frame = codec.encode("WHEEL_SPEEDS_FRONT", {"WHEEL_SPEED_FL": 1.0, "WHEEL_SPEED_FR": 2.0})
    assert bound.unavailable_inputs(codec.decode(frame.frame_id, frame.data)) == ()


def test_default_commands_from_si() -> None:
    codec = Codec.default()
    bound = default_mapping().bind(codec)
    frames = bound.encode(_commands())
    assert len(frames) == 5
    decoded = {d.message: d.signals for d in (codec.decode(f.frame_id, f.data) for f in frames)}
    assert decoded["STEERING_CMD"]["STEER_ANGLE_CMD"] == pytest.approx(0.5 / DEG, abs=0.05)
    assert decoded["STEERING_CMD"]["STEER_RATE_LIMIT"] == pytest.approx(2.0 / DEG, abs=0.05)
    assert decoded["AMD_CONTROL_STATUS"]["YAW_RATE_SETPOINT"] == pytest.approx(0.1 / DEG, abs=0.005)
    assert decoded["AMD_HEARTBEAT"] == {"ENABLE_REQUEST": 1, "SYSTEM_STATE": 1}


def test_other_vehicle_inputs_in_si() -> None:
    mapping, codec = _other()
    bound = mapping.bind(codec)
    assert set(mapping.inputs) == set(INPUTS) and set(mapping.commands) == set(COMMANDS)
    cases = [
        ("WHL_SPD_FRONT", {"WHL_FL": 50.0, "WHL_FR": 10.0}, {"wheel_speed_fl_mps": 50 * MPH}),
        ("WHL_SPD_REAR", {"WHL_RL": 1.0, "WHL_RR": 2.0}, {"wheel_speed_rr_mps": 2 * MPH}),
        ("YAW_ACC", {"YAW": 0.3, "LONG_ACC": -0.5, "LAT_ACC": 0.25}, {"accel_lon_mps2": -0.5 * G}),
        (
            "STEER_STATUS",
            {"ANGLE": 1.0, "ANGLE_SPEED": -2.0, "DRV_TORQUE": 1.5},
            {"steer_wheel_angle_rad": -1.0, "steer_wheel_rate_radps": 2.0, "steer_torque_nm": 1.5},
        ),
        (
            "PEDALS",
            {"BRK_POS": 0.25, "THR_POS": 0, "BRAKE_SW": 1, "BTN_SET": 0, "BTN_CANCEL": 1},
            {"brake_pedal_pct": 25.0, "brake_pressed": True, "cancel_button": True},
        ),
        (
            "DBW_RPT",
            {
                "ENABLED": 1,
                "OVR_BRK": 0,
                "OVR_THR": 1,
                "OVR_STR": 0,
                "WDOG_TIMEOUT": 1,
                "FAULT": 200,
            },
            {"override_throttle": True, "dbw_cmd_timeout": True, "dbw_fault_code": 200},
        ),
    ]
    for message, values, expected in cases:
        frame = codec.encode(message, values)
        si = bound.inputs_from(codec.decode(frame.frame_id, frame.data))
        for quantity, value in expected.items():
            assert si[quantity] == pytest.approx(value, abs=1e-3), (message, quantity)


def test_other_vehicle_counter_layout_through_the_monitor() -> None:
    mapping, codec = _other()
    monitor = ReceptionMonitor(codec, mapping.bind(codec).input_messages)
    ms = 1_000_000
    for i in range(3):
        frame = codec.encode("YAW_ACC", {"YAW": 0.1, "LONG_ACC": 0, "LAT_ACC": 0})
        assert frame.data[1] >> 4 == i  # ALIVE in byte 1's high nibble
        assert monitor.update_raw(frame.frame_id, frame.data, now_ns=i * 10 * ms) is not None
    assert monitor.valid("YAW_ACC", 20 * ms)
    repeated = codec.encode_with_counter("YAW_ACC", {"YAW": 0.1, "LONG_ACC": 0, "LAT_ACC": 0}, 2)
    assert monitor.update_raw(repeated.frame_id, repeated.data, now_ns=30 * ms) is None
    assert monitor.errors.bad_counter == 1
    corrupted = bytes([frame.data[0] ^ 0xFF]) + frame.data[1:]  # CRC in byte 0
    assert monitor.update_raw(frame.frame_id, corrupted, now_ns=31 * ms) is None
    assert monitor.errors.bad_checksum == 1
    # PEDALS has neither counter nor checksum: timing and length are still checked.
    pedals = codec.encode(
        "PEDALS", {"BRK_POS": 0, "THR_POS": 0, "BRAKE_SW": 0, "BTN_SET": 0, "BTN_CANCEL": 0}
    )
    assert len(pedals.data) == 6
    monitor.update_raw(pedals.frame_id, pedals.data, now_ns=0)
    monitor.update_raw(pedals.frame_id, pedals.data, now_ns=50 * ms)
    assert monitor.valid("PEDALS", 50 * ms) and not monitor.valid("PEDALS", 301 * ms)


@settings(max_examples=100, derandomize=True, deadline=None)
@given(
    st.fixed_dictionaries(
        {
            "throttle_pct": st.floats(0, 100),
            "brake_pct": st.floats(0, 100),
            "steer_wheel_angle_cmd_rad": st.floats(-15, 15),
            "steer_wheel_rate_limit_radps": st.floats(0, 20),
            "speed_setpoint_mps": st.floats(0, 200 * MPH),
            "system_state": st.sampled_from(sorted(SYSTEM_STATES.values())),
        }
    )
)
def test_other_vehicle_commands_from_si(si: dict[str, float]) -> None:
    mapping, codec = _other()
    bound = mapping.bind(codec)
    commands = _commands(**si)
    throttle, brake = si["throttle_pct"], si["brake_pct"]
    angle, rate = si["steer_wheel_angle_cmd_rad"], si["steer_wheel_rate_limit_radps"]
    speed, state = si["speed_setpoint_mps"], int(si["system_state"])
    decoded = {
        d.message: d.signals
        for d in (codec.decode(f.frame_id, f.data) for f in bound.encode(commands))
    }
    assert set(decoded) == {"LONG_CMD", "STEER_CMD", "AD_STATE"}
    assert decoded["LONG_CMD"]["THR_REQ"] == pytest.approx(throttle / 100, abs=0.6e-4)
    assert decoded["LONG_CMD"]["BRK_REQ"] == pytest.approx(brake / 100, abs=0.6e-4)
    assert decoded["STEER_CMD"]["ANGLE_REQ"] == pytest.approx(-angle, abs=0.6e-3)
    assert decoded["STEER_CMD"]["RATE_LIM"] == pytest.approx(rate, abs=0.6e-3)
    assert decoded["STEER_CMD"]["LKAS_MODE"] == 2
    assert decoded["AD_STATE"]["SPD_TGT"] == pytest.approx(speed / MPH, abs=0.006)
    assert decoded["AD_STATE"]["STATE"] == {0: 1, 1: 3, 2: 4, 3: 5, 4: 7}[state]


def test_partial_command_frame_is_refused() -> None:
    mapping, codec = _other()
    bound = mapping.bind(codec)
    with pytest.raises(EncodeError, match="brake_enable"):
        bound.encode({"throttle_pct": 10.0, "throttle_enable": True, "brake_pct": 0.0})
    with pytest.raises(EncodeError, match="no command mapping"):
        bound.encode({"warp_drive": 1.0})


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"throttle_pct": 100.5}, "throttle_pct"),
        ({"steer_wheel_angle_cmd_rad": 16.0}, "steer_wheel_angle_cmd_rad"),
        ({"speed_setpoint_mps": math.nan}, "not a finite"),
        ({"system_state": 9}, "value_map"),
        ({"steer_enable": 2}, "flag"),
    ],
)
def test_out_of_range_si_commands_raise(overrides: dict[str, float], match: str) -> None:
    mapping, codec = _other()
    with pytest.raises(EncodeError, match=match):
        mapping.bind(codec).encode(_commands(**overrides))


def _edit(section: str, quantity: str, **ref: object) -> VehicleMapping:
    mapping, _ = _other()
    data = mapping.model_dump()
    data[section][quantity] = {**data[section][quantity], **ref}
    return VehicleMapping.model_validate(data)


@pytest.mark.parametrize(
    ("section", "quantity", "ref", "match"),
    [
        ("inputs", "yaw_rate_radps", {"message": "NO_SUCH"}, "no message"),
        ("inputs", "yaw_rate_radps", {"signal": "NO_SUCH"}, "no such payload signal"),
        ("inputs", "yaw_rate_radps", {"signal": "ALIVE"}, "no such payload signal"),
        ("inputs", "steer_wheel_angle_rad", {"unit": "mph"}, "does not measure angle"),
        ("inputs", "steer_wheel_angle_rad", {"unit": "deg"}, "the DBC says 'rad'"),
        ("inputs", "brake_pedal_pct", {"unit": None}, "does not measure percent"),
        ("commands", "steer_enable", {"signal": "LKAS_MODE"}, "set twice"),
    ],
)
def test_mapping_errors_name_the_quantity(
    section: str, quantity: str, ref: dict[str, object], match: str
) -> None:
    _, codec = _other()
    with pytest.raises(MappingError, match=match) as exc:
        _edit(section, quantity, **ref).bind(codec)
    assert quantity in str(exc.value) or "STEER_CMD" in str(exc.value)


def test_uncovered_command_signal_and_bad_names() -> None:
    mapping, codec = _other()
    data = mapping.model_dump()
    data["defaults"] = {}
    with pytest.raises(MappingError, match="LKAS_MODE"):
        VehicleMapping.model_validate(data).bind(codec)
    with pytest.raises(ValidationError, match="warp_drive"):
        VehicleMapping.model_validate({**mapping.model_dump(), "inputs": {"warp_drive": {}}})
    with pytest.raises(ValidationError, match="unknown unit"):
        _edit("inputs", "yaw_rate_radps", unit="furlong/fortnight")
    with pytest.raises(MappingError, match="counter/checksum"):
        mapping.bind(Codec.default())
