"""Geometry, scripted traffic and the perception model (range, occlusion) on hand cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drive.sim.errors import SimConfigError
from drive.sim.geometry import Footprint, Path, arc_points, segment_hits_circles, surface_gap_m
from drive.sim.perception import PerceptionModel, PerceptionParams, ground_truth_gaps
from drive.sim.traffic import (
    LaneEvent,
    SpeedEvent,
    Traffic,
    TrafficState,
    TrafficVehicle,
    TrafficVehicleSpec,
)

STRAIGHT = Path([[0.0, 0.0], [1000.0, 0.0]])
CAR = Footprint()


def test_footprint_circles_cover_the_rectangle() -> None:
    fp = Footprint(length_m=4.7, width_m=1.85, n_circles=3)
    assert fp.radius_m == pytest.approx(math.hypot(4.7 / 6, 1.85 / 2))
    assert fp.offsets_m == pytest.approx([-4.7 / 3, 0.0, 4.7 / 3])
    circles = fp.circles(10.0, 5.0, 0.7)
    xs, ys = np.meshgrid(np.linspace(-2.35, 2.35, 41), np.linspace(-0.925, 0.925, 17))
    c, s = math.cos(0.7), math.sin(0.7)
    px = 10.0 + c * xs - s * ys
    py = 5.0 + s * xs + c * ys
    d = np.hypot(px[..., None] - circles[:, 0], py[..., None] - circles[:, 1])
    assert np.all(d.min(axis=-1) <= fp.radius_m + 1e-9)


def test_surface_gap_hand_cases() -> None:
    a = np.array([[0.0, 0.0, 1.0]])
    b = np.array([[5.0, 0.0, 1.0]])
    assert surface_gap_m(a, b) == pytest.approx(3.0)
    assert surface_gap_m(a, np.array([[1.0, 0.0, 0.5]])) == pytest.approx(-0.5)
    # Two default cars nose to tail 10 m apart (centres): front circle of one at +4.7/3, rear
    # circle of the other at 10 - 4.7/3, each of radius hypot(4.7/6, 1.85/2).
    r = math.hypot(4.7 / 6, 1.85 / 2)
    gap = surface_gap_m(CAR.circles(0, 0, 0), CAR.circles(10, 0, 0))
    assert gap == pytest.approx(10 - 2 * 4.7 / 3 - 2 * r)
    gaps = ground_truth_gaps(CAR.circles(0, 0, 0), [_still(7, 10.0, 0.0), _still(8, 0.0, 4.0)])
    assert gaps == pytest.approx({7: 10 - 2 * 4.7 / 3 - 2 * r, 8: 4.0 - 2 * r})


def test_segment_hits_circles() -> None:
    c = np.array([[5.0, 1.0, 0.9], [20.0, 0.0, 1.0]])
    assert not segment_hits_circles((0.0, 0.0), (10.0, 0.0), c)  # passes 1.0 from a 0.9 circle
    assert segment_hits_circles((0.0, 0.0), (10.0, 0.2), c)
    assert segment_hits_circles((0.0, 0.0), (30.0, 0.0), c)  # through the second circle
    assert not segment_hits_circles((0.0, 0.0), (18.5, 0.0), c)  # ends before it
    assert segment_hits_circles((5.0, 1.0), (5.0, 1.0), c)  # a point inside
    assert segment_hits_circles((0.0, 0.1), (10.0, 0.1), c)  # tangent counts (0.9 away)


def test_path_coordinates_and_offsets() -> None:
    path = Path([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert path.length_m == 20.0
    assert path.to_xy(5.0, 1.0) == pytest.approx((5.0, 1.0, 0.0))
    assert path.to_xy(15.0, 1.0) == pytest.approx((9.0, 5.0, math.pi / 2))
    assert path.to_xy(25.0) == pytest.approx((10.0, 15.0, math.pi / 2))  # extrapolated
    assert path.offset(1.0) == pytest.approx(np.array([[0, 1], [9, 1], [9, 10]]))
    arc = arc_points((0.0, 0.0, 0.0), 50.0, math.pi / 2)
    assert np.hypot(arc[:, 0], arc[:, 1] - 50.0) == pytest.approx(np.full(len(arc), 50.0))
    assert arc[-1] == pytest.approx([50.0, 50.0])
    right = arc_points((0.0, 0.0, 0.0), 50.0, -math.pi / 2)
    assert right[-1] == pytest.approx([50.0, -50.0])
    with pytest.raises(SimConfigError):
        Path([[0.0, 0.0], [0.0, 0.0]])


def test_constant_speed_and_hard_braking() -> None:
    spec = TrafficVehicleSpec(
        id=1,
        s0_m=30.0,
        speed_mps=15.0,
        speed_events=(SpeedEvent(t_s=2.0, target_speed_mps=0.0, accel_mps2=8.0),),
    )
    veh = TrafficVehicle(spec, STRAIGHT)
    assert veh.state(1.0).x_m == pytest.approx(45.0)
    assert veh.state(3.0).speed_mps == pytest.approx(7.0)
    stop_x = 30.0 + 15.0 * 2.0 + 15.0**2 / (2 * 8.0)
    for t in (2.0 + 15.0 / 8.0, 10.0, 100.0):
        st = veh.state(t)
        assert st.x_m == pytest.approx(stop_x) and st.speed_mps == pytest.approx(0.0)


def test_later_event_replaces_a_ramp_in_progress() -> None:
    spec = TrafficVehicleSpec(
        id=1,
        s0_m=0.0,
        speed_mps=10.0,
        speed_events=(
            SpeedEvent(t_s=5.0, target_speed_mps=20.0, accel_mps2=1.0),
            SpeedEvent(t_s=1.0, target_speed_mps=0.0, accel_mps2=2.0),
        ),
    )
    veh = TrafficVehicle(spec, STRAIGHT)
    # From 1 s it brakes at 2 m/s^2 towards 0 (which would take 5 s); at 5 s it is at 2 m/s
    # when the later event takes over and accelerates it at 1 m/s^2 towards 20 m/s.
    assert veh.state(5.0).speed_mps == pytest.approx(2.0)
    assert veh.state(7.0).speed_mps == pytest.approx(4.0)
    assert veh.state(30.0).speed_mps == pytest.approx(20.0)
    s5 = 10.0 + 10.0 * 4.0 - 0.5 * 2.0 * 16.0
    assert veh.state(5.0).x_m == pytest.approx(s5)
    assert veh.state(7.0).x_m == pytest.approx(s5 + 2.0 * 2.0 + 0.5 * 4.0)


def test_lane_change_is_smooth() -> None:
    spec = TrafficVehicleSpec(
        id=2,
        s0_m=0.0,
        speed_mps=10.0,
        lane_events=(LaneEvent(t_s=1.0, target_offset_m=3.5, duration_s=4.0),),
    )
    veh = TrafficVehicle(spec, STRAIGHT)
    assert veh.state(0.9).y_m == 0.0 and veh.state(0.9).heading_rad == 0.0
    mid = veh.state(3.0)
    assert mid.y_m == pytest.approx(1.75)
    # Peak lateral speed of the quintic step: 1.875 * 3.5 / 4.
    assert mid.heading_rad == pytest.approx(math.atan2(1.875 * 3.5 / 4.0, 10.0))
    end = veh.state(5.0)
    assert end.y_m == pytest.approx(3.5) and end.heading_rad == pytest.approx(0.0)
    assert veh.state(1.01).heading_rad == pytest.approx(0.0, abs=1e-4)


def test_traffic_on_a_curve_and_ids() -> None:
    path = Path(arc_points((0.0, 0.0, 0.0), 100.0, math.pi / 2, step_m=0.5))
    spec = TrafficVehicleSpec(id=3, s0_m=0.0, d0_m=3.5, speed_mps=10.0)
    st = TrafficVehicle(spec, path).state(5.0)
    # On the inner lane of a left curve: radius 100 - 3.5 about (0, 100).
    assert math.hypot(st.x_m, st.y_m - 100.0) == pytest.approx(96.5, abs=0.01)
    assert st.heading_rad == pytest.approx(50.0 / 100.0, abs=0.01)
    traffic = Traffic([spec, spec.model_copy(update={"id": 4})], path)
    assert traffic.trajectories(np.array([0.0, 1.0])).shape == (2, 2, 4)
    with pytest.raises(SimConfigError, match="unique"):
        Traffic([spec, spec], path)


def _still(vid: int, x: float, y: float, fp: Footprint = CAR, heading: float = 0.0) -> TrafficState:
    return TrafficState(vid, 0.0, x, y, heading, 0.0, fp.circles(x, y, heading))


def test_range_limit() -> None:
    model = PerceptionModel()
    near = _still(1, 69.0 + 4.7 / 3, 3.5)  # rear circle centre hypot(69, 3.5) = 69.09 m away
    far = _still(2, 72.0 + 4.7 / 3, 0.0)  # rear circle 72 m away
    seen = model.observe(0.0, 0.0, 0.0, [near, far], stamp_ns=5)
    assert [o.id for o in seen] == [1]
    assert seen[0].stamp_ns == 5 and len(seen[0].circles) == 3
    assert seen[0].x_m == near.x_m


def test_occlusion_by_a_vehicle_in_between() -> None:
    van = _still(1, 20.0, 0.0, Footprint(length_m=5.5, width_m=2.0))
    hidden = _still(2, 35.0, 0.0)
    beside = _still(3, 35.0, 3.5)
    model = PerceptionModel()
    assert [o.id for o in model.observe(0.0, 0.0, 0.0, [van, hidden, beside], 0)] == [1, 3]
    # From the next lane the line of sight to the hidden car clears the van.
    assert [o.id for o in model.observe(0.0, 3.5, 0.0, [van, hidden, beside], 0)] == [1, 2, 3]
    # Without occlusion everything in range is seen.
    free = PerceptionModel(PerceptionParams(occlusion=False))
    assert len(free.observe(0.0, 0.0, 0.0, [van, hidden, beside], 0)) == 3


def test_partly_visible_vehicle_is_seen() -> None:
    van = _still(1, 20.0, 0.0, Footprint(length_m=5.5, width_m=2.0))
    model = PerceptionModel()
    ego = (0.0, 0.0)
    # Pulling out from behind the van: only the front circle clears it first.
    seen_at = None
    for k in range(40):
        d = 0.1 * k
        target = TrafficState(2, 0.0, 35.0, d, 0.3, 0.0, CAR.circles(35.0, d, 0.3))
        rays_clear = [
            not segment_hits_circles(ego, (float(c[0]), float(c[1])), van.circles)
            for c in target.circles
        ]
        assert model.visible(ego, target, [van, target]) == any(rays_clear)
        if any(rays_clear) and seen_at is None:
            seen_at = d
            assert rays_clear[-1] and not rays_clear[0]  # the front circle comes out first
    assert seen_at is not None and 0.0 < seen_at < 3.0


def test_perception_noise_is_seeded_and_keeps_the_shape() -> None:
    params = PerceptionParams(
        position_noise_std_m=0.2, heading_noise_std_rad=0.05, speed_noise_std_mps=0.3
    )
    target = TrafficState(1, 0.0, 30.0, 0.0, 0.0, 10.0, CAR.circles(30.0, 0.0, 0.0))
    a = [PerceptionModel(params, seed=4).observe(0, 0, 0, [target], 0)[0] for _ in range(2)]
    assert a[0] == a[1]
    b = PerceptionModel(params, seed=5).observe(0, 0, 0, [target], 0)[0]
    assert b != a[0]
    c = np.array(b.circles)
    # The circles are the footprint at the noisy pose.
    assert c == pytest.approx(CAR.circles(b.x_m, b.y_m, b.heading_rad))
    assert b.model_dump()["id"] == 1
