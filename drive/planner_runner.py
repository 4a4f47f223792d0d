"""Running the planner in its own process, so a solve can never delay a command frame.

The control loop :meth:`~PlannerRunner.submit` s a planning request (state, goal, obstacles: any
picklable object) and later :meth:`~PlannerRunner.poll` s for the result; neither call blocks.
The worker is a *spawned* process (never forked: a Zenoh session opened in a process forked
after the parent opened one hangs, and a forked copy of the loop's threads is unsafe) that
builds the planner once from ``"module:callable"`` and the config, then solves one request at a
time. A request submitted while the worker is still solving the previous one is refused and
counted as an overrun; the loop keeps following the previous plan and the safety gate bounds
that (fallback). An exception in the planner comes back as an error result; a dead worker is
reported and can be restarted.
"""

from __future__ import annotations

import importlib
import logging
import multiprocessing as mp
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

from drive.errors import DriveError

log = logging.getLogger(__name__)


class PlannerProcessError(DriveError):
    """The planner process could not be started or died."""


@dataclass(frozen=True, slots=True)
class PlanResult:
    """One solve: the plan or the error, and timing measured in the worker."""

    request_id: int
    stamp_ns: int  # the stamp the request was submitted with (the state's time)
    plan: Any | None
    error: str
    solve_time_s: float

    @property
    def ok(self) -> bool:
        """The planner returned a plan (its own ``ok`` says whether it solved)."""
        return self.plan is not None and not self.error


def _load(factory: str) -> Any:
    module_name, _, attr = factory.partition(":")
    if not module_name or not attr:
        raise ValueError(f"planner factory must be 'module:callable', got {factory!r}")
    return getattr(importlib.import_module(module_name), attr)


def _worker(conn: Connection, factory: str, config: Any) -> None:
    """The planner process: build once, then solve requests until the pipe closes."""
    try:
        planner = _load(factory)(config)
    except Exception as e:
        conn.send(("init_error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", ""))
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message is None:
            return
        request_id, stamp_ns, request = message
        t0 = time.perf_counter()
        try:
            plan = planner.plan(request)
            error = ""
        except Exception as e:  # the planner's failure is a result, not a dead worker
            plan = None
            error = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=5)}"
        result = PlanResult(request_id, stamp_ns, plan, error, time.perf_counter() - t0)
        try:
            conn.send(result)
        except (BrokenPipeError, OSError):
            return


class PlannerRunner:
    """A planner in a spawned process, driven without blocking.

    Parameters
    ----------
    factory
        ``"module:callable"``; ``callable(config)`` returns an object with ``plan(request)``.
    config
        Passed to the factory (picklable, e.g. the ``planner`` table of the daemon config).
    start_timeout_s
        How long :meth:`start` waits for the worker to build the planner.
    """

    def __init__(self, factory: str, config: Any, *, start_timeout_s: float = 60.0) -> None:
        self._factory = factory
        self._config = config
        self._start_timeout_s = start_timeout_s
        self._conn: Connection | None = None
        self._proc: Any = None
        self._busy_id: int | None = None
        self._next_id = 0
        self.submitted = 0
        self.overruns = 0
        self.errors = 0

    def start(self) -> None:
        """Spawn the worker and wait until the planner is built."""
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=_worker, args=(child, self._factory, self._config), name="amdrive-planner",
            daemon=True,
        )  # fmt: skip
        proc.start()
        child.close()
        if not parent.poll(self._start_timeout_s):
            proc.kill()
            proc.join(1.0)
            raise PlannerProcessError(f"the planner did not start in {self._start_timeout_s} s")
        try:
            kind, detail = parent.recv()
        except EOFError as e:
            proc.join(1.0)
            raise PlannerProcessError(f"the planner process died (exit {proc.exitcode})") from e
        if kind != "ready":
            proc.join(1.0)
            raise PlannerProcessError(f"the planner could not be built: {detail}")
        self._conn, self._proc = parent, proc
        self._busy_id = None

    @property
    def alive(self) -> bool:
        """The worker is running."""
        return self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """Process id of the worker (``None`` when not started)."""
        return None if self._proc is None else int(self._proc.pid)

    @property
    def busy(self) -> bool:
        """A request is being solved."""
        return self._busy_id is not None

    def submit(self, request: Any, stamp_ns: int) -> bool:
        """Send a request if the worker is idle; return whether it was sent (else overrun)."""
        if self._conn is None or not self.alive:
            raise PlannerProcessError("the planner process is not running")
        if self._busy_id is not None:
            self.overruns += 1
            return False
        request_id = self._next_id
        self._next_id += 1
        try:
            self._conn.send((request_id, stamp_ns, request))
        except (BrokenPipeError, OSError) as e:
            raise PlannerProcessError(f"the planner process is gone: {e}") from e
        self._busy_id = request_id
        self.submitted += 1
        return True

    def poll(self, timeout_s: float = 0.0) -> PlanResult | None:
        """The result of the request in flight if it is done (waits at most ``timeout_s``)."""
        if self._conn is None or self._busy_id is None:
            return None
        try:
            if not self._conn.poll(timeout_s):
                if not self.alive:
                    raise PlannerProcessError(
                        f"the planner process died (exit {self._proc.exitcode})"
                    )
                return None
            result: PlanResult = self._conn.recv()
        except (EOFError, OSError) as e:
            raise PlannerProcessError("the planner process died") from e
        self._busy_id = None
        if not result.ok:
            self.errors += 1
        return result

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the worker (kill it if it does not stop in time)."""
        if self._conn is not None:
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        if self._proc is not None:
            self._proc.join(timeout_s)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(1.0)
        if self._conn is not None:
            self._conn.close()
        self._conn, self._proc, self._busy_id = None, None, None

    def __enter__(self) -> PlannerRunner:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
