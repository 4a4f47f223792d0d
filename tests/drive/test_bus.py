"""The daemon's bus on python-can's ``virtual`` and ``udp_multicast`` interfaces."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus
from pydantic import ValidationError

from can_dbc.codec import Codec
from can_dbc.monitor import ReceptionMonitor
from drive.bus import BusConfig, CanLink, can_filters, frame_message, open_bus
from drive.errors import BusError

IMU = {"YAW_RATE": 1.0, "ACCEL_LON": 0.5, "ACCEL_LAT": -0.25}


def _channel() -> str:
    return f"test-{uuid.uuid4().hex}"


def _config(channel: str, **overrides: object) -> BusConfig:
    return BusConfig.model_validate(
        {
            "interface": "virtual",
            "channel": channel,
            "reconnect_initial_s": 0.01,
            "reconnect_max_s": 0.08,
            "recv_timeout_s": 0.02,
            **overrides,
        }
    )


def _wait(predicate: object, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():  # type: ignore[operator]
            return True
        time.sleep(0.005)
    return False


class Collector(can.Listener):
    def __init__(self) -> None:
        self.messages: list[can.Message] = []
        self.stopped = False

    def on_message_received(self, msg: can.Message) -> None:
        self.messages.append(msg)

    def stop(self) -> None:
        self.stopped = True


@pytest.fixture
def peer() -> Iterator[tuple[str, can.BusABC]]:
    channel = _channel()
    bus = can.Bus(interface="virtual", channel=channel)
    yield channel, bus
    bus.shutdown()


def _imu_message(codec: Codec) -> can.Message:
    return frame_message(codec.encode("IMU", IMU))


def test_filters_pass_only_consumed_ids(peer: tuple[str, can.BusABC]) -> None:
    channel, sender = peer
    codec = Codec.default()
    monitor = ReceptionMonitor(codec)
    filters = can_filters(monitor.frame_ids)
    assert {"can_id": 0x0B1, "can_mask": 0x7FF, "extended": False} in filters
    bus = open_bus(_config(channel), filters)
    try:
        sender.send(can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False))
        sender.send(can.Message(arbitration_id=0x0B1, data=bytes(8), is_extended_id=True))
        sender.send(_imu_message(codec))
        got = bus.recv(1.0)
        assert got is not None and got.arbitration_id == 0x0B1 and not got.is_extended_id
        assert bus.recv(0.05) is None
    finally:
        bus.shutdown()


def test_link_receives_sends_and_feeds_the_monitor(peer: tuple[str, can.BusABC]) -> None:
    channel, other = peer
    codec = Codec.default()
    monitor = ReceptionMonitor(codec, ["IMU"])
    collector = Collector()
    with CanLink(
        _config(channel),
        [collector, lambda m: monitor.update(m, time.monotonic_ns())],
        filters=can_filters(monitor.frame_ids),
    ) as link:
        assert link.wait_connected(5.0)
        for _ in range(3):
            other.send(_imu_message(codec))
        assert _wait(lambda: monitor.errors.good == 3)
        assert monitor.valid("IMU", time.monotonic_ns())
        out = codec.encode("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 5.0, "THROTTLE_ENABLE": 1})
        assert link.send(frame_message(out))
        got = other.recv(1.0)
        assert got is not None and bytes(got.data) == out.data
        assert link.stats.tx_frames == 1 and link.stats.rx_frames == 3
    assert collector.stopped  # stop() reaches the listeners (frame logs flush there)


def test_sent_frames_reach_the_frame_log(peer: tuple[str, can.BusABC], tmp_path: Path) -> None:
    from drive.framelog import FrameLog, FrameLogConfig

    channel, other = peer
    log = FrameLog(FrameLogConfig(path=tmp_path / "drive.log"))
    with CanLink(_config(channel), [log], sent_listeners=[log.log_sent]) as link:
        assert link.wait_connected(5.0)
        other.send(can.Message(arbitration_id=0x0B1, data=bytes(8), is_extended_id=False))
        assert _wait(lambda: log.frames == 1)
        assert link.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    back = list(can.LogReader(tmp_path / "drive.log"))
    assert [(m.arbitration_id, m.is_rx) for m in back] == [(0x0B1, True), (0x100, False)]


def test_a_raising_listener_does_not_kill_the_receive_thread(peer: tuple[str, can.BusABC]) -> None:
    channel, other = peer
    collector = Collector()

    def broken(msg: can.Message) -> None:
        raise RuntimeError("listener bug")

    with CanLink(_config(channel), [broken, collector]) as link:
        assert link.wait_connected(5.0)
        for i in range(5):
            other.send(can.Message(arbitration_id=i, data=bytes(8), is_extended_id=False))
        assert _wait(lambda: len(collector.messages) == 5)
        assert link.stats.listener_errors == 5
        assert link.stats.bus_errors == 0 and link.stats.connects == 1


class FlakyBus(VirtualBus):
    """A real virtual bus whose receive fails while its channel is marked broken."""

    broken: set[str] = set()  # noqa: RUF012 -- shared on purpose: the "cable" of the channel

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self.channel_id in FlakyBus.broken:
            raise can.CanOperationError("Failed to receive: Network is down", 100)
        return super()._recv_internal(timeout)


class FlakyFactory:
    def __init__(self, refuse_first: int = 0) -> None:
        self.refuse = refuse_first
        self.opened: list[FlakyBus] = []
        self.attempts: list[float] = []

    def __call__(
        self, config: BusConfig, filters: Sequence[can.typechecking.CanFilter] | None
    ) -> can.BusABC:
        self.attempts.append(time.monotonic())
        if self.refuse > 0 or config.channel in FlakyBus.broken:
            self.refuse -= 1
            raise BusError("no such device")
        bus = FlakyBus(channel=config.channel, can_filters=filters)
        self.opened.append(bus)
        return bus


def test_reconnects_with_back_off_after_the_bus_fails(peer: tuple[str, can.BusABC]) -> None:
    channel, other = peer
    collector = Collector()
    factory = FlakyFactory(refuse_first=3)
    link = CanLink(_config(channel), [collector], bus_factory=factory)
    link.start()
    try:
        assert link.wait_connected(5.0)
        assert link.stats.open_failures == 3
        # the wait doubles (0.01, 0.02, 0.04 s), and each attempt waited at least that long
        assert list(link.retry_delays_s) == pytest.approx([0.01, 0.02, 0.04])
        gaps = [b - a for a, b in zip(factory.attempts, factory.attempts[1:], strict=False)]
        assert all(g >= 0.99 * d for g, d in zip(gaps, link.retry_delays_s, strict=True))
        other.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert _wait(lambda: len(collector.messages) == 1)

        FlakyBus.broken.add(channel)  # the cable is pulled: recv raises, reopening fails
        assert _wait(lambda: not link.connected)
        assert not link.send(can.Message(arbitration_id=2, data=b"", is_extended_id=False))
        assert _wait(lambda: link.stats.open_failures >= 5)
        FlakyBus.broken.discard(channel)  # plugged back in
        assert _wait(lambda: link.connected)
        other.send(can.Message(arbitration_id=3, data=b"\x03", is_extended_id=False))
        assert _wait(lambda: [m.arbitration_id for m in collector.messages] == [1, 3])
        assert link.stats.connects == 2 and link.stats.bus_errors >= 1
        assert link.stats.tx_dropped == 1
        assert all(
            thread.is_alive() for thread in threading.enumerate() if "Notifier" in thread.name
        )
        assert isinstance(link.last_error, BusError | can.CanOperationError)
    finally:
        FlakyBus.broken.discard(channel)
        link.stop()
    assert all(bus._open is False for bus in factory.opened)  # every bus was shut down
    assert not [t for t in threading.enumerate() if t.name == "can-link"]


def test_bus_config_validation() -> None:
    with pytest.raises(ValidationError, match="interface"):
        BusConfig.model_validate({"interface": "pcan"})
    with pytest.raises(ValidationError, match="reconnect_max_s"):
        BusConfig(reconnect_initial_s=2.0, reconnect_max_s=1.0)
    with pytest.raises(ValidationError, match="own messages"):
        BusConfig(interface="udp_multicast", receive_own_messages=True)
    assert BusConfig().interface == "socketcan" and BusConfig().bitrate == 500_000


def test_open_failure_is_a_bus_error() -> None:
    config = BusConfig(interface="socketcan", channel="amdrive-no-such-if0")
    with pytest.raises(BusError, match="amdrive-no-such-if0"):
        open_bus(config)


_SENDER = """
import sys, time, can
from can_dbc.codec import Codec
codec = Codec.default()
bus = can.Bus(interface="udp_multicast", channel=sys.argv[1], port=int(sys.argv[2]))
time.sleep(0.3)
for i in range(20):
    frame = codec.encode("IMU", {"YAW_RATE": 1.0, "ACCEL_LON": 0.5, "ACCEL_LAT": -0.25})
    bus.send(can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False))
    bus.send(can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False))
    time.sleep(0.005)
