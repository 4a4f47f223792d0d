"""The daemon's configuration: one frozen pydantic model tree, loaded from TOML.

Sources, later ones override earlier ones field by field (tables are merged deeply):

1. the defaults below, which run on a bench (virtual bus, Zenoh on loopback only);
2. the files named by the top-level ``include`` list of the config file (paths relative to it),
   e.g. the ``actuator.toml`` the identification tool writes (``[planner.actuator]``);
3. the config file itself;
4. environment variables ``AMDRIVE__<SECTION>__<FIELD>[__<KEY>...]`` (case-insensitive), whose
   value is read as a TOML value (``20``, ``true``, ``[1.0, 2.0]``, ``"text"``) or else taken as
   a plain string: ``AMDRIVE__CONTROL__COMMAND_RATE_HZ=20``.

The result is validated once; any bad value raises :class:`~drive.errors.ConfigError` whose
message names the field path and its source, e.g. ``control.command_rate_hz: must be > 0``.

The ``planner`` section is passed through as a table: the planner validates it
(``planner.PlannerConfig``), so this module never duplicates the planner's rules. Product
defaults differ from the planner's: ``planner.limits.accel_bound`` is ``"body"`` unless set
(:data:`PRODUCT_ACCEL_BOUND`; the paper's is ``"command"``), and ``planner.solver`` has the
deadline, edge margin and extra guesses of :data:`PRODUCT_SOLVER_DEFAULTS` (the library has no
deadline, no margin, one guess), ``planner.safety.following`` is on
(:data:`PRODUCT_SAFETY_DEFAULTS`; the paper's problem has no following distance), and the
terminal weights are along and across the goal's heading (:data:`PRODUCT_WEIGHTS_DEFAULTS`).
"""

from __future__ import annotations

import itertools
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from drive.errors import ConfigError
from drive.realtime import RealtimeConfig
from drive.steptest_config import StepTestConfig

ENV_PREFIX = "AMDRIVE__"
#: The largest config file read (the defaults dumped as TOML are about 3 kB).
MAX_CONFIG_BYTES = 1024 * 1024

_M = TypeVar("_M", bound=BaseModel)

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
Percent = Annotated[float, Field(ge=0.0, le=100.0, allow_inf_nan=False)]


