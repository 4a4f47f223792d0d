"""Progress of a run (drive.sim.progress): distance against the free road, maneuvers, stalls."""

from __future__ import annotations

import numpy as np
import pytest

from drive.sim.geometry import Path
from drive.sim.progress import FREE_ACCEL_MPS2, free_road_m, progress
from drive.sim.scenarios import build_scenario


def _drive(scenario, speeds: np.ndarray, d_m: np.ndarray, dt: float = 0.1):
    """Ego poses along the road reference at ``speeds``, ``d_m`` to its left."""
    road = Path(scenario.road_reference)
    s = np.concatenate(([0.0], np.cumsum(speeds[:-1]) * dt))
    poses = np.array([road.to_xy(float(si), float(di)) for si, di in zip(s, d_m, strict=True)])
    t = np.arange(len(speeds)) * dt
    return t, np.column_stack((poses, speeds))


def test_the_free_road_car_holds_its_speed_on_a_flat_schedule_and_accelerates_to_it() -> None:
    sc = build_scenario("sudden-braking")
    v = sc.desired_speed_mps(0.0)
    assert free_road_m(sc, v, 10.0) == pytest.approx(10.0 * v, rel=1e-3)
    # from standstill: v²/(2a) to reach it, then at v
    t_up = v / FREE_ACCEL_MPS2
    expected = v * v / (2 * FREE_ACCEL_MPS2) + v * (10.0 - t_up)
    assert free_road_m(sc, 0.0, 10.0) == pytest.approx(expected, rel=0.01)


def test_a_car_that_stops_for_nothing_has_low_progress_and_standstill_time() -> None:
    sc = build_scenario("lane-change")
    n = 100
    speeds = np.where(np.arange(n) < 20, sc.desired_speed_mps(0.0), 0.0)
    t, ego = _drive(sc, speeds, np.zeros(n))
    far = np.full((1, n, 2), 1e4)  # no vehicle near
    row = progress(sc, t, ego, far)
    assert row["progress_pct"] < 30.0
    assert row["standstill_free_s"] == pytest.approx(7.9, abs=0.15)
    assert row["maneuver"] == "not done"


def test_a_lane_change_that_ends_in_the_target_lane_is_done() -> None:
    sc = build_scenario("lane-change")
    n = 100
    d = np.linspace(0.0, sc.lane_width_m, n)
    speeds = np.full(n, sc.desired_speed_mps(0.0))
    t, ego = _drive(sc, speeds, d)
    row = progress(sc, t, ego, np.full((1, n, 2), 1e4))
    assert row["maneuver"] == "done"
    assert row["standstill_free_s"] == 0.0
    assert row["progress_pct"] == pytest.approx(100.0, abs=3.0)


def test_an_overtake_that_stays_behind_the_van_is_aborted_not_done() -> None:
    sc = build_scenario("occluded-overtake")
    n = 50
    speeds = np.full(n, 8.0)
    t, ego = _drive(sc, speeds, np.zeros(n))
    road = Path(sc.road_reference)
    van = np.array([road.to_xy(30.0 + 8.0 * 0.1 * k)[:2] for k in range(n)])[None]
    assert progress(sc, t, ego, van)["maneuver"] == "aborted"
    ahead = np.array([road.to_xy(-30.0 + 8.0 * 0.1 * k)[:2] for k in range(n)])[None]
    assert progress(sc, t, ego, ahead)["maneuver"] == "done"
