"""Codec: round trips, rolling counters, checksums, and no silent clipping."""

from __future__ import annotations

import math

import pytest
from cantools.database.can import Message
from hypothesis import given, settings
from hypothesis import strategies as st

from can_dbc.checksum import frame_checksum
from can_dbc.codec import Codec, IntegrityConfig
from can_dbc.errors import (
    ChecksumError,
    DatabaseError,
    DlcError,
    EncodeError,
    UnknownFrameError,
)


def physical_values(message: Message, skip: tuple[str, ...]) -> st.SearchStrategy[dict[str, float]]:
    """Values on the signal's raw grid inside its DBC [min, max]: they encode exactly."""
    fields: dict[str, st.SearchStrategy[float]] = {}
    for signal in message.signals:
        if signal.name in skip:
            continue
        if signal.is_signed:
            raw_lo, raw_hi = -(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1
        else:
            raw_lo, raw_hi = 0, (1 << signal.length) - 1
        lo = max(raw_lo, math.ceil((signal.minimum - signal.offset) / signal.scale - 1e-9))
        hi = min(raw_hi, math.floor((signal.maximum - signal.offset) / signal.scale + 1e-9))
        scale, offset = signal.scale, signal.offset
        fields[signal.name] = st.integers(lo, hi).map(lambda r, s=scale, o=offset: r * s + o)
    return st.fixed_dictionaries(fields)


CODEC = Codec.default()
NAMES = [spec.name for spec in CODEC.specs]


@pytest.mark.parametrize("name", NAMES)
def test_round_trip_every_message(name: str) -> None:
    spec = CODEC.spec(name)

    @settings(max_examples=60, derandomize=True, deadline=None)
    @given(
        values=physical_values(spec.message, ("COUNTER", "CHECKSUM")), counter=st.integers(0, 15)
    )
    def check(values: dict[str, float], counter: int) -> None:
        frame = CODEC.encode_with_counter(name, values, counter)
        assert frame.frame_id == spec.frame_id and len(frame.data) == 8
        assert frame.data[6] & 0x0F == counter
        assert frame.data[7] == frame_checksum(spec.frame_id, frame.data, 7)
        decoded = CODEC.decode(frame.frame_id, frame.data)
        assert decoded.message == name and decoded.counter == counter
        assert set(decoded.signals) == set(values)
        for signal_name, value in values.items():
            scale = spec.message.get_signal_by_name(signal_name).scale
            assert math.isclose(decoded.signals[signal_name], value, abs_tol=scale * 1e-6)

    check()


def _imu(yaw: float = 1.0) -> dict[str, float]:
    return {"YAW_RATE": yaw, "ACCEL_LON": 0.5, "ACCEL_LAT": -0.25}


def test_counter_rolls_per_message(codec: Codec) -> None:
    imu = [codec.encode("IMU", _imu()).data[6] & 0x0F for _ in range(20)]
    assert imu == [i % 16 for i in range(20)]
    # Another message has its own counter.
    frame = codec.encode("STEERING_FEEDBACK", {"STEER_ANGLE": 0.0, "STEER_RATE": 0.0})
    assert frame.data[6] & 0x0F == 0


def test_failed_encode_does_not_advance_counter(codec: Codec) -> None:
    codec.encode("IMU", _imu())
    with pytest.raises(EncodeError):
        codec.encode("IMU", _imu(yaw=1e6))
    assert codec.encode("IMU", _imu()).data[6] & 0x0F == 1


@pytest.mark.parametrize(
    ("name", "values", "match"),
    [
        ("IMU", _imu(yaw=300.01), "YAW_RATE"),
        ("IMU", _imu(yaw=-301), "YAW_RATE"),
        ("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 100.5, "THROTTLE_ENABLE": 1}, "THROTTLE"),
        ("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": -0.1, "THROTTLE_ENABLE": 1}, "THROTTLE"),
        ("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 10, "THROTTLE_ENABLE": 2}, "ENABLE"),
        ("AMD_HEARTBEAT", {"ENABLE_REQUEST": 0, "SYSTEM_STATE": 5}, "SYSTEM_STATE"),
        ("IMU", _imu(yaw=math.nan), "not finite"),
        ("IMU", _imu(yaw=math.inf), "not finite"),
        ("IMU", {"YAW_RATE": 1.0, "ACCEL_LON": 0.5}, "ACCEL_LAT: missing"),
        ("IMU", {**_imu(), "COUNTER": 3}, "COUNTER"),
        ("IMU", {**_imu(), "NO_SUCH": 3}, "NO_SUCH"),
    ],
)
def test_bad_values_raise_never_clip(
    codec: Codec, name: str, values: dict[str, float], match: str
) -> None:
    with pytest.raises(EncodeError, match=match):
        codec.encode(name, values)


WHEEL_MESSAGES = {"WHEEL_SPEEDS_FRONT": ("FL", "FR"), "WHEEL_SPEEDS_REAR": ("RL", "RR")}


@pytest.mark.parametrize(("name", "wheels"), WHEEL_MESSAGES.items())
def test_wheel_speed_at_the_top_of_its_range(codec: Codec, name: str, wheels: tuple[str]) -> None:
    speeds = {f"WHEEL_SPEED_{w}": 655.34 for w in wheels}
    frame = codec.encode(name, speeds)
    decoded = codec.decode(frame.frame_id, frame.data)
    assert decoded.signals == pytest.approx(speeds) and decoded.unavailable == ()
    last = f"WHEEL_SPEED_{wheels[-1]}"
    # 655.35 is the raw 0xFFFF "not available" code: cantools would encode it (it is in the
    # value table) and a receiver would see SNA. Our packer refuses it like any other
    # out-of-range number, and anything above too.
    for too_high in (655.35, 655.349, 655.36, 700.0):
        with pytest.raises(EncodeError, match=last):
            codec.encode(name, {**speeds, last: too_high})
    # 0.01 km/h steps all the way (25 m/s = 90 km/h is mid-range).
    frame = codec.encode(name, dict.fromkeys(speeds, 90.01))
    assert codec.decode(frame.frame_id, frame.data).signals == pytest.approx(
        dict.fromkeys(speeds, 90.01), abs=1e-9
    )


@pytest.mark.parametrize(("name", "wheels"), WHEEL_MESSAGES.items())
def test_wheel_speed_not_available_decodes_as_nan(
    codec: Codec, name: str, wheels: tuple[str]
) -> None:
    first, second = (f"WHEEL_SPEED_{w}" for w in wheels)
    for sna in ("SNA", math.nan):
        frame = codec.encode(name, {first: sna, second: 12.34})
        assert frame.data[0:2] == b"\xff\xff"
        decoded = codec.decode(frame.frame_id, frame.data)
        assert decoded.unavailable == (first,)
        assert math.isnan(decoded.signals[first]) and decoded.signals[second] == 12.34
    # Raw bytes of a foreign sender: 0xFFFF in both speeds, valid checksum.
    spec = codec.spec(name)
    data = bytearray(b"\xff\xff\xff\xff\x00\x00\x03\x00")
    data[7] = frame_checksum(spec.frame_id, data, 7)
    decoded = codec.decode(spec.frame_id, data)
    assert decoded.unavailable == (first, second) and decoded.counter == 3
    assert all(math.isnan(v) for v in decoded.signals.values())
    # 0xFFFE is the top of the range, a speed.
    data[0:2] = b"\xfe\xff"
    data[7] = frame_checksum(spec.frame_id, data, 7)
    decoded = codec.decode(spec.frame_id, data)
    assert decoded.unavailable == (second,) and decoded.signals[first] == 655.34


def test_not_available_labels_are_configurable() -> None:
    plain = Codec(CODEC.db, IntegrityConfig(not_available_labels=()))
    spec = plain.spec("WHEEL_SPEEDS_FRONT")
    assert spec.not_available == {}
    assert CODEC.spec("WHEEL_SPEEDS_FRONT").not_available == {
        "WHEEL_SPEED_FL": (0xFFFF, 655.35, "SNA"),
        "WHEEL_SPEED_FR": (0xFFFF, 655.35, "SNA"),
    }
    data = bytearray(b"\xff\xff\x00\x00\x00\x00\x00\x00")
    data[7] = frame_checksum(spec.frame_id, data, 7)
    assert plain.decode(spec.frame_id, data).signals["WHEEL_SPEED_FL"] == 655.35


def test_enum_by_name(codec: Codec) -> None:
    frame = codec.encode("AMD_HEARTBEAT", {"ENABLE_REQUEST": True, "SYSTEM_STATE": "FALLBACK"})
    assert codec.decode(frame.frame_id, frame.data).signals == {
        "ENABLE_REQUEST": 1,
        "SYSTEM_STATE": 2,
    }


@settings(max_examples=200, derandomize=True)
@given(bit=st.integers(0, 63), name=st.sampled_from(NAMES))
def test_any_single_bit_flip_fails_the_checksum(bit: int, name: str) -> None:
    codec = Codec(CODEC.db)
    values = {}
    for signal_name in codec.spec(name).payload_signals:
        signal = codec.spec(name).message.get_signal_by_name(signal_name)
        values[signal_name] = max(signal.minimum, min(signal.maximum, 0))
    frame = codec.encode(name, values)
    data = bytearray(frame.data)
    data[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(ChecksumError):
        codec.decode(frame.frame_id, data)


def test_checksum_covers_the_id(codec: Codec) -> None:
    # THROTTLE_CMD and BRAKE_CMD share a layout: a frame moved to the other ID is rejected.
    frame = codec.encode("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 10.0, "THROTTLE_ENABLE": 1})
    with pytest.raises(ChecksumError):
        codec.decode(codec.spec("BRAKE_CMD").frame_id, frame.data)


def test_decode_rejects_unknown_id_wrong_width_and_length(codec: Codec) -> None:
    frame = codec.encode("IMU", _imu())
    with pytest.raises(UnknownFrameError):
        codec.decode(0x7FF, frame.data)
    with pytest.raises(UnknownFrameError):
        codec.decode(frame.frame_id, frame.data, is_extended_id=True)
    with pytest.raises(DlcError):
        codec.decode(frame.frame_id, frame.data[:7])
    with pytest.raises(DlcError):
        codec.decode(frame.frame_id, frame.data + b"\x00")


def test_unknown_message_and_missing_file() -> None:
    with pytest.raises(DatabaseError):
        CODEC.spec("NO_SUCH_MESSAGE")
    with pytest.raises(DatabaseError):
        Codec.from_file("/nonexistent/vehicle.dbc")


def test_overlapping_signals_are_rejected(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "bad.dbc"
    path.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
        "BO_ 1 M: 8 A\n"
        ' SG_ X : 0|16@1+ (1,0) [0|100] "" Vector__XXX\n'
        ' SG_ Y : 8|16@1+ (1,0) [0|100] "" Vector__XXX\n'
    )
    with pytest.raises(DatabaseError, match="overlapping"):
        Codec.from_file(path)


def test_multiplexed_message_needs_only_the_selected_signals(tmp_path: object) -> None:
    from pathlib import Path

    path = Path(str(tmp_path)) / "mux.dbc"
    path.write_text(
        'VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n'
        "BO_ 100 MUXED: 8 A\n"
        ' SG_ PAGE M : 0|8@1+ (1,0) [0|1] "" Vector__XXX\n'
        ' SG_ TEMP m0 : 8|16@1+ (0.1,0) [0|100] "degC" Vector__XXX\n'
        ' SG_ VOLT m1 : 8|16@1+ (0.01,0) [0|50] "V" Vector__XXX\n'
        ' SG_ COUNTER : 48|4@1+ (1,0) [0|15] "" Vector__XXX\n'
        ' SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" Vector__XXX\n'
    )
    codec = Codec.from_file(path)
    frame = codec.encode("MUXED", {"PAGE": 1, "VOLT": 12.5})
    decoded = codec.decode(frame.frame_id, frame.data)
    assert decoded.signals == pytest.approx({"PAGE": 1, "VOLT": 12.5})
    assert decoded.counter == 0
    with pytest.raises(EncodeError):
        codec.encode("MUXED", {"PAGE": 0, "VOLT": 12.5})  # VOLT is not on page 0


def test_checks_can_be_turned_off_for_a_foreign_scheme() -> None:
    # A DBC whose CHECKSUM is another algorithm: with the check off, it is a payload signal.
    off = Codec(CODEC.db, IntegrityConfig(counter_signal=None, checksum_signal=None))
    spec = off.spec("IMU")
    assert spec.counter_signal is None and spec.checksum_byte is None
    assert {"COUNTER", "CHECKSUM"} <= set(spec.payload_signals)
    frame = off.encode("IMU", {**_imu(), "COUNTER": 5, "CHECKSUM": 0x42})
    assert frame.data[6] & 0x0F == 5 and frame.data[7] == 0x42
    decoded = off.decode(frame.frame_id, frame.data)  # no ChecksumError for 0x42
    assert decoded.counter is None and decoded.signals["CHECKSUM"] == 0x42
    with pytest.raises(ChecksumError):
        CODEC.decode(frame.frame_id, frame.data)


@settings(max_examples=300, derandomize=True)
@given(raw=st.integers(0, 0xFFFF), name=st.sampled_from(sorted(WHEEL_MESSAGES)))
def test_every_raw_wheel_speed_is_a_speed_or_not_available(raw: int, name: str) -> None:
    # Whatever a sender puts on the bus: 0x0000..0xFFFE is raw x 0.01 km/h, 0xFFFF is SNA.
    spec = CODEC.spec(name)
    data = bytearray(raw.to_bytes(2, "little") + bytes(6))
    data[7] = frame_checksum(spec.frame_id, data, 7)
    decoded = CODEC.decode(spec.frame_id, data)
    first = f"WHEEL_SPEED_{WHEEL_MESSAGES[name][0]}"
    value = decoded.signals[first]
    if raw == 0xFFFF:
        assert decoded.unavailable == (first,) and math.isnan(value)
    else:
        assert decoded.unavailable == () and value == pytest.approx(raw * 0.01, abs=1e-9)
        assert 0.0 <= value <= 655.34
        # and it encodes back to the same bytes
        again = CODEC.encode_with_counter(name, decoded.signals, 0)
        assert again.data[:2] == data[:2]