class _Section(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class VehicleConfig(_Section):
    """Geometry and hard limits of the car."""

    id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = "bench"
    wheelbase_m: Annotated[float, Field(gt=0.5, le=10.0, allow_inf_nan=False)] = 2.7
    # steering-wheel angle / road-wheel angle
    steering_ratio: Annotated[float, Field(gt=1.0, le=50.0, allow_inf_nan=False)] = 15.0
    max_road_wheel_angle_rad: Annotated[float, Field(gt=0.0, le=1.2, allow_inf_nan=False)] = 0.55
    max_speed_mps: Annotated[float, Field(gt=0.0, le=70.0, allow_inf_nan=False)] = 25.0
    # K of the steady-state cornering relation delta = L kappa + K a_y (rad of road-wheel angle
    # per m/s^2 of lateral acceleration; > 0: the car understeers, as road cars do). The
    # lateral controller adds K a_y, so the car yaws at the planned rate, not about
    # 1 / (1 + K v^2 / L) of it (0: the kinematic bicycle)
    understeer_gradient_radpmps2: Annotated[float, Field(ge=-0.1, le=0.1, allow_inf_nan=False)] = (
        0.0
    )
    # the car's CAN contract: a mapping TOML (can_dbc.mapping.load_mapping) of amdrive's
    # quantities onto the car's DBC, which it names (bus.dbc, when set, overrides that);
    # relative to the config file that sets it; None: amdrive's own contract
    # (can_dbc/amdrive_vehicle.dbc)
    mapping: str | None = None


#: the python-can interfaces the daemon opens (drive/bus.py: reconnects, filters, echo rules)
BusInterface = Literal["socketcan", "virtual", "udp_multicast"]
#: the frame log's formats, by file extension (drive/framelog.py: python-can's writers that
#: survive a kill and rotate)
FrameLogFormat = Literal["blf", "asc", "log"]


class BusConfig(_Section):
    """Where the CAN frames go; read by the bus module (``can.Bus(**...)``)."""

    interface: BusInterface = "virtual"
    channel: Annotated[str, Field(min_length=1)] = "vcan0"
    bitrate: Annotated[int, Field(gt=0, le=8_000_000)] = 500_000
    udp_port: Annotated[int, Field(gt=0, lt=65536)] = 43113  # udp_multicast only
    # None: the DBC shipped with amdrive (can_dbc/amdrive_vehicle.dbc)
    dbc: str | None = None


class CalibrationMap(_Section):
    """Pedal position (%) over a regular (speed, acceleration) grid.

    For the throttle map ``accels_mps2`` are accelerations, for the brake map decelerations
    (positive numbers). ``pedal_pct[i][j]`` is the pedal at ``speeds_mps[i]``, ``accels_mps2[j]``.
    """

    speeds_mps: tuple[NonNegFloat, ...]
    accels_mps2: tuple[FiniteFloat, ...]
    pedal_pct: tuple[tuple[Percent, ...], ...]

    @model_validator(mode="after")
    def _check_grid(self) -> CalibrationMap:
        for name in ("speeds_mps", "accels_mps2"):
            axis = getattr(self, name)
            if len(axis) < 2:
                raise ValueError(f"{name} needs at least 2 points")
            if any(b <= a for a, b in itertools.pairwise(axis)):
                raise ValueError(f"{name} must be strictly increasing")
        if len(self.pedal_pct) != len(self.speeds_mps) or any(
            len(row) != len(self.accels_mps2) for row in self.pedal_pct
        ):
            raise ValueError(
                f"pedal_pct must be {len(self.speeds_mps)} rows of {len(self.accels_mps2)} values"
            )
        for row in self.pedal_pct:
            if any(b < a for a, b in itertools.pairwise(row)):
                raise ValueError("pedal_pct must not decrease with acceleration")
        return self


def _default_throttle_map() -> CalibrationMap:
    # A mid-size car on a level road: about 8 % pedal per m/s^2 plus drag compensation.
    speeds = (0.0, 5.0, 10.0, 20.0, 30.0)
    accels = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0)
    rows = tuple(
        tuple(min(100.0, 2.0 + 0.25 * v + 8.0 * a + 1.5 * a * v / 10.0) for a in accels)
        for v in speeds
    )
    return CalibrationMap(speeds_mps=speeds, accels_mps2=accels, pedal_pct=rows)


def _default_brake_map() -> CalibrationMap:
    # About 10 % pedal per m/s^2 of deceleration, a little less at low speed.
    speeds = (0.0, 5.0, 10.0, 20.0, 30.0)
    decels = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0)
    rows = tuple(
        tuple(min(100.0, 10.0 * d * (0.9 if v < 5.0 else 1.0)) for d in decels) for v in speeds
    )
    return CalibrationMap(speeds_mps=speeds, accels_mps2=decels, pedal_pct=rows)


class ControlConfig(_Section):
    """Loop rates and the longitudinal and lateral controllers."""

    plan_rate_hz: Annotated[float, Field(gt=0.0, le=100.0, allow_inf_nan=False)] = 10.0
    command_rate_hz: Annotated[float, Field(gt=0.0, le=1000.0, allow_inf_nan=False)] = 50.0
    # sample the plan this far ahead of now to cover the actuator's transport delay
    lookahead_s: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    # the yaw rate is sampled this much further ahead than the speed: the delay of the
    # steering and of the car's yaw response to it (openpilot's steerActuatorDelay); without
    # it the car yaws late, and a swerve planned to the road edge runs over it
    steer_lookahead_s: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.0
    throttle_map: CalibrationMap = Field(default_factory=_default_throttle_map)
    brake_map: CalibrationMap = Field(default_factory=_default_brake_map)
    # speed PI: accel demand = kp * (v_cmd - v) + ki * integral + feed-forward accel
    kp_per_s: NonNegFloat = 1.5
    ki_per_s2: NonNegFloat = 0.2
    integral_limit_mps2: NonNegFloat = 1.0
    # integrate only while |v_cmd - v| is within this band: during a speed change the error is
    # the actuator lag by design, integrating it would only overshoot
    integral_band_mps: PositiveFloat = 0.5
    # acceleration of the car with no pedal (drag, engine braking): the middle of the dead band
    coast_accel_mps2: Annotated[float, Field(ge=-3.0, le=0.0, allow_inf_nan=False)] = -0.3
    # no pedal while the demand is within +-dead_band/2 of the coast acceleration
    dead_band_mps2: Annotated[float, Field(ge=0.0, le=2.0, allow_inf_nan=False)] = 0.2
    # below this speed the curvature is computed at this speed (no division by ~0)
    low_speed_guard_mps: Annotated[float, Field(gt=0.0, le=5.0, allow_inf_nan=False)] = 1.0
    # commanded below standstill_cmd_mps and slower than standstill_speed_mps: hold the brake
    # at standstill_brake_pct (a plan starting from rest commands small speeds: keep it small)
    standstill_cmd_mps: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.05
    standstill_speed_mps: Annotated[float, Field(gt=0.0, le=2.0, allow_inf_nan=False)] = 0.2
    standstill_brake_pct: Percent = 20.0

    @model_validator(mode="after")
    def _check_rates(self) -> ControlConfig:
        if self.command_rate_hz < self.plan_rate_hz:
            raise ValueError("command_rate_hz must be >= plan_rate_hz")
        return self


