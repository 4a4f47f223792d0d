"""python-can's ``socketcan`` interface on a real vcan interface (the kernel's SocketCAN).

These run where the kernel has vcan — natively, or in the qemu guest of ``tests/vcan_guest``
(one boot for all of them). They pin down the kernel and python-can behaviour that the bus
layer relies on: delivery between sockets, filters applied in the kernel, error frames, and
what python-can raises when the interface goes down, comes back, or disappears.
"""

from __future__ import annotations

import errno
import socket
import struct
from collections.abc import Iterator
from typing import Any

import can
import pytest

from tests.vcan_guest.plugin import ensure_vcan, ip

pytestmark = pytest.mark.vcan

_RECV_TIMEOUT_S = 2.0
# struct can_filter {canid_t can_id; canid_t can_mask;} from <linux/can.h>
_CAN_FILTER = struct.Struct("=II")
_SOL_CAN_RAW = socket.SOL_CAN_BASE + socket.CAN_RAW


def _bus(channel: str, **kwargs: Any) -> can.BusABC:
    return can.Bus(interface="socketcan", channel=channel, **kwargs)


@pytest.fixture
def pair(vcan_channel: str) -> Iterator[tuple[can.BusABC, can.BusABC]]:
    tx, rx = _bus(vcan_channel), _bus(vcan_channel)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def _drain(bus: can.BusABC) -> list[can.Message]:
    frames = []
    while (msg := bus.recv(timeout=0.2)) is not None:
        frames.append(msg)
    return frames


def test_standard_and_extended_frames_arrive_unchanged(
    pair: tuple[can.BusABC, can.BusABC], vcan_channel: str
) -> None:
    tx, rx = pair
    sent = [
        can.Message(arbitration_id=0x0B0, data=bytes(range(8)), is_extended_id=False),
        can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False),
        can.Message(arbitration_id=0x18DAF110, data=b"\x02\x10\x03", is_extended_id=True),
        can.Message(arbitration_id=0x123, is_remote_frame=True, dlc=4, is_extended_id=False),
    ]
    for msg in sent:
        tx.send(msg)
    received = [rx.recv(timeout=_RECV_TIMEOUT_S) for _ in sent]
    for want, got in zip(sent, received, strict=True):
        assert got is not None
        # python-can's is_rx is "not MSG_DONTROUTE", and the kernel sets MSG_DONTROUTE on every
        # frame created on this host: on vcan all frames read is_rx=False (see below).
        want.is_rx = False
        assert got.equals(want, timestamp_delta=None, check_channel=False)
        assert got.channel == vcan_channel
        assert got.timestamp > 0


def test_sender_does_not_see_its_own_frame_unless_asked(vcan_channel: str) -> None:
    plain, own = _bus(vcan_channel), _bus(vcan_channel, receive_own_messages=True)
    try:
        plain.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False))
        own.send(can.Message(arbitration_id=0x101, data=b"\x02", is_extended_id=False))
        own_frames = _drain(own)
        plain_frames = _drain(plain)
    finally:
        plain.shutdown()
        own.shutdown()
    # own sees the other socket's frame and, asked for it, its own one. On vcan every frame is
    # local, so python-can reports is_rx=False for both: a log's Rx/Tx direction cannot come
    # from is_rx there (on a real can0, frames from other nodes read is_rx=True).
    assert [(m.arbitration_id, m.is_rx) for m in own_frames] == [(0x100, False), (0x101, False)]
    assert [(m.arbitration_id, m.is_rx) for m in plain_frames] == [(0x101, False)]


def test_can_fd_frame_round_trip(vcan_channel: str) -> None:
    tx, rx = _bus(vcan_channel, fd=True), _bus(vcan_channel, fd=True)
    try:
        sent = can.Message(
            arbitration_id=0x0C0, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
            is_extended_id=False,
        )  # fmt: skip
        tx.send(sent)
        got = rx.recv(timeout=_RECV_TIMEOUT_S)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert got is not None
    sent.is_rx = False  # local frame, see test_standard_and_extended_frames_arrive_unchanged
    assert got.equals(sent, timestamp_delta=None, check_channel=False)


def test_kernel_filter_passes_only_matching_ids(vcan_channel: str) -> None:
    filters = [
        {"can_id": 0x0B0, "can_mask": 0x7F0, "extended": False},  # 0x0B0..0x0BF
        {"can_id": 0x18DAF110, "can_mask": 0x1FFFFFFF, "extended": True},
    ]
    tx, rx = _bus(vcan_channel), _bus(vcan_channel, can_filters=filters)
    try:
        # python-can hands the filters to the kernel (CAN_RAW_FILTER) and then trusts it; it
        # adds CAN_EFF_FLAG to each mask so a standard filter never matches an extended frame.
        assert rx._is_filtered  # type: ignore[attr-defined]
        raw = rx.socket.getsockopt(  # type: ignore[attr-defined]
            _SOL_CAN_RAW, socket.CAN_RAW_FILTER, 2 * _CAN_FILTER.size
        )
        assert list(_CAN_FILTER.iter_unpack(raw)) == [
            (0x0B0, 0x7F0 | socket.CAN_EFF_FLAG),
            (0x18DAF110 | socket.CAN_EFF_FLAG, 0x1FFFFFFF | socket.CAN_EFF_FLAG),
        ]
        for arbitration_id, extended in [
            (0x0AF, False), (0x0B0, False), (0x0B1, False), (0x0BF, False), (0x0C0, False),
            (0x1B0, False), (0x0B0, True), (0x18DAF110, True), (0x18DAF111, True),
        ]:  # fmt: skip
            tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=extended))
        got = [(m.arbitration_id, m.is_extended_id) for m in _drain(rx)]
    finally:
        tx.shutdown()
        rx.shutdown()
    assert got == [(0x0B0, False), (0x0B1, False), (0x0BF, False), (0x18DAF110, True)]


