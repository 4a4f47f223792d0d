"""The simulator's input messages for the daemon: exactly what drive.zenoh_inputs accepts."""

from __future__ import annotations

import json
import math
import uuid

import can
import numpy as np
import pytest

from drive.messages import GoalMsg, ObstaclesMsg
from drive.sim.ecu import EcuEmulator
from drive.sim.ecu_perception import (
    GOAL_TOPIC,
    MAX_OBSTACLES,
    OBSTACLES_TOPIC,
    POSE_TOPIC,
    PerceptionOutput,
    PerceptionOutputParams,
)
from drive.sim.geometry import Path
from drive.sim.perception import PerceivedObject
from drive.sim.scenarios import SCENARIO_NAMES, build_scenario
from drive.sim.world import SimWorld, WorldParams
from drive.zenoh_inputs import InputStore, parse_input

MS = 1_000_000


def _circles(msg: ObstaclesMsg, prefix: str) -> list[tuple[float, float, float]]:
    """World circles (x, y, r) at t = 0 of the obstacles whose id starts with ``prefix``."""
    out = []
    for ob in msg.obstacles:
        if not ob.id.startswith(prefix):
            continue
        p = ob.trajectory[0]
        for off in ob.circle_offsets_m:
            out.append(
                (
                    p.x_m + off * math.cos(p.theta_rad),
                    p.y_m + off * math.sin(p.theta_rad),
                    ob.radius_m,
                )
            )
    return out


def test_a_perceived_vehicle_becomes_an_obstacle_with_its_circles_and_motion() -> None:
    sc = build_scenario("sudden-braking")
    out = PerceptionOutput(sc, PerceptionOutputParams(road_edges=False))
    h = 0.3
    obj = PerceivedObject(
        id=7,
        x_m=50.0,
        y_m=2.0,
        heading_rad=h,
        speed_mps=10.0,
        circles=tuple(
            (50.0 + d * math.cos(h), 2.0 + d * math.sin(h), 1.2) for d in (-1.5, 0.0, 1.5)
        ),
        stamp_ns=123,
    )
    msg = out.obstacles([obj], 0.0, 0.0, stamp_ns=5_000)
    (ob,) = msg.obstacles
    assert ob.id == "vehicle-7" and ob.radius_m == 1.2
    np.testing.assert_allclose(_circles(msg, "vehicle"), obj.circles, atol=1e-9)
    last = ob.trajectory[-1]
    assert last.t_s == pytest.approx(6.0)
    assert last.x_m == pytest.approx(50.0 + 60.0 * math.cos(h))
    assert last.y_m == pytest.approx(2.0 + 60.0 * math.sin(h))
    # exactly what the daemon's input validation accepts
    parsed = parse_input(
        OBSTACLES_TOPIC, msg.model_dump_json().encode(), now_wall_ns=5_000, max_age_s=0.5
    )
    assert parsed == msg


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_road_edge_circles_stay_outside_the_road(name: str) -> None:
    sc = build_scenario(name)
    params = PerceptionOutputParams()
    out = PerceptionOutput(sc, params)
    ref = Path(sc.road_reference)
    w = sc.lane_width_m
    # sample the ego along the route: every edge row sent is outside the road and in range
    route = Path(sc.route)
    for s in np.linspace(0.0, route.length_m, 12):
        x, y, _ = route.to_xy(float(s))
        msg = out.obstacles([], x, y, stamp_ns=0)
        circles = _circles(msg, "edge")
        assert circles and len(msg.obstacles) <= MAX_OBSTACLES
        for cx, cy, r in circles:
            _, d = ref.project(cx, cy)
            # surface outside the edge at d = -w/2 or d = 1.5 w; a chord's sagitta inside
            assert d - r >= 1.5 * w - 0.2 or d + r <= -0.5 * w + 0.2, (cx, cy, d)
        near = min(math.hypot(cx - x, cy - y) for cx, cy, _ in circles)
        assert near < w + 2 * params.road_edge_radius_m  # the nearest edge is sent
        rows = [ob for ob in msg.obstacles if ob.id.startswith("edge")]
        for ob in rows:
            p = ob.trajectory[0]
            d_row = [
                math.hypot(
                    p.x_m + o * math.cos(p.theta_rad) - x, p.y_m + o * math.sin(p.theta_rad) - y
                )
                for o in ob.circle_offsets_m
            ]
            assert min(d_row) <= params.road_edge_range_m + 1e-6


