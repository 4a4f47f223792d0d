"""The daemon's bus reconnect on a real vcan interface (``pytest -m vcan``, in the qemu guest).

The daemon opens ``[bus]`` itself (socketcan through its CanLink) and runs its real-time loop;
the interface goes down (the kernel reports ENETDOWN: the link drops the bus and keeps trying to
reopen it) and up again: the daemon sends its command frames again, without a restart.
"""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can
import pytest
from drive_foreign_sender import check_a_foreign_sender_is_caught

from can_dbc.codec import Codec
from drive.config import validate_config
from drive.daemon import Daemon

pytestmark = pytest.mark.vcan

HEARTBEAT_ID = 0x110


def _wait(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def _set_link(channel: str, state: str) -> None:
    subprocess.run(["ip", "link", "set", channel, state], check=True, timeout=10)


def _heartbeats(channel: str, timeout_s: float) -> list[can.Message]:
    """Heartbeats received on a fresh socket within ``timeout_s`` (at most 5)."""
    got: list[can.Message] = []
    with can.Bus(interface="socketcan", channel=channel) as bus:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and len(got) < 5:
            msg = bus.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id == HEARTBEAT_ID:
                got.append(msg)
    return got


def test_daemon_resumes_sending_after_the_interface_goes_down_and_up(vcan_channel: str) -> None:
    cfg = validate_config(
        {"bus": {"interface": "socketcan", "channel": vcan_channel}, "zenoh": {"enabled": False}}
    )
    daemon = Daemon(cfg, planner_mode="inline")
    status: list[int] = []
    thread = threading.Thread(target=lambda: status.append(daemon.run()), daemon=True)
    thread.start()
    codec = Codec.default()
    try:
        assert _heartbeats(vcan_channel, 60.0), "the daemon never sent"
        link = daemon.link
        assert link is not None
        sent_before = daemon.counters.tx_frames
        _set_link(vcan_channel, "down")
        try:
            assert _wait(lambda: link.stats.bus_errors >= 1, 10.0), link.stats
            failed = daemon.counters.tx_failed
            assert _wait(lambda: daemon.counters.tx_failed > failed, 5.0)  # it keeps trying
        finally:
            _set_link(vcan_channel, "up")
        assert _wait(lambda: link.connected and link.stats.connects >= 2, 20.0), link.stats
        again = _heartbeats(vcan_channel, 10.0)
        assert len(again) == 5
        # neutral frames (nothing is engaged: no car on this bus), counters rolling, checksums good
        for msg in again:
            signals = codec.decode(msg.arbitration_id, msg.data).signals
            assert signals["ENABLE_REQUEST"] == 0
        assert daemon.counters.tx_frames > sent_before
    finally:
        daemon.request_stop()
        thread.join(20.0)
    assert status == [0]


def test_a_second_socket_sending_our_command_frames_is_caught(
    vcan_channel: str, tmp_path: Path
) -> None:
    # a socket does not receive its own frames: the daemon's never fault it, another's do
    section = {"interface": "socketcan", "channel": vcan_channel}
    check_a_foreign_sender_is_caught(section, tmp_path / "frames.log")
