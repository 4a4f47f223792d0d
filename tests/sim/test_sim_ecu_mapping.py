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


_ONE_FRAME_WHEELS = """BO_ 176 WHEEL_SPEEDS: 8 VEHICLE
 SG_ WHEEL_SPEED_FL : 7|13@0+ (0.01,0) [0|81.91] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_FR : 10|13@0+ (0.01,0) [0|81.91] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_RL : 29|13@0+ (0.01,0) [0|81.91] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_RR : 32|13@0+ (0.01,0) [0|81.91] "km/h" AMDRIVE
 SG_ COUNTER : 51|4@0+ (1,0) [0|15] "" AMDRIVE
 SG_ CHECKSUM : 63|8@0+ (1,0) [0|255] "" AMDRIVE
"""


def _one_frame_wheels_codec(tmp_path: Path) -> tuple[Codec, VehicleMapping]:
    """The packaged DBC with its two wheel-speed frames merged into one 13-bit-per-wheel frame
    (the layout of an older contract, range 81.91 km/h), and the default mapping with the
    wheel quantities moved to it."""

    lines = default_dbc_path().read_text().splitlines(keepends=True)
    out: list[str] = []
    skipping = False
    for line in lines:
        if line.startswith(("BO_ 176 ", "BO_ 178 ")):
            skipping = True
            if line.startswith("BO_ 176 "):
                out.append(_ONE_FRAME_WHEELS)
            continue
        if skipping:
            if line.strip():
                continue
            skipping = False
        if any(tag in line for tag in ("BO_ 178 ", "SG_ 178 ", "VAL_ 176 ", "VAL_ 178 ")):
            continue
        if line.startswith(("CM_ BO_ 176 ", "CM_ SG_ 176 WHEEL")):
            continue
        out.append(line)
    path = tmp_path / "one_frame.dbc"
    path.write_text("".join(out))
    codec = Codec.from_file(path)
    data = default_mapping().model_dump()
    for wheel in ("fl", "fr", "rl", "rr"):
        data["inputs"][f"wheel_speed_{wheel}_mps"]["message"] = "WHEEL_SPEEDS"
    return codec, VehicleMapping.model_validate(data)


def _fast_world() -> SimWorld:
    """Ego and lead at 24 m/s: beyond the one-frame layout's 81.91 km/h wheel-speed range."""
    overrides = {"ego_speed_mps": 24.0, "lead_speed_mps": 24.0}
    return SimWorld(build_scenario("sudden-braking", overrides=overrides))


def _run(
    ecu: EcuEmulator, daemon_bus: can.BusABC, codec: Codec, mapping: VehicleMapping
) -> tuple[dict[str, float | int | bool], dict[str, list[int]]]:
    bound = mapping.bind(codec)
    monitor = ReceptionMonitor(codec)
    values: dict[str, float | int | bool] = {}
    stamps: dict[str, list[int]] = {}
    for k in range(1, 501):
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            decoded = monitor.update(msg, k * MS)
            assert decoded is not None
            stamps.setdefault(decoded.message, []).append(k)
            values.update(bound.inputs_from(decoded))
    return values, stamps


def test_the_packaged_split_wheel_speeds_carry_24_mps_without_saturation(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    ecu = EcuEmulator(ecu_bus, _fast_world())
    values, stamps = _run(ecu, daemon_bus, Codec.default(), default_mapping())
    for name in ("WHEEL_SPEEDS_FRONT", "WHEEL_SPEEDS_REAR"):
        assert set(np.diff(stamps[name])) == {10}, name
    speed = ecu.world.vehicle.state.speed_mps
    assert speed > 23.0
    for wheel in ("fl", "fr", "rl", "rr"):
        assert values[f"wheel_speed_{wheel}_mps"] == pytest.approx(speed, rel=0.02, abs=0.1)
    assert sum(ecu.encoder.saturated.values()) == 0


def test_a_dbc_with_one_wheel_speed_frame_needs_only_its_mapping_and_saturation_is_counted(
    buses: tuple[can.BusABC, can.BusABC], tmp_path: Path
) -> None:
    ecu_bus, daemon_bus = buses
    codec, mapping = _one_frame_wheels_codec(tmp_path)
    ecu = EcuEmulator(ecu_bus, _fast_world(), codec=codec, mapping=mapping)
    values, stamps = _run(ecu, daemon_bus, Codec.from_file(tmp_path / "one_frame.dbc"), mapping)
    assert set(stamps) == {"WHEEL_SPEEDS", "IMU", "STEERING_FEEDBACK", "DRIVER_INPUT", "DBW_STATUS"}
    assert set(np.diff(stamps["WHEEL_SPEEDS"])) == {10}
    # 24 m/s is beyond this layout's range: every wheel of every frame saturates, and is counted
    assert values["wheel_speed_fl_mps"] == pytest.approx(81.91 / 3.6)
    assert ecu.encoder.saturated["WHEEL_SPEEDS"] == ecu.stats.tx_frames["WHEEL_SPEEDS"] * 4
