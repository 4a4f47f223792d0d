"""drive.realtime: the rate keeper on a simulated clock."""

from __future__ import annotations

import pytest

from drive.realtime import RateKeeper


class SimClock:
    def __init__(self) -> None:
        self.now_ns = 1_000_000_000
        self.sleeps: list[float] = []

    def clock(self) -> int:
        return self.now_ns

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now_ns += round(s * 1e9)


def test_absolute_schedule_does_not_drift() -> None:
    sim = SimClock()
    rk = RateKeeper(50.0, clock_ns=sim.clock, sleep_s=sim.sleep)
    start = sim.now_ns
    dues = []
    for i in range(500):
        sim.now_ns += 3_000_000 + (i % 7) * 1_000_000  # work of 3..9 ms
        due, lag = rk.keep_time()
        dues.append(due)
        assert lag == 0.0
    assert dues[-1] == start + 500 * 20_000_000  # exactly on the grid after 10 s
    assert rk.stats.late == 0 and rk.stats.skipped == 0


def test_late_tick_is_reported_and_a_stall_skips_ahead() -> None:
    sim = SimClock()
    rk = RateKeeper(50.0, clock_ns=sim.clock, sleep_s=sim.sleep)
    rk.keep_time()
    sim.now_ns += 25_000_000  # 5 ms late for the next tick
    _, lag = rk.keep_time()
    assert lag == pytest.approx(0.005)
    assert rk.stats.late == 1
    grid = rk.next_due_ns
    sim.now_ns += 100_000_000  # a 100 ms stall
    rk.keep_time()
    assert rk.stats.skipped == 4
    due, lag = rk.keep_time()
    assert lag == 0.0 and (due - grid) % 20_000_000 == 0
    assert rk.stats.max_lag_s == pytest.approx(0.085)


def test_bad_rate() -> None:
    with pytest.raises(ValueError, match="rate_hz"):
        RateKeeper(0.0)


# -- [realtime]: SCHED_FIFO and CPU affinity (openpilot's config_realtime_process) -----------


@pytest.mark.parametrize(
    ("section", "field"),
    [
        ({"priority": 0}, "realtime.priority"),
        ({"priority": 100}, "realtime.priority"),
        ({"cpus": [1, 1]}, "realtime.cpus"),
        ({"cpus": [-1]}, "realtime.cpus"),
        ({"policy": "rr"}, "realtime.policy"),
        ({"priority": 50, "planner_priority": 50}, "must be below priority"),
    ],
)
def test_a_bad_realtime_section_names_the_field(section: dict[str, object], field: str) -> None:
    from drive.config import validate_config
    from drive.errors import ConfigError

    with pytest.raises(ConfigError, match=field):
        validate_config({"realtime": {"enabled": True, **section}})


def test_realtime_is_opt_in_and_the_car_config_turns_it_on() -> None:
    from pathlib import Path

    from drive.config import DriveConfig, load_config
    from drive.realtime import RealtimeConfig, config_realtime

    assert DriveConfig().realtime.enabled is False

    def never(*_: object) -> None:
        raise AssertionError("called although disabled")

    out = config_realtime(RealtimeConfig(cpus=(0,)), set_affinity=never, set_scheduler=never)
    assert (out.fifo, out.pinned, out.refused) == (False, False, ())
    car = load_config(Path(__file__).parents[2] / "deploy" / "car.toml", env={})
    assert car.realtime.enabled and car.realtime.priority == 50
    assert car.realtime.planner_priority is None  # measured: it starves what feeds the planner
    # the process campaign's daemons run as deployed
    from drive.bench import faults_process as fp

    assert fp.REALTIME_PRIORITY == car.realtime.priority


def test_a_refusal_is_a_reason_not_an_exception() -> None:
    import errno
    import os

    from drive.realtime import RealtimeConfig, config_realtime

    calls: list[tuple[object, ...]] = []

    def no_cpu(pid: int, cpus: object) -> None:
        calls.append(("affinity", pid, cpus))
        raise OSError(errno.EINVAL, os.strerror(errno.EINVAL))

    def no_privilege(pid: int, policy: int, param: os.sched_param) -> None:
        calls.append(("scheduler", pid, policy, param.sched_priority))
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    cfg = RealtimeConfig(enabled=True, priority=42, cpus=(7,))
    out = config_realtime(cfg, set_affinity=no_cpu, set_scheduler=no_privilege)
    assert calls == [("affinity", 0, {7}), ("scheduler", 0, os.SCHED_FIFO, 42)]
    assert out.fifo is False and out.pinned is False
    assert len(out.refused) == 2
    assert "CPU affinity [7]" in out.refused[0] and "Invalid argument" in out.refused[0]
    assert "SCHED_FIFO priority 42" in out.refused[1] and "CAP_SYS_NICE" in out.refused[1]


def _in_thread(fn: object) -> object:
    import threading

    box: list[object] = []
    thread = threading.Thread(target=lambda: box.append(fn()))  # type: ignore[operator]
    thread.start()
    thread.join(60.0)
    assert box, "the thread did not finish"
    return box[0]


