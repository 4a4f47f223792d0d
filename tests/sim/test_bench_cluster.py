"""The bench's runs on a Dask cluster: a real ``dask scheduler`` and ``dask worker`` processes on
loopback ports, a ``LocalCluster``, and one process give the same rows and frame logs."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

pytest.importorskip("distributed")

from distributed import Client

from drive.bench.actuator_id import fixed_identification
from drive.bench.cluster import TaskResult, map_runs, parse_target
from drive.bench.scenarios import bench_scenarios, run_name, run_scenario

ROOT = Path(__file__).resolve().parents[2]
#: what a run's wall clock sets (the rest of a row is the same wherever it ran)
TIMING_KEYS = ("wall_s", "realtime_factor", "solve_ms_p50", "solve_ms_p99", "solve_ms_max")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _dask(workers: int) -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """``dask scheduler`` and ``workers`` single-threaded ``dask worker`` processes (no nanny:
    the process is the worker) on loopback; their address and the worker processes."""
    dask = str(Path(sys.executable).with_name("dask"))
    address = f"tcp://127.0.0.1:{_free_port()}"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    quiet: dict[str, Any] = {"env": env, "stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    port = address.rsplit(":", 1)[1]
    procs = [
        subprocess.Popen(
            [dask, "scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard"], **quiet
        )
    ]
    try:
        with Client(address, timeout=60) as client:
            procs += [
                subprocess.Popen(
                    [dask, "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                    **quiet,
                )
                for _ in range(workers)
            ]
            client.wait_for_workers(workers, timeout=120)
        yield address, procs[1:]
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


def _campaign(out: Path, cluster: tuple[str, int | str] | None) -> dict[str, Any]:
    _, doc = bench_scenarios(
        ["lane-change"],
        ["first-order"],
        seeds=2,
        short=True,
        duration_s=1.5,
        latency_s=0.1,
        ident=fixed_identification(),
        out_dir=out,
        cluster=cluster,
    )
    return doc


def _rows(doc: dict[str, Any]) -> str:
    """The rows without their wall-clock figures and paths, as JSON (NaN equals NaN there)."""
    rows = [
        {k: v for k, v in r.items() if k not in (*TIMING_KEYS, "frame_log")} for r in doc["runs"]
    ]
    return json.dumps(rows, sort_keys=True)


def test_a_scheduler_a_local_cluster_and_one_process_give_the_same_rows(tmp_path: Path) -> None:
    one = _campaign(tmp_path / "one", None)
    with _dask(2) as (address, _):
        remote = _campaign(tmp_path / "scheduler", parse_target(address, None))
    local = _campaign(tmp_path / "local", parse_target(None, "local:2"))
    assert len(one["runs"]) == 2 and not any(r.get("error") for r in one["runs"])
    assert _rows(remote) == _rows(one) == _rows(local)
    assert remote["settings"]["cluster"] == f"scheduler:{address}"
    # the frame logs came back with the rows, byte for byte, where the client asked
    for row in one["runs"]:
        name = Path(row["frame_log"]).name
        logs = [(tmp_path / where / name).read_bytes() for where in ("one", "scheduler", "local")]
        assert logs[0] and logs[0] == logs[1] == logs[2]
    assert {Path(r["frame_log"]).parent.name for r in remote["runs"]} == {"scheduler"}


def test_a_killed_worker_loses_no_run_and_a_failing_run_is_a_row(tmp_path: Path) -> None:
    def crash(*args: Any, out_dir: Path, **kwargs: Any) -> Any:
        raise RuntimeError("no such vehicle")

    ident = fixed_identification()
    from drive.sim.scenarios import scenario_variants

    variants = scenario_variants("lane-change", 4, overrides={"duration_s": 1.5})
    tasks = [(run_name(sc, "first-order"), (sc, "first-order", ident)) for sc in variants]
    with _dask(2) as (address, workers), Client(address) as client:
        pids = {pid: a for a, pid in client.run(os.getpid).items()}
        logs: dict[str, bytes] = {}
        lost: list[str] = []  # the runs the killed worker held when it died

        def kill_one(result: TaskResult) -> None:
            logs[result.name] = result.frame_log
            if lost:
                return
            busy = client.processing()
            for proc in workers:  # a worker dies in the middle of a run
                if busy.get(pids[proc.pid]):
                    lost.extend(str(k) for k in busy[pids[proc.pid]])
                    os.kill(proc.pid, signal.SIGKILL)
                    assert proc.wait(timeout=10) == -signal.SIGKILL
                    return

        done = map_runs(client, run_scenario, tasks, {"latency_s": 0.1}, on_done=kill_one)
        failed = map_runs(client, crash, tasks[:1], {})
    assert lost, "no worker was running a task to kill"
    assert any(name in key for key in lost for name, _ in tasks)
    assert [r.name for r in done] == [name for name, _ in tasks]  # every run, once, in order
    assert all(r.result is not None and not r.error for r in done)
    assert sorted(logs) == sorted(name for name, _ in tasks) and all(logs.values())
    assert not any(r.frame_log for r in done)  # handed to on_done, not kept for the campaign
    assert failed[0].result is None and "RuntimeError: no such vehicle" in failed[0].error
    assert re.search(r"\(at \S+:\d+\)$", failed[0].error)  # where it failed


@pytest.mark.parametrize(
    ("scheduler", "cluster", "message"),
    [
        ("tcp://h:1", "local:2", "give one of them"),
        (None, "remote:2", "expected local:N"),
        (None, "local:0", "N must be a whole number >= 1"),
        ("  ", None, "expected an address"),
    ],
)
def test_a_bad_cluster_flag_names_the_flag(
    scheduler: str | None, cluster: str | None, message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        parse_target(scheduler, cluster)


def test_no_scheduler_at_the_address_is_a_clear_error(tmp_path: Path) -> None:
    from drive.bench.cluster import client_for
    from drive.errors import DriveError

    start = time.monotonic()
    with pytest.raises(DriveError, match="no Dask scheduler at"):
        with client_for(("scheduler", f"tcp://127.0.0.1:{_free_port()}"), timeout_s=3.0):
            pass
    assert time.monotonic() - start < 30
