"""Another car's CAN contract from configuration: ``[vehicle] mapping`` binds the daemon to the
car's DBC, and the simulated car speaking the same contract is driven by it in closed loop."""

from __future__ import annotations

from pathlib import Path

import pytest

from drive.config import validate_config
from drive.daemon_support import vehicle_contract
from drive.errors import ConfigError

DATA = Path(__file__).resolve().parents[1] / "data"
MAPPING = DATA / "other_vehicle_mapping.toml"
#: the other car's slowest input: DBW_RPT every 100 ms
SLOW_TIMEOUTS = {"dbw_status": 0.5, "driver_input": 0.25, "wheel_speeds": 0.1}


def test_the_daemon_binds_the_configured_mapping_and_its_dbc() -> None:
    cfg = validate_config(
        {"vehicle": {"mapping": str(MAPPING)}, "safety": {"input_timeouts_s": SLOW_TIMEOUTS}}
    )
    codec, bound = vehicle_contract(cfg)
    names = {spec.name for spec in codec.specs}
    assert {"WHL_SPD_FRONT", "DBW_RPT", "LONG_CMD"} <= names
    assert "THROTTLE_CMD" not in names  # amdrive's own contract is not in it
    assert bound.mapping.integrity.counter_signal == "ALIVE"


@pytest.mark.parametrize(
    ("vehicle", "safety", "match"),
    [
        ({"mapping": "/nonexistent/map.toml"}, {}, r"vehicle\.mapping: .*cannot read"),
        # amdrive's watchdogs (0.1 s) on a car whose status comes every 100 ms
        ({"mapping": str(MAPPING)}, {}, r"safety\.input_timeouts_s\.dbw_status: 0\.1 s is shorter"),
    ],
)
def test_a_contract_the_daemon_cannot_use_is_refused_naming_the_field(
    vehicle: dict, safety: dict, match: str
) -> None:
    cfg = validate_config({"vehicle": vehicle, "safety": safety})
    with pytest.raises(ConfigError, match=match):
        vehicle_contract(cfg)


def test_a_mapping_without_its_dbc_needs_bus_dbc(tmp_path: Path) -> None:
    mapping = tmp_path / "m.toml"
    mapping.write_text(
        "\n".join(line for line in MAPPING.read_text().splitlines() if not line.startswith("dbc"))
    )
    cfg = validate_config({"vehicle": {"mapping": str(mapping)}})
    with pytest.raises(ConfigError, match="names no dbc"):
        vehicle_contract(cfg)
    cfg = validate_config(
        {
            "vehicle": {"mapping": str(mapping)},
            "bus": {"dbc": str(DATA / "other_vehicle.dbc")},
            "safety": {"input_timeouts_s": SLOW_TIMEOUTS},
        }
    )
    assert "DBW_RPT" in {s.name for s in vehicle_contract(cfg)[0].specs}


@pytest.mark.slow
def test_the_car_is_driven_over_another_cars_contract(tmp_path: Path) -> None:
    from drive.bench.actuator_id import fixed_identification
    from drive.bench.scenarios import actuator_section, run_lockstep
    from drive.sim.scenarios import build_scenario

    scenario = build_scenario("sudden-braking", seed=0, overrides={"duration_s": 6.0})
    run = run_lockstep(
        scenario,
        actuator_section("first-order", fixed_identification()),
        out_dir=tmp_path,
        stem="other",
        latency_s=0.1,
        vehicle_mapping=str(MAPPING),
    )
    gate = run.daemon.core.gate.counters
    assert gate.engagements == 1
    # the only faults are the start-up's (an input not yet received), cleared before the
    # press; the car was driven to the end without a stop of the gate's
    assert gate.by_fault and all(name.startswith("input_stale:") for name in gate.by_fault)
    assert gate.stops == 0 and not run.daemon.core.gate.faults
    assert not run.world.metrics().collision
    sent = {line.split()[2].split("#")[0] for line in run.log_path.read_text().splitlines()
            if line.endswith(" T")}  # fmt: skip
    assert sent == {"200", "201", "210"}  # LONG_CMD, STEER_CMD, AD_STATE: the car's own