def test_set_filters_replaces_the_kernel_filter_on_an_open_bus(
    pair: tuple[can.BusABC, can.BusABC],
) -> None:
    tx, rx = pair
    rx.set_filters([{"can_id": 0x101, "can_mask": 0x7FF, "extended": False}])
    for arbitration_id in (0x100, 0x101, 0x102):
        tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False))
    first = [m.arbitration_id for m in _drain(rx)]
    rx.set_filters(None)  # back to receive-all
    for arbitration_id in (0x100, 0x101, 0x102):
        tx.send(can.Message(arbitration_id=arbitration_id, is_extended_id=False))
    second = [m.arbitration_id for m in _drain(rx)]
    assert first == [0x101]
    assert second == [0x100, 0x101, 0x102]


def test_error_frames_reach_python_can_unless_ignored(vcan_channel: str) -> None:
    # vcan loops an error frame written to it back to every socket whose error mask lets it
    # through; python-can sets CAN_RAW_ERR_FILTER to all classes unless ignore_rx_error_frames.
    tx = _bus(vcan_channel)
    rx = _bus(vcan_channel)
    deaf = _bus(vcan_channel, ignore_rx_error_frames=True)
    error_class = 0x040  # CAN_ERR_BUSOFF from <linux/can/error.h>
    try:
        tx.send(can.Message(arbitration_id=error_class, is_error_frame=True, dlc=8))
        tx.send(can.Message(arbitration_id=0x0B0, data=b"\x00", is_extended_id=False))
        got = _drain(rx)
        deaf_got = _drain(deaf)
    finally:
        for bus in (tx, rx, deaf):
            bus.shutdown()
    assert [(m.is_error_frame, m.arbitration_id) for m in got] == [
        (True, error_class),
        (False, 0x0B0),
    ]
    assert [(m.is_error_frame, m.arbitration_id) for m in deaf_got] == [(False, 0x0B0)]


def test_interface_down_raises_then_the_same_bus_recovers_when_up(
    pair: tuple[can.BusABC, can.BusABC],
    vcan_channel: str,
) -> None:
    tx, rx = pair
    ip("link", "set", vcan_channel, "down")
    with pytest.raises(can.CanOperationError) as sent_down:
        tx.send(can.Message(arbitration_id=0x100, is_extended_id=False))
    assert sent_down.value.error_code == errno.ENETDOWN
    # The kernel also queues ENETDOWN on every socket bound to the interface: recv reports it
    # once, then the socket is quiet again.
    with pytest.raises(can.CanOperationError) as recv_down:
        rx.recv(timeout=_RECV_TIMEOUT_S)
    assert recv_down.value.error_code == errno.ENETDOWN
    assert rx.recv(timeout=0.1) is None

    ip("link", "set", vcan_channel, "up")
    tx.send(can.Message(arbitration_id=0x101, is_extended_id=False))
    got = rx.recv(timeout=_RECV_TIMEOUT_S)
    assert got is not None
    assert got.arbitration_id == 0x101


def test_opening_a_down_interface_works_but_sending_fails(vcan_channel: str) -> None:
    ip("link", "set", vcan_channel, "down")
    bus = _bus(vcan_channel)  # bind() to a down interface succeeds
    try:
        with pytest.raises(can.CanOperationError) as sent:
            bus.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        assert sent.value.error_code == errno.ENETDOWN
    finally:
        bus.shutdown()


def test_vanished_interface_needs_a_new_bus(vcan_channel: str) -> None:
    # Like a USB adapter unplugged: the socket loses its device for good (ENODEV), opening a
    # missing interface fails, and after the interface is back a new bus works.
    old = _bus(vcan_channel)
    try:
        ip("link", "del", vcan_channel)
        with pytest.raises(can.CanOperationError) as recv_gone:
            old.recv(timeout=_RECV_TIMEOUT_S)
        assert recv_gone.value.error_code == errno.ENODEV
        with pytest.raises(OSError) as open_missing:
            _bus(vcan_channel)
        assert open_missing.value.errno == errno.ENODEV

        ensure_vcan(vcan_channel)
        with pytest.raises(can.CanOperationError):
            old.send(can.Message(arbitration_id=0x100, is_extended_id=False))
        new_tx, new_rx = _bus(vcan_channel), _bus(vcan_channel)
        try:
            new_tx.send(can.Message(arbitration_id=0x102, is_extended_id=False))
            got = new_rx.recv(timeout=_RECV_TIMEOUT_S)
        finally:
            new_tx.shutdown()
            new_rx.shutdown()
    finally:
        old.shutdown()
    assert got is not None
    assert got.arbitration_id == 0x102
