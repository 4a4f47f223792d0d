"""The ECU emulator follows the vehicle mapping: quantities, not frame names, decide the frames."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from can_dbc.codec import Codec, default_dbc_path
from can_dbc.mapping import VehicleMapping, default_mapping
from can_dbc.monitor import ReceptionMonitor
from drive.sim.ecu import EcuEmulator
from drive.sim.scenarios import build_scenario
from drive.sim.world import SimWorld

MS = 1_000_000


@pytest.fixture
def buses() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    channel = f"ecu-test-{uuid.uuid4().hex[:8]}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    yield ecu_bus, daemon_bus
    ecu_bus.shutdown()
    daemon_bus.shutdown()


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


_SPLIT_WHEELS = """BO_ 176 WHEEL_SPEEDS_FRONT: 8 VEHICLE
 SG_ WHEEL_SPEED_FL : 7|16@0+ (0.01,0) [0|655.35] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_FR : 23|16@0+ (0.01,0) [0|655.35] "km/h" AMDRIVE
 SG_ COUNTER : 51|4@0+ (1,0) [0|15] "" AMDRIVE
 SG_ CHECKSUM : 63|8@0+ (1,0) [0|255] "" AMDRIVE

BO_ 178 WHEEL_SPEEDS_REAR: 8 VEHICLE
 SG_ WHEEL_SPEED_RL : 7|16@0+ (0.01,0) [0|655.35] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_RR : 23|16@0+ (0.01,0) [0|655.35] "km/h" AMDRIVE
 SG_ COUNTER : 51|4@0+ (1,0) [0|15] "" AMDRIVE
 SG_ CHECKSUM : 63|8@0+ (1,0) [0|255] "" AMDRIVE
"""


def _split_wheels_codec(tmp_path: Path) -> tuple[Codec, VehicleMapping]:
    """The packaged DBC with WHEEL_SPEEDS split in two (as branch ``wheels`` does), and the
    default mapping with the wheel quantities moved to the new messages."""

    text = default_dbc_path().read_text()
    start = text.index("BO_ 176 WHEEL_SPEEDS:")
    end = text.index("BO_ 177 IMU:")
    text = text[:start] + _SPLIT_WHEELS + "\n" + text[end:]
    text = text.replace(
        'BA_ "GenMsgCycleTime" BO_ 176 10;',
        'BA_ "GenMsgCycleTime" BO_ 176 10;\nBA_ "GenMsgCycleTime" BO_ 178 10;',
    )
    start = text.index("CM_ BO_ 176 ")
    text = text[:start] + text[text.index("\n", start) + 1 :]
    path = tmp_path / "split.dbc"
    path.write_text(text)
    codec = Codec.from_file(path)
    data = default_mapping().model_dump()
    for wheel, message in (("fl", "FRONT"), ("fr", "FRONT"), ("rl", "REAR"), ("rr", "REAR")):
        data["inputs"][f"wheel_speed_{wheel}_mps"]["message"] = f"WHEEL_SPEEDS_{message}"
    return codec, VehicleMapping.model_validate(data)


def _fast_world() -> SimWorld:
    """Ego and lead at 24 m/s: beyond the packaged DBC's 81.91 km/h wheel-speed range."""
    overrides = {"ego_speed_mps": 24.0, "lead_speed_mps": 24.0}
    return SimWorld(build_scenario("sudden-braking", overrides=overrides))


def test_a_dbc_with_split_wheel_speeds_needs_only_its_mapping(
    buses: tuple[can.BusABC, can.BusABC], tmp_path: Path
) -> None:
    ecu_bus, daemon_bus = buses
    codec, mapping = _split_wheels_codec(tmp_path)
    ecu = EcuEmulator(ecu_bus, _fast_world(), codec=codec, mapping=mapping)
    bound = mapping.bind(Codec.from_file(tmp_path / "split.dbc"))
    monitor = ReceptionMonitor(bound.codec)
    values: dict[str, float | int | bool] = {}
    stamps: dict[str, list[int]] = {n: [] for n in monitor.messages}
    for k in range(1, 501):
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            decoded = monitor.update(msg, k * MS)
            assert decoded is not None
            stamps[decoded.message].append(k)
            values.update(bound.inputs_from(decoded))
    assert set(stamps) == {
        "WHEEL_SPEEDS_FRONT",
        "WHEEL_SPEEDS_REAR",
        "IMU",
        "STEERING_FEEDBACK",
        "DRIVER_INPUT",
        "DBW_STATUS",
    }
    for name in ("WHEEL_SPEEDS_FRONT", "WHEEL_SPEEDS_REAR"):
        assert set(np.diff(stamps[name])) == {10}, name
    speed = ecu.world.vehicle.state.speed_mps
    assert speed > 23.0
    for wheel in ("fl", "fr", "rl", "rr"):
        assert values[f"wheel_speed_{wheel}_mps"] == pytest.approx(speed, rel=0.02, abs=0.1)
    assert sum(ecu.encoder.saturated.values()) == 0


def test_a_reading_beyond_the_signal_range_saturates_and_is_counted(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    mapping = default_mapping().bind(codec)
    ecu = EcuEmulator(ecu_bus, _fast_world())
    values: dict[str, float | int | bool] = {}
    for k in range(1, 101):
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            values.update(mapping.inputs_from(codec.decode(msg.arbitration_id, msg.data)))
    assert values["wheel_speed_fl_mps"] == pytest.approx(81.91 / 3.6)
    assert ecu.encoder.saturated["WHEEL_SPEEDS"] == ecu.stats.tx_frames["WHEEL_SPEEDS"] * 4
