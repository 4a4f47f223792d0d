"""The bench's runs as tasks on a Dask cluster (``amdrive bench scenarios --scheduler/--cluster``).

Every (scenario, actuator model, seed) is one task. A task runs on whatever machine its worker
is on, with no shared filesystem: it writes its frame log to a temporary folder there and
returns it with its summary row and the series the plots need (:class:`TaskResult`); the
client writes the logs beside ``summary.json`` as a local run does. Dask reruns the task of a
worker that died (``distributed.scheduler.allowed-failures``); a run that raises, or whose
task fails for good, becomes a row with its error (:func:`error_row`), never a gap.

``distributed`` is the optional extra ``cluster`` (``pip install 'amdrive[cluster]'`` on the
client and on every worker, the same version of amdrive).
"""

from __future__ import annotations

import dataclasses
import tempfile
import traceback
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drive.errors import DriveError

#: ``--cluster local:N``
LOCAL_PREFIX = "local:"


@dataclass(frozen=True)
class TaskResult:
    """What a task sends back: the run (``None`` if it raised), its frame log, or the error."""

    name: str
    result: Any  # drive.bench.scenarios.RunResult | None
    frame_log: bytes
    error: str = ""


def run_task(
    run: Callable[..., Any], name: str, args: tuple[Any, ...], kwargs: dict[str, Any]
) -> TaskResult:
    """``run(*args, out_dir=<a temporary folder>, **kwargs)`` on a worker; its frame log
    ``<name>.log`` read back. An exception is returned as the error's text, not raised: the
    run's row then says what went wrong (a raised task would be retried as if its worker had
    died)."""
    with tempfile.TemporaryDirectory(prefix="amdrive-task-") as tmp:
        try:
            result = run(*args, out_dir=Path(tmp), **kwargs)
        except Exception as e:  # any failure of the run is its row's error
            where = traceback.extract_tb(e.__traceback__)[-1]
            at = f"{Path(where.filename).name}:{where.lineno}"
            return TaskResult(name, None, b"", f"{type(e).__name__}: {e} (at {at})")
        log = Path(tmp) / f"{name}.log"
        return TaskResult(name, result, log.read_bytes() if log.exists() else b"")


def parse_target(scheduler: str | None, cluster: str | None) -> tuple[str, int | str]:
    """``("local", N)`` for ``--cluster local:N``, ``("scheduler", address)`` for
    ``--scheduler``; a :class:`ValueError` naming the flag otherwise."""
    if scheduler is not None and cluster is not None:
        raise ValueError("--scheduler and --cluster: give one of them")
    if cluster is not None:
        if not cluster.startswith(LOCAL_PREFIX):
            raise ValueError(f"--cluster: expected local:N, got {cluster!r}")
        count = cluster[len(LOCAL_PREFIX) :]
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"--cluster: N must be a whole number >= 1, got {count!r}")
        return "local", int(count)
    if scheduler is None or not scheduler.strip():
        raise ValueError("--scheduler: expected an address such as tcp://HOST:8786")
    return "scheduler", scheduler.strip()


#: a worker's Dask settings for the bench: no statistical profiler (it samples the running
#: task's stack every 10 ms, for a dashboard the bench does not start); the README's worker
#: command sets the same by its environment variable
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


@contextmanager
def client_for(target: tuple[str, int | str], *, timeout_s: float = 30.0) -> Iterator[Any]:
    """A ``distributed.Client`` of ``target`` (:func:`parse_target`); a ``LocalCluster`` of
    single-threaded worker processes is started for ``local`` and closed after (with
    :data:`WORKER_CONFIG`). A scheduler that does not answer within ``timeout_s`` is a
    :class:`~drive.errors.DriveError`."""
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError as e:
        raise DriveError(
            "--scheduler/--cluster need Dask's distributed: pip install 'amdrive[cluster]'"
        ) from e
    kind, value = target
    if kind == "local":
        with (
            dask.config.set(WORKER_CONFIG),
            LocalCluster(
                n_workers=int(value),
                threads_per_worker=1,
                processes=True,
                dashboard_address=None,
            ) as cluster,
            Client(cluster) as client,
        ):
            yield client
        return
    try:
        client = Client(str(value), timeout=timeout_s)
    except OSError as e:
        raise DriveError(f"--scheduler: no Dask scheduler at {value}: {e}") from e
    with client:
        yield client


def map_runs(
    client: Any,
    run: Callable[..., Any],
    tasks: Sequence[tuple[str, tuple[Any, ...]]],
    kwargs: dict[str, Any],
    on_done: Callable[[TaskResult], None] = lambda _r: None,
) -> list[TaskResult]:
    """Every ``(name, args)`` of ``tasks`` as a task (:func:`run_task`), in ``tasks``' order.

    The tasks' keys are the run names under one campaign id, so that two campaigns on one
    scheduler never share a result. ``on_done`` gets each result as it arrives (in any order)
    with its frame log, which is not kept after it (the caller writes it: a campaign's logs
    are gigabytes), nor is the task's result on the cluster. A task that failed for good (its
    worker died more often than the scheduler allows) is a :class:`TaskResult` with the error.
    """
    from distributed import as_completed

    campaign = uuid.uuid4().hex[:12]
    futures = [
        client.submit(run_task, run, name, args, kwargs, key=f"amdrive-{campaign}-{name}")
        for name, args in tasks
    ]
    order = {f.key: i for i, f in enumerate(futures)}
    out: list[TaskResult | None] = [None] * len(futures)
    for future in as_completed(futures):
        name = tasks[order[future.key]][0]
        try:
            res: TaskResult = future.result()
        except Exception as e:  # the task failed for good: its row says so
            res = TaskResult(name, None, b"", f"task failed: {type(e).__name__}: {e}")
        on_done(res)
        out[order[future.key]] = dataclasses.replace(res, frame_log=b"")
        future.release()
    return [r for r in out if r is not None]


def error_row(name: str, fields: dict[str, Any], error: str) -> dict[str, Any]:
    """The summary row of a run that did not finish: what it was (``fields``: scenario,
    actuator, seed, ...) and why; no metric (``collision`` unknown: ``None``)."""
    return {**fields, "collision": None, "error": error, "run": name}
