"""The packaged DBC matches the CAN contract (CONTRACT.md) and loads strictly."""

from __future__ import annotations

import subprocess
import sys

import cantools

from can_dbc.codec import default_dbc_path, load_database

# The contract table: ID -> (name, sender, cycle ms, payload signals).
CONTRACT = {
    0x0B0: ("WHEEL_SPEEDS_FRONT", "VEHICLE", 10, {"WHEEL_SPEED_FL", "WHEEL_SPEED_FR"}),
    0x0B1: ("IMU", "VEHICLE", 10, {"YAW_RATE", "ACCEL_LON", "ACCEL_LAT"}),
    0x0B2: ("WHEEL_SPEEDS_REAR", "VEHICLE", 10, {"WHEEL_SPEED_RL", "WHEEL_SPEED_RR"}),
    0x0C0: ("STEERING_FEEDBACK", "VEHICLE", 10, {"STEER_ANGLE", "STEER_RATE"}),
    0x0D0: (
        "DRIVER_INPUT",
        "VEHICLE",
        20,
        {
            "BRAKE_PRESSED",
            "BRAKE_PEDAL",
            "ACCEL_PEDAL",
            "STEER_TORQUE",
            "ENGAGE_BUTTON",
            "CANCEL_BUTTON",
        },
    ),
    0x0E0: (
        "DBW_STATUS",
        "VEHICLE",
        20,
        {
            "DBW_ENABLED",
            "OVERRIDE_BRAKE",
            "OVERRIDE_THROTTLE",
            "OVERRIDE_STEER",
            "FAULT_CODE",
            "CMD_TIMEOUT",
        },
    ),
    0x100: ("THROTTLE_CMD", "AMDRIVE", 20, {"THROTTLE_PEDAL_CMD", "THROTTLE_ENABLE"}),
    0x101: ("BRAKE_CMD", "AMDRIVE", 20, {"BRAKE_PEDAL_CMD", "BRAKE_ENABLE"}),
    0x102: (
        "STEERING_CMD",
        "AMDRIVE",
        20,
        {"STEER_ANGLE_CMD", "STEER_RATE_LIMIT", "STEER_ENABLE"},
    ),
    0x110: ("AMD_HEARTBEAT", "AMDRIVE", 20, {"ENABLE_REQUEST", "SYSTEM_STATE"}),
    0x111: (
        "AMD_CONTROL_STATUS",
        "AMDRIVE",
        20,
        {"SPEED_SETPOINT", "ACCEL_SETPOINT", "YAW_RATE_SETPOINT"},
    ),
}

UNITS = {
    "WHEEL_SPEED_FL": "km/h",
    "WHEEL_SPEED_FR": "km/h",
    "WHEEL_SPEED_RL": "km/h",
    "WHEEL_SPEED_RR": "km/h",
    "YAW_RATE": "deg/s",
    "ACCEL_LON": "m/s^2",
    "STEER_ANGLE": "deg",
    "STEER_RATE": "deg/s",
    "BRAKE_PEDAL": "%",
    "STEER_TORQUE": "Nm",
    "THROTTLE_PEDAL_CMD": "%",
    "STEER_ANGLE_CMD": "deg",
    "STEER_RATE_LIMIT": "deg/s",
    "SPEED_SETPOINT": "m/s",
    "ACCEL_SETPOINT": "m/s^2",
    "YAW_RATE_SETPOINT": "deg/s",
}


def test_dbc_matches_contract_table() -> None:
    db = load_database(default_dbc_path())
    assert {m.frame_id for m in db.messages} == set(CONTRACT)
    assert {n.name for n in db.nodes} == {"VEHICLE", "AMDRIVE"}
    for message in db.messages:
        name, sender, cycle_ms, signals = CONTRACT[message.frame_id]
        assert message.name == name
        assert message.senders == [sender]
        assert message.cycle_time == cycle_ms
        assert message.length == 8
        assert not message.is_extended_frame
        assert {s.name for s in message.signals} == signals | {"COUNTER", "CHECKSUM"}
        receiver = "AMDRIVE" if sender == "VEHICLE" else "VEHICLE"
        for signal in message.signals:
            assert signal.receivers == [receiver], signal.name
            assert signal.minimum is not None and signal.maximum is not None, signal.name
            if signal.name in UNITS:
                assert signal.unit == UNITS[signal.name]


