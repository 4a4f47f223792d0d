"""The bench's scenarios (issue 5): seeded, parameters overridable, randomized variants.

Each scenario is a two-lane road (lanes ``lane_width_m`` wide; the right lane's centreline is
the road reference, the left lane at ``d = +lane_width_m``; road edges at ``d = -w/2`` and
``d = 1.5·w`` as polylines), the ego start state, the route and goal for the planner, a
desired-speed schedule along the route, the traffic script, and the speed step the metrics
measure overshoot and settling against.

``occluded-overtake``
    Ego at 15 m/s in the right lane closes on a slow van (8 m/s). A car hidden in front of the
    van (in line behind it as seen from the ego) pulls out into the left lane mid-manoeuvre
    and speeds up to 12 m/s: the ego, overtaking, must slow to about 12 m/s behind it.
``lane-change``
    Ego at 10 m/s must change into the adjacent (left) lane where traffic runs at 15 m/s, with
    a vehicle approaching from behind in that lane.
``sudden-braking``
    Ego follows a lead vehicle at 15 m/s; at ``brake_time_s`` the lead brakes hard (6 m/s²)
    to a stop.
``curve``
    Lane keeping on a curved two-lane road (straight, left arc, straight) with road edges; the
    desired speed drops before the arc and rises again after it. No traffic.

:func:`build_scenario` builds one (nominal, or randomized from ``seed`` when ``randomize`` is
set: speeds, gaps and timing drawn uniformly around the nominal values within each
parameter model's ``JITTER``); explicit ``overrides`` always win over randomization.
:func:`scenario_variants` gives the K randomized variants of ``--seeds K``.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from drive.sim.errors import SimConfigError
from drive.sim.geometry import Footprint, Path, arc_points
from drive.sim.traffic import LaneEvent, SpeedEvent, Traffic, TrafficVehicleSpec

Polyline = tuple[tuple[float, float], ...]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class EgoStart(_Frozen):
    """Initial pose (centre of gravity) and speed of the ego car."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float = Field(ge=0.0)


class GoalPose(_Frozen):
    """A planner goal ``(x_f, y_f, θ_f)``."""

    x_m: float
    y_m: float
    theta_rad: float


class SpeedStep(_Frozen):
    """The speed change a scenario demands at ``t_s`` (for overshoot and settling)."""

    t_s: float = Field(ge=0.0)
    target_speed_mps: float = Field(ge=0.0)


class ScenarioParams(_Frozen):
    """Parameters common to every scenario."""

    JITTER: ClassVar[dict[str, float]] = {}

    duration_s: float = Field(gt=0.0)
    lane_width_m: float = Field(3.5, gt=2.0)
    ego_length_m: float = Field(4.7, gt=0.0)
    ego_width_m: float = Field(1.85, gt=0.0)
    goal_distance_m: float = Field(300.0, gt=0.0)


class OccludedOvertakeParams(ScenarioParams):
    """``occluded-overtake``; gaps are centre to centre."""

    JITTER: ClassVar[dict[str, float]] = {
        "ego_speed_mps": 1.0,
        "van_speed_mps": 1.0,
        "van_gap_m": 5.0,
        "hidden_gap_m": 1.5,
        "pull_out_time_s": 0.7,
        "hidden_target_speed_mps": 1.0,
    }

    duration_s: float = Field(14.0, gt=0.0)
    ego_speed_mps: float = Field(15.0, gt=0.0)
    van_speed_mps: float = Field(8.0, ge=0.0)
    van_gap_m: float = Field(30.0, gt=0.0)
    van_length_m: float = Field(5.5, gt=0.0)
    van_width_m: float = Field(2.1, gt=0.0)
    hidden_gap_m: float = Field(10.0, gt=0.0)  # hidden car ahead of the van
    pull_out_time_s: float = Field(3.0, ge=0.0)
    pull_out_duration_s: float = Field(2.5, gt=0.0)
    hidden_target_speed_mps: float = Field(12.0, ge=0.0)
    hidden_accel_mps2: float = Field(1.5, gt=0.0)


