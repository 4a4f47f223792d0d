"""The bench's route planner and localization: the goal and pose messages of a run.

The obstacles come from the simulator (:class:`drive.sim.ecu.EcuEmulator`'s perception output:
perceived vehicles with a constant-velocity prediction, and the road edges as rows of static
circles). The bench adds what the car's route planner and localization publish, as the JSON
payloads of the daemon's Zenoh inputs (:mod:`drive.messages`), so that they go through
exactly the validation a message from the car's stack goes through
(:func:`drive.zenoh_inputs.parse_input`), only without the network:

- the goal (``input/goal``) is the route point ``desired_speed x horizon`` ahead of the ego's
  projection on the route: a receding goal whose distance asks for the scenario's desired
  speed at the ego's place on the route (the planner's terminal cost pulls the plan's end
  there, so the plan's speed settles at the desired one);
- the gap (:class:`GapChoice`, what the car's behaviour planner decides before it hands a
  goal to the motion planner, as Autoware's lane-change and cruise modules do): the goal is
  never nearer than the ego's following distance behind where a vehicle it should stay behind
  will be at the horizon: a lead in the route's lane that drives about as fast as the desired
  speed (nothing to gain by passing it: a goal beyond it only makes the planner dodge
  sideways), and, where the route runs in another lane than the ego's, every vehicle ahead in
  that lane once it is open, or every vehicle that blocks it until then (the ego merges behind
  them: it yields to a faster car in the target lane);
- the pose (``input/pose``) is the simulator's ground-truth pose (a localization without
  error).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from drive.sim.geometry import Path
from drive.sim.scenarios import Scenario
from drive.sim.traffic import TrafficState
from planner.problem import Safety


@dataclass(frozen=True)
class GapChoice:
    """Which gap of the route's lane the goal aims at.

    The route's lane is open when, at constant speeds for ``duration_s`` (the time a lane
    change takes), every vehicle in it keeps the planner's RSS distances (:class:`planner.
    problem.Safety`): one ahead of the ego the ego's following distance, one behind the
    distance that lets it stop behind the ego (the rule the plan keeps when it merges in front
    of a car). While the lane is not open, the vehicles that block it count as ahead of the
    ego: the goal drops back behind them, and the planner merges in once its own rules allow.
    Once open, the lane stays open unless a gap falls below ``abort_fraction`` of its distance
    (a hysteresis, so that the goal does not flip while the ego is between the lanes). A lead
    in the route's lane more than ``pass_below_mps`` slower than the desired speed is one to
    pass: the goal does not stay behind it.
    """

    safety: Safety = field(default_factory=Safety)
    duration_s: float = 4.0
    abort_fraction: float = 0.8
    pass_below_mps: float = 1.0

    def front_distance_m(self, ego_mps: float, lead_mps: float) -> float:
        """The ego's RSS distance behind a lead (bumper to bumper)."""
        s = self.safety
        d = (
            s.response_time_s * ego_mps
            + ego_mps**2 / (2.0 * s.ego_brake_mps2)
            - lead_mps**2 / (2.0 * s.lead_brake_mps2)
        )
        return max(d, 0.0) + s.distance_margin_m

    def rear_distance_m(self, rear_mps: float, ego_mps: float) -> float:
        """A rear car's RSS distance behind the ego (it responds late, the ego brakes hard)."""
        s = self.safety
        d = (
            s.rear_response_time_s * rear_mps
            + rear_mps**2 / (2.0 * s.rear_brake_mps2)
            - ego_mps**2 / (2.0 * s.lead_brake_mps2)
        )
        return max(d, 0.0) + s.distance_margin_m

    def gap_end_m(self, others: Sequence[tuple[float, float, float]], horizon_s: float) -> float:
        """How far ahead of the ego (along the lane, centre to centre) a goal ``horizon_s``
        ahead may lie: behind the nearest of ``others`` ahead (``(along, speed, half lengths)``)
        by the ego's distance at that vehicle's speed, where it will be then (inf: none)."""
        best = math.inf
        for along, speed, lengths in others:
            if along > 0.0:
                end = along + speed * horizon_s - lengths - self.front_distance_m(speed, speed)
                best = min(best, end)
        return best

    def shortfall(
        self, ego_mps: float, others: Sequence[tuple[float, float, float]], *, fraction: float
    ) -> float:
        """The largest shortfall (m) of ``fraction`` times the RSS distance over the lane
        change, for vehicles ``(along, speed, half length + ego half length)`` in the target
        lane (``along``: centre to centre, positive ahead); 0 when the lane is open."""
        worst = 0.0
        for t in (0.0, 0.25 * self.duration_s, 0.5 * self.duration_s, 0.75 * self.duration_s,
                  self.duration_s):  # fmt: skip
            for along, speed, lengths in others:
                ahead = along + (speed - ego_mps) * t
                gap = abs(ahead) - lengths
                need = (
                    self.front_distance_m(ego_mps, speed)
                    if ahead > 0.0
                    else self.rear_distance_m(speed, ego_mps)
                )
                worst = max(worst, fraction * need - gap)
        return worst


class RouteInputs:
    """Builds the goal and pose payloads of one scenario run.

    Parameters
    ----------
    scenario
        The scenario (route and desired-speed schedule).
    horizon_s
        The planner's horizon (``horizon_steps · dt_s``).
    """

    def __init__(self, scenario: Scenario, horizon_s: float, gaps: GapChoice | None = None) -> None:
        if not (math.isfinite(horizon_s) and horizon_s > 0.0):
            raise ValueError(f"horizon_s: must be > 0, got {horizon_s}")
        self.scenario = scenario
        self.horizon_s = horizon_s
        self.gaps = gaps or GapChoice()
        self._route = scenario.route_path()
        self._lengths = {v.id: 0.5 * v.footprint.length_m for v in scenario.traffic}
        self._sent_over = False

    def goal_payload(
        self,
        ego_x_m: float,
        ego_y_m: float,
        *,
        stamp_ns: int,
        speed_mps: float | None = None,
        traffic: Sequence[TrafficState] = (),
    ) -> bytes:
        """``input/goal``: the route point the desired speed reaches in one horizon, or nearer
        where a gap ends there (:class:`GapChoice`, from the ego's speed ``speed_mps`` and the
        other vehicles ``traffic``; without the speed, the route point)."""
        route = self._route
        s, d = route.project(ego_x_m, ego_y_m)
        speed = self.scenario.desired_speed_mps(s)
        along = speed * self.horizon_s
        if speed_mps is not None:
            rules = self.gaps
            w = self.scenario.lane_width_m
            others = self._route_lane(route, s, d, traffic)
            if round(d / w) == 0:
                # in the route's lane: a lead that drives about as fast as the desired speed
                # is followed (nothing to gain by passing it); a slower one is the planner's
                # to pass or follow
                leads = [o for o in others if o[1] >= speed - rules.pass_below_mps]
            elif self._lane_open(speed_mps, others):
                leads = others
            else:
                # the gap behind the cars that block the route's lane: they count as ahead
                leads = [(max(a, 1e-3), v, n) for a, v, n in others]
            along = max(min(along, rules.gap_end_m(leads, self.horizon_s)), 0.0)
        x, y, h = route.to_xy(min(s + along, route.length_m))
        return _dump(
            {
                "stamp_ns": stamp_ns,
                "x_m": x,
                "y_m": y,
                "theta_rad": math.remainder(h, 2.0 * math.pi),
            }
        )

    def _route_lane(
        self, route: Path, s: float, d: float, traffic: Sequence[TrafficState]
    ) -> list[tuple[float, float, float]]:
        """``(along, speed, half lengths)`` of the vehicles in the route's lane, in the route's
        frame at the ego's projection."""
        h = route.heading_at(s)
        c, sn = math.cos(h), math.sin(h)
        x0, y0, _ = route.to_xy(s, d)
        ego_half = 0.5 * self.scenario.ego_footprint.length_m
        out = []
        for v in traffic:
            along = c * (v.x_m - x0) + sn * (v.y_m - y0)
            across = d + (-sn * (v.x_m - x0) + c * (v.y_m - y0))
            if abs(across) < 0.5 * self.scenario.lane_width_m:
                speed = v.speed_mps * math.cos(v.heading_rad - h)
                out.append((along, speed, self._lengths.get(v.id, ego_half) + ego_half))
        return out

    def _lane_open(self, speed_mps: float, others: Sequence[tuple[float, float, float]]) -> bool:
        gate = self.gaps
        fraction = gate.abort_fraction if self._sent_over else 1.0
        self._sent_over = gate.shortfall(speed_mps, others, fraction=fraction) <= 0.0
        return self._sent_over

    @staticmethod
    def pose_payload(x_m: float, y_m: float, heading_rad: float, *, stamp_ns: int) -> bytes:
        """``input/pose``: the ego's pose."""
        return _dump({"stamp_ns": stamp_ns, "x_m": x_m, "y_m": y_m, "theta_rad": heading_rad})


def _dump(doc: dict[str, object]) -> bytes:
    return json.dumps(doc, allow_nan=False).encode()
