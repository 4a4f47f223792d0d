"""Metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drive.sim.errors import SimConfigError
from drive.sim.geometry import Footprint
from drive.sim.metrics import (
    gap_series_m,
    min_gap,
    rise_time_s,
    rms_jerk_mps3,
    rms_theta_ddot_radps2,
    settling_time_s,
    step_overshoot_pct,
)

ONE = Footprint(length_m=2.0, width_m=2.0, n_circles=1)  # one circle of radius sqrt(2)


def test_gap_series_and_min_gap_hand_case() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    ego = np.column_stack([np.array([0.0, 1.0, 2.0, 3.0]), np.zeros(4), np.zeros(4)])
    # A vehicle ahead that the ego closes on, and one alongside that never comes closer.
    ahead = np.column_stack([np.array([10.0, 9.0, 8.0, 7.0]), np.zeros(4), np.zeros(4)])
    side = np.column_stack([t * 1.0, np.full(4, 5.0), np.zeros(4)])
    gaps = gap_series_m(ego, ONE, np.stack([ahead, side]), [ONE, ONE])
    r2 = 2 * math.sqrt(2.0)
    assert gaps[0] == pytest.approx([10 - r2, 8 - r2, 6 - r2, 4 - r2])
    assert gaps[1] == pytest.approx(np.full(4, 5 - r2))
    res = min_gap(t, gaps)
    assert res.min_gap_m == pytest.approx(4 - r2)
    assert (res.t_s, res.vehicle_index, res.collision) == (3.0, 0, False)
    crash = gap_series_m(ego, ONE, ahead[None, :, :] - [[[5.0, 0.0, 0.0]]], [ONE])
    assert min_gap(t, crash).collision
    # Three-circle cars side by side with headings: the side-by-side gap is width-limited.
    car = Footprint()
    g = gap_series_m([[0.0, 0.0, 0.0]], car, [[[0.0, 3.5, 0.0]]], [car])
    assert g[0, 0] == pytest.approx(3.5 - 2 * car.radius_m)
    assert min_gap([0.0], np.empty((0, 1))).min_gap_m == math.inf


def test_second_order_step_metrics_match_the_formulas() -> None:
    # Underdamped second-order step: overshoot exp(-zeta pi / sqrt(1 - zeta^2)).
    zeta, wn = 0.4, 2.0
    t = np.linspace(0.0, 20.0, 20001)
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    y = 10.0 + 5.0 * (1 - np.exp(-zeta * wn * t) * np.sin(wd * t + phi) / math.sqrt(1 - zeta**2))
    expected_os = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert step_overshoot_pct(t, y, 0.0, 15.0) == pytest.approx(expected_os, rel=1e-4)
    # 2 % settling: the last time the envelope-bounded response leaves the band, which the
    # classic 4 / (zeta wn) approximates; check against a brute-force scan instead.
    band = 0.02 * 5.0
    last_out = t[np.nonzero(np.abs(y - 15.0) > band)[0][-1]]
    assert settling_time_s(t, y, 0.0, 15.0, band_frac=0.02) == pytest.approx(last_out, abs=2e-3)
    assert 0.7 * 4 / (zeta * wn) < last_out < 1.3 * 4 / (zeta * wn)


def test_first_order_step_metrics() -> None:
    tau = 0.5
    t = np.linspace(-1.0, 10.0, 11001)
    y = np.where(t < 0, 8.0, 8.0 - 4.0 * (1 - np.exp(-np.clip(t, 0, None) / tau)))  # a decrease
    assert step_overshoot_pct(t, y, 0.0, 4.0) == 0.0
    assert rise_time_s(t, y, 0.0, 4.0) == pytest.approx(tau * math.log(9), rel=1e-3)
    assert settling_time_s(t, y, 0.0, 4.0) == pytest.approx(tau * math.log(20), abs=2e-3)
    # Undershoot past a decreasing target counts as overshoot.
    y2 = y.copy()
    y2[t > 5] = 3.5
    assert step_overshoot_pct(t, y2, 0.0, 4.0) == pytest.approx(12.5)
    # Never settling within the log is NaN, never reaching 90 % too.
    assert math.isnan(settling_time_s(t, y2, 0.0, 4.0))
    assert math.isnan(rise_time_s(t[:1500], y[:1500], 0.0, 2.0))
    assert step_overshoot_pct(t, y, 0.0, 8.0) == 0.0  # zero-size step


def test_rms_jerk_and_theta_ddot() -> None:
    t = np.arange(0.0, 4.0, 0.01)
    # Constant jerk 0.5 m/s^3: v = 0.25 t^2.
    assert rms_jerk_mps3(t, 10 + 0.25 * t**2) == pytest.approx(0.5, rel=1e-6)
    assert rms_jerk_mps3(t, 10 + 2 * t) == pytest.approx(0.0, abs=1e-9)
    # Sinusoidal yaw rate A sin(w t): theta_ddot = A w cos(w t), RMS A w / sqrt(2) over periods.
    t2 = np.linspace(0.0, 2 * math.pi * 5, 50001)
    rms = rms_theta_ddot_radps2(t2, 0.2 * np.sin(t2))
    assert rms == pytest.approx(0.2 / math.sqrt(2), rel=1e-4)


def test_bad_series_are_errors() -> None:
    with pytest.raises(SimConfigError, match="increasing"):
        rms_jerk_mps3([0.0, 0.0, 1.0], [1.0, 2.0, 3.0])
    with pytest.raises(SimConfigError, match="finite"):
        rms_jerk_mps3([0.0, 1.0, 2.0], [1.0, math.nan, 3.0])
    with pytest.raises(SimConfigError, match="after the end"):
        step_overshoot_pct([0.0, 1.0], [0.0, 1.0], 5.0, 1.0)
    with pytest.raises(SimConfigError):
        gap_series_m(np.zeros((3, 3)), ONE, np.zeros((1, 2, 3)), [ONE])


def test_edge_gap_hand_case() -> None:
    from drive.sim.metrics import edge_gap_series_m

    edges = [np.array([[-10.0, -1.75], [100.0, -1.75]]), np.array([[-10.0, 5.25], [100.0, 5.25]])]
    ego = np.array([[0.0, 0.0, 0.0], [10.0, 4.0, 0.0], [20.0, 0.0, math.pi / 2]])
    car = Footprint()
    g = edge_gap_series_m(ego, car, edges)
    r = car.radius_m
    # Straight in the lane; 1.25 m from the left edge; turned across the lane, its rear circle
    # 4.7/3 m closer to the right edge (crossing it).
    assert g == pytest.approx([1.75 - r, 1.25 - r, 1.75 - 4.7 / 3 - r])
    assert g[1] > 0.0 > g[2]
    assert edge_gap_series_m(ego, car, []).tolist() == [math.inf] * 3


def test_summarize_run_hand_case() -> None:
    from drive.sim.metrics import summarize_run

    t = np.arange(0.0, 10.0, 0.01)
    v = np.where(t < 1.0, 10.0, 12.0 + 0.0 * t)  # an ideal step 10 -> 12 at 1 s
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * 0.01)])
    ego = np.column_stack([x, np.zeros_like(t), np.zeros_like(t)])
    lead = np.column_stack([x + 20.0, np.zeros_like(t), np.zeros_like(t)])
    m = summarize_run(
        t,
        ego,
        v,
        np.zeros_like(t),
        ONE,
        other_poses=lead[None],
        other_footprints=[ONE],
        road_edges=[],
        speed_step=(1.0, 12.0),
    )
    assert m.min_gap_m == pytest.approx(20.0 - 2 * math.sqrt(2.0))
    assert not m.collision and m.overshoot_pct == 0.0 and m.settling_time_s == 0.0
    assert m.rms_theta_ddot_radps2 == 0.0 and m.min_edge_gap_m == math.inf


def test_plan_tracking_splits_the_offset_across_and_along_the_plan() -> None:
    from drive.sim.metrics import plan_tracking_m

    t = np.arange(0.0, 3.0, 0.01)
    heading = 0.5
    # the car drives at 10 m/s along the heading, 0.3 m to the left of its plans and 0.1 m ahead
    c, s = np.cos(heading), np.sin(heading)
    along = 10.0 * t + 0.1
    pose = np.column_stack((along * c - 0.3 * s, along * s + 0.3 * c))
    pt = np.arange(0.0, 5.01, 0.1)
    plans = []
    for stamp in (0.0, 0.5, 1.0):
        d = 10.0 * (stamp + pt)
        plans.append((stamp, pt, d * c, d * s, np.full(pt.size, heading)))
    out = plan_tracking_m(plans, t, pose)
    assert out["tracking_lateral_max_m_0.2s"] == pytest.approx(0.3)
    assert out["tracking_along_max_m_0.5s"] == pytest.approx(0.1)
    assert math.isnan(plan_tracking_m([], t, pose)["tracking_lateral_p95_m_0.5s"])
