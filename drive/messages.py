"""The Zenoh messages of amdrive: JSON payloads defined as pydantic models.

Key space ``amdrive/<vehicle_id>/<topic>``. Outputs (published by the daemon):

=====================  ====================  ===========================================
topic                  model                 what
=====================  ====================  ===========================================
``state``              :class:`StateMsg`     the state estimate, with the age of each part
``plan``               :class:`PlanMsg`      the plan being followed
``solver``             :class:`SolverMsg`    solver statistics of the last solve
``safety/state``       :class:`SafetyStateMsg`  gate state, latched faults, commands sent
``safety/event``       :class:`SafetyEventMsg`  one transition, fault or refusal
``can/stats``          :class:`CanStatsMsg`  per-message reception and transmission counts
``telemetry/stats``    :class:`TelemetryStatsMsg`  the publisher's own queue and drops
``inputs/stats``       :class:`InputStatsMsg`  accepted and rejected input messages
=====================  ====================  ===========================================

Inputs (subscribed by the daemon, from a perception stack / route planner / the simulator):
``input/goal`` (:class:`GoalMsg`), ``input/obstacles`` (:class:`ObstaclesMsg`),
``input/pose`` (:class:`PoseMsg`).

Every message carries ``stamp_ns``: wall-clock time (``time.time_ns()``, UTC) of the data —
wall time because it crosses machines; the daemon's control uses its monotonic clock inside.
Non-finite numbers are sent as ``null`` (JSON has no NaN). The JSON schemas of all models
are committed under ``deploy/schemas/`` (``write_schemas``; a test keeps them up to date).
"""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

KEY_ROOT = "amdrive"

# input ranges: a local map frame, positions within 100 km of its origin
_MAX_COORD_M = 100_000.0
Coord = Annotated[float, Field(ge=-_MAX_COORD_M, le=_MAX_COORD_M, allow_inf_nan=False)]
Angle = Annotated[float, Field(ge=-4.0 * math.pi, le=4.0 * math.pi, allow_inf_nan=False)]
Stamp = Annotated[int, Field(ge=0, description="wall-clock time of the data, ns since 1970 UTC")]


