"""What the simulator tells the daemon over Zenoh: obstacles, the route goal, the ego's pose.

The daemon accepts obstacles and goals only as the JSON messages of :mod:`drive.messages`
(``input/obstacles``: :class:`~drive.messages.ObstaclesMsg`, ``input/goal``:
:class:`~drive.messages.GoalMsg`), validated by :func:`drive.zenoh_inputs.parse_input`. This
module builds exactly those messages from the simulated world:

- every perceived vehicle (:class:`~drive.sim.perception.PerceivedObject`) becomes an
  :class:`~drive.messages.Obstacle`: its circles as offsets along its heading, and a
  constant-velocity, constant-heading prediction over ``prediction_horizon_s`` (what a simple
  tracker publishes; the daemon resamples it onto the plan grid);
- the road edges (the map's, not perception's: they are known in advance) become rows of
  static circles placed just outside each edge line, so that their surfaces touch the edge and
  never reach into the lane, each marked with the side the road is on (``road_side``: the
  planner turns a row into a half-plane, the AEB checks its circles); only the part within
  ``road_edge_range_m`` of the ego is sent.
  Each row is a short chord (``road_edge_circles`` circles), so on a curve the circles stray
  from the edge by the chord's sagitta (0.16 m for a 10 m chord on an 80 m radius);
- the goal is the route point ``goal_lookahead_m`` ahead of the ego (a receding-horizon goal,
  :meth:`~drive.sim.scenarios.Scenario.goal_ahead`), or the scenario's final goal when None;
- the ego's pose (``input/pose``: :class:`~drive.messages.PoseMsg`, when ``publish_pose``) is
  what the car's localization would publish, here the ground truth: without it a daemon that
  starts (or restarts) with the car anywhere but the map's origin dead-reckons from (0, 0) in
  a world whose obstacles and goal are in map coordinates.

:class:`ZenohInputPublisher` puts them on ``amdrive/<vehicle_id>/input/...`` through
publishers declared once and reused.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drive.messages import GoalMsg, Obstacle, ObstaclesMsg, PoseMsg, PredictedPoint, key
from drive.sim.geometry import FloatArray
from drive.sim.perception import PerceivedObject
from drive.sim.scenarios import Scenario

log = logging.getLogger(__name__)

GOAL_TOPIC = "input/goal"
OBSTACLES_TOPIC = "input/obstacles"
POSE_TOPIC = "input/pose"
#: ``ObstaclesMsg.obstacles`` holds at most this many (drive.messages).
MAX_OBSTACLES = 128


class PerceptionOutputParams(BaseModel):
    """How the world is turned into the daemon's input messages."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    prediction_horizon_s: float = Field(6.0, gt=0.0, le=60.0)
    prediction_step_s: float = Field(0.5, gt=0.0)
    goal_lookahead_m: float | None = Field(80.0, gt=0.0)
    road_edges: bool = True
    road_edge_radius_m: float = Field(2.0, gt=0.0, le=50.0)
    road_edge_spacing_m: float = Field(2.0, gt=0.0)
    road_edge_circles: int = Field(6, ge=1, le=16)
    road_edge_range_m: float = Field(70.0, gt=0.0)
    publish_pose: bool = True  # the localization's pose of the ego (ground truth)


@dataclass(frozen=True)
class InputMessage:
    """One message for the daemon: its input topic, JSON payload and stamp."""

    topic: str
    payload: bytes
    stamp_ns: int


