"""Helpers for tests on Zenoh over loopback: free ports and peer sessions."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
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


@contextmanager
def publishing_peer(
    keys: Sequence[str], payloads: Callable[[int], Sequence[bytes]], period_s: float
) -> Iterator[str]:
    """A peer on a free loopback port putting ``payloads(i)`` (one per key of ``keys``) every
    ``period_s``, ``i`` counting from 0; yields its endpoint."""
    port = free_port()
    stop = threading.Event()
    with peer(port) as session:
        pubs = [session.declare_publisher(k) for k in keys]

        def run() -> None:
            i = 0
            while not stop.is_set():
                for pub, payload in zip(pubs, payloads(i), strict=True):
                    pub.put(payload)
                i += 1
                stop.wait(period_s)

        thread = threading.Thread(target=run)
        thread.start()
        try:
            yield f"tcp/127.0.0.1:{port}"
        finally:
            stop.set()
            thread.join()
            for pub in pubs:
                pub.undeclare()
