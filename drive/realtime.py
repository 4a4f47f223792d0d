"""A rate keeper on an absolute schedule (openpilot's ``common/realtime.py`` idea).

The n-th tick is due at ``start + n * period``: waiting for it never accumulates drift, a late
tick is reported with its lag, and when the loop falls more than one period behind the schedule
skips ahead (counting the missed ticks) instead of bursting to catch up. The clock and the sleep
are injected, so tests run on a simulated clock.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(slots=True)
class RateStats:
    """Counts since start."""

    ticks: int = 0
    late: int = 0  # ticks that started later than lag_tolerance after their due time
    skipped: int = 0  # due times dropped because the loop was more than a period behind
    max_lag_s: float = 0.0


class RateKeeper:
    """Keeps a loop at ``rate_hz``.

    Parameters
    ----------
    rate_hz
        Loop rate.
    lag_tolerance_s
        A tick starting later than this after its due time counts as late.
    clock_ns, sleep_s
        Monotonic clock and sleep (injected for tests).
    """

    def __init__(
        self,
        rate_hz: float,
        *,
        lag_tolerance_s: float = 0.002,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        sleep_s: Callable[[float], None] = time.sleep,
    ) -> None:
        if not rate_hz > 0.0:
            raise ValueError("rate_hz must be > 0")
        self.period_ns = round(1e9 / rate_hz)
        self._tolerance_ns = int(lag_tolerance_s * 1e9)
        self._clock = clock_ns
        self._sleep = sleep_s
        self._next_ns = clock_ns() + self.period_ns
        self.stats = RateStats()

    @property
    def next_due_ns(self) -> int:
        """When the next tick is due."""
        return self._next_ns

    def keep_time(self) -> tuple[int, float]:
        """Sleep until the next tick is due; return ``(due_ns, lag_s)`` of this tick."""
        now = self._clock()
        if self._next_ns > now:
            self._sleep((self._next_ns - now) / 1e9)
            now = self._clock()
        due = self._next_ns
        lag_ns = max(now - due, 0)
        self.stats.ticks += 1
        if lag_ns > self._tolerance_ns:
            self.stats.late += 1
        self.stats.max_lag_s = max(self.stats.max_lag_s, lag_ns / 1e9)
        self._next_ns = due + self.period_ns
        if now >= self._next_ns:
            # already due again (more than a period behind): skip to the next grid point
            # in the future rather than bursting to catch up
            missed = (now - self._next_ns) // self.period_ns + 1
            self._next_ns += missed * self.period_ns
            self.stats.skipped += missed
        return due, lag_ns / 1e9


def enter_realtime(priority: int) -> bool:
    """Run the calling thread (and the threads and processes it starts later) at ``SCHED_FIFO``.

    What ``CPUSchedulingPolicy=fifo`` in the systemd unit does for the whole daemon. Returns
    False (and changes nothing) where the OS refuses (no privilege, no RT scheduler).
    """
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError):
        return False
    return True


def leave_realtime() -> bool:
    """Drop an inherited real-time policy back to ``SCHED_OTHER``; return whether it had one.

    The planner process calls it: a solve must never compete with the control loop at
    real-time priority (a child inherits the daemon's ``SCHED_FIFO`` across fork and exec).
    """
    try:
        if os.sched_getscheduler(0) not in (os.SCHED_FIFO, os.SCHED_RR):
            return False
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        return False
    return True