class LaneChangeParams(ScenarioParams):
    """``lane-change``; the rear vehicle starts ``rear_gap_m`` behind the ego (centres)."""

    JITTER: ClassVar[dict[str, float]] = {
        "ego_speed_mps": 1.0,
        "lane_speed_mps": 1.0,
        "rear_gap_m": 7.0,
    }

    duration_s: float = Field(12.0, gt=0.0)
    ego_speed_mps: float = Field(10.0, ge=0.0)
    lane_speed_mps: float = Field(15.0, gt=0.0)
    rear_gap_m: float = Field(25.0, gt=0.0)
    goal_distance_m: float = Field(250.0, gt=0.0)


class SuddenBrakingParams(ScenarioParams):
    """``sudden-braking``; ``lead_gap_m`` is centre to centre."""

    JITTER: ClassVar[dict[str, float]] = {
        "ego_speed_mps": 1.5,
        "lead_speed_mps": 1.5,
        "lead_gap_m": 5.0,
        "brake_time_s": 1.0,
        "brake_decel_mps2": 1.0,
    }

    duration_s: float = Field(12.0, gt=0.0)
    ego_speed_mps: float = Field(15.0, ge=0.0)
    lead_speed_mps: float = Field(15.0, ge=0.0)
    lead_gap_m: float = Field(25.0, gt=0.0)
    brake_time_s: float = Field(3.0, ge=0.0)
    brake_decel_mps2: float = Field(6.0, gt=0.0)
    lead_final_speed_mps: float = Field(0.0, ge=0.0)


class CurveParams(ScenarioParams):
    """``curve``: straight, a circular arc (positive angle turns left), straight."""

    JITTER: ClassVar[dict[str, float]] = {
        "radius_m": 20.0,
        "straight_speed_mps": 1.5,
        "curve_speed_mps": 1.5,
    }

    duration_s: float = Field(20.0, gt=0.0)
    straight_before_m: float = Field(60.0, gt=0.0)
    radius_m: float = Field(80.0, gt=10.0)
    angle_deg: float = Field(90.0, ge=-180.0, le=180.0)
    straight_after_m: float = Field(200.0, gt=0.0)
    straight_speed_mps: float = Field(15.0, gt=0.0)
    curve_speed_mps: float = Field(10.0, gt=0.0)
    slow_down_before_m: float = Field(30.0, ge=0.0)


class Scenario(_Frozen):
    """Everything the closed-loop bench needs to run one scenario."""

    name: str
    seed: int
    randomized: bool
    params: dict[str, float]
    duration_s: float
    ego_start: EgoStart
    ego_footprint: Footprint
    goal: GoalPose
    route: Polyline  # the lane centreline the ego should drive
    road_reference: Polyline  # right-lane centreline; the traffic's (s, d) frame
    road_edges: tuple[Polyline, Polyline]  # right edge, left edge
    lane_width_m: float
    speed_schedule: tuple[tuple[float, float], ...]  # (s along route, desired speed from s)
    traffic: tuple[TrafficVehicleSpec, ...]
    speed_step: SpeedStep | None

    def route_path(self) -> Path:
        """The route as a :class:`Path`."""
        return Path(self.route)

    def traffic_model(self) -> Traffic:
        """The scripted traffic on the road reference."""
        return Traffic(self.traffic, Path(self.road_reference))

    def desired_speed_mps(self, s_m: float) -> float:
        """Desired speed at arc length ``s_m`` of the route."""
        starts = [s for s, _ in self.speed_schedule]
        k = max(bisect.bisect_right(starts, s_m) - 1, 0)
        return self.speed_schedule[k][1]

    def goal_ahead(self, x_m: float, y_m: float, lookahead_m: float) -> GoalPose:
        """The route point ``lookahead_m`` ahead of the projection of ``(x, y)``, capped at
        the final goal (a receding-horizon goal for the MPC)."""
        path = self.route_path()
        s, _ = path.project(x_m, y_m)
        s_goal = min(s + lookahead_m, path.length_m)
        gx, gy, gh = path.to_xy(s_goal)
        return GoalPose(x_m=gx, y_m=gy, theta_rad=gh)