def obstacle_of(obj: PerceivedObject, params: PerceptionOutputParams) -> Obstacle:
    """The :class:`~drive.messages.Obstacle` of one perceived vehicle (trajectory times are
    relative to the message stamp, which is the object list's)."""
    c, s = math.cos(obj.heading_rad), math.sin(obj.heading_rad)
    offsets = [(cx - obj.x_m) * c + (cy - obj.y_m) * s for cx, cy, _ in obj.circles]
    radius = max(r for _, _, r in obj.circles)
    n = max(round(params.prediction_horizon_s / params.prediction_step_s), 1)
    trajectory = [
        PredictedPoint(
            t_s=k * params.prediction_horizon_s / n,
            x_m=obj.x_m + obj.speed_mps * c * k * params.prediction_horizon_s / n,
            y_m=obj.y_m + obj.speed_mps * s * k * params.prediction_horizon_s / n,
            theta_rad=math.remainder(obj.heading_rad, 2.0 * math.pi),
        )
        for k in range(n + 1)
    ]
    return Obstacle(
        id=f"vehicle-{obj.id}", radius_m=radius, circle_offsets_m=offsets, trajectory=trajectory
    )


@dataclass(frozen=True)
class _EdgeRow:
    """A row of static edge circles: reference point, heading, offsets, centres."""

    x_m: float
    y_m: float
    heading_rad: float
    offsets_m: tuple[float, ...]
    centres: FloatArray
    road_side: Literal["left", "right"]


def _resample(points: FloatArray, spacing_m: float) -> tuple[FloatArray, FloatArray]:
    """Points every ``spacing_m`` along a polyline, and the unit left normal at each."""
    seg = np.diff(points, axis=0)
    seg_len = np.hypot(seg[:, 0], seg[:, 1])
    keep = seg_len > 1e-9
    seg, seg_len = seg[keep], seg_len[keep]
    starts = np.concatenate([[0.0], np.cumsum(seg_len)])
    s = np.arange(0.0, starts[-1] + 1e-9, spacing_m)
    i = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(seg) - 1)
    base = points[np.concatenate([[True], keep])][:-1][i]
    u = seg[i] / seg_len[i, None]
    xy = base + u * (s - starts[i])[:, None]
    normal = np.column_stack([-u[:, 1], u[:, 0]])
    return xy, normal


def road_edge_rows(scenario: Scenario, params: PerceptionOutputParams) -> list[_EdgeRow]:
    """The rows of static circles along both road edges (right edge first)."""
    rows: list[_EdgeRow] = []
    r = params.road_edge_radius_m
    for side, edge in zip((-1.0, 1.0), scenario.road_edges, strict=True):
        xy, normal = _resample(np.asarray(edge, dtype=np.float64), params.road_edge_spacing_m)
        # The right edge's outside is to the right of the road direction, the left's to the left.
        centres = xy + side * r * normal
        n = params.road_edge_circles
        for k in range(0, len(centres), n):
            chunk = centres[k : k + n]
            x0, y0 = float(chunk[0, 0]), float(chunk[0, 1])
            if len(chunk) > 1:
                heading = math.atan2(chunk[-1, 1] - y0, chunk[-1, 0] - x0)
            else:
                heading = math.atan2(-normal[k, 0], normal[k, 1])  # the road direction
            c, s = math.cos(heading), math.sin(heading)
            offsets = tuple(float((x - x0) * c + (y - y0) * s) for x, y in chunk)
            # the row runs along the road: the road is left of the right edge, right of the left
            road_side: Literal["left", "right"] = "left" if side < 0.0 else "right"
            rows.append(_EdgeRow(x0, y0, heading, offsets, chunk.copy(), road_side))
    return rows


