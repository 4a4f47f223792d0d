"""Real time for the control loop (openpilot's ``common/realtime.py``).

:class:`RateKeeper`: the n-th tick is due at ``start + n * period``: waiting for it never
accumulates drift, a late tick is reported with its lag, and when the loop falls more than one
period behind the schedule skips ahead (counting the missed ticks) instead of bursting to catch
up. The clock and the sleep are injected, so tests run on a simulated clock.

:class:`RealtimeConfig` / :func:`config_realtime`: the ``[realtime]`` section of the daemon's
config and what openpilot's ``config_realtime_process(cores, priority)`` does -- the calling
thread pinned to ``cpus`` and run at ``SCHED_FIFO`` ``priority``. Opt-in (``enabled``). The OS
may refuse (no ``CAP_SYS_NICE`` and no ``RLIMIT_RTPRIO``, a CPU not in the machine or the
cgroup): each refusal is returned as a reason, never raised, so the daemon warns, counts it and
runs on without.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Set
from dataclasses import dataclass
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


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
    if not 1 <= priority <= 99:
        return False
    return config_realtime(RealtimeConfig(enabled=True, priority=priority)).fifo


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


class RealtimeConfig(BaseModel):
    """``[realtime]``: the daemon's threads at ``SCHED_FIFO``, pinned (opt-in).

    Applied by the daemon's :meth:`~drive.daemon.Daemon.start` after the planner process has
    started (the planner stays ``SCHED_OTHER``: a solve must not compete with the loop) and
    before the CAN receive and Zenoh threads: they inherit it. All of the process's threads,
    not just the loop's, because of the GIL: a ``SCHED_OTHER`` thread preempted by an ordinary
    process while it holds the GIL would stall the real-time loop behind it (priority
    inversion). On the car the unit grants the right (``LimitRTPRIO=`` in
    ``deploy/amdrive.service``); ``deploy/car.toml`` turns it on.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    enabled: bool = False
    # 1..99; openpilot's control processes run at 51-55, above the kernel's default threads
    priority: Annotated[int, Field(ge=1, le=99)] = 50
    cpus: tuple[Annotated[int, Field(ge=0, le=4095)], ...] = ()  # empty: no pinning
    # the planner process at SCHED_FIFO below the loop (openpilot: plannerd 51 < controlsd 53);
    # None: it stays SCHED_OTHER
    planner_priority: Annotated[int, Field(ge=1, le=98)] | None = None

    @model_validator(mode="after")
    def _planner_below(self) -> RealtimeConfig:
        if self.planner_priority is not None and self.planner_priority >= self.priority:
            raise ValueError(
                f"planner_priority ({self.planner_priority}) must be below priority "
                f"({self.priority}): a solve must never preempt the control loop"
            )
        return self

    @field_validator("cpus")
    @classmethod
    def _unique(cls, value: tuple[int, ...]) -> tuple[int, ...]:
        if len(set(value)) != len(value):
            raise ValueError(f"a CPU is listed twice in {list(value)}")
        return value


@dataclass(frozen=True, slots=True)
class RealtimeOutcome:
    """What :func:`config_realtime` got from the OS."""

    fifo: bool  # the thread runs at SCHED_FIFO now
    pinned: bool  # the thread's affinity is the configured CPUs now
    refused: tuple[str, ...] = ()  # why the OS refused, one reason per refused call

    def as_json(self) -> dict[str, object]:
        """JSON-ready."""
        return {"fifo": self.fifo, "pinned": self.pinned, "refused": list(self.refused)}


def config_realtime(
    cfg: RealtimeConfig,
    *,
    set_affinity: Callable[[int, Set[int]], None] = os.sched_setaffinity,
    set_scheduler: Callable[[int, int, os.sched_param], None] = os.sched_setscheduler,
) -> RealtimeOutcome:
    """Pin the calling thread to ``cfg.cpus`` and run it at ``SCHED_FIFO`` ``cfg.priority``.

    On Linux both apply to the calling thread (pid 0) and are inherited by the threads and
    processes it starts afterwards. Nothing happens when ``cfg.enabled`` is false. The OS calls
    are injected for tests.

    Returns
    -------
    RealtimeOutcome
        What was applied, and each refusal's reason (an ``OSError``'s message): the caller
        warns and counts them; it is never an exception.
    """
    if not cfg.enabled:
        return RealtimeOutcome(fifo=False, pinned=False)
    refused: list[str] = []
    pinned = False
    if cfg.cpus:
        try:
            set_affinity(0, set(cfg.cpus))
            pinned = True
        except (OSError, AttributeError, ValueError) as e:
            refused.append(f"CPU affinity {list(cfg.cpus)} refused: {_reason(e)}")
    why = set_fifo(0, cfg.priority, set_scheduler=set_scheduler)
    if why is not None:
        refused.append(why)
    return RealtimeOutcome(fifo=why is None, pinned=pinned, refused=tuple(refused))


def set_fifo(
    pid: int,
    priority: int,
    *,
    set_scheduler: Callable[[int, int, os.sched_param], None] = os.sched_setscheduler,
) -> str | None:
    """Run ``pid`` (0: the calling thread; else that process's main thread) at ``SCHED_FIFO``.

    Returns None, or why the OS refused (never raises).
    """
    try:
        set_scheduler(pid, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as e:
        return f"SCHED_FIFO priority {priority} refused: {_reason(e)}"
    return None


def _reason(e: BaseException) -> str:
    if isinstance(e, PermissionError):
        return f"{e.strerror or e} (needs CAP_SYS_NICE or LimitRTPRIO)"
    if isinstance(e, OSError) and e.strerror:
        return e.strerror
    return str(e) or type(e).__name__
