"""The socketcan path on a real vcan interface (``pytest -m vcan``, run inside the qemu guest).

``vcan_channel`` (a ``str``, an up vcan interface; the tests run as root and may take it down
and up) is provided by the test harness in ``tests/conftest.py``.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from can_dbc.codec import Codec
from can_dbc.monitor import ReceptionMonitor
from drive.bus import BusConfig, CanLink, can_filters, frame_message, open_bus
from drive.framelog import FrameLog, FrameLogConfig

pytestmark = pytest.mark.vcan

CAN_ERR_CRTL = 0x004  # linux/can/error.h: controller problem, details in data[1]
CAN_ERR_CRTL_RX_WARNING = 0x04


def _wait(predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def _config(channel: str) -> BusConfig:
    return BusConfig(
        interface="socketcan",
        channel=channel,
        reconnect_initial_s=0.05,
        reconnect_max_s=0.4,
        recv_timeout_s=0.05,
    )


def _midrange(codec: Codec, name: str) -> dict[str, float]:
    """A value inside every signal's range, on its raw grid, away from zero."""
    values = {}
    for signal_name in codec.spec(name).payload_signals:
        signal = codec.spec(name).message.get_signal_by_name(signal_name)
        low, high = float(signal.minimum), float(signal.maximum)
        target = low + 0.3 * (high - low)
        values[signal_name] = round(target / signal.scale) * signal.scale
    return values


@pytest.fixture
def sender(vcan_channel: str) -> Iterator[can.BusABC]:
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    yield bus
    bus.shutdown()


def test_every_dbc_message_over_socketcan(vcan_channel: str, sender: can.BusABC) -> None:
    codec = Codec.default()
    ids = [(spec.frame_id, False) for spec in codec.specs]
    receiver = open_bus(_config(vcan_channel), can_filters(ids))
    try:
        for spec in codec.specs:
            values = _midrange(codec, spec.name)
            for _ in range(3):  # three frames: the counter rolls per message
                sender.send(frame_message(codec.encode(spec.name, values)))
        counters: dict[str, list[int]] = {}
        for _ in range(3 * len(codec.specs)):
            got = receiver.recv(2.0)
            assert got is not None, "a frame sent on vcan did not arrive"
            assert got.channel == vcan_channel and not got.is_extended_id and got.dlc == 8
            decoded = codec.decode(got.arbitration_id, got.data)
            assert decoded.signals == pytest.approx(_midrange(codec, decoded.message), abs=1e-6)
            assert decoded.counter is not None
            counters.setdefault(decoded.message, []).append(decoded.counter)
        assert counters == {spec.name: [0, 1, 2] for spec in codec.specs}
    finally:
        receiver.shutdown()


def test_kernel_filters_pass_only_consumed_ids(vcan_channel: str, sender: can.BusABC) -> None:
    codec = Codec.default()
    monitor = ReceptionMonitor(codec)  # consumes the vehicle's five messages
    bus = open_bus(_config(vcan_channel), can_filters(monitor.frame_ids))
    try:
        not_consumed = [
            can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False),
            can.Message(arbitration_id=0x0B1, data=bytes(8), is_extended_id=True),
        ]
        for message in not_consumed:
            sender.send(message)
        sender.send(frame_message(codec.encode("IMU", _midrange(codec, "IMU"))))
        # _recv_internal is below python-can's software filter: what it returns is what the
        # kernel let through, and it reports that the kernel filtered.
        received = []
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            message, kernel_filtered = bus._recv_internal(0.1)
            if message is not None:
                assert kernel_filtered
                received.append(message)
        assert [(m.arbitration_id, m.is_extended_id) for m in received] == [(0x0B1, False)]
    finally:
        bus.shutdown()


def _set_link(channel: str, state: str) -> None:
    subprocess.run(["ip", "link", "set", channel, state], check=True, timeout=10)


