"""Helpers for tests on Zenoh over loopback: free ports and peer sessions."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import Any

from drive.config import ZenohConfig
from drive.telemetry import open_session


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def peer(port: int, connect: int | None = None) -> Any:
    """A peer session listening on 127.0.0.1:port (and connecting to another)."""
    cfg = ZenohConfig(
        listen=(f"tcp/127.0.0.1:{port}",),
        connect=(f"tcp/127.0.0.1:{connect}",) if connect else (),
    )
    return open_session(cfg)


def wait_for(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll until ``cond()`` (a bound on waiting, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.01)
    return cond()