_PARAMS: dict[str, type[ScenarioParams]] = {
    "occluded-overtake": OccludedOvertakeParams,
    "lane-change": LaneChangeParams,
    "sudden-braking": SuddenBrakingParams,
    "curve": CurveParams,
}

SCENARIO_NAMES: tuple[str, ...] = tuple(_PARAMS)


def _poly(points: np.ndarray) -> Polyline:
    return tuple((float(x), float(y)) for x, y in points)


def _straight_road(p: ScenarioParams, route_d_m: float) -> dict[str, Any]:
    x1 = p.goal_distance_m + 300.0
    # The reference starts at the ego's x (s = 0 there; negative s extrapolates behind);
    # the road edges reach 200 m behind it.
    ref = Path([[0.0, 0.0], [x1, 0.0]])
    road = Path([[-200.0, 0.0], [x1, 0.0]])
    w = p.lane_width_m
    route = np.array([[0.0, route_d_m], [p.goal_distance_m, route_d_m]])
    return {
        "road_reference": _poly(ref.points_m),
        "road_edges": (_poly(road.offset(-0.5 * w)), _poly(road.offset(1.5 * w))),
        "route": _poly(route),
        "goal": GoalPose(x_m=p.goal_distance_m, y_m=route_d_m, theta_rad=0.0),
        "lane_width_m": w,
    }


def _occluded_overtake(p: OccludedOvertakeParams) -> dict[str, Any]:
    van = Footprint(length_m=p.van_length_m, width_m=p.van_width_m, n_circles=3)
    traffic = (
        TrafficVehicleSpec(id=1, s0_m=p.van_gap_m, speed_mps=p.van_speed_mps, footprint=van),
        TrafficVehicleSpec(
            id=2,
            s0_m=p.van_gap_m + p.hidden_gap_m,
            speed_mps=p.van_speed_mps,
            speed_events=(
                SpeedEvent(
                    t_s=p.pull_out_time_s,
                    target_speed_mps=p.hidden_target_speed_mps,
                    accel_mps2=p.hidden_accel_mps2,
                ),
            ),
            lane_events=(
                LaneEvent(
                    t_s=p.pull_out_time_s,
                    target_offset_m=p.lane_width_m,
                    duration_s=p.pull_out_duration_s,
                ),
            ),
        ),
    )
    return {
        **_straight_road(p, 0.0),
        "ego_start": EgoStart(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=p.ego_speed_mps),
        "speed_schedule": ((0.0, p.ego_speed_mps),),
        "traffic": traffic,
        "speed_step": SpeedStep(t_s=p.pull_out_time_s, target_speed_mps=p.hidden_target_speed_mps),
    }


def _lane_change(p: LaneChangeParams) -> dict[str, Any]:
    traffic = (
        TrafficVehicleSpec(
            id=1, s0_m=-p.rear_gap_m, d0_m=p.lane_width_m, speed_mps=p.lane_speed_mps
        ),
    )
    return {
        **_straight_road(p, p.lane_width_m),
        "ego_start": EgoStart(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=p.ego_speed_mps),
        "speed_schedule": ((0.0, p.lane_speed_mps),),
        "traffic": traffic,
        "speed_step": SpeedStep(t_s=0.0, target_speed_mps=p.lane_speed_mps),
    }


def _sudden_braking(p: SuddenBrakingParams) -> dict[str, Any]:
    traffic = (
        TrafficVehicleSpec(
            id=1,
            s0_m=p.lead_gap_m,
            speed_mps=p.lead_speed_mps,
            speed_events=(
                SpeedEvent(
                    t_s=p.brake_time_s,
                    target_speed_mps=p.lead_final_speed_mps,
                    accel_mps2=p.brake_decel_mps2,
                ),
            ),
        ),
    )
    return {
        **_straight_road(p, 0.0),
        "ego_start": EgoStart(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=p.ego_speed_mps),
        "speed_schedule": ((0.0, p.ego_speed_mps),),
        "traffic": traffic,
        "speed_step": SpeedStep(t_s=p.brake_time_s, target_speed_mps=p.lead_final_speed_mps),
    }