def test_a_relative_mapping_is_found_beside_the_config_that_names_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from drive.config import load_config

    car = tmp_path / "cars" / "other"
    car.mkdir(parents=True)
    for name in ("other_vehicle_mapping.toml", "other_vehicle.dbc"):
        (car / name).write_text((DATA / name).read_text())
    (car / "car.toml").write_text(
        '[vehicle]\nmapping = "other_vehicle_mapping.toml"\n'
        "[safety.input_timeouts_s]\ndbw_status = 0.5\ndriver_input = 0.25\nwheel_speeds = 0.1\n"
    )
    monkeypatch.chdir(tmp_path)  # started elsewhere, as systemd starts it in /
    cfg = load_config(car / "car.toml", env={})
    assert Path(cfg.vehicle.mapping or "") == car / "other_vehicle_mapping.toml"
    assert "DBW_RPT" in {s.name for s in vehicle_contract(cfg)[0].specs}


def test_one_command_message_feeds_every_kit_frame_it_carries() -> None:
    # LONG_CMD carries the throttle and the brake: a good one feeds both of the kit's frames,
    # a bad one (a broken checksum) counts as invalid for both
    import can

    from can_dbc.codec import Codec
    from can_dbc.mapping import load_mapping
    from drive.sim.ecu import EcuEmulator
    from drive.sim.scenarios import build_scenario
    from drive.sim.world import SimWorld, WorldParams

    mapping, dbc = load_mapping(MAPPING)
    assert dbc is not None
    codec = Codec.from_file(dbc, mapping.integrity)
    world = SimWorld(build_scenario("curve", seed=0), WorldParams(engage_at_s=None), start_ns=0)
    bus = can.Bus(interface="virtual", channel="kit-frames", receive_own_messages=False)
    sender = can.Bus(interface="virtual", channel="kit-frames", receive_own_messages=False)
    try:
        ecu = EcuEmulator(bus, world, codec=codec, mapping=mapping)
        assert ecu.commands.kit_frames["LONG_CMD"] == ("THROTTLE_CMD", "BRAKE_CMD")
        values = {"THR_REQ": 0.2, "THR_EN": 1, "BRK_REQ": 0.0, "BRK_EN": 1}
        frame = codec.encode("LONG_CMD", values)
        sender.send(can.Message(arbitration_id=frame.frame_id, data=frame.data,
                                is_extended_id=False))  # fmt: skip
        bad = bytearray(codec.encode("LONG_CMD", values).data)
        bad[-1] ^= 0xFF  # the CRC byte
        sender.send(can.Message(arbitration_id=frame.frame_id, data=bytes(bad),
                                is_extended_id=False))  # fmt: skip
        for k in range(1, 6):
            ecu.step(k * 10_000_000)
        kit = world.vehicle.dbw
        assert kit.invalid_frames["THROTTLE_CMD"] == kit.invalid_frames["BRAKE_CMD"] == 1
        assert kit._frames["THROTTLE_CMD"].last_valid_ns == kit._frames["BRAKE_CMD"].last_valid_ns
        assert kit._frames["THROTTLE_CMD"].last_valid_ns is not None
    finally:
        bus.shutdown()
        sender.shutdown()


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (b"\xff\xfe not text", "not UTF-8"),
        (b"[[[[[[" * 2000, "not TOML"),
        (b'[integrity]\nchecksum_algorithm = "xor"\n', r"integrity\.checksum_algorithm: unknown"),
    ],
)
def test_a_bad_mapping_file_is_named_with_its_problem(
    tmp_path: Path, text: bytes, match: str
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_bytes(text)
    cfg = validate_config({"vehicle": {"mapping": str(bad)}})
    with pytest.raises(ConfigError, match=rf"vehicle\.mapping: .*bad\.toml: .*{match}"):
        vehicle_contract(cfg)
