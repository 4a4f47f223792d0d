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
  that lane, and until the lane is open every vehicle that blocks it from behind or beside,
  counted level with the ego (it yields to a faster car in the target lane and merges behind
  it);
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
    of a car). While the lane is not open, a vehicle that blocks it from behind or beside counts
    as level with the ego: the goal eases the ego off behind it, and the planner merges in once
    its own rules allow (a blocking vehicle ahead keeps its place).
    Once open, the lane stays open unless a gap falls below ``abort_fraction`` of its distance
    (a hysteresis, so that the goal does not flip while the ego is between the lanes). A lead
    in the route's lane more than ``pass_below_mps`` slower than the desired speed is one to
    pass: the goal does not stay behind it.
    """

    safety: Safety = field(default_factory=Safety)
    duration_s: float = 4.0
    abort_fraction: float = 0.8
    pass_below_mps: float = 1.0

    def gap_end_m(self, others: Sequence[tuple[float, float, float]], horizon_s: float) -> float:
        """How far ahead of the ego (along the lane, centre to centre) a goal ``horizon_s``
        ahead may lie: behind the nearest of ``others`` ahead (``(along, speed, half lengths)``)
        by the ego's distance at that vehicle's speed, where it will be then (inf: none)."""
        best = math.inf
        for along, speed, lengths in others:
            if along > 0.0:
                end = (
                    along
                    + speed * horizon_s
                    - lengths
                    - float(self.safety.lead_distance_m(speed, speed))
                )
                best = min(best, end)
        return best

    def shortfalls(
        self, ego_mps: float, others: Sequence[tuple[float, float, float]], *, fraction: float
    ) -> list[float]:
        """Per vehicle ``(along, speed, half length + ego half length)`` in the target lane
        (``along``: centre to centre, positive ahead), the largest shortfall (m) of
        ``fraction`` times its RSS distance over the lane change (0: it does not block)."""
        times = [k * 0.25 * self.duration_s for k in range(5)]
        out = []
        for along, speed, lengths in others:
            worst = 0.0
            for t in times:
                ahead = along + (speed - ego_mps) * t
                gap = abs(ahead) - lengths
                need = float(
                    self.safety.lead_distance_m(ego_mps, speed)
                    if ahead > 0.0
                    else self.safety.rear_distance_m(speed, ego_mps)
                )
                worst = max(worst, fraction * need - gap)
            out.append(worst)
        return out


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
        self._open = False  # the route's lane was open at the last goal (the hysteresis)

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
                self._open = False  # the next lane change decides afresh
            else:
                leads = self._gap_leads(speed_mps, others)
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

    def _gap_leads(
        self, speed_mps: float, others: Sequence[tuple[float, float, float]]
    ) -> list[tuple[float, float, float]]:
        """The vehicles of the route's lane the goal stays behind: those ahead, and while the
        lane is not open those that block it from behind or beside, counted level with the
        ego (the goal then asks the ego to ease off as if the car were beside it now, and the
        planner's rules hold it back until the car has passed: a goal behind where that car
        will be in a horizon would brake the ego to drop back a whole gap it need not)."""
        gaps = self.gaps
        short = gaps.shortfalls(
            speed_mps, others, fraction=gaps.abort_fraction if self._open else 1.0
        )
        self._open = max(short, default=0.0) <= 0.0
        leads = [o for o in others if o[0] > 0.0]
        if not self._open:
            leads += [
                (1e-3, v, n)
                for (a, v, n), f in zip(others, short, strict=True)
                if f > 0.0 and a <= 0.0
            ]
        return leads

    @staticmethod
    def pose_payload(x_m: float, y_m: float, heading_rad: float, *, stamp_ns: int) -> bytes:
        """``input/pose``: the ego's pose."""
        return _dump({"stamp_ns": stamp_ns, "x_m": x_m, "y_m": y_m, "theta_rad": heading_rad})


def _dump(doc: dict[str, object]) -> bytes:
    return json.dumps(doc, allow_nan=False).encode()
