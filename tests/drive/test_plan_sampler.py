"""drive.plan_sampler: age compensation on t_s, zero-order hold of inputs, fallback holder."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from drive_toy_car import ToyPlan

from drive.plan_sampler import PlanHolder, StampedPlan, plan_problem, sample_plan

N, DT = 50, 0.1


def make_plan(v0: float = 5.0, a: float = 1.0, ok: bool = True) -> ToyPlan:
    t = np.arange(N + 1) * DT
    v = v0 + a * t
    return ToyPlan(
        t_s=t,
        x_m=v0 * t + 0.5 * a * t**2,
        y_m=np.zeros(N + 1),
        theta_rad=0.01 * t,
        theta_dot_radps=np.full(N + 1, 0.01),
        v_mps=v,
        theta_ddot_radps2=np.arange(N, dtype=float),
        v_cmd_mps=v[1:] + 0.5,
        ok=ok,
        status="solved" if ok else "infeasible",
    )


STAMP = 5_000_000_000


def test_sample_at_the_stamp_is_the_first_point() -> None:
    s = sample_plan(StampedPlan(make_plan(), STAMP), STAMP)
    assert s.age_s == 0.0 and s.t_s == 0.0
    assert s.speed_mps == 5.0 and s.x_m == 0.0
    assert s.speed_cmd_mps == pytest.approx(5.6)
    assert s.accel_mps2 == pytest.approx(1.0)


def test_age_is_compensated_by_interpolation() -> None:
    s = sample_plan(StampedPlan(make_plan(), STAMP), STAMP + 250_000_000)
    assert s.age_s == pytest.approx(0.25)
    assert s.speed_mps == pytest.approx(5.25)
    assert s.theta_rad == pytest.approx(0.0025)
    # x is interpolated linearly between the grid points 0.2 and 0.3
    assert s.x_m == pytest.approx(0.5 * (1.02 + 1.545))


def test_inputs_are_held_over_their_step() -> None:
    plan = make_plan()
    for k in (0, 1, 17):
        for frac in (0.0, 0.5, 0.99):
            now = STAMP + int((k + frac) * DT * 1e9)
            s = sample_plan(StampedPlan(plan, now - int((k + frac) * DT * 1e9)), now)
            s2 = sample_plan(StampedPlan(plan, STAMP), now)
            assert s2.theta_ddot_radps2 == k and s.theta_ddot_radps2 == k
            assert s2.speed_cmd_mps == pytest.approx(plan.v_cmd_mps[k])


def test_lookahead_samples_ahead() -> None:
    stamped = StampedPlan(make_plan(), STAMP)
    ahead = sample_plan(stamped, STAMP, lookahead_s=0.3)
    later = sample_plan(stamped, STAMP + 300_000_000)
    assert ahead.speed_mps == pytest.approx(later.speed_mps)
    assert ahead.age_s == 0.0


def test_beyond_the_horizon_holds_the_last_point() -> None:
    plan = make_plan()
    s = sample_plan(StampedPlan(plan, STAMP), STAMP + 7_000_000_000)
    assert s.beyond_horizon and s.remaining_s == 0.0
    assert s.speed_mps == plan.v_mps[-1]
    assert s.speed_cmd_mps == plan.v_cmd_mps[-1]
    inside = sample_plan(StampedPlan(plan, STAMP), STAMP + 1_000_000_000)
    assert not inside.beyond_horizon and inside.remaining_s == pytest.approx(4.0)


def test_plan_problems_are_found() -> None:
    good = make_plan()
    assert plan_problem(good) is None
    assert "non-finite" in str(
        plan_problem(dataclasses.replace(good, v_mps=np.full(N + 1, math.nan)))
    )
    assert "v_cmd_mps must have" in str(
        plan_problem(dataclasses.replace(good, v_cmd_mps=np.zeros(N + 1)))
    )
    assert "t_s must start at 0" in str(
        plan_problem(dataclasses.replace(good, t_s=good.t_s[::-1].copy()))
    )
    assert "not a plan" in str(plan_problem(object()))


def test_holder_keeps_the_previous_plan_when_the_planner_fails() -> None:
    holder = PlanHolder()
    assert holder.sample(STAMP) is None and holder.stamp_ns is None
    first = StampedPlan(make_plan(v0=5.0), STAMP)
    assert holder.offer(first) and holder.planner_ok
    assert not holder.offer(StampedPlan(make_plan(ok=False), STAMP + 100_000_000))
    assert not holder.planner_ok and "infeasible" in holder.last_problem
    bad = dataclasses.replace(make_plan(), x_m=np.full(N + 1, math.inf))
    assert not holder.offer(StampedPlan(bad, STAMP + 200_000_000))
    assert holder.current is first and holder.stamp_ns == STAMP
    # following the previous plan shifted in time
    s = holder.sample(STAMP + 500_000_000)
    assert s is not None and s.speed_mps == pytest.approx(5.5)
    assert holder.counters.rejected_not_ok == 1 and holder.counters.rejected_invalid == 1
    assert holder.offer(StampedPlan(make_plan(v0=7.0), STAMP + 300_000_000))
    assert holder.planner_ok


def test_holder_rejects_an_older_plan_and_marks_failures() -> None:
    holder = PlanHolder()
    holder.offer(StampedPlan(make_plan(), STAMP))
    assert not holder.offer(StampedPlan(make_plan(), STAMP - 1))
    assert holder.counters.rejected_old == 1
    holder.offer(StampedPlan(make_plan(), STAMP + 1))
    holder.mark_failed("overrun")
    assert not holder.planner_ok and holder.last_problem == "overrun"