def _curve(p: CurveParams) -> dict[str, Any]:
    angle = math.radians(p.angle_deg)
    arc = arc_points((p.straight_before_m, 0.0, 0.0), p.radius_m, angle, step_m=1.0)
    h_end = angle
    last = arc[-1]
    after = last + p.straight_after_m * np.array([math.cos(h_end), math.sin(h_end)])
    centre = np.vstack([[[0.0, 0.0]], arc, [after]])
    ref = Path(centre)
    w = p.lane_width_m
    arc_len = abs(angle) * p.radius_m
    s_arc0 = p.straight_before_m
    s_arc1 = s_arc0 + arc_len
    return {
        "road_reference": _poly(ref.points_m),
        "road_edges": (_poly(ref.offset(-0.5 * w)), _poly(ref.offset(1.5 * w))),
        "route": _poly(ref.points_m),
        "goal": GoalPose(x_m=float(after[0]), y_m=float(after[1]), theta_rad=h_end),
        "lane_width_m": w,
        "ego_start": EgoStart(x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=p.straight_speed_mps),
        "speed_schedule": (
            (0.0, p.straight_speed_mps),
            (max(s_arc0 - p.slow_down_before_m, 0.0), p.curve_speed_mps),
            (s_arc1, p.straight_speed_mps),
        ),
        "traffic": (),
        "speed_step": None,
    }


_BUILDERS: dict[str, Callable[[Any], dict[str, Any]]] = {
    "occluded-overtake": _occluded_overtake,
    "lane-change": _lane_change,
    "sudden-braking": _sudden_braking,
    "curve": _curve,
}


def params_model(name: str) -> type[ScenarioParams]:
    """The parameter model of scenario ``name`` (its fields are the valid overrides)."""
    if name not in _PARAMS:
        raise SimConfigError(f"unknown scenario {name!r}; choose from {', '.join(SCENARIO_NAMES)}")
    return _PARAMS[name]


def _randomized_values(cls: type[ScenarioParams], name: str, seed: int) -> dict[str, float]:
    rng = np.random.default_rng([seed, 1000 + SCENARIO_NAMES.index(name)])
    nominal = cls.model_fields
    out: dict[str, float] = {}
    for field, half_width in cls.JITTER.items():
        default = nominal[field].default
        out[field] = float(default + rng.uniform(-half_width, half_width))
    return out


def build_scenario(
    name: str,
    *,
    seed: int = 0,
    randomize: bool = False,
    overrides: Mapping[str, Any] | None = None,
) -> Scenario:
    """Build scenario ``name``.

    Parameters
    ----------
    name
        One of :data:`SCENARIO_NAMES`.
    seed
        Seed of the randomized variant, and the run's seed (sensors, perception noise).
    randomize
        Draw speeds, gaps and timing around the nominal values from ``seed``.
    overrides
        Parameter values that replace the nominal or drawn ones (validated).

    Raises
    ------
    SimConfigError
        Unknown scenario name, unknown parameter, or an invalid value (the message names it).
    """
    cls = params_model(name)
    values: dict[str, Any] = _randomized_values(cls, name, seed) if randomize else {}
    values.update(overrides or {})
    try:
        params = cls.model_validate(values)
    except ValidationError as e:
        problems = "; ".join(
            f"{name}.{'.'.join(str(x) for x in err['loc'])}: {err['msg']}" for err in e.errors()
        )
        raise SimConfigError(problems) from e
    parts = _BUILDERS[name](params)
    return Scenario(
        name=name,
        seed=seed,
        randomized=randomize,
        params={k: float(v) for k, v in params.model_dump().items()},
        duration_s=params.duration_s,
        ego_footprint=Footprint(length_m=params.ego_length_m, width_m=params.ego_width_m),
        **parts,
    )


def scenario_variants(
    name: str, seeds: int, *, overrides: Mapping[str, Any] | None = None
) -> list[Scenario]:
    """The ``seeds`` randomized variants of ``name`` (seeds 0 .. K-1)."""
    if seeds < 1:
        raise SimConfigError("seeds must be >= 1")
    return [build_scenario(name, seed=k, randomize=True, overrides=overrides) for k in range(seeds)]