@pytest.mark.parametrize("name", SCENARIO_NAMES)
def test_edge_rows_reach_the_planner_as_the_road_edges_they_stand_for(name: str) -> None:
    # through the daemon's path (message -> plan grid -> adapter): each row is a RoadEdge on
    # the edge line itself, its road side facing the lanes
    from drive.planner_adapter import planner_obstacle
    from drive.telemetry_builders import obstacle_arrays
    from planner import RoadEdge

    sc = build_scenario(name)
    out = PerceptionOutput(sc)
    ref = Path(sc.road_reference)
    w = sc.lane_width_m
    x, y, _ = Path(sc.route).to_xy(20.0)
    msg = out.obstacles([], x, y, stamp_ns=0)
    grid = np.arange(51) * 0.1
    edges = [
        planner_obstacle(obstacle_arrays(ob, age_s=0.0, t_grid_s=grid))
        for ob in msg.obstacles
        if ob.road_side is not None
    ]
    assert edges and all(isinstance(e, RoadEdge) for e in edges)
    assert len(edges) == sum(ob.id.startswith("edge") for ob in msg.obstacles)
    for edge in edges:
        start, _, normal = edge.segments()
        for (px, py), (nx, ny) in zip(start, normal, strict=True):
            s_m, d = ref.project(px, py)
            if not 0.0 < s_m < ref.length_m:
                continue  # beside the road's reference line only
            # on the edge line (a chord's sagitta off on a bend), the normal towards the road
            assert abs(d + 0.5 * w) < 0.2 or abs(d - 1.5 * w) < 0.2, (px, py, d)
            _, d_in = ref.project(px + nx, py + ny)
            assert abs(d_in - 0.5 * w) < abs(d - 0.5 * w)


def test_goal_is_the_route_point_ahead_or_the_final_goal() -> None:
    sc = build_scenario("lane-change")
    ahead = PerceptionOutput(sc, PerceptionOutputParams(goal_lookahead_m=50.0))
    g = ahead.goal(10.0, 0.0, stamp_ns=1)
    s0, _ = sc.route_path().project(10.0, 0.0)
    s1, d1 = sc.route_path().project(g.x_m, g.y_m)
    assert s1 - s0 == pytest.approx(50.0) and d1 == pytest.approx(0.0, abs=1e-9)
    final = PerceptionOutput(sc, PerceptionOutputParams(goal_lookahead_m=None)).goal(10, 0, 1)
    assert (final.x_m, final.y_m) == (sc.goal.x_m, sc.goal.y_m)
    assert parse_input(
        GOAL_TOPIC, final.model_dump_json().encode(), now_wall_ns=1, max_age_s=0.5
    ) == GoalMsg.model_validate_json(final.model_dump_json())


def test_lock_step_inputs_pass_the_daemons_input_store() -> None:
    channel = f"ecu-test-{uuid.uuid4().hex[:8]}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        world = SimWorld(build_scenario("occluded-overtake"))
        offset = 1_700_000_000 * 10**9  # a wall-clock epoch for the stamps
        ecu = EcuEmulator(bus, world, stamp_offset_ns=offset)
        clock = {"now": 0}
        store = InputStore(
            max_age_s=0.5,
            wall_clock_ns=lambda: clock["now"] + offset,
            mono_clock_ns=lambda: clock["now"],
        )
        first_seen: dict[str, int] = {}
        for k in range(1, 6001):
            clock["now"] = k * MS
            ecu.step(k * MS)
            for message in ecu.take_inputs():
                assert store.offer(message.topic, message.payload), message.payload[:200]
                if message.topic == OBSTACLES_TOPIC:
                    data = json.loads(message.payload)
                    for o in data["obstacles"]:
                        first_seen.setdefault(o["id"], k)
        # 10 Hz object lists at 0, 0.1, ... 6 s: 61 obstacle, goal and pose messages, accepted
        assert store.accepted[OBSTACLES_TOPIC] == 61 == store.accepted[GOAL_TOPIC]
        assert store.accepted[POSE_TOPIC] == 61
        # the pose is the ego's (localization), stamped like the object list it came with
        pose = store.latest(POSE_TOPIC)
        assert pose is not None and pose.stamp_mono_ns == 6000 * MS
        ego = world.vehicle.state
        assert pose.message.x_m == pytest.approx(ego.x_m, abs=0.5)
        assert pose.message.y_m == pytest.approx(ego.y_m, abs=0.05)
        assert ecu.stats.object_lists == 61
        latest = store.latest(OBSTACLES_TOPIC)
        assert latest is not None and latest.stamp_mono_ns == 6000 * MS
        # the van is seen at once; the car hidden in front of it only once it pulls out (3 s)
        assert first_seen["vehicle-1"] == 1  # the first list (stamped 0) at the first step
        assert 3000 < first_seen["vehicle-2"] < 6000
    finally:
        bus.shutdown()


def test_inputs_nobody_takes_are_dropped_oldest_first_and_counted() -> None:
    bus = can.Bus(interface="virtual", channel=f"ecu-test-{uuid.uuid4().hex[:8]}")
    try:
        world = SimWorld(build_scenario("curve"), WorldParams(perception_period_ms=1))
        ecu = EcuEmulator(bus, world)
        ecu.step(1000 * MS)  # 1001 object lists, three messages each, queue of 1000
        assert ecu.stats.inputs_dropped == 3 * 1001 - 1000
        taken = ecu.take_inputs()
        assert len(taken) == 1000 and taken[-1].stamp_ns == 1000 * MS
        assert ecu.take_inputs() == []
    finally:
        bus.shutdown()