def _default_timeouts() -> dict[str, float]:
    # 5 cycles of the 10 ms frames, 5 cycles of the 20 ms frames
    return {
        "wheel_speeds": 0.05,
        "imu": 0.05,
        "steering": 0.05,
        "driver_input": 0.1,
        "dbw_status": 0.1,
    }


class EstimatorConfig(_Section):
    """State estimation from the wheel speeds and the IMU."""

    # a wheel further than max(abs, rel * |median|) from the median of the four is rejected
    wheel_outlier_abs_mps: PositiveFloat = 0.5
    wheel_outlier_rel: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = 0.05
    # the gyro's yaw-rate bias at start (from the car's calibration), subtracted from the IMU
    yaw_rate_bias_radps: FiniteFloat = 0.0
    # learn the bias online at standstill (every wheel below bias_standstill_speed_mps for
    # bias_standstill_min_s): the reading is then bias plus noise, averaged with this time
    # constant; a reading beyond bias_max_radps is not a bias but motion or a broken sensor
    bias_learning: bool = True
    bias_standstill_speed_mps: PositiveFloat = 0.02
    bias_standstill_min_s: NonNegFloat = 1.0
    bias_time_constant_s: PositiveFloat = 5.0
    bias_max_radps: Annotated[float, Field(gt=0.0, le=0.2, allow_inf_nan=False)] = 0.035
    # an external pose older than this is not used (dead reckoning continues from it)
    external_pose_max_age_s: PositiveFloat = 0.5


class AebConfig(_Section):
    """Autonomous emergency braking in the safety gate (:mod:`drive.aeb`), independent of the
    planner: every command tick the ego's predicted paths (the plan being followed; in the
    gate's fallback the arc of constant speed and yaw rate too) are checked against the
    validated obstacle inputs under the hypothesis "brake at ``decel_mps2`` after
    ``response_time_s``"; when even that would touch an obstacle ahead (within the margins),
    the gate brakes at ``safety.max_brake_pct`` (which the brake map must say gives at least
    ``decel_mps2``) until standstill, or until the check has been clear for
    ``release_clear_s``."""

    enabled: bool = True
    # the deceleration the check assumes; the brake map must reach it below max_brake_pct
    decel_mps2: Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False)] = 6.0
    # ego keeps its speed this long before the braking bites (gate ramp, brake dead time, lag)
    response_time_s: Annotated[float, Field(ge=0.0, le=2.0, allow_inf_nan=False)] = 0.4
    # the ego stops at least this far short of an obstacle (checked that far along its path)
    longitudinal_margin_m: Annotated[float, Field(ge=0.0, le=20.0, allow_inf_nan=False)] = 2.0
    # circle-surface gap below which ego and obstacle count as touching. 0: the circles of the
    # planner's footprint themselves (they already overestimate the car's width); more makes
    # every pass the planner plans at its own constraint an emergency
    lateral_margin_m: Annotated[float, Field(ge=0.0, le=5.0, allow_inf_nan=False)] = 0.0
    # an obstacle moving our way is assumed to brake this hard from now (0: as predicted)
    obstacle_decel_mps2: Annotated[float, Field(ge=0.0, le=12.0, allow_inf_nan=False)] = 6.0
    # how far ahead in time the check looks, and its time step
    horizon_s: Annotated[float, Field(gt=0.0, le=20.0, allow_inf_nan=False)] = 6.0
    time_step_s: Annotated[float, Field(gt=0.0, le=0.5, allow_inf_nan=False)] = 0.05
    # no check below this speed (the car is at or near standstill)
    min_speed_mps: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 1.0
    # braking ends when the check has been clear this long (the obstacle left the path)
    release_clear_s: Annotated[float, Field(ge=0.0, le=10.0, allow_inf_nan=False)] = 1.0

    @model_validator(mode="after")
    def _check(self) -> AebConfig:
        if self.time_step_s > self.horizon_s:
            raise ValueError("time_step_s must be <= horizon_s")
        return self