def test_counter_and_checksum_layout() -> None:
    # COUNTER is byte 6 bits 0..3, CHECKSUM byte 7, whatever the message's byte order.
    db = load_database(default_dbc_path())
    for message in db.messages:
        for name, byte_index, mask in (("COUNTER", 6, 0x0F), ("CHECKSUM", 7, 0xFF)):
            signal = message.get_signal_by_name(name)
            assert not signal.is_signed and signal.scale == 1 and signal.offset == 0
            data = bytearray(8)
            data[byte_index] = mask
            decoded = message.decode(bytes(data), decode_choices=False)
            assert decoded[name] == mask, (message.name, name)
            assert all(v == 0 for k, v in decoded.items() if k != name)


WHEEL_SPEEDS = {
    "WHEEL_SPEEDS_FRONT": ("WHEEL_SPEED_FL", "WHEEL_SPEED_FR"),
    "WHEEL_SPEEDS_REAR": ("WHEEL_SPEED_RL", "WHEEL_SPEED_RR"),
}


def test_wheel_speed_resolution() -> None:
    db = load_database(default_dbc_path())
    for message, names in WHEEL_SPEEDS.items():
        for name in names:
            signal = db.get_message_by_name(message).get_signal_by_name(name)
            assert signal.scale <= 0.01
            # The planner's v_max (25 m/s = 90 km/h) and any road car's top speed fit.
            assert signal.maximum >= 400.0 and signal.minimum == 0


def test_wheel_speed_layout_and_not_available_code() -> None:
    # 16-bit unsigned little-endian at 0.01 km/h; raw 0xFFFF is SNA and outside the range.
    db = load_database(default_dbc_path())
    for message, names in WHEEL_SPEEDS.items():
        for name, start in zip(names, (0, 16), strict=True):
            signal = db.get_message_by_name(message).get_signal_by_name(name)
            assert (signal.start, signal.length, signal.byte_order) == (start, 16, "little_endian")
            assert not signal.is_signed and (signal.scale, signal.offset) == (0.01, 0)
            assert signal.maximum == 655.34
            assert signal.choices is not None
            assert {k: str(v) for k, v in signal.choices.items()} == {0xFFFF: "SNA"}
            assert "SNA" in (signal.comment or "")


def test_enums_have_value_tables() -> None:
    db = load_database(default_dbc_path())
    states = db.get_message_by_name("AMD_HEARTBEAT").get_signal_by_name("SYSTEM_STATE").choices
    assert states is not None
    assert {str(v) for v in states.values()} == {
        "DISENGAGED",
        "ENGAGED",
        "FALLBACK",
        "STOPPING",
        "FAULT",
    }
    faults = db.get_message_by_name("DBW_STATUS").get_signal_by_name("FAULT_CODE").choices
    assert faults is not None and str(faults[0]) == "NONE"


def test_dbc_comment_documents_the_checksum() -> None:
    text = default_dbc_path().read_text()
    assert "CRC-8 SAE J1850" in text and "0x1D" in text and "init" in text.lower()


def test_cantools_dump_lists_every_message() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "cantools", "dump", str(default_dbc_path())],
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    for name, *_ in CONTRACT.values():
        assert f"Name:           {name}" in out
    assert "Cycle time:     10 ms" in out


def test_survives_cantools_writer() -> None:
    # What cantools writes back loads strictly to the same messages, signals and attributes.
    db = load_database(default_dbc_path())
    again = cantools.database.load_string(db.as_dbc_string(), database_format="dbc", strict=True)
    assert isinstance(again, cantools.database.can.Database)
    for message in db.messages:
        other = again.get_message_by_frame_id(message.frame_id)
        assert (other.name, other.cycle_time, other.senders) == (
            message.name,
            message.cycle_time,
            message.senders,
        )
        for signal in message.signals:
            copy = other.get_signal_by_name(signal.name)
            assert (copy.start, copy.length, copy.byte_order, copy.is_signed) == (
                signal.start,
                signal.length,
                signal.byte_order,
                signal.is_signed,
            )
            assert (copy.scale, copy.offset, copy.minimum, copy.maximum, copy.unit) == (
                signal.scale,
                signal.offset,
                signal.minimum,
                signal.maximum,
                signal.unit,
            )
