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