class SafetyConfig(_Section):
    """The safety gate: watchdogs, override thresholds, command limits, fallback and stop."""

    # every required input and the age after which it is stale
    input_timeouts_s: dict[str, PositiveFloat] = Field(default_factory=_default_timeouts)
    # obstacles (input/obstacles), once received, older than this latch input_stale:obstacles:
    # the controlled stop — a plan made from what is no longer seen is not followed for the whole
    # fallback horizon (None: perception loss is only a planner failure). 1 s, not the inputs'
    # 0.5 s: a Zenoh peer that reconnects (measured ~0.5 s) must not stop the car
    perception_timeout_s: PositiveFloat | None = 1.0
    # a plan older than this (or a failed solve) starts the fallback on the previous plan
    plan_timeout_s: PositiveFloat = 0.25
    fallback_horizon_s: PositiveFloat = 1.0
    # controlled stop: brake ramp to this deceleration, steering held
    stop_decel_mps2: Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False)] = 3.0
    stop_brake_rate_pct_per_s: PositiveFloat = 50.0
    standstill_speed_mps: PositiveFloat = 0.1
    standstill_hold_s: NonNegFloat = 0.5
    # a latched fault clears after its cause has been absent this long (and never while engaged)
    fault_clear_s: NonNegFloat = 1.0
    # driver override thresholds
    steer_torque_override_nm: PositiveFloat = 2.5
    accel_pedal_override_pct: Percent = 5.0
    brake_pedal_override_pct: Percent = 5.0
    # the DBW kit must report enabled this soon after we engage
    dbw_enable_timeout_s: PositiveFloat = 0.5
    # command limits
    max_throttle_pct: Percent = 60.0
    max_brake_pct: Percent = 80.0
    throttle_rate_pct_per_s: PositiveFloat = 100.0
    brake_rate_pct_per_s: PositiveFloat = 200.0
    max_accel_mps2: Annotated[float, Field(gt=0.0, le=10.0, allow_inf_nan=False)] = 4.0
    min_accel_mps2: Annotated[float, Field(lt=0.0, ge=-12.0, allow_inf_nan=False)] = -6.0
    max_jerk_mps3: PositiveFloat = 10.0
    max_steer_wheel_angle_rad: Annotated[float, Field(gt=0.0, le=20.0, allow_inf_nan=False)] = 8.0
    max_lat_accel_mps2: Annotated[float, Field(gt=0.0, le=15.0, allow_inf_nan=False)] = 3.0
    # steering-wheel rate limit, interpolated over speed
    steer_rate_speeds_mps: tuple[NonNegFloat, ...] = (0.0, 5.0, 15.0, 30.0)
    steer_rate_limits_radps: tuple[PositiveFloat, ...] = (6.0, 4.0, 2.0, 1.0)
    aeb: AebConfig = Field(default_factory=AebConfig)

    @model_validator(mode="after")
    def _check(self) -> SafetyConfig:
        if len(self.steer_rate_speeds_mps) != len(self.steer_rate_limits_radps):
            raise ValueError("steer_rate_speeds_mps and steer_rate_limits_radps differ in length")
        if not self.steer_rate_speeds_mps:
            raise ValueError("steer_rate_speeds_mps must not be empty")
        speeds = self.steer_rate_speeds_mps
        if any(b <= a for a, b in itertools.pairwise(speeds)):
            raise ValueError("steer_rate_speeds_mps must be strictly increasing")
        return self