def test_link_reconnects_when_the_interface_goes_down_and_up(vcan_channel: str) -> None:
    codec = Codec.default()
    monitor = ReceptionMonitor(codec, ["IMU"])
    link = CanLink(
        _config(vcan_channel),
        [lambda m: monitor.update(m, time.monotonic_ns())],
        filters=can_filters(monitor.frame_ids),
    )
    command = codec.encode("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": 0.0, "THROTTLE_ENABLE": 0})
    link.start()
    try:
        assert link.wait_connected(5.0)
        with can.Bus(interface="socketcan", channel=vcan_channel) as before:
            before.send(frame_message(codec.encode("IMU", _midrange(codec, "IMU"))))
        assert _wait(lambda: monitor.errors.good == 1)

        _set_link(vcan_channel, "down")
        # The kernel reports ENETDOWN on the bound socket; the link drops and reopens it.
        assert _wait(lambda: link.stats.bus_errors >= 1), link.stats
        assert not link.send(frame_message(command))  # nothing goes out while the interface is down
    finally:
        _set_link(vcan_channel, "up")
    try:
        assert _wait(lambda: link.connected and link.stats.connects >= 2), link.stats
        # A fresh sender: the old socket would first report the pending ENETDOWN.
        with can.Bus(interface="socketcan", channel=vcan_channel) as after:

            def received_again() -> bool:
                after.send(frame_message(codec.encode("IMU", _midrange(codec, "IMU"))))
                time.sleep(0.02)
                return monitor.errors.good >= 3

            assert _wait(received_again), (link.stats, monitor.errors)
        assert link.send(frame_message(command))
        assert link.stats.listener_errors == 0
    finally:
        link.stop()


def test_error_frames_are_counted_not_fatal(vcan_channel: str, sender: can.BusABC) -> None:
    codec = Codec.default()
    monitor = ReceptionMonitor(codec, ["IMU"])
    received: list[can.Message] = []
    with CanLink(
        _config(vcan_channel),
        [received.append, lambda m: monitor.update(m, time.monotonic_ns())],
        filters=can_filters(monitor.frame_ids),
    ) as link:
        assert link.wait_connected(5.0)
        error = can.Message(
            arbitration_id=CAN_ERR_CRTL,
            is_error_frame=True,
            is_extended_id=False,
            dlc=8,
            data=bytes([0, CAN_ERR_CRTL_RX_WARNING, 0, 0, 0, 0, 0, 0]),
        )
        sender.send(error)  # vcan lets a raw socket inject an error frame
        for _ in range(2):
            sender.send(frame_message(codec.encode("IMU", _midrange(codec, "IMU"))))
        assert _wait(lambda: monitor.errors.good == 2)
        # Error frames pass the kernel's ID filters (python-can enables CAN_RAW_ERR_FILTER).
        assert link.stats.error_frames == 1
        assert monitor.errors.bad_format == 1
        errors = [m for m in received if m.is_error_frame]
        assert errors and errors[0].data[1] == CAN_ERR_CRTL_RX_WARNING
        assert link.connected and link.stats.bus_errors == 0
        assert monitor.valid("IMU", time.monotonic_ns())


@pytest.mark.skipif(shutil.which("canplayer") is None, reason="can-utils (canplayer) not installed")
def test_frame_log_replays_with_canplayer(
    vcan_channel: str, sender: can.BusABC, tmp_path: Path
) -> None:
    codec = Codec.default()
    path = tmp_path / "drive.log"
    log = FrameLog(FrameLogConfig(path=path, max_bytes=0))
    with CanLink(_config(vcan_channel), [log]) as link:
        assert link.wait_connected(5.0)
        for _ in range(16):
            sender.send(frame_message(codec.encode("IMU", _midrange(codec, "IMU"))))
        assert _wait(lambda: log.frames == 16)
    # link.stop() stopped (flushed and closed) the log.
    assert len(path.read_text().splitlines()) == 16

    monitor = ReceptionMonitor(codec, ["IMU"])
    with can.Bus(interface="socketcan", channel=vcan_channel) as receiver:
        subprocess.run(["canplayer", "-I", str(path)], check=True, timeout=30)
        t0 = time.monotonic_ns()
        for i in range(16):
            got = receiver.recv(2.0)
            assert got is not None, f"canplayer replayed only {i} of 16 frames"
            monitor.update(got, t0 + i)
    assert monitor.errors.good == 16 and monitor.errors.bad_counter == 0