def test_the_os_call_applies_to_the_calling_thread_only() -> None:
    import os

    from drive.realtime import RealtimeConfig, RealtimeOutcome, config_realtime

    cpu = min(os.sched_getaffinity(0))
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))

    def apply() -> tuple[RealtimeOutcome, int, set[int]]:
        out = config_realtime(RealtimeConfig(enabled=True, priority=5, cpus=(cpu,)))
        return out, os.sched_getscheduler(0), os.sched_getaffinity(0)

    result = _in_thread(apply)
    assert isinstance(result, tuple)
    out, policy, affinity = result
    # granted or refused, the outcome says what the thread really runs at
    assert out.fifo == (policy == os.SCHED_FIFO)
    assert out.fifo or "SCHED_FIFO priority 5" in out.refused[-1]
    assert out.pinned and affinity == {cpu}
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before  # this thread: as was


def test_the_daemon_warns_counts_and_runs_on_when_the_os_refuses(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging
    import uuid

    import can

    from drive.config import validate_config
    from drive.daemon import Daemon

    # CPU 4095 is in no machine here: the kernel refuses the affinity (EINVAL)
    cfg = validate_config(
        {"zenoh": {"enabled": False}, "realtime": {"enabled": True, "priority": 5, "cpus": [4095]}}
    )
    bus = can.Bus(interface="virtual", channel=f"rt-{uuid.uuid4().hex[:8]}")
    try:
        daemon = Daemon(cfg, bus=bus, planner_mode="inline")
        with caplog.at_level(logging.WARNING, logger="drive.daemon"):
            status = _in_thread(lambda: daemon.run(duration_s=0.2))
    finally:
        bus.shutdown()
    assert status == 0
    assert daemon.counters.command_ticks >= 1  # the loop ran on
    summary = daemon.exit_summary()["realtime"]
    assert daemon.counters.realtime_refused == len(summary["refused"]) >= 1
    assert "CPU affinity [4095] refused" in summary["refused"][0]
    assert any("realtime: CPU affinity [4095] refused" in r.message for r in caplog.records)


@pytest.mark.parametrize("planner_priority", [None, 3])
def test_the_daemons_threads_get_it_and_the_planner_process_its_own(
    planner_priority: int | None,
) -> None:
    import os
    import threading
    import time
    import uuid

    from drive.config import validate_config
    from drive.daemon import Daemon

    channel = f"rt-{uuid.uuid4().hex[:8]}"
    cfg = validate_config(
        {
            "bus": {"interface": "virtual", "channel": channel},
            "zenoh": {"enabled": False},
            "realtime": {"enabled": True, "priority": 5, "planner_priority": planner_priority},
        }
    )
    daemon = Daemon(cfg)  # opens its own bus through a CanLink, planner in its own process

    def started() -> tuple[dict[str, int], int | None, int | None]:
        daemon.start()
        try:
            deadline = time.monotonic() + 30.0
            while time.monotonic() < deadline and not any(  # the bus opens in can-link
                channel in t.name and t.native_id is not None for t in threading.enumerate()
            ):
                time.sleep(0.01)
            policies = {
                t.name: os.sched_getscheduler(t.native_id)
                for t in threading.enumerate()
                if t.native_id is not None and t is not threading.main_thread()
            }
            pid = daemon.planner_pid
            if pid is None:
                return policies, None, None
            return policies, os.sched_getscheduler(pid), os.sched_getparam(pid).sched_priority
        finally:
            daemon.close()

    result = _in_thread(started)
    assert isinstance(result, tuple)
    policies, planner_policy, planner_param = result
    assert planner_policy is not None
    summary = daemon.exit_summary()["realtime"]
    if not summary["fifo"]:  # no privilege here: warned, counted
        assert daemon.counters.realtime_refused == 1 + (planner_priority is not None)
        pytest.skip(f"SCHED_FIFO refused on this machine: {summary['refused']}")
    if planner_priority is None:
        # started before [realtime] is applied: SCHED_OTHER, never competing with the loop
        assert planner_policy == os.SCHED_OTHER and summary["planner_fifo"] is None
    else:
        assert planner_policy == os.SCHED_FIFO and summary["planner_fifo"] is True
        assert planner_param == planner_priority
    started_after = {n: p for n, p in policies.items() if n == "can-link" or channel in n}
    assert "can-link" in started_after and len(started_after) >= 2, policies
    assert set(started_after.values()) == {os.SCHED_FIFO}, policies


def test_the_loop_runs_with_the_start_ups_objects_out_of_the_collectors_passes() -> None:
    """A pass of the garbage collector's oldest generation over everything the daemon loaded
    stalled a tick by two command periods: the loop runs with those objects frozen (and the
    daemon thaws them when it closes)."""
    import gc
    import uuid

    import can

    from drive.config import validate_config
    from drive.daemon import Daemon

    cfg = validate_config({"zenoh": {"enabled": False}})
    bus = can.Bus(interface="virtual", channel=f"gc-{uuid.uuid4().hex[:8]}")
    try:
        daemon = Daemon(cfg, bus=bus, planner_mode="inline")
        frozen: list[int] = []
        step = daemon.step

        def counting(now_ns: int) -> None:
            frozen.append(gc.get_freeze_count())
            step(now_ns)

        daemon.step = counting  # type: ignore[method-assign]
        assert daemon.run(duration_s=0.1) == 0
    finally:
        bus.shutdown()
    assert frozen and min(frozen) > 10_000  # the modules, the DBC, numpy: all frozen
    assert gc.get_freeze_count() == 0