bus.shutdown()
"""


def test_udp_multicast_between_processes() -> None:
    group = "239.74.163.2"
    port = 40000 + os.getpid() % 20000  # other test runs on this machine use other ports
    codec = Codec.default()
    monitor = ReceptionMonitor(codec, ["IMU"])
    config = BusConfig(interface="udp_multicast", channel=group, udp_port=port, recv_timeout_s=0.05)
    with CanLink(
        config,
        [lambda m: monitor.update(m, time.monotonic_ns())],
        filters=can_filters(monitor.frame_ids),
    ) as link:
        if not link.wait_connected(5.0):
            pytest.skip(f"udp_multicast unavailable here: {link.last_error}")
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
        subprocess.run(
            [sys.executable, "-c", _SENDER, group, str(port)], check=True, env=env, timeout=60
        )
        assert _wait(lambda: monitor.errors.good == 20, timeout_s=5.0)
    assert monitor.errors.frames == 20  # 0x7FF was filtered out before the monitor
    assert monitor.errors.bad_counter == 0


def _frame(i: int) -> can.Message:
    return can.Message(arbitration_id=0x100, data=bytes([i, 0, 0, 0]), is_extended_id=False)


def test_own_echoes_are_matched_in_order_once_and_a_stranger_is_not_one() -> None:
    from drive.bus import ECHO_MEMORY, _OwnEchoes

    echoes = _OwnEchoes()
    for i in range(3):
        echoes.sent(_frame(i))
    assert echoes.is_echo(_frame(1))  # frame 0's echo was lost: its entry goes with it
    assert not echoes.is_echo(_frame(0))  # so a frame 0 now is another node's
    assert echoes.is_echo(_frame(2)) and not echoes.is_echo(_frame(2))  # once
    assert not echoes.is_echo(_frame(9))  # never sent
    echoes.sent(_frame(4))
    echoes.unsent(_frame(4))  # the send failed: no echo will come
    assert not echoes.is_echo(_frame(4))
    for i in range(ECHO_MEMORY + 1):
        echoes.sent(can.Message(arbitration_id=0x101, data=i.to_bytes(4, "little")))
    assert not echoes.is_echo(can.Message(arbitration_id=0x101, data=(0).to_bytes(4, "little")))
    assert echoes.is_echo(can.Message(arbitration_id=0x101, data=(1).to_bytes(4, "little")))