class ZenohConfig(_Section):
    """The Zenoh session. Defaults: peer on loopback only, no multicast scouting."""

    enabled: bool = True
    mode: Literal["peer", "client"] = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    # a full Zenoh JSON5 config (TLS, ACL); its settings are applied first, then the fields above
    config_file: str | None = None
    # None: vehicle.id
    vehicle_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] | None = None
    publish_queue: Annotated[int, Field(gt=0, le=100_000)] = 256
    # inputs (goal, obstacles, pose) older than this are rejected
    input_max_age_s: PositiveFloat = 0.5
    # use a pose received over Zenoh instead of dead reckoning
    external_pose: bool = False

    @field_validator("listen", "connect")
    @classmethod
    def _check_endpoints(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        for endpoint in value:
            if not re.fullmatch(r"(tcp|udp|tls|quic|unixsock-stream)/.+", endpoint):
                raise ValueError(f"{endpoint!r} is not a Zenoh endpoint like tcp/127.0.0.1:7447")
        return value


class LoggingConfig(_Section):
    """Process log level and the CAN frame log (written by ``drive/framelog.py``)."""

    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    frame_log_path: str | None = None  # None: no frame log
    # validated with its default too: a path of another extension needs the format said
    frame_log_format: Annotated[FrameLogFormat, Field(validate_default=True)] = "blf"
    rotation_max_bytes: Annotated[int, Field(gt=0)] = 64 * 1024 * 1024
    rotation_keep: Annotated[int, Field(ge=1, le=10_000)] = 20  # rotated files kept
    # text logs are pushed to the OS at least this often: what a SIGKILL can lose at most
    frame_log_flush_s: Annotated[float, Field(gt=0.0, le=60.0)] = 1.0

    @field_validator("frame_log_format", mode="after")
    @classmethod
    def _format_is_the_extension(cls, fmt: str, info: ValidationInfo) -> str:
        # python-can writes the format of the file's extension: never silently another
        path = info.data.get("frame_log_path")
        if path is not None and Path(path).suffix.lower().lstrip(".") != fmt:
            raise ValueError(
                f"{fmt!r} does not match frame_log_path {path!r} (the extension sets the format)"
            )
        return fmt


#: ``planner.limits.accel_bound`` when the config does not set it (the paper's is ``"command"``)
PRODUCT_ACCEL_BOUND = "body"
#: ``planner.solver.deadline_s`` when the config does not set it: a plan 60 ms after its
#: request at the 10 Hz plan rate, leaving the rest of the period to the transport
PRODUCT_DEADLINE_S = 0.06
#: ``planner.solver`` keys the car sets unless the config does (the library's are the
#: paper's and deterministic): the deadline; back-offs from vehicles and road edges for the
#: car's tracking error about its plan; the lane-change guesses beside the shifted plan
#: (twice a second at 10 Hz), so that a slower car ahead is passed where the road is free
#: rather than followed for ever.
#:
#: The back-offs cover the tracking error measured by ``amdrive bench scenarios`` (its
#: ``tracking_*`` columns: the ground truth 0.2 s after each plan's stamp, when the next plan
#: starts from the car, against that plan; 10 randomized seeds of each scenario, first-order
#: model, fixed latency 0.1 s): along the plan at most 0.19 m (sudden braking; the speed loop
#: lags a hard braking), across it at most 0.08 m (a swerve in the overtake). Half a second
#: after the stamp the errors reach 0.87 m and 0.43 m, but every plan starts again from the
#: car. The collision back-off is 0.2 m, the edge margin 0.3 m (the edge rows' back-off
#: included: 0.2 + 0.3 m inside the road, as the circles' radius already makes the car's
#: corners). The errors do not grow with the curvature on the bench's curve (0.02 m across)
#: and are largest in the hardest braking and swerves, so one value per back-off is kept.
PRODUCT_SOLVER_DEFAULTS: dict[str, Any] = {
    "deadline_s": PRODUCT_DEADLINE_S,
    "collision_backoff_m": 0.2,
    "edge_margin_m": 0.3,
    "extra_guesses": ["left", "right"],
    "extra_guesses_every": 5,
}
#: ``planner.limits`` keys the car sets unless the config does: the body acceleration bound,
#: and the heading within 0.35 rad (20°) of the road's direction (its nearest edge's), so
#: that a swerve round a stopped car at walking speed does not turn the car across the road
#: towards its far edge (README: the measured effect). A lane change turns the car less than
#: 0.1 rad, the occluded overtake's swerve less than 0.3 rad; pi/2 sets no bound.
PRODUCT_LIMITS_DEFAULTS: dict[str, Any] = {
    "accel_bound": PRODUCT_ACCEL_BOUND,
    "heading_deviation_max_rad": 0.35,
}
#: ``planner.safety`` keys the car sets unless the config does: the following distance in
#: every plan (the paper's problem, the library's default, has none), and the gap it keeps
#: at a standstill behind a car: the AEB's ``longitudinal_margin_m`` (2 m) and 0.5 m more for
#: the along-track error at the stop (at most 0.19 m 0.2 s after a plan, see the back-offs
#: above). At or inside the AEB's margin, a plan that follows a car to a stop, or creeps on
#: behind a stopped one, has the AEB brake for it (the bench's full-length sudden braking,
#: README). The margin is in the distance a car behind keeps when the plan merges in front of
#: it too, so a merge needs that 1.5 m more room than the library's 1 m margin gives.
PRODUCT_SAFETY_DEFAULTS: dict[str, Any] = {"following": True, "distance_margin_m": 2.5}
#: ``planner.weights`` keys the car sets unless the config does: the terminal position's
#: weights along and across the goal's heading, so that a config with unequal weights means
#: the same on a road that runs north as on one that runs east (the paper's are the map's x
#: and y; with its equal weights the two are the same cost)
PRODUCT_WEIGHTS_DEFAULTS: dict[str, Any] = {"terminal_frame": "goal"}


class DriveConfig(_Section):
    """The whole daemon configuration."""

    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    # validated by planner.PlannerConfig; [planner.actuator] is what sysid writes
    # (validate_default: the product's planner defaults below apply to the default table too)
    planner: dict[str, Any] = Field(default_factory=dict, validate_default=True)
    control: ControlConfig = Field(default_factory=ControlConfig)
    estimator: EstimatorConfig = Field(default_factory=EstimatorConfig)
    safety: SafetyConfig = Field(default_factory=SafetyConfig)
    zenoh: ZenohConfig = Field(default_factory=ZenohConfig)
    logging: LoggingConfig = Field(default_factory=LoggingConfig)
    # the control loop at SCHED_FIFO, pinned (opt-in; drive/realtime.py)
    realtime: RealtimeConfig = Field(default_factory=RealtimeConfig)
    # the velocity steps of ``amdrive steptest`` (drive/steptest_config.py); ignored by run
    steptest: StepTestConfig | None = None

    @field_validator("planner", mode="after")
    @classmethod
    def _product_planner_defaults(cls, section: dict[str, Any]) -> dict[str, Any]:
        # Where the car's planner differs from the paper's defaults (planner.PlannerConfig).
        # The paper bounds the command step (v_c,i - v_{i-1}); with the first-order model that
        # caps the planned body deceleration at (1 - exp(-dt/tau)) |a_min|, 0.6 of 6 m/s^2 at
        # tau 0.93 s, so the plan cannot brake for a slower car or a bend although the car
        # can. On the car the limits bound the body speed step (v_i - v_{i-1}) unless the
        # config says otherwise (README status: the measured effect).
        limits = section.get("limits", {})
        if isinstance(limits, Mapping):
            section = {**section, "limits": {**PRODUCT_LIMITS_DEFAULTS, **limits}}
        # On the car a tick never holds the plan for longer than the deadline; the planner
        # library has none, so that its answers do not depend on the machine.
        solver = section.get("solver", {})
        if isinstance(solver, Mapping):
            section = {**section, "solver": {**PRODUCT_SOLVER_DEFAULTS, **solver}}
        # On the car every plan keeps a safe following distance (RSS's longitudinal rule).
        safety = section.get("safety", {})
        if isinstance(safety, Mapping):
            section = {**section, "safety": {**PRODUCT_SAFETY_DEFAULTS, **safety}}
        weights = section.get("weights", {})
        if isinstance(weights, Mapping):
            section = {**section, "weights": {**PRODUCT_WEIGHTS_DEFAULTS, **weights}}
        return section  # anything else is planner.PlannerConfig's to reject

    @model_validator(mode="after")
    def _check_stop_gap(self) -> DriveConfig:
        # a plan that stops inside the margin the AEB keeps is an emergency brake at every
        # stop behind a car: the AEB is the last resort, not the way the car stops
        aeb, safety = self.safety.aeb, self.planner.get("safety", {})
        if aeb.enabled and isinstance(safety, Mapping) and safety.get("following"):
            margin = safety.get("distance_margin_m")
            if isinstance(margin, int | float) and margin <= aeb.longitudinal_margin_m:
                raise ValueError(
                    f"planner.safety.distance_margin_m ({margin:g} m) is not beyond "
                    f"safety.aeb.longitudinal_margin_m ({aeb.longitudinal_margin_m:g} m): "
                    "every plan that follows a car to a stop would end in an emergency brake"
                )
        return self

    @model_validator(mode="after")
    def _check_aeb_brake(self) -> DriveConfig:
        # the AEB check assumes aeb.decel_mps2 while the gate brakes at max_brake_pct: the
        # brake map must say that pedal is enough at every speed
        aeb, brake_map = self.safety.aeb, self.control.brake_map
        if aeb.enabled:
            decels = brake_map.accels_mps2
            if aeb.decel_mps2 > decels[-1]:
                raise ValueError(
                    f"safety.aeb.decel_mps2 ({aeb.decel_mps2:g} m/s^2) is beyond "
                    f"control.brake_map (up to {decels[-1]:g} m/s^2)"
                )
            for speed, row in zip(brake_map.speeds_mps, brake_map.pedal_pct, strict=True):
                pedal = float(np.interp(aeb.decel_mps2, decels, row))
                if pedal > self.safety.max_brake_pct:
                    raise ValueError(
                        f"safety.aeb.decel_mps2 ({aeb.decel_mps2:g} m/s^2) needs {pedal:.0f} % "
                        f"brake at {speed:g} m/s by control.brake_map, above "
                        f"safety.max_brake_pct ({self.safety.max_brake_pct:g} %), the pedal "
                        "emergency braking presses"
                    )
        return self

    @property
    def vehicle_id(self) -> str:
        """The vehicle id of the Zenoh key space ``amdrive/<vehicle_id>/...``."""
        return self.zenoh.vehicle_id or self.vehicle.id


def load_config(
    path: str | os.PathLike[str] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> DriveConfig:
    """Load and validate the daemon configuration.

    Parameters
    ----------
    path
        The TOML config file; ``None`` for the defaults only.
    env
        Environment for ``AMDRIVE__...`` overrides; ``None`` reads ``os.environ``, pass ``{}``
        for none.

    Raises
    ------
    ConfigError
        A file is missing or not TOML, an override names no field, or a value is invalid; the
        message names the field path and where the value came from.
    """
    # start from the defaults so that tables (e.g. safety.input_timeouts_s) merge key by key
    try:
        return _load(path, env)
    except RecursionError as e:  # [a.a.a. ... a] a thousand tables deep
        raise ConfigError(f"{path}: tables nested too deeply") from e


def _load(path: str | os.PathLike[str] | None, env: Mapping[str, str] | None) -> DriveConfig:
    data: dict[str, Any] = DriveConfig().model_dump(mode="python")
    source = "defaults"
    if path is not None:
        file_path = Path(path)
        main = _read_toml(file_path)
        includes = main.pop("include", [])
        if not isinstance(includes, list) or not all(isinstance(i, str) for i in includes):
            raise ConfigError(f"{file_path}: include: must be a list of file names")
        for include in includes:
            inc_path = Path(include)
            if not inc_path.is_absolute():
                inc_path = file_path.parent / inc_path
            included = _read_toml(inc_path)
            if "include" in included:
                # one level only: no include cycles, and every source is named in the main file
                raise ConfigError(f"{inc_path}: include: an included file cannot include others")
            _merge(data, _relative_to(included, inc_path))
        _merge(data, _relative_to(main, file_path))
        source = str(file_path)
    env_map = os.environ if env is None else env
    overrides = _env_overrides(env_map)
    if overrides:
        _merge(data, overrides)
        source += " + AMDRIVE__ environment"
    return validate_config(data, source=source)


def _relative_to(table: dict[str, Any], file_path: Path) -> dict[str, Any]:
    """``table`` with its ``vehicle.mapping`` resolved against ``file_path``'s folder (as an
    ``include`` is: a car's files sit beside its config, wherever the daemon is started)."""
    vehicle = table.get("vehicle")
    if isinstance(vehicle, dict) and isinstance(vehicle.get("mapping"), str):
        mapping = Path(vehicle["mapping"])
        if not mapping.is_absolute():
            table = {**table, "vehicle": {**vehicle, "mapping": str(file_path.parent / mapping)}}
    return table


def validate_config(data: Mapping[str, Any], *, source: str = "config") -> DriveConfig:
    """Validate a config table; raise :class:`ConfigError` naming the first bad fields."""
    try:
        return DriveConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"{source}: " + "; ".join(format_validation_errors(e))) from e


def validate_section(model: type[_M], data: Any, *, path: str, source: str = "config") -> _M:
    """Validate a pass-through section (e.g. ``planner`` with ``planner.PlannerConfig``).

    Errors name the field under ``path``: ``planner.horizon_steps: must be > 0 (got 0)``.
    """
    try:
        return model.model_validate(data)
    except ValidationError as e:
        problems = format_validation_errors(e, prefix=path)
        raise ConfigError(f"{source}: " + "; ".join(problems)) from e


def format_validation_errors(error: ValidationError, prefix: str = "") -> list[str]:
    """Each error of ``error`` as ``field.path: problem`` (``prefix`` before the path)."""
    lines = []
    for item in error.errors():
        parts = [str(p) for p in item["loc"] if not str(p).startswith("function-")]
        loc = ".".join([prefix, *parts] if prefix else parts)
        msg = _short_message(item)
        lines.append(f"{loc}: {msg}" if loc else msg)
    return lines


def _short_message(item: Any) -> str:
    ctx = item.get("ctx") or {}
    kind = item["type"]
    bounds = {
        "greater_than": ">",
        "greater_than_equal": ">=",
        "less_than": "<",
        "less_than_equal": "<=",
    }
    if kind in bounds:
        limit = next(iter(ctx.values()))
        return f"must be {bounds[kind]} {limit} (got {item.get('input')!r})"
    if kind == "extra_forbidden":
        return "unknown field"
    if kind == "finite_number":
        return "must be a finite number"
    msg = str(item["msg"])
    return msg.removeprefix("Value error, ")


def read_config_text(path: Path) -> str:
    """The text of a config file, read to at most :data:`MAX_CONFIG_BYTES` (``/dev/zero`` or a
    runaway file must not fill the memory).

    Raises
    ------
    ConfigError
        The file is larger.
    OSError, UnicodeDecodeError
        It cannot be read, or is not UTF-8.
    """
    with path.open("rb") as f:
        data = f.read(MAX_CONFIG_BYTES + 1)
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes: not a config file")
    return data.decode("utf-8")


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(read_config_text(path))
    except ConfigError:
        raise
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: no such config file") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: not UTF-8 ({e.reason}, byte {e.start})") from e
    except RecursionError as e:
        raise ConfigError(f"{path}: not valid TOML: arrays or tables nested too deeply") from e
    except ValueError as e:  # an integer of more than 4300 digits (sys.int_max_str_digits)
        raise ConfigError(f"{path}: not valid TOML: {str(e)[:80]}") from e
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror}") from e