class PerceptionOutput:
    """Builds the daemon's input messages for one scenario (see the module docstring)."""

    def __init__(self, scenario: Scenario, params: PerceptionOutputParams | None = None) -> None:
        self.scenario = scenario
        self.params = params or PerceptionOutputParams()
        self._edges = road_edge_rows(scenario, self.params) if self.params.road_edges else []
        self.dropped_edge_rows = 0

    def obstacles(
        self,
        objects: Sequence[PerceivedObject],
        ego_x_m: float,
        ego_y_m: float,
        stamp_ns: int,
    ) -> ObstaclesMsg:
        """The ``input/obstacles`` message: perceived vehicles, then the nearby road edges."""
        p = self.params
        obstacles = [obstacle_of(o, p) for o in objects][:MAX_OBSTACLES]
        rows = []
        for i, row in enumerate(self._edges):
            d = np.hypot(row.centres[:, 0] - ego_x_m, row.centres[:, 1] - ego_y_m)
            dmin = float(d.min())
            if dmin <= p.road_edge_range_m:
                rows.append((dmin, i, row))
        rows.sort()  # nearest first, so a full message drops the farthest edge rows
        room = MAX_OBSTACLES - len(obstacles)
        self.dropped_edge_rows += max(len(rows) - room, 0)
        for _, i, row in rows[: max(room, 0)]:
            obstacles.append(
                Obstacle(
                    id=f"edge-{i}",
                    radius_m=p.road_edge_radius_m,
                    circle_offsets_m=list(row.offsets_m),
                    road_side=row.road_side,
                    trajectory=[
                        PredictedPoint(
                            t_s=0.0,
                            x_m=row.x_m,
                            y_m=row.y_m,
                            theta_rad=math.remainder(row.heading_rad, 2.0 * math.pi),
                        )
                    ],
                )
            )
        return ObstaclesMsg(stamp_ns=stamp_ns, obstacles=obstacles)

    def goal(self, ego_x_m: float, ego_y_m: float, stamp_ns: int) -> GoalMsg:
        """The ``input/goal`` message."""
        sc = self.scenario
        lookahead = self.params.goal_lookahead_m
        g = sc.goal if lookahead is None else sc.goal_ahead(ego_x_m, ego_y_m, lookahead)
        return GoalMsg(
            stamp_ns=stamp_ns,
            x_m=g.x_m,
            y_m=g.y_m,
            theta_rad=math.remainder(g.theta_rad, 2.0 * math.pi),
        )

    def messages(
        self,
        objects: Sequence[PerceivedObject],
        ego_x_m: float,
        ego_y_m: float,
        stamp_ns: int,
        ego_heading_rad: float | None = None,
    ) -> list[InputMessage]:
        """The messages as JSON bytes: obstacles, goal, and the pose when ``publish_pose`` and
        the heading is given."""
        obstacles = self.obstacles(objects, ego_x_m, ego_y_m, stamp_ns)
        goal = self.goal(ego_x_m, ego_y_m, stamp_ns)
        out = [
            InputMessage(OBSTACLES_TOPIC, obstacles.model_dump_json().encode(), stamp_ns),
            InputMessage(GOAL_TOPIC, goal.model_dump_json().encode(), stamp_ns),
        ]
        if self.params.publish_pose and ego_heading_rad is not None:
            pose = PoseMsg(
                stamp_ns=stamp_ns,
                x_m=ego_x_m,
                y_m=ego_y_m,
                theta_rad=math.remainder(ego_heading_rad, 2.0 * math.pi),
            )
            out.append(InputMessage(POSE_TOPIC, pose.model_dump_json().encode(), stamp_ns))
        return out


class ZenohInputPublisher:
    """Puts :class:`InputMessage` payloads on ``amdrive/<vehicle_id>/input/...``.

    Publishers are declared once per topic and reused; a failed put is counted and logged
    at a limited rate, never raised into the simulator's loop.
    """

    def __init__(self, session: Any, vehicle_id: str) -> None:
        self._publishers = {
            topic: session.declare_publisher(key(vehicle_id, topic))
            for topic in (OBSTACLES_TOPIC, GOAL_TOPIC, POSE_TOPIC)
        }
        self.published = 0
        self.errors = 0

    def publish(self, message: InputMessage) -> None:
        """Put one message."""
        try:
            self._publishers[message.topic].put(message.payload)
            self.published += 1
        except Exception as e:  # zenoh raises ZError; the simulator keeps running
            self.errors += 1
            if self.errors == 1 or self.errors % 100 == 0:
                log.warning("zenoh put on %s failed (%d so far): %s", message.topic, self.errors, e)

    def close(self) -> None:
        """Undeclare the publishers (before the session closes)."""
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)
