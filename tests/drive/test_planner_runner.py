"""drive.planner_runner: a spawned planner process, driven without blocking."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from drive.planner_runner import PlannerProcessError, PlannerRunner

FACTORY = "drive_toy_planner:make"


@pytest.fixture(scope="module")
def runner() -> Iterator[PlannerRunner]:
    r = PlannerRunner(FACTORY, {"scale": 3})
    r.start()
    yield r
    r.close()


def test_solves_in_another_process(runner: PlannerRunner) -> None:
    assert runner.submit("pid", stamp_ns=5)
    result = runner.poll(timeout_s=30.0)
    assert result is not None and result.ok and result.stamp_ns == 5
    assert result.plan != os.getpid()
    assert runner.submit(7, stamp_ns=6)
    result = runner.poll(timeout_s=30.0)
    assert result is not None and result.plan == 21 and result.solve_time_s >= 0.0


def test_submit_and_poll_do_not_block_while_solving_and_overruns_count(
    runner: PlannerRunner,
) -> None:
    assert runner.submit(("sleep", 0.5), stamp_ns=1)
    assert runner.busy
    assert runner.poll() is None  # not done yet: returns at once
    before = runner.overruns
    assert not runner.submit(1, stamp_ns=2)  # refused, counted
    assert runner.overruns == before + 1
    result = runner.poll(timeout_s=30.0)
    assert result is not None and result.plan == "slept" and not runner.busy


def test_planner_exception_is_an_error_result(runner: PlannerRunner) -> None:
    runner.submit("fail", stamp_ns=3)
    result = runner.poll(timeout_s=30.0)
    assert result is not None and not result.ok and "solver blew up" in result.error
    assert runner.errors >= 1
    runner.submit(1, stamp_ns=4)  # the worker is still alive
    result = runner.poll(timeout_s=30.0)
    assert result is not None and result.plan == 3


def test_a_dead_worker_is_reported_and_can_be_restarted() -> None:
    r = PlannerRunner(FACTORY, {})
    r.start()
    try:
        r.submit("die", stamp_ns=1)
        with pytest.raises(PlannerProcessError, match="died"):
            r.poll(timeout_s=30.0)
        r.close()
        r.start()
        r.submit(2, stamp_ns=2)
        result = r.poll(timeout_s=30.0)
        assert result is not None and result.plan == 4
    finally:
        r.close()


def test_a_planner_that_cannot_be_built() -> None:
    with pytest.raises(PlannerProcessError, match="bad planner config"):
        PlannerRunner(FACTORY, {"broken": True}).start()
    with pytest.raises(PlannerProcessError, match="module:callable"):
        PlannerRunner("nocolon", {}).start()