def _merge(into: dict[str, Any], other: Mapping[str, Any]) -> None:
    for key, value in other.items():
        if isinstance(value, Mapping) and isinstance(into.get(key), dict):
            _merge(into[key], value)
        elif isinstance(value, Mapping):
            into[key] = {}
            _merge(into[key], value)
        else:
            into[key] = value


def _env_overrides(env: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    seen: dict[str, str] = {}
    for name in sorted(env):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        if name.upper() in seen:
            # names are case-insensitive: which of the two values wins would be a guess
            raise ConfigError(f"{name}: also given as {seen[name.upper()]} (names ignore case)")
        seen[name.upper()] = name
        parts = [p.lower() for p in name[len(ENV_PREFIX) :].split("__")]
        if not parts or any(not p for p in parts):
            raise ConfigError(f"{name}: malformed override name (AMDRIVE__SECTION__FIELD)")
        node = out
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{name}: {part} is both a value and a table")
            node = child
        node[parts[-1]] = _parse_env_value(env[name])
    return out


def _parse_env_value(text: str) -> Any:
    # a TOML value (number, bool, array, quoted string) or else the text itself
    try:
        doc = tomllib.loads(f"v = {text}")
    except (tomllib.TOMLDecodeError, RecursionError, ValueError):
        return text
    # "1\n[x]\nv = 2" parses, but is not one value: the whole text is the string then
    return doc["v"] if list(doc) == ["v"] else text
