"""The ECU emulator in lock-step on a python-can ``virtual`` bus with a simulated clock.

The "daemon" side here is a small commander that encodes command quantities through the
default mapping and the codec (what the real daemon does), and a ReceptionMonitor reading the
vehicle frames (what the real daemon reads them with).
"""

from __future__ import annotations

import itertools
import uuid
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest

from can_dbc.codec import Codec
from can_dbc.mapping import default_mapping
from can_dbc.monitor import ReceptionMonitor
from drive.bus import frame_message
from drive.sim.dbw import DbwMode, FaultCode
from drive.sim.ecu import EcuEmulator
from drive.sim.scenarios import build_scenario
from drive.sim.vehicle import DriverEvent, DriverScript
from drive.sim.world import SimWorld, WorldParams

MS = 1_000_000


@pytest.fixture
def channel() -> str:
    return f"ecu-test-{uuid.uuid4().hex[:8]}"


@pytest.fixture
def buses(channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    yield ecu_bus, daemon_bus
    ecu_bus.shutdown()
    daemon_bus.shutdown()


class Commander:
    """Sends the four command frames (and AMD_CONTROL_STATUS) every 20 ms through the mapping."""

    def __init__(self, bus: can.BusABC, codec: Codec) -> None:
        self.bus = bus
        self.codec = codec
        self.mapping = default_mapping().bind(codec)
        self.throttle_pct = 0.0
        self.brake_pct = 0.0
        self.enable_request = True

    def quantities(self) -> dict[str, float | bool | int]:
        return {
            "throttle_pct": self.throttle_pct,
            "throttle_enable": True,
            "brake_pct": self.brake_pct,
            "brake_enable": True,
            "steer_wheel_angle_cmd_rad": 0.0,
            "steer_wheel_rate_limit_radps": 6.0,
            "steer_enable": True,
            "enable_request": self.enable_request,
            "system_state": 1,
            "speed_setpoint_mps": 15.0,
            "accel_setpoint_mps2": 0.0,
            "yaw_rate_setpoint_radps": 0.0,
        }

    def send(self) -> None:
        for frame in self.mapping.encode(self.quantities()):
            self.bus.send(frame_message(frame))


def _world(name: str = "sudden-braking", **world: object) -> SimWorld:
    return SimWorld(build_scenario(name), WorldParams.model_validate(world))


def _drain(bus: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := bus.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def test_every_vehicle_frame_decodes_at_its_dbc_cycle_time(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    ecu = EcuEmulator(ecu_bus, _world())
    monitor = ReceptionMonitor(codec)  # every message not sent by AMDRIVE: the vehicle's
    stamps: dict[str, list[int]] = {name: [] for name in monitor.messages}
    counters: dict[str, list[int]] = {name: [] for name in monitor.messages}
    for k in range(1, 3001):  # 3 s at 1 ms
        now = k * MS
        ecu.step(now)
        for msg in _drain(daemon_bus):
            assert not msg.is_extended_id and msg.dlc == 8
            decoded = monitor.update(msg, now)
            assert decoded is not None, f"0x{msg.arbitration_id:X} was rejected"
            stamps[decoded.message].append(now)
            assert decoded.counter is not None
            counters[decoded.message].append(decoded.counter)
    assert monitor.errors.frames == monitor.errors.good > 0
    assert monitor.all_valid(3000 * MS)
    for name in monitor.messages:
        cycle_ms = codec.spec(name).cycle_time_ms
        assert cycle_ms is not None
        periods_ms = np.diff(stamps[name]) / MS
        assert len(periods_ms) >= 3000 // cycle_ms - 2, name
        assert np.all(np.abs(periods_ms - cycle_ms) <= 1.0), (name, set(periods_ms))
        # the 4-bit counter rolls over 0..15 with no repeat or gap
        assert all(b == (a + 1) % 16 for a, b in itertools.pairwise(counters[name])), name
        assert set(counters[name]) == set(range(16)), name
    assert ecu.stats.tx_frames == {n: len(s) for n, s in stamps.items()}


def test_frames_carry_the_cars_state(buses: tuple[can.BusABC, can.BusABC]) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    mapping = default_mapping().bind(codec)
    ecu = EcuEmulator(ecu_bus, _world())  # ego at 15 m/s
    values: dict[str, float | int | bool] = {}
    for k in range(1, 101):
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            values.update(mapping.inputs_from(codec.decode(msg.arbitration_id, msg.data)))
    speed = ecu.world.vehicle.state.speed_mps
    wheels = [values[f"wheel_speed_{w}_mps"] for w in ("fl", "fr", "rl", "rr")]
    assert speed > 10.0
    assert np.allclose(wheels, speed, rtol=0.02, atol=0.1)
    assert values["dbw_enabled"] is False  # nothing asked to engage
    assert values["engage_button"] is True  # the driver's press at 0.05 s, held 0.2 s


def _engage(ecu: EcuEmulator, commander: Commander, daemon_bus: can.BusABC, until_ms: int) -> int:
    """Lock-step: commands every 20 ms until ``until_ms``; returns the last ms stepped."""
    for k in range(1, until_ms + 1):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
        _drain(daemon_bus)
    return until_ms


def test_engages_on_valid_commands_and_counts_nothing(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    ecu = EcuEmulator(ecu_bus, _world())
    commander = Commander(daemon_bus, Codec.default())
    _engage(ecu, commander, daemon_bus, 500)
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    assert sum(ecu.rejected.values()) == 0
    assert ecu.monitor.errors.good == ecu.stats.rx_frames == 5 * 25


def _step_past(ecu: EcuEmulator, t_ms: int) -> int:
    """Drain at the next ms; the kit sees the frames at the tick after that."""
    ecu.step((t_ms + 1) * MS)
    ecu.step((t_ms + 2) * MS)
    return t_ms + 2


def test_bad_checksum_and_stale_counter_are_rejected_and_counted(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    ecu = EcuEmulator(ecu_bus, _world())
    commander = Commander(daemon_bus, codec)
    t = _engage(ecu, commander, daemon_bus, 300)
    kit = ecu.world.vehicle.dbw
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    good = commander.mapping.encode({"throttle_pct": 20.0, "throttle_enable": True})[0]
    counter = codec.decode(good.frame_id, good.data).counter
    assert counter is not None
    # 50 % with the counter the good frame has, and a broken checksum
    wrong = codec.encode_with_counter(
        "THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 50.0, "THROTTLE_ENABLE": 1}, counter
    )
    corrupt = bytearray(wrong.data)
    corrupt[7] ^= 0x5A
    daemon_bus.send(can.Message(arbitration_id=wrong.frame_id, data=corrupt, is_extended_id=False))
    t = _step_past(ecu, t)
    assert ecu.rejected["THROTTLE_CMD"] == 1
    assert ecu.monitor.errors.bad_checksum == 1
    assert kit.invalid_frames["THROTTLE_CMD"] == 1
    # the 50 % of the rejected frame never reached the actuator (it holds the last good 0 %)
    assert ecu.world.vehicle.dbw_output.command.throttle_pct == pytest.approx(0.0)
    # a good frame, then the same frame again: a repeated counter (a replayed or stuck sender)
    daemon_bus.send(frame_message(good))
    daemon_bus.send(frame_message(good))
    t = _step_past(ecu, t)
    assert ecu.world.vehicle.dbw_output.command.throttle_pct == pytest.approx(20.0)
    assert ecu.rejected["THROTTLE_CMD"] == 2
    assert ecu.monitor.errors.bad_counter == 1
    assert kit.invalid_frames["THROTTLE_CMD"] == 2
    # a short frame of a command ID
    daemon_bus.send(
        can.Message(arbitration_id=good.frame_id, data=good.data[:6], is_extended_id=False)
    )
    t = _step_past(ecu, t)
    assert ecu.rejected["THROTTLE_CMD"] == 3
    assert ecu.monitor.errors.wrong_dlc == 1
    assert kit.invalid_frames["THROTTLE_CMD"] == 3
    # a 29-bit frame with the same number is another message, not a throttle command: the
    # kit's acceptance filter drops it before its parser
    daemon_bus.send(can.Message(arbitration_id=good.frame_id, data=good.data, is_extended_id=True))
    t = _step_past(ecu, t)
    assert ecu.rejected["THROTTLE_CMD"] == 3
    assert ecu.stats.rx_filtered == 1
    assert ecu.monitor.errors.unknown_id == 0
    assert sum(v for k, v in ecu.rejected.items() if k != "THROTTLE_CMD") == 0


def test_invalid_frames_in_a_row_latch_the_kits_fault(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    ecu = EcuEmulator(ecu_bus, _world())
    commander = Commander(daemon_bus, codec)
    t = _engage(ecu, commander, daemon_bus, 300)
    frame = commander.mapping.encode({"brake_pct": 0.0, "brake_enable": True})[0]
    limit = ecu.world.vehicle.dbw.params.invalid_frames_to_fault
    for _ in range(limit):
        bad = bytearray(frame.data)
        bad[7] ^= 0xFF
        daemon_bus.send(can.Message(arbitration_id=frame.frame_id, data=bad, is_extended_id=False))
    _step_past(ecu, t)
    assert ecu.rejected["BRAKE_CMD"] == limit
    status = ecu.world.vehicle.dbw_output.status
    assert status.dbw_fault_code == 5  # COMMAND_INTEGRITY
    assert ecu.world.vehicle.mode is DbwMode.STOPPING


def _run_with_commands(
    stop_commands_at_ms: int | None, total_ms: int
) -> tuple[EcuEmulator, list[float], list[bool]]:
    channel = f"ecu-test-{uuid.uuid4().hex[:8]}"
    ecu_bus = can.Bus(interface="virtual", channel=channel)
    daemon_bus = can.Bus(interface="virtual", channel=channel)
    try:
        codec = Codec.default()
        mapping = default_mapping().bind(codec)
        ecu = EcuEmulator(ecu_bus, _world())
        commander = Commander(daemon_bus, codec)
        # hold 15 m/s: the throttle the plant needs at that speed
        commander.throttle_pct = ecu.world.vehicle.plant.steady_state_throttle_pct(15.0)
        speeds: list[float] = []
        timeouts: list[bool] = []
        for k in range(1, total_ms + 1):
            if k % 20 == 0 and (stop_commands_at_ms is None or k < stop_commands_at_ms):
                commander.send()
            ecu.step(k * MS)
            for msg in _drain(daemon_bus):
                q = mapping.inputs_from(codec.decode(msg.arbitration_id, msg.data))
                if "wheel_speed_fl_mps" in q:
                    speeds.append(float(q["wheel_speed_fl_mps"]))
                if "dbw_cmd_timeout" in q:
                    timeouts.append(bool(q["dbw_cmd_timeout"]))
        return ecu, speeds, timeouts
    finally:
        ecu_bus.shutdown()
        daemon_bus.shutdown()


def test_dbw_timeout_brakes_the_car_to_a_stop_when_the_daemon_dies() -> None:
    # commands until 2 s (the daemon is killed), then nothing; 10 s in all
    ecu, speeds, timeouts = _run_with_commands(2000, 10_000)
    vehicle = ecu.world.vehicle
    assert vehicle.mode is DbwMode.STOPPING
    assert vehicle.dbw_output.command.brake_pct > 0.0  # the kit holds it braked
    assert vehicle.state.speed_mps < 0.05
    assert speeds[-1] == 0.0  # the wheel-speed frames say so too
    assert speeds[150] > 14.0  # at 1.5 s it was still at speed
    assert timeouts[0] and not any(timeouts[2:95]) and all(timeouts[-100:])
    # the ground-truth log: stopped within a few seconds of the timeout
    log = vehicle_log(ecu)
    stopped = log["t_s"][log["speed"] < 0.05]
    assert stopped.size and 2.2 < stopped[0] < 7.0


def test_without_the_timeout_the_car_keeps_its_speed() -> None:
    # the control run for the test above: the same commands never stop
    ecu, speeds, timeouts = _run_with_commands(None, 6000)
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    assert ecu.world.vehicle.state.speed_mps > 13.0
    assert min(speeds) > 13.0
    assert not any(timeouts[2:])  # the first says no command yet


def vehicle_log(ecu: EcuEmulator) -> dict[str, np.ndarray]:
    a = ecu.world.log.arrays()
    return {"t_s": a["t_s"], "speed": a["ego"][:, 3]}


def test_driver_brake_override_disengages_and_shows_on_the_bus(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    mapping = default_mapping().bind(codec)
    driver = DriverScript(
        [
            DriverEvent(t_s=0.05, engage_button=True),
            DriverEvent(t_s=0.25),
            DriverEvent(t_s=1.0, brake_pedal_pct=30.0),
            DriverEvent(t_s=1.5),
        ]
    )
    ecu = EcuEmulator(ecu_bus, _world(), driver=driver)
    commander = Commander(daemon_bus, codec)
    seen: list[tuple[int, dict[str, float | int | bool]]] = []
    for k in range(1, 1301):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            seen.append((k, mapping.inputs_from(codec.decode(msg.arbitration_id, msg.data))))
        if k == 900:
            assert ecu.world.vehicle.mode is DbwMode.ENABLED
    assert ecu.world.vehicle.mode is DbwMode.DISABLED
    after = [q for k, q in seen if k > 1100]
    assert any(q.get("brake_pressed") is True and q.get("brake_pedal_pct", 0) > 29 for q in after)
    assert any(q.get("override_brake") is True and q.get("dbw_enabled") is False for q in after)


def test_steering_torque_override(buses: tuple[can.BusABC, can.BusABC]) -> None:
    ecu_bus, daemon_bus = buses
    driver = DriverScript(
        [
            DriverEvent(t_s=0.05, engage_button=True),
            DriverEvent(t_s=0.25),
            DriverEvent(t_s=0.6, steer_torque_nm=5.0),
        ]
    )
    ecu = EcuEmulator(ecu_bus, _world(), driver=driver)
    commander = Commander(daemon_bus, Codec.default())
    _engage(ecu, commander, daemon_bus, 550)
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    for k in range(551, 800):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
        _drain(daemon_bus)
    assert ecu.world.vehicle.mode is DbwMode.DISABLED
    assert ecu.world.vehicle.dbw_output.status.override_steer


def test_engage_on_request_presses_the_button_once(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    # the driver never presses by script; the daemon starts asking at 3 s
    ecu_bus, daemon_bus = buses
    ecu = EcuEmulator(ecu_bus, _world(engage_at_s=None), engage_on_request=True)
    commander = Commander(daemon_bus, Codec.default())
    for k in range(1, 3000):
        ecu.step(k * MS)
    assert ecu.world.vehicle.mode is not DbwMode.ENABLED
    _engage_from = 3000
    for k in range(_engage_from, _engage_from + 500):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
        _drain(daemon_bus)
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    # a CANCEL-free disengagement (enable_request false) needs a new press: none comes
    commander.enable_request = False
    for k in range(_engage_from + 500, _engage_from + 700):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
    commander.enable_request = True
    for k in range(_engage_from + 700, _engage_from + 1200):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
    assert ecu.world.vehicle.mode is DbwMode.DISABLED


def test_step_backwards_is_an_error(buses: tuple[can.BusABC, can.BusABC]) -> None:
    from drive.sim.errors import SimError

    ecu = EcuEmulator(buses[0], _world())
    ecu.step(10 * MS)
    with pytest.raises(SimError, match="backwards"):
        ecu.step(5 * MS)


def test_stepping_on_the_frame_grid_sends_every_frame_at_its_slot(channel: str) -> None:
    # a bench stepping 10 ms at a time gets the same frames as one stepping every 1 ms
    sent: dict[int, list[tuple[int, bytes]]] = {}
    for step_ms in (1, 10):
        ecu_bus = can.Bus(interface="virtual", channel=f"{channel}-{step_ms}")
        rx = can.Bus(interface="virtual", channel=f"{channel}-{step_ms}")
        try:
            ecu = EcuEmulator(ecu_bus, _world())
            for k in range(step_ms, 1001, step_ms):
                ecu.step(k * MS)
            sent[step_ms] = [(m.arbitration_id, bytes(m.data)) for m in _drain(rx)]
            assert not any(ecu.skipped_slots.values())
        finally:
            ecu_bus.shutdown()
            rx.shutdown()
    # one second: four 10 ms messages (wheel speeds front and rear, IMU, steering) + two 20 ms ones
    assert len(sent[1]) == 4 * 100 + 2 * 50
    assert sent[10] == sent[1]


def test_a_scheduled_fault_shows_in_dbw_status_and_stops_the_car(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    from drive.sim.dbw import FaultCode

    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    mapping = default_mapping().bind(codec)
    ecu = EcuEmulator(ecu_bus, _world())
    ecu.schedule_fault(1.0, FaultCode.BRAKE)
    commander = Commander(daemon_bus, codec)
    commander.throttle_pct = ecu.world.vehicle.plant.steady_state_throttle_pct(15.0)
    codes: list[tuple[int, int]] = []
    for k in range(1, 1201):
        if k % 20 == 0:
            commander.send()
        ecu.step(k * MS)
        for msg in _drain(daemon_bus):
            q = mapping.inputs_from(codec.decode(msg.arbitration_id, msg.data))
            if "dbw_fault_code" in q:
                codes.append((k, int(q["dbw_fault_code"])))
        if k == 999:
            assert ecu.world.vehicle.mode is DbwMode.ENABLED
    assert ecu.world.vehicle.mode is DbwMode.STOPPING
    assert all(code == 0 for k, code in codes if k < 1000)
    assert [code for k, code in codes if k > 1000] == [1] * len([k for k, _ in codes if k > 1000])
    assert ecu.world.vehicle.dbw_output.command.brake_pct > 0.0


def test_a_foreign_flood_does_not_delay_the_commands(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    # 4 foreign frames every ms (4000/s, more than the 3650/s that fill 500 kbit/s beside the
    # DBC's traffic) on a bus whose interface filters in Python, set up as `amdrive sim` does
    from drive.bench.busload_flood import plan_flood

    ecu_bus, daemon_bus = buses
    codec = Codec.default()
    ecu = EcuEmulator(ecu_bus, _world())
    assert ecu.install_filters() is False  # virtual: no kernel filter, the kit's own instead
    commander = Commander(daemon_bus, codec)
    _, pool = plan_flood()
    sent = foreign = 0
    late_ms: list[int] = []
    for k in range(1, 3001):
        for _ in range(4):
            daemon_bus.send(pool[foreign % len(pool)])
            foreign += 1
        if k % 20 == 0:
            commander.send()
            sent += 5
            if k == 1500:
                commander.throttle_pct = 12.5
        ecu.step(k * MS)
        _drain(daemon_bus)
        if ecu.stats.rx_frames < sent:
            late_ms.append(k)  # a command frame still queued behind foreign ones
    assert late_ms == []
    assert ecu.stats.rx_frames == sent == 5 * 150
    assert ecu.stats.rx_filtered == foreign == 4 * 3000
    assert ecu.monitor.errors.good == sent  # nothing foreign reached the parser
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    assert ecu.world.vehicle.dbw_output.command.throttle_pct == pytest.approx(12.5)


def _engaged(
    buses: tuple[can.BusABC, can.BusABC],
) -> tuple[EcuEmulator, Commander, can.BusABC, int]:
    """The emulator with its kit enabled by a commander (amdrive) on the daemon's bus: the
    emulator, the commander, that bus and the last ms stepped."""
    ecu_bus, daemon_bus = buses
    ecu = EcuEmulator(ecu_bus, _world())
    amdrive = Commander(daemon_bus, Codec.default())
    t = _engage(ecu, amdrive, daemon_bus, 300)
    assert ecu.world.vehicle.mode is DbwMode.ENABLED
    return ecu, amdrive, daemon_bus, t


def _run(
    ecu: EcuEmulator, t_ms: int, ms: int, each_ms: Callable[[int], None], daemon_bus: can.BusABC
) -> list[tuple[DbwMode, float]]:
    """Step ``ms`` ms from ``t_ms``, calling ``each_ms(k)`` first; the kit's mode and brake
    command at every ms."""
    seen = []
    for k in range(t_ms + 1, t_ms + ms + 1):
        each_ms(k)
        ecu.step(k * MS)
        _drain(daemon_bus)
        vehicle = ecu.world.vehicle
        seen.append((vehicle.mode, vehicle.dbw_output.command.brake_pct))
    return seen


def test_a_second_sender_of_the_command_frames_latches_command_integrity_and_never_drives(
    buses: tuple[can.BusABC, can.BusABC], channel: str
) -> None:
    ecu, amdrive, daemon_bus, t = _engaged(buses)
    other_bus = can.Bus(interface="virtual", channel=channel)
    try:
        other = Commander(other_bus, Codec.default())  # valid frames, its own counters
        other.brake_pct = 80.0

        def both(k: int) -> None:
            if k % 20 == 0:
                amdrive.send()
            elif k % 20 == 10:
                other.send()

        seen = _run(ecu, t, 200, both, daemon_bus)
    finally:
        other_bus.shutdown()
    kit = ecu.world.vehicle.dbw
    assert kit.fault is FaultCode.COMMAND_INTEGRITY
    assert "second sender" in kit.fault_detail
    assert ecu.world.vehicle.mode is DbwMode.STOPPING
    # the other sender's 80 % brake never reached the actuator while the kit was enabled
    assert max(b for mode, b in seen if mode is DbwMode.ENABLED) == pytest.approx(0.0)
    # it stopped within a few of the other sender's frames (one every 20 ms)
    first_stop = next(i for i, (mode, _) in enumerate(seen) if mode is DbwMode.STOPPING)
    assert first_stop < 100


def test_one_lost_command_frame_is_not_a_second_sender(
    buses: tuple[can.BusABC, can.BusABC],
) -> None:
    ecu, amdrive, daemon_bus, t = _engaged(buses)

    def one_lost(k: int) -> None:
        if k % 20 == 0:
            if k == t + 40:
                amdrive.mapping.encode(amdrive.quantities())  # sent, then lost on the bus
                amdrive.brake_pct = 30.0  # a new command from the next frame on
                return
            amdrive.send()

    seen = _run(ecu, t, 300, one_lost, daemon_bus)
    kit = ecu.world.vehicle.dbw
    assert kit.fault is FaultCode.NONE and ecu.world.vehicle.mode is DbwMode.ENABLED
    # the frame after the loss breaks the sequence: it and the next counter_resync_frames
    # frames are held (the last good 0 %), the one after them is taken
    held, taken = 20 + 5, 20 * (kit.params.counter_resync_frames + 2) + 5
    assert seen[40 + held][1] == pytest.approx(0.0)
    assert seen[40 + taken][1] == pytest.approx(30.0)


def test_a_log_replayed_beside_the_live_sender_is_refused(
    buses: tuple[can.BusABC, can.BusABC], channel: str
) -> None:
    recorder = can.Bus(interface="virtual", channel=channel)
    try:
        ecu, amdrive, daemon_bus, t = _engaged(buses)
        recorded = [m for m in _drain(recorder) if m.arbitration_id == 0x101]  # BRAKE_CMD
        assert len(recorded) >= 10
        replay = iter(recorded)

        def live_and_replay(k: int) -> None:
            if k % 20 == 0:
                amdrive.send()
            elif k % 20 == 10:
                recorder.send(next(replay))  # old counters, old (valid) checksums

        _run(ecu, t, 200, live_and_replay, daemon_bus)
    finally:
        recorder.shutdown()
    kit = ecu.world.vehicle.dbw
    assert kit.fault is FaultCode.COMMAND_INTEGRITY and "second sender" in kit.fault_detail
