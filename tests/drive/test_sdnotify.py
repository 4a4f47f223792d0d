"""drive.sdnotify: datagrams to $NOTIFY_SOCKET (a real socket) and the watchdog period."""

from __future__ import annotations

import os
import socket
from pathlib import Path

from drive.sdnotify import notify, watchdog_period_s


def test_notify_sends_a_datagram(tmp_path: Path) -> None:
    path = str(tmp_path / "notify.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind(path)
        assert notify("READY=1", env={"NOTIFY_SOCKET": path})
        assert notify("WATCHDOG=1", env={"NOTIFY_SOCKET": path})
        assert server.recv(64) == b"READY=1"
        assert server.recv(64) == b"WATCHDOG=1"


def test_notify_abstract_socket() -> None:
    name = f"amdrive-test-{os.getpid()}"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as server:
        server.bind("\0" + name)
        assert notify("STOPPING=1", env={"NOTIFY_SOCKET": "@" + name})
        assert server.recv(64) == b"STOPPING=1"


def test_notify_outside_systemd_or_to_nobody_is_a_no_op(tmp_path: Path) -> None:
    assert not notify("READY=1", env={})
    assert not notify("READY=1", env={"NOTIFY_SOCKET": str(tmp_path / "nobody.sock")})


def test_watchdog_period() -> None:
    assert watchdog_period_s(env={}) is None
    assert watchdog_period_s(env={"WATCHDOG_USEC": "2000000"}) == 2.0
    assert watchdog_period_s(env={"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    mine = {"WATCHDOG_USEC": "500000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_period_s(env=mine) == 0.5
    assert watchdog_period_s(env={"WATCHDOG_USEC": "x"}) is None
