"""The telemetry as Foxglove's well-known schemas: the car, its plan and what it plans around.

Foxglove's 3D panel draws ``foxglove.SceneUpdate`` and ``foxglove.FrameTransform`` messages
(protobuf, https://docs.foxglove.dev/docs/visualization/message-schemas). From amdrive's
JSON messages (:mod:`drive.messages`) :class:`SceneBuilder` makes, per vehicle id ``V``:

=======================  ===================  ============================================
topic                    from                 what
=======================  ===================  ============================================
``/V/tf``                ``state``            ``map`` -> ``V/base_link``: the car's pose
``/V/scene/ego``         ``state``            the footprint's circles, in ``V/base_link``
``/V/scene/plan``        ``plan``             the planned path (green; red if not solved)
``/V/scene/obstacles``   ``input/obstacles``  each obstacle's circles now and its
                                              predicted path; a road edge as a grey line
``/V/scene/goal``        ``input/goal``       the goal pose as an arrow
=======================  ===================  ============================================

Each scene message replaces the topic's entities (a ``SceneEntityDeletion`` of all of them,
then the new ones). Every message is stamped with the JSON message's own ``stamp_ns``. The
plan and the obstacles have a lifetime of :data:`LIFETIME_S` (the gate's perception timeout):
when their input stops, they leave the scene rather than stand in it. Every car has a frame of
its own under the shared ``map``, so the cars of one recording do not clash. A
message that does not validate against its model makes no scene message (its JSON is still
recorded and served as it came).

Pure: :meth:`SceneBuilder.convert` takes a key and a payload and returns messages; the
recorder (``amdrive telemetry record``) writes them into its MCAP and the bridge (``amdrive
telemetry serve``) logs them to its WebSocket clients.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from foxglove import messages as fm
from pydantic import ValidationError

from drive.messages import (
    GoalMsg,
    Obstacle,
    ObstaclesMsg,
    PlanMsg,
    StateMsg,
    topic_of,
)

#: the map frame every position is in; each car's own is ``<vehicle id>/base_link`` (its
#: reference point)
MAP_FRAME = "map"
EGO_FRAME = "base_link"
#: how long a plan or an obstacle stays in the scene without a newer message
#: (``safety.perception_timeout_s``' default)
LIFETIME_S = 1.0

_EGO_COLOR = fm.Color(r=0.2, g=0.5, b=1.0, a=0.5)
_PLAN_COLOR = fm.Color(r=0.1, g=0.9, b=0.3, a=1.0)
_FAILED_PLAN_COLOR = fm.Color(r=1.0, g=0.2, b=0.2, a=1.0)
_OBSTACLE_COLOR = fm.Color(r=1.0, g=0.6, b=0.1, a=0.6)
_PATH_COLOR = fm.Color(r=1.0, g=0.6, b=0.1, a=1.0)
_EDGE_COLOR = fm.Color(r=0.6, g=0.6, b=0.6, a=1.0)
_EDGE_CIRCLE_COLOR = fm.Color(r=0.6, g=0.6, b=0.6, a=0.15)
_GOAL_COLOR = fm.Color(r=1.0, g=1.0, b=0.2, a=1.0)
#: the drawn height of a footprint circle (a flat disc on the road)
_DISC_HEIGHT_M = 0.1
_LINE_M = 0.1
#: plan statuses whose plan is followed (planner.plan.USABLE_STATUSES; not imported: the
#: recorder and the bridge start without the planner's compiled kernels)
_USABLE = ("solved", "solved_inaccurate", "deadline")
_LIFETIME = fm.Duration(sec=int(LIFETIME_S), nsec=round((LIFETIME_S % 1.0) * 1e9))


@dataclass(frozen=True)
class SceneMessage:
    """One Foxglove message: the topic, the message (``encode()``, ``get_schema()``), and the
    stamp of the amdrive message it was made from (ns since 1970)."""

    topic: str
    message: Any
    stamp_ns: int


def _timestamp(stamp_ns: int) -> fm.Timestamp:
    return fm.Timestamp(sec=stamp_ns // 1_000_000_000, nsec=stamp_ns % 1_000_000_000)


def _yaw(theta_rad: float) -> fm.Quaternion:
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta_rad / 2.0), w=math.cos(theta_rad / 2.0))


def _pose(x_m: float, y_m: float, theta_rad: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=x_m, y=y_m, z=0.0), orientation=_yaw(theta_rad))


def _disc(x_m: float, y_m: float, radius_m: float, color: fm.Color) -> fm.CylinderPrimitive:
    d = 2.0 * radius_m
    return fm.CylinderPrimitive(
        pose=_pose(x_m, y_m),
        size=fm.Vector3(x=d, y=d, z=_DISC_HEIGHT_M),
        bottom_scale=1.0,
        top_scale=1.0,
        color=color,
    )


def _line(points: list[tuple[float, float]], color: fm.Color) -> fm.LinePrimitive:
    return fm.LinePrimitive(
        type=fm.LinePrimitiveLineType.LineStrip,
        pose=_pose(0.0, 0.0),
        thickness=_LINE_M,
        scale_invariant=False,
        points=[fm.Point3(x=x, y=y, z=0.0) for x, y in points],
        color=color,
    )


def _replace(stamp_ns: int, entities: list[fm.SceneEntity]) -> fm.SceneUpdate:
    """A scene update that replaces every entity of its topic by ``entities``."""
    deletion = fm.SceneEntityDeletion(
        timestamp=_timestamp(stamp_ns), type=fm.SceneEntityDeletionType.All, id=""
    )
    return fm.SceneUpdate(deletions=[deletion], entities=entities)


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


class SceneBuilder:
    """Foxglove messages from amdrive's; ``circle_offsets_m`` and ``circle_radius_m`` are the
    car's footprint (``[planner.ego]``)."""

    def __init__(self, circle_offsets_m: tuple[float, ...], circle_radius_m: float) -> None:
        self.circle_offsets_m = tuple(circle_offsets_m)
        self.circle_radius_m = circle_radius_m

    def convert(self, key_expr: str, payload: bytes) -> list[SceneMessage]:
        """The scene messages of one amdrive message (none for other topics, or for one that
        does not validate)."""
        topic = topic_of(key_expr)
        if topic is None:
            return []
        vehicle = key_expr.split("/", 2)[1]
        make = {
            "state": self._state,
            "plan": self._plan,
            "input/obstacles": self._obstacles,
            "input/goal": self._goal,
        }.get(topic)
        if make is None:
            return []
        try:
            return make(vehicle, payload)
        except ValidationError:
            return []

    def _state(self, vehicle: str, payload: bytes) -> list[SceneMessage]:
        msg = StateMsg.model_validate_json(payload)
        x, y, theta = msg.x_m, msg.y_m, msg.theta_rad
        if x is None or y is None or theta is None or not _finite(x, y, theta):
            return []  # no pose yet: nothing to place the car at
        stamp = _timestamp(msg.stamp_ns)
        transform = fm.FrameTransform(
            timestamp=stamp,
            parent_frame_id=MAP_FRAME,
            child_frame_id=f"{vehicle}/{EGO_FRAME}",
            translation=fm.Vector3(x=x, y=y, z=0.0),
            rotation=_yaw(theta),
        )
        ego = fm.SceneEntity(
            timestamp=stamp,
            frame_id=f"{vehicle}/{EGO_FRAME}",
            id="ego",
            frame_locked=True,
            cylinders=[
                _disc(off, 0.0, self.circle_radius_m, _EGO_COLOR) for off in self.circle_offsets_m
            ],
        )
        return [
            SceneMessage(f"/{vehicle}/tf", transform, msg.stamp_ns),
            SceneMessage(f"/{vehicle}/scene/ego", _replace(msg.stamp_ns, [ego]), msg.stamp_ns),
        ]

    def _plan(self, vehicle: str, payload: bytes) -> list[SceneMessage]:
        msg = PlanMsg.model_validate_json(payload)
        points = [(x, y) for x, y in zip(msg.x_m, msg.y_m, strict=False) if _finite(x, y)]
        color = _PLAN_COLOR if msg.status in _USABLE else _FAILED_PLAN_COLOR
        plan = fm.SceneEntity(
            timestamp=_timestamp(msg.stamp_ns),
            frame_id=MAP_FRAME,
            id="plan",
            lifetime=_LIFETIME,
            lines=[_line(points, color)] if len(points) >= 2 else [],
        )
        update = _replace(msg.stamp_ns, [plan])
        return [SceneMessage(f"/{vehicle}/scene/plan", update, msg.stamp_ns)]

    def _obstacles(self, vehicle: str, payload: bytes) -> list[SceneMessage]:
        msg = ObstaclesMsg.model_validate_json(payload)
        entities = [self._obstacle(msg.stamp_ns, obs) for obs in msg.obstacles]
        update = _replace(msg.stamp_ns, entities)
        return [SceneMessage(f"/{vehicle}/scene/obstacles", update, msg.stamp_ns)]

    @staticmethod
    def _obstacle(stamp_ns: int, obs: Obstacle) -> fm.SceneEntity:
        now = obs.trajectory[0]
        c, s = math.cos(now.theta_rad), math.sin(now.theta_rad)
        centres = [(now.x_m + off * c, now.y_m + off * s) for off in obs.circle_offsets_m]
        if obs.road_side is not None:
            # a road edge: the line of its circles' centres (the planner keeps the car on the
            # road's side of it), the circles faint
            return fm.SceneEntity(
                timestamp=_timestamp(stamp_ns),
                frame_id=MAP_FRAME,
                id=obs.id,
                lifetime=_LIFETIME,
                lines=[_line(centres, _EDGE_COLOR)] if len(centres) >= 2 else [],
                cylinders=[_disc(x, y, obs.radius_m, _EDGE_CIRCLE_COLOR) for x, y in centres],
            )
        path = [(p.x_m, p.y_m) for p in obs.trajectory]
        return fm.SceneEntity(
            timestamp=_timestamp(stamp_ns),
            frame_id=MAP_FRAME,
            id=obs.id,
            lifetime=_LIFETIME,
            cylinders=[_disc(x, y, obs.radius_m, _OBSTACLE_COLOR) for x, y in centres],
            lines=[_line(path, _PATH_COLOR)] if len(path) >= 2 else [],
        )

    def _goal(self, vehicle: str, payload: bytes) -> list[SceneMessage]:
        msg = GoalMsg.model_validate_json(payload)
        goal = fm.SceneEntity(
            timestamp=_timestamp(msg.stamp_ns),
            frame_id=MAP_FRAME,
            id="goal",
            arrows=[
                fm.ArrowPrimitive(
                    pose=_pose(msg.x_m, msg.y_m, msg.theta_rad),
                    shaft_length=2.0,
                    shaft_diameter=0.2,
                    head_length=1.0,
                    head_diameter=0.6,
                    color=_GOAL_COLOR,
                )
            ],
        )
        update = _replace(msg.stamp_ns, [goal])
        return [SceneMessage(f"/{vehicle}/scene/goal", update, msg.stamp_ns)]
