"""systemd notification (``sd_notify``) without a dependency: a datagram to ``$NOTIFY_SOCKET``.

The unit is ``Type=notify`` with ``WatchdogSec``: the daemon sends ``READY=1`` once the bus,
the planner and Zenoh are up, ``WATCHDOG=1`` from its control loop at least twice per watchdog
period (only while the loop really runs: a stuck loop gets the process restarted), and
``STOPPING=1`` on SIGTERM. Outside systemd (no ``$NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


def _address(env: Mapping[str, str]) -> str | None:
    path = env.get("NOTIFY_SOCKET")
    if not path:
        return None
    if path.startswith("@"):  # abstract namespace
        return "\0" + path[1:]
    return path


def notify(state: str, *, env: Mapping[str, str] | None = None) -> bool:
    """Send one notification (e.g. ``"READY=1"``); return whether it was sent.

    Errors are swallowed (a notification must never stop the daemon) and reported as False.
    """
    address = _address(os.environ if env is None else env)
    if address is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            sock.connect(address)
            sock.sendall(state.encode())
    except OSError:
        return False
    return True


def watchdog_period_s(*, env: Mapping[str, str] | None = None) -> float | None:
    """The watchdog period systemd expects (``WATCHDOG_USEC``), or None if not enabled.

    Honours ``WATCHDOG_PID``: the watchdog is for another process if it names one.
    """
    e = os.environ if env is None else env
    usec = e.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = e.get("WATCHDOG_PID")
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    try:
        value = int(usec)
    except ValueError:
        return None
    return value / 1e6 if value > 0 else None
