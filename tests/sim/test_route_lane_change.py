"""The bench's route planner: which gap the goal aims at (``GapChoice``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drive.bench.scenario_inputs import GapChoice, RouteInputs
from drive.sim.scenarios import build_scenario
from drive.sim.traffic import TrafficState
from planner.problem import Safety

GAPS = GapChoice()
SAFETY = Safety()
HORIZON_S = 5.0
LANE_W = 3.5
LENGTHS = 4.7  # half the ego's length and half the car's: centre to bumper on both sides
DESIRED = 15.0  # the lane-change scenario's lane speed


def car(x: float, y: float, speed: float) -> TrafficState:
    """A 4.7 m car on the straight road heading +x."""
    circles = np.array([[x + o, y, 1.2] for o in (-1.6, 0.0, 1.6)])
    return TrafficState(id=1, t_s=0.0, x_m=x, y_m=y, heading_rad=0.0, speed_mps=speed,
                        circles=circles)  # fmt: skip


def goal(
    route: RouteInputs, speed: float, traffic: list[TrafficState], y: float = 0.0
) -> tuple[float, float]:
    """The goal's ``(x, y)`` for the ego at ``(0, y)``."""
    doc = json.loads(route.goal_payload(0.0, y, stamp_ns=1, speed_mps=speed, traffic=traffic))
    return doc["x_m"], doc["y_m"]


def route() -> RouteInputs:
    return RouteInputs(build_scenario("lane-change"), HORIZON_S)


def behind(car_x: float, car_speed: float) -> float:
    """Where a goal behind a car ends: its place in one horizon less the ego's distance."""
    return car_x + car_speed * HORIZON_S - LENGTHS - SAFETY.lead_distance_m(car_speed, car_speed)


def test_the_distances_are_the_planners_rss_rules() -> None:
    # the ego behind a lead: rho v + v^2 / 2 b_ego - v_lead^2 / 2 b_lead + margin
    assert SAFETY.lead_distance_m(15.0, 15.0) == pytest.approx(
        0.8 * 15 + 15**2 / 10 - 15**2 / 16 + 1.0
    )
    # a rear car behind the ego: it responds after 1 s and brakes at 4, the ego at 8
    assert SAFETY.rear_distance_m(15.0, 10.0) == pytest.approx(15 + 15**2 / 8 - 10**2 / 16 + 1.0)
    # never below the margin, however fast the lead drives away
    assert SAFETY.lead_distance_m(5.0, 30.0) == SAFETY.distance_margin_m


def test_an_empty_target_lane_is_the_route_point() -> None:
    x, y = goal(route(), 10.0, [])
    assert y == pytest.approx(LANE_W)
    assert x == pytest.approx(DESIRED * HORIZON_S, abs=0.5)


def test_a_faster_car_behind_in_the_target_lane_is_merged_behind() -> None:
    # 25 m behind at 15 m/s, the ego at 10: no gap in front of it
    x, y = goal(route(), 10.0, [car(-25.0, LANE_W, 15.0)])
    assert y == pytest.approx(LANE_W)
    assert x == pytest.approx(behind(0.0, 15.0), abs=0.5)  # it counts as level with the ego
    assert x < 10.0 * HORIZON_S  # so the ego eases off and lets it pass


def test_once_the_car_has_passed_the_gap_behind_it_is_where_it_is() -> None:
    # 15 m ahead (centres) at 15 m/s, the ego at 10: 4.6 m would do, 10.3 m are there
    x, y = goal(route(), 10.0, [car(15.0, LANE_W, 15.0)])
    assert y == pytest.approx(LANE_W)
    assert x == pytest.approx(behind(15.0, 15.0), abs=0.5)


def test_only_the_cars_that_block_the_lane_hold_the_goal_back() -> None:
    near = car(8.0, LANE_W, 10.0)  # 3.3 m of the 12.75 m it needs at 10 m/s: blocks
    far_behind = car(-150.0, LANE_W, 10.0)  # cannot come near in a lane change
    alone = goal(route(), 10.0, [near])[0]
    assert alone == pytest.approx(behind(8.0, 10.0), abs=0.5)  # a blocker ahead keeps its place
    assert goal(route(), 10.0, [near, far_behind])[0] == pytest.approx(alone, abs=1e-9)


def test_the_lane_stays_open_unless_a_gap_closes_by_a_fifth() -> None:
    r = route()
    need = SAFETY.rear_distance_m(10.0, 10.0)  # a car behind at the ego's speed

    def goal_x(rear_gap: float) -> float:
        return goal(r, 10.0, [car(-(rear_gap + LENGTHS), LANE_W, 10.0)])[0]

    free = DESIRED * HORIZON_S
    assert goal_x(need + 0.1) == pytest.approx(free, abs=0.5)  # open: the route point
    # a little closer: still open (hysteresis) ...
    assert goal_x(0.9 * need) == pytest.approx(free, abs=0.5)
    # ... until the gap is below 80 % of the distance: merge behind the car
    assert goal_x(0.7 * need) == pytest.approx(behind(0.0, 10.0), abs=0.5)
    # and a fresh decision needs the whole distance again
    assert goal_x(0.9 * need) == pytest.approx(behind(0.0, 10.0), abs=0.5)


def test_in_the_routes_lane_only_a_lead_at_the_desired_speed_is_followed() -> None:
    r = route()
    # a lead at the desired speed: nothing to gain by passing it, the goal stays behind it
    x, y = goal(r, 15.0, [car(20.0, LANE_W, DESIRED)], y=LANE_W)
    assert (x, y) == pytest.approx((behind(20.0, DESIRED), LANE_W), abs=0.5)
    assert x < DESIRED * HORIZON_S
    # a slow one is the planner's to pass or follow: the route point
    x, _ = goal(r, 15.0, [car(20.0, LANE_W, DESIRED - 2.0 * GAPS.pass_below_mps)], y=LANE_W)
    assert x == pytest.approx(DESIRED * HORIZON_S, abs=0.5)
    # a car behind in the lane is its own to keep away from
    x, _ = goal(r, 15.0, [car(-10.0, LANE_W, 20.0)], y=LANE_W)
    assert x == pytest.approx(DESIRED * HORIZON_S, abs=0.5)


def test_without_the_egos_speed_the_goal_is_the_route_point() -> None:
    doc = json.loads(route().goal_payload(0.0, 0.0, stamp_ns=1))
    assert (doc["x_m"], doc["y_m"]) == pytest.approx((DESIRED * HORIZON_S, LANE_W), abs=0.5)


def test_a_goal_never_lies_behind_the_ego() -> None:
    # a car at the desired speed right ahead: the gap behind it ends behind the ego
    x, _ = goal(route(), 15.0, [car(5.0, LANE_W, 1.0)], y=LANE_W)
    assert x == pytest.approx(DESIRED * HORIZON_S, abs=0.5)  # slow: to pass
    x, _ = goal(route(), 15.0, [car(5.0, LANE_W, 14.5)], y=LANE_W)
    assert x >= 0.0