class _Msg(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    stamp_ns: Stamp


def finite_or_none(value: float) -> float | None:
    """A float for JSON: non-finite values become ``None`` (``null``)."""
    return value if math.isfinite(value) else None


# ---------------------------------------------------------------------------- outputs
class StateMsg(_Msg):
    """The state estimate; ``*_age_s`` are the ages of its sources when published."""

    x_m: float | None
    y_m: float | None
    theta_rad: float | None
    pose_source: str
    pose_age_s: float | None
    speed_mps: float | None
    speed_age_s: float | None
    yaw_rate_radps: float | None
    yaw_rate_age_s: float | None
    yaw_rate_bias_radps: float | None  # the gyro bias taken off (learned at standstill)
    accel_lon_mps2: float | None
    steer_wheel_angle_rad: float | None
    steer_age_s: float | None


class PlanMsg(_Msg):
    """The plan being followed (arrays of the planner's ``Plan``)."""

    plan_stamp_ns: Stamp
    status: str
    t_s: list[float]
    x_m: list[float]
    y_m: list[float]
    theta_rad: list[float]
    v_mps: list[float]
    v_cmd_mps: list[float]


class SolverMsg(_Msg):
    """Statistics of the last solve."""

    status: str
    ok: bool
    iterations_angular: int
    iterations_velocity: int
    solve_time_s: float
    max_violation_m: float | None
    cost_terms: dict[str, float | None]
    overruns: int = Field(description="solves that took longer than the plan period")
    failures: int = Field(description="solves that raised or returned not ok")
    start: Literal["warm", "cold", "braking_retry"] = Field(
        "cold",
        description="what the solve started from: the previous plan shifted, the cold guess, "
        "or the braking guess after the cold guess failed (solve_time_s is then both solves; "
        "if not ok, both failed)",
    )


class SafetyCommandsMsg(BaseModel):
    """The commands sent this tick (the command quantities of the CAN mapping)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    throttle_pct: float
    throttle_enable: bool
    brake_pct: float
    brake_enable: bool
    steer_wheel_angle_cmd_rad: float
    steer_wheel_rate_limit_radps: float
    steer_enable: bool
    enable_request: bool
    system_state: str
    speed_setpoint_mps: float
    accel_setpoint_mps2: float
    yaw_rate_setpoint_radps: float


class SafetyStateMsg(_Msg):
    """The gate: state, latched faults, counters and the last commands."""

    state: str
    faults: list[str]
    #: whether an ENGAGE press now would engage (disengaged, no fault, a fresh plan, no
    #: override): what a safety driver waits for before pressing
    ready: bool = False
    #: why a press now would be refused (the refusal's reasons, or the active state); "" if ready
    not_ready: str = ""
    #: whether a press would engage once the driver lets go of the pedals and the wheel: what a
    #: safety driver who is driving waits for before handing over
    ready_once_released: bool = False
    counters: dict[str, int]
    faults_by_name: dict[str, int]
    commands: SafetyCommandsMsg


class SafetyEventMsg(_Msg):
    """One safety event: ``transition``, ``fault``, ``fault_cleared`` or ``engage_refused``."""

    kind: str
    state_from: str
    state_to: str
    reason: str
    detail: str


class CanMessageStatsMsg(BaseModel):
    """Reception statistics of one CAN message."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    received: int
    bad_checksum: int
    bad_counter: int
    timeouts: int
    age_s: float | None


class CanStatsMsg(_Msg):
    """CAN reception per message, transmission and bus errors."""

    rx: dict[str, CanMessageStatsMsg]
    tx_frames: int
    tx_errors: int
    bus_errors: int
    foreign_command_frames: int = Field(
        0, description="frames of amdrive's own transmit IDs sent by another node"
    )


class TelemetryStatsMsg(_Msg):
    """The telemetry publisher's own counters."""

    queued: int
    published: int
    dropped: int = Field(description="messages dropped (oldest first) because the queue was full")
    errors: int


class InputStatsMsg(_Msg):
    """Input messages accepted and rejected, per topic and reason."""

    accepted: dict[str, int]
    rejected: dict[str, dict[str, int]]


# ---------------------------------------------------------------------------- inputs
class GoalMsg(_Msg):
    """The goal pose of the planner (map frame)."""

    x_m: Coord
    y_m: Coord
    theta_rad: Angle


class PredictedPoint(BaseModel):
    """An obstacle's predicted reference point at ``t_s`` after the message stamp."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    t_s: Annotated[float, Field(ge=0.0, le=60.0, allow_inf_nan=False)]
    x_m: Coord
    y_m: Coord
    theta_rad: Angle = 0.0


class Obstacle(BaseModel):
    """Circles of one radius along the heading of a predicted reference point.

    The shape of ``planner.Obstacle``: circle ``k`` is centred ``circle_offsets_m[k]`` along
    the heading from the reference point; the daemon resamples the trajectory onto the plan's
    time grid (a road edge is a row of static circles).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: Annotated[str, Field(min_length=1, max_length=64)]
    radius_m: Annotated[float, Field(gt=0.0, le=50.0, allow_inf_nan=False)]
    circle_offsets_m: Annotated[
        list[Annotated[float, Field(ge=-50.0, le=50.0, allow_inf_nan=False)]],
        Field(min_length=1, max_length=16),
    ] = [0.0]  # pydantic copies mutable defaults
    trajectory: Annotated[list[PredictedPoint], Field(min_length=1, max_length=200)]
    #: set for a road edge: on which side of the row (along its heading) the road is. The
    #: planner then keeps the ego on that side of the edge the row stands for (the circles
    #: moved by their radius to the road), as a half-plane rather than circles; the AEB
    #: checks the circles as they are.
    road_side: Literal["left", "right"] | None = None

    @model_validator(mode="after")
    def _increasing(self) -> Obstacle:
        times = [p.t_s for p in self.trajectory]
        if any(b <= a for a, b in itertools.pairwise(times)):
            raise ValueError("trajectory t_s must increase")
        return self


class ObstaclesMsg(_Msg):
    """Every obstacle currently known (replaces the previous message)."""

    obstacles: Annotated[list[Obstacle], Field(max_length=128)]


class PoseMsg(_Msg):
    """An external pose (GNSS / localization), map frame."""

    x_m: Coord
    y_m: Coord
    theta_rad: Angle


class CanFrameMsg(_Msg):
    """A CAN frame as ``amdrive telemetry record --can`` records it beside the telemetry (the
    bus's own stamp, ns since 1970; not a Zenoh topic)."""

    id: int = Field(ge=0, lt=2**29, description="arbitration ID")
    extended: bool
    dlc: int = Field(ge=0, le=64)
    data: str = Field(description="payload bytes, hex")
    error_frame: bool = False


OUTPUT_TOPICS: dict[str, type[BaseModel]] = {
    "state": StateMsg,
    "plan": PlanMsg,
    "solver": SolverMsg,
    "safety/state": SafetyStateMsg,
    "safety/event": SafetyEventMsg,
    "can/stats": CanStatsMsg,
    "telemetry/stats": TelemetryStatsMsg,
    "inputs/stats": InputStatsMsg,
}

INPUT_TOPICS: dict[str, type[BaseModel]] = {
    "input/goal": GoalMsg,
    "input/obstacles": ObstaclesMsg,
    "input/pose": PoseMsg,
}

ALL_TOPICS: dict[str, type[BaseModel]] = {**OUTPUT_TOPICS, **INPUT_TOPICS}


def key(vehicle_id: str, topic: str) -> str:
    """The Zenoh key of a topic: ``amdrive/<vehicle_id>/<topic>``."""
    return f"{KEY_ROOT}/{vehicle_id}/{topic}"


def topic_of(key_expr: str) -> str | None:
    """The topic of a concrete key ``amdrive/<vehicle_id>/<topic>`` (None if not ours)."""
    parts = key_expr.split("/", 2)
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        return None
    return parts[2] if parts[2] in ALL_TOPICS else None


def schema_name(topic: str) -> str:
    """The schema's name: the model's class name prefixed ``amdrive.``."""
    return f"amdrive.{ALL_TOPICS[topic].__name__}"


def json_schema(topic: str) -> dict[str, object]:
    """The JSON schema of a topic's model (with a ``title`` naming the model)."""
    schema = ALL_TOPICS[topic].model_json_schema(mode="serialization")
    schema["$id"] = f"https://amdrive.invalid/schemas/{topic.replace('/', '.')}.json"
    return schema


def schema_files() -> dict[str, str]:
    """``{file name: text}`` of every schema, as committed under ``deploy/schemas/``."""
    return {
        f"{topic.replace('/', '.')}.json": json.dumps(json_schema(topic), indent=2, sort_keys=True)
        + "\n"
        for topic in ALL_TOPICS
    }


def write_schemas(folder: Path) -> list[Path]:
    """Write every schema into ``folder`` (each atomically); return the files written."""
    from sysid.files import write_atomic

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in schema_files().items():
        path = folder / name
        write_atomic(path, text)
        written.append(path)
    return written
