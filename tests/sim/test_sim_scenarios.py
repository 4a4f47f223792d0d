"""Scenarios: reproducible per seed, overridable, randomized within their ranges, and each
set up the way its description says (occlusion, approach, braking, road geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drive.sim.errors import SimConfigError
from drive.sim.geometry import Path
from drive.sim.metrics import gap_series_m, min_gap
from drive.sim.perception import PerceptionModel
from drive.sim.scenarios import (
    SCENARIO_NAMES,
    OccludedOvertakeParams,
    Scenario,
    build_scenario,
    params_model,
    scenario_variants,
)


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_reproducible_for_a_seed_and_serializable(name: str) -> None:
    a = build_scenario(name, seed=11, randomize=True)
    b = build_scenario(name, seed=11, randomize=True)
    assert a == b
    assert build_scenario(name, seed=12, randomize=True) != a
    assert Scenario.model_validate_json(a.model_dump_json()) == a
    # Nominal scenarios do not depend on the seed's draws.
    n1, n2 = build_scenario(name, seed=1), build_scenario(name, seed=2)
    assert n1.params == n2.params and n1.traffic == n2.traffic
    assert a.duration_s > 0 and a.ego_start.speed_mps > 0
    assert len(a.road_edges) == 2 and len(a.route) >= 2


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_variants_stay_within_their_ranges(name: str) -> None:
    variants = scenario_variants(name, 20)
    nominal = build_scenario(name).params
    assert len({v.model_dump_json() for v in variants}) == 20
    jitter = params_model(name).JITTER
    assert jitter
    for field, half in jitter.items():
        values = np.array([v.params[field] for v in variants])
        assert np.all(np.abs(values - nominal[field]) <= half)
        assert values.std() > 0.2 * half  # actually spread, not a constant
    for field in set(nominal) - set(jitter):
        assert {v.params[field] for v in variants} == {nominal[field]}


def test_overrides_win_and_bad_values_name_their_field() -> None:
    s = build_scenario(
        "occluded-overtake", seed=3, randomize=True, overrides={"ego_speed_mps": 14.0}
    )
    assert s.params["ego_speed_mps"] == 14.0 and s.ego_start.speed_mps == 14.0
    assert s.params["van_gap_m"] != OccludedOvertakeParams().van_gap_m  # still randomized
    with pytest.raises(SimConfigError, match=r"occluded-overtake\.van_gap_m"):
        build_scenario("occluded-overtake", overrides={"van_gap_m": -5.0})
    with pytest.raises(SimConfigError, match=r"sudden-braking\.no_such"):
        build_scenario("sudden-braking", overrides={"no_such": 1.0})
    with pytest.raises(SimConfigError, match="unknown scenario"):
        build_scenario("roundabout")
    with pytest.raises(SimConfigError):
        scenario_variants("curve", 0)
    with pytest.raises(ValueError):  # the CLI maps it to exit status 2
        build_scenario("curve", overrides={"radius_m": "wide"})


def test_occluded_overtake_hides_the_car_behind_the_van() -> None:
    s = build_scenario("occluded-overtake")
    traffic = s.traffic_model()
    per = PerceptionModel()
    ego = s.ego_start
    # At the start the ego sees the van but not the car in front of it.
    seen = per.observe(ego.x_m, ego.y_m, ego.heading_rad, traffic.states(0.0), 0)
    assert [o.id for o in seen] == [1]
    # Driving on in its lane at its speed, the car stays hidden until it pulls out.
    for t in np.arange(0.0, s.params["pull_out_time_s"], 0.1):
        x = ego.x_m + ego.speed_mps * t
        ids = [o.id for o in per.observe(x, 0.0, 0.0, traffic.states(float(t)), 0)]
        assert 2 not in ids
    # After the pull-out it is in the left lane at 12 m/s, ahead of the van.
    late = {st.id: st for st in traffic.states(s.params["pull_out_time_s"] + 5.0)}
    assert late[2].y_m == pytest.approx(s.lane_width_m)
    assert late[2].speed_mps == pytest.approx(12.0)
    assert late[2].x_m > late[1].x_m
    assert s.speed_step is not None and s.speed_step.target_speed_mps == 12.0
    # Mid-manoeuvre: an ego that kept 15 m/s in the left lane would run into it.
    t = np.arange(0.0, s.duration_s, 0.05)
    ego_pose = np.column_stack([15.0 * t, np.full_like(t, s.lane_width_m), np.zeros_like(t)])
    poses = traffic.trajectories(t)
    gaps = gap_series_m(ego_pose, s.ego_footprint, poses, [v.footprint for v in s.traffic])
    assert min_gap(t, gaps).collision
    assert min_gap(t, gaps).vehicle_index == 1  # the hidden car, not the van


def test_lane_change_vehicle_approaches_from_behind() -> None:
    s = build_scenario("lane-change")
    (rear,) = s.traffic_model().states(0.0)
    assert rear.x_m < s.ego_start.x_m and rear.y_m == s.lane_width_m
    assert rear.speed_mps == 15.0 > s.ego_start.speed_mps == 10.0
    assert s.goal.y_m == s.lane_width_m
    # Staying in the ego lane at 10 m/s is safe; it passes the ego alongside.
    t = np.arange(0.0, s.duration_s, 0.05)
    ego_pose = np.column_stack([10.0 * t, np.zeros_like(t), np.zeros_like(t)])
    gaps = gap_series_m(
        ego_pose, s.ego_footprint, s.traffic_model().trajectories(t), [s.traffic[0].footprint]
    )
    assert not min_gap(t, gaps).collision


def test_sudden_braking_needs_a_reaction_but_is_feasible() -> None:
    s = build_scenario("sudden-braking")
    traffic = s.traffic_model()
    p = s.params
    stop_x = p["lead_gap_m"] + 15.0 * p["brake_time_s"] + 15.0**2 / (2 * p["brake_decel_mps2"])
    assert traffic.states(20.0)[0].x_m == pytest.approx(stop_x)
    t = np.arange(0.0, s.duration_s, 0.01)
    fp = [s.traffic[0].footprint]
    poses = traffic.trajectories(t)

    def ego_braking_after(delay_s: float, decel: float) -> np.ndarray:
        tb = p["brake_time_s"] + delay_s
        v = np.where(t < tb, 15.0, np.maximum(15.0 - decel * (t - tb), 0.0))
        x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        return np.column_stack([x, np.zeros_like(t), np.zeros_like(t)])

    assert min_gap(
        t, gap_series_m(ego_braking_after(99.0, 0.0), s.ego_footprint, poses, fp)
    ).collision
    assert not min_gap(
        t, gap_series_m(ego_braking_after(0.3, 6.0), s.ego_footprint, poses, fp)
    ).collision


def test_curve_road_geometry_and_speed_schedule() -> None:
    s = build_scenario("curve")
    route = s.route_path()
    w = s.lane_width_m
    for edge, d_expected in zip(s.road_edges, (-0.5 * w, 1.5 * w), strict=True):
        for x, y in edge[5:-5:7]:
            _, d = route.project(x, y)
            assert d == pytest.approx(d_expected, abs=0.02)
    assert s.goal.theta_rad == pytest.approx(math.pi / 2)
    # The arc is a circle of the given radius about (straight_before_m, radius_m).
    pts = np.array(s.route[1:-1])
    r = np.hypot(pts[:, 0] - s.params["straight_before_m"], pts[:, 1] - s.params["radius_m"])
    assert r == pytest.approx(np.full(len(pts), s.params["radius_m"]))
    assert s.desired_speed_mps(0.0) == 15.0
    assert s.desired_speed_mps(60.0) == 10.0
    assert s.desired_speed_mps(60.0 + 80 * math.pi / 2 + 1.0) == 15.0
    assert s.traffic == () and s.speed_step is None
    g = s.goal_ahead(0.0, 0.3, 70.0)
    assert (
        math.hypot(g.x_m - 60.0 - 80 * math.sin(10 / 80), g.y_m - 80 * (1 - math.cos(10 / 80)))
        < 0.1
    )
    end = s.goal_ahead(0.0, 0.0, 1e4)
    assert (end.x_m, end.y_m) == pytest.approx((s.goal.x_m, s.goal.y_m))


def test_path_projection() -> None:
    path = Path([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert path.project(5.0, 2.0) == pytest.approx((5.0, 2.0))
    assert path.project(12.0, 5.0) == pytest.approx((15.0, -2.0))
    assert path.project(-3.0, -1.0) == pytest.approx((0.0, -math.hypot(3.0, 1.0)))


def test_every_overtake_variant_starts_with_the_car_hidden() -> None:
    per = PerceptionModel()
    for s in scenario_variants("occluded-overtake", 30):
        ego = s.ego_start
        states = s.traffic_model().states(0.0)
        assert [o.id for o in per.observe(ego.x_m, ego.y_m, 0.0, states, 0)] == [1]
        # The van and the car do not touch, before or during the pull-out.
        t = np.arange(0.0, s.duration_s, 0.1)
        poses = s.traffic_model().trajectories(t)
        van, car = (v.footprint for v in s.traffic)
        gaps = gap_series_m(poses[0, :, :3], van, poses[1:, :, :3], [car])
        assert gaps.min() > 1.0
