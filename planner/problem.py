"""The optimal-control problem: configuration, ego state, goal and obstacles (pydantic).

:class:`PlannerConfig` is the ``[planner]`` section of the daemon's config (frozen, validated
once); its ``actuator`` section is the one ``sysid`` writes as ``actuator.toml``::

    [planner.actuator]
    model = "first-order"      # "linear" | "first-order" | "tau-v"
    tau_s = 0.45

Per tick the planner gets an :class:`EgoState`, a :class:`Goal` and a tuple of
:class:`Obstacle` (circles with a predicted trajectory over the horizon; see
:func:`constant_velocity_obstacle`), :class:`StaticCircles` and :class:`RoadEdge` (a polyline
the ego stays on one side of). Every model is frozen and a
bad value raises a ``ValidationError`` (a ``ValueError``) naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    FiniteFloat,
    PlainSerializer,
    model_validator,
)

from planner.models import (
    ActuatorModel,
    FirstOrderActuator,
    LinearActuator,
    TauOfSpeedActuator,
    actuator_class,
)

FloatArray = NDArray[np.float64]


def _as_finite_1d(value: object) -> FloatArray:
    arr = np.array(value, dtype=float)
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim != 1:
        raise ValueError(f"must be one-dimensional, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("must be finite (no NaN or inf)")
    arr.setflags(write=False)
    return arr


Vector = Annotated[
    FloatArray,
    BeforeValidator(_as_finite_1d),
    PlainSerializer(lambda a: [float(v) for v in a], return_type=list),
]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", arbitrary_types_allowed=True)


class ActuatorConfig(_Frozen):
    """``[planner.actuator]``: which actuator model the planner assumes."""

    model: Literal["linear", "first-order", "tau-v"] = "first-order"
    tau_s: float = Field(0.45, gt=0.0, allow_inf_nan=False)
    speed_centres_mps: tuple[FiniteFloat, ...] = ()
    tau_weights_s: tuple[FiniteFloat, ...] = ()
    rbf_width_mps: float = Field(2.0, gt=0.0, allow_inf_nan=False)
    tau_offset_s: FiniteFloat = 0.0

    @model_validator(mode="after")
    def _check_tau_v(self) -> ActuatorConfig:
        if self.model == "tau-v" and (
            not self.speed_centres_mps or len(self.speed_centres_mps) != len(self.tau_weights_s)
        ):
            raise ValueError(
                "tau_weights_s: the tau-v model needs one weight per speed centre "
                f"({len(self.tau_weights_s)} weights, {len(self.speed_centres_mps)} centres)"
            )
        return self

    def build(self) -> ActuatorModel:
        """Instantiate the configured model through the registry."""
        cls = actuator_class(self.model)
        if cls is LinearActuator:
            return LinearActuator()
        if cls is FirstOrderActuator:
            return FirstOrderActuator(tau_s=self.tau_s)
        if cls is TauOfSpeedActuator:
            return TauOfSpeedActuator(
                speed_centres_mps=self.speed_centres_mps,
                tau_weights_s=self.tau_weights_s,
                rbf_width_mps=self.rbf_width_mps,
                tau_offset_s=self.tau_offset_s,
            )
        raise ValueError(f"model: no constructor for {self.model!r}")  # pragma: no cover


class Limits(_Frozen):
    """Bounds of the problem (the paper's values by default).

    ``accel_bound`` says what ``accel_min_mps2 <= a <= accel_max_mps2`` bounds:

    - ``"command"`` (the paper's): ``a = (v_c,i - v_{i-1}) / Δt``, the commanded speed's step
      from the body speed. For the first-order model the body acceleration is then bounded by
      ``(1 - exp(-Δt/τ))`` times the limit (0.6 m/s² of a 6 m/s² limit at τ 0.93 s): the plan
      cannot brake hard even where the car could.
    - ``"body"``: ``a = (v_i - v_{i-1}) / Δt``, the car's own acceleration; the command may
      then lead the body speed by what the actuator model needs to reach it.

    For the linear model (``v_i = v_c,i``) the two are the same constraint.
    """

    accel_bound: Literal["command", "body"] = "command"

    yaw_rate_max_radps: float = Field(0.6, gt=0.0, allow_inf_nan=False)
    yaw_accel_max_radps2: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    speed_max_mps: float = Field(25.0, gt=0.0, allow_inf_nan=False)
    accel_min_mps2: float = Field(-6.0, lt=0.0, allow_inf_nan=False)
    accel_max_mps2: float = Field(4.0, gt=0.0, allow_inf_nan=False)
    curvature_max_1pm: float = Field(0.2, gt=0.0, allow_inf_nan=False)
    # |θ_i - θ_road,i| at every step, the road's direction being its nearest edge's (None or
    # pi/2: no bound, the paper's problem; with no road edges in the scene there is none)
    heading_deviation_max_rad: float | None = Field(None, gt=0.0, le=math.pi / 2)


class Weights(_Frozen):
    """Cost weights: ``Σθ̈²``, velocity jerk, terminal goal.

    ``terminal_frame`` is the frame of the terminal position's two weights: ``"world"`` (the
    paper's: ``terminal_x`` on ``x - x_f``, ``terminal_y`` on ``y - y_f``) or ``"goal"``
    (``terminal_x`` on the error along the goal's heading ``θ_f``, ``terminal_y`` across it),
    where the cost does not depend on which way the map's axes run. With equal weights the
    two are the same.
    """

    yaw_accel: float = Field(10.0, ge=0.0, allow_inf_nan=False)
    jerk: float = Field(0.01, ge=0.0, allow_inf_nan=False)
    terminal_x: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    terminal_y: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    terminal_theta: float = Field(10.0, ge=0.0, allow_inf_nan=False)
    terminal_frame: Literal["world", "goal"] = "world"

    def terminal_matrix(self, goal_theta_rad: float) -> np.ndarray:
        """``W`` (2x2) of the terminal position cost ``eᵀ W e``, ``e = (x - x_f, y - y_f)``."""
        if self.terminal_frame == "world":
            return np.diag([self.terminal_x, self.terminal_y])
        c, s = math.cos(goal_theta_rad), math.sin(goal_theta_rad)
        rot = np.array([[c, -s], [s, c]])  # columns: along and across the goal's heading
        return rot @ np.diag([self.terminal_x, self.terminal_y]) @ rot.T


class Footprint(_Frozen):
    """The ego vehicle as circles on its longitudinal axis (offsets from the reference point)."""

    circle_offsets_m: tuple[FiniteFloat, ...] = Field((-1.0, 1.0, 3.0), min_length=1)
    circle_radius_m: float = Field(1.1, gt=0.0, allow_inf_nan=False)


class SolverSettings(_Frozen):
    """Settings of the SCP solvers (AM and joint share them, so the comparison is fair)."""

    max_iterations: int = Field(30, gt=0)
    # the QP solver of every layer and of the joint QP: "daqp" (a dense dual active-set
    # method, exact at its optimum) or "osqp" (ADMM, to osqp_eps_* accuracy)
    qp_solver: Literal["daqp", "osqp"] = "daqp"
    # a tick never runs past this (seconds after it starts; None: no deadline, so that a
    # result does not depend on the machine's speed). At the deadline the solver returns its
    # best iterate that keeps the true constraints (status "deadline"), or a failed plan if it
    # has none. The MPC's extra guesses and the braking retry share the same deadline. The
    # car's daemon sets 0.06 s (drive.config.PRODUCT_DEADLINE_S) unless configured.
    deadline_s: float | None = Field(None, gt=0.0)
    # cold start (no previous plan): "straight" = a straight line at the current speed (the
    # brief's); "goal_arc" = the arc from the current pose through the goal, which on a curved
    # road follows the lane (see planner.scp.goal_arc_guess)
    cold_guess: Literal["straight", "goal_arc"] = "straight"
    # a cold start that fails from that guess is solved once more from the braking guess
    # (planner.scp.braking_guess): the same tick, so a failing cold tick takes both solves
    cold_retry_braking: bool = True
    # a warm start that fails is solved again from the cold guess in the same tick (its basin
    # is gone: the car left the shifted plan, or the scene changed); so is one that converged
    # with an exact penalty's shortfall (the following distance or the edge margin broken:
    # worse than the basin that keeps them), and the cheaper plan is kept
    warm_retry_cold: bool = True
    # MPC: more guesses solved in the same tick when time is left before the deadline
    # ("straight", "goal_arc", "braking", "left"/"right": a lane change by
    # lateral_guess_offset_m); the feasible plan of lowest true cost is kept
    extra_guesses: tuple[Literal["straight", "goal_arc", "braking", "left", "right"], ...] = ()
    # ... on every this many ticks (the basins change slowly; the other ticks stay cheap)
    extra_guesses_every: int = Field(1, gt=0)
    lateral_guess_offset_m: float = Field(3.5, gt=0.0, allow_inf_nan=False)
    # MPC: a plan that an obstacle circle ahead holds back head-on (planner.scp.held_head_on:
    # a fixed point of the SCP, a saddle of the NLP) is solved again in the same tick from the
    # "left" and "right" guesses, while they fit before the deadline; the feasible plan of
    # lowest true cost is kept (the tick's time and iterations count every solve)
    head_on_guesses: bool = True
    # MPC warm start only while the previous plan still describes the car: its speed and
    # position at the elapsed time within these of the measured state (else a cold start;
    # inf: no check). NaN is refused by gt.
    warm_start_max_speed_error_mps: float = Field(2.0, gt=0.0)
    warm_start_max_position_error_m: float = Field(2.0, gt=0.0)
    # ε of Algorithm 1: a layer has converged when its step changes the true cost J by at most
    # max(cost_tolerance·|J|, cost_tolerance_abs)
    cost_tolerance: float = Field(1e-3, gt=0.0, allow_inf_nan=False)
    cost_tolerance_abs: float = Field(1e-6, gt=0.0, allow_inf_nan=False)
    trust_region_theta_rad: float = Field(0.2, gt=0.0, allow_inf_nan=False)
    trust_region_v_mps: float = Field(3.0, gt=0.0, allow_inf_nan=False)
    # actual-vs-predicted decrease of the merit: a step below accept_ratio is rejected (the
    # trust region shrinks), one above expand_ratio lets it grow back
    trust_region_accept_ratio: float = Field(0.1, ge=0.0, lt=1.0, allow_inf_nan=False)
    trust_region_expand_ratio: float = Field(0.75, gt=0.0, le=1.0, allow_inf_nan=False)
    # MPC warm start: the shifted plan's θ̈ re-aligned to the measured heading and yaw rate by a
    # critically damped feedback of this bandwidth onto the previous plan's heading (0: the
    # plain shift). Replayed from a different θ̇₀ the plain shift keeps the yaw-rate error for
    # the whole horizon, and a guess along a bend runs wide into the road edge
    warm_start_heading_bandwidth_radps: float = Field(3.0, ge=0.0, allow_inf_nan=False)
    trust_region_shrink: float = Field(0.5, gt=0.0, lt=1.0, allow_inf_nan=False)
    trust_region_min_fraction: float = Field(1.0 / 64.0, gt=0.0, le=1.0, allow_inf_nan=False)
    slack_weight: float = Field(100.0, gt=0.0, allow_inf_nan=False)
    slack_growth: float = Field(10.0, gt=1.0, allow_inf_nan=False)
    slack_weight_max: float = Field(1e4, gt=0.0, allow_inf_nan=False)
    violation_tolerance_m: float = Field(1e-3, gt=0.0, allow_inf_nan=False)
    # the QPs' collision and road-edge rows keep this much more distance than the true
    # constraint, so that the plant's tracking and an inexact QP stay outside it
    collision_backoff_m: float = Field(0.02, ge=0.0, allow_inf_nan=False)
    # road-edge rows keep the ego circles this much further inside the road (beyond the
    # back-off): the car's tracking error about its plan (a plan on the edge line put the car
    # over it, and the next tick started outside, infeasible); the true check is on the edge
    edge_margin_m: float = Field(0.0, ge=0.0, allow_inf_nan=False)
    # w_e of the exact penalty w_e (φ + φ²) on the largest depth φ a plan reaches into the
    # road edges' back-off and margin (the cost's "edge_margin" term; its own slack in every
    # QP): the margin is kept wherever it can be, and a plan that only eats into it stays
    # usable (the true check is on the edge itself)
    edge_margin_weight: float = Field(1e4, ge=0.0, allow_inf_nan=False)
    # OSQP (qp_solver = "osqp"): ADMM tolerances and iteration cap
    osqp_eps_abs: float = Field(1e-6, gt=0.0, allow_inf_nan=False)
    osqp_eps_rel: float = Field(1e-6, gt=0.0, allow_inf_nan=False)
    osqp_max_iter: int = Field(20000, gt=0)
    osqp_polishing: bool = True


#: a speed or an array of speeds (the RSS distances take either)
ArrayOrFloat = TypeVar("ArrayOrFloat", float, NDArray[np.float64])


class Safety(_Frozen):
    """``[planner.safety]``: the safe following distance every plan keeps.

    RSS's longitudinal rule (Shalev-Shwartz, Shammah, Shashua, *On a Formal Model of Safe and
    Scalable Self-driving Cars*, 2017, arXiv:1708.06374, Definition 1), in the form Autoware's
    obstacle cruise planner uses: at every planned step, to a vehicle ahead in the ego's
    corridor (driving its way), the bumper-to-bumper gap is at least

        rho v + v² / (2 b_ego) - v_lead² / (2 b_lead) + margin

    so the ego, responding after ``response_time_s`` and braking at ``ego_brake_mps2``, stops
    behind a lead that brakes at ``lead_brake_mps2`` from its predicted state at that step. A
    vehicle behind that the plan merges in front of (not in the corridor now, in it later)
    gets the same rule with the roles swapped: it responds after ``rear_response_time_s`` and
    brakes at ``rear_brake_mps2`` while the ego brakes at ``lead_brake_mps2``. RSS's
    acceleration during the response is left out: the plan's speed at each step is the
    speed the ego will have.

    Defaults: ``lead_brake_mps2`` 8 m/s² is RSS's b_max,brake (a car's emergency braking on dry
    asphalt); ``ego_brake_mps2`` 5 m/s² is the braking the ego is sure to reach, below the
    planner's a_min 6 m/s²; ``response_time_s`` 0.8 s covers one plan period, the planner's
    latency and the speed loop's τ (0.45 s fitted on the simulated car, see ``amdrive bench
    scenarios``); the rear car is driven by a human: 1.0 s and 4 m/s² (RSS's rho and b_min,brake
    for human drivers). The rule is an exact penalty (``weight``), not a hard constraint: a
    lead that brakes harder than predicted puts the ego inside the distance at once, and the
    plan must then do at least what braking at ``ego_brake_mps2`` from now would (the shortfall
    of that braking profile is allowed, step by step), never stall as infeasible.
    """

    # off in the library (the paper's problem); the car's daemon turns it on
    # (drive.config.PRODUCT_SAFETY_DEFAULTS)
    following: bool = False
    response_time_s: float = Field(0.8, ge=0.0, allow_inf_nan=False)
    ego_brake_mps2: float = Field(5.0, gt=0.0, allow_inf_nan=False)
    lead_brake_mps2: float = Field(8.0, gt=0.0, allow_inf_nan=False)
    rear_response_time_s: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    rear_brake_mps2: float = Field(4.0, gt=0.0, allow_inf_nan=False)
    # kept on top of the distance (bumper to bumper)
    distance_margin_m: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    # a vehicle is in the ego's corridor when its reference point is within the two radii and
    # this of the ego's axis
    corridor_margin_m: float = Field(0.5, ge=0.0, allow_inf_nan=False)
    # w_f of the penalty w_f (φ + φ²) on the largest shortfall φ (metres)
    weight: float = Field(1e4, gt=0.0, allow_inf_nan=False)

    def lead_distance_m(self, ego_mps: ArrayOrFloat, lead_mps: ArrayOrFloat) -> ArrayOrFloat:
        """The ego's distance behind a lead, bumper to bumper (the margin included)."""
        d = (
            self.response_time_s * ego_mps
            + ego_mps * ego_mps / (2.0 * self.ego_brake_mps2)
            - lead_mps * lead_mps / (2.0 * self.lead_brake_mps2)
        )
        return np.maximum(d, 0.0) + self.distance_margin_m

    def rear_distance_m(self, rear_mps: ArrayOrFloat, ego_mps: ArrayOrFloat) -> ArrayOrFloat:
        """A rear car's distance behind the ego that merged in front of it (the margin
        included): it responds late and brakes as a human does, the ego brakes hard."""
        d = (
            self.rear_response_time_s * rear_mps
            + rear_mps * rear_mps / (2.0 * self.rear_brake_mps2)
            - ego_mps * ego_mps / (2.0 * self.lead_brake_mps2)
        )
        return np.maximum(d, 0.0) + self.distance_margin_m


class PlannerConfig(_Frozen):
    """``[planner]``: horizon, bounds, weights, footprint, actuator and solver settings."""

    horizon_steps: int = Field(50, gt=0)
    dt_s: float = Field(0.1, gt=0.0, allow_inf_nan=False)
    limits: Limits = Limits()
    weights: Weights = Weights()
    ego: Footprint = Footprint()
    actuator: ActuatorConfig = ActuatorConfig()
    solver: SolverSettings = SolverSettings()
    safety: Safety = Safety()

    @model_validator(mode="after")
    def _warm_start_stable(self) -> PlannerConfig:
        # the realigned warm start is a discrete feedback at dt_s: past ω·Δt ≈ 0.5 it rings
        # (measured at Δt 0.1 s: ω 10 oscillates over the whole horizon, 12 chatters at θ̈_max)
        omega = self.solver.warm_start_heading_bandwidth_radps
        if omega * self.dt_s > 0.5:
            raise ValueError(
                f"solver.warm_start_heading_bandwidth_radps: {omega} rad/s with dt_s "
                f"{self.dt_s} s rings; keep it at most 0.5 / dt_s ({0.5 / self.dt_s:g} rad/s)"
            )
        return self


class EgoState(_Frozen):
    """The ego vehicle's state at the plan's stamp."""

    x_m: FiniteFloat
    y_m: FiniteFloat
    theta_rad: FiniteFloat
    theta_dot_radps: FiniteFloat = 0.0
    v_mps: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0

    def as_tuple(self) -> tuple[float, float, float, float, float]:
        """``(x, y, θ, θ̇, v)``."""
        return (self.x_m, self.y_m, self.theta_rad, self.theta_dot_radps, self.v_mps)


class Goal(_Frozen):
    """Terminal goal ``(x_f, y_f, θ_f)``."""

    x_m: FiniteFloat
    y_m: FiniteFloat
    theta_rad: FiniteFloat = 0.0


class Obstacle(_Frozen):
    """An obstacle as circles of one radius, its reference point predicted over the horizon.

    ``x_m``, ``y_m``, ``theta_rad`` are sampled at the plan's time grid ``[0..N]``; circle ``k``
    is centred ``circle_offsets_m[k]`` along the heading from the reference point.
    """

    x_m: Vector
    y_m: Vector
    theta_rad: Vector
    circle_offsets_m: tuple[FiniteFloat, ...] = Field((0.0,), min_length=1)
    radius_m: float = Field(gt=0.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _consistent(self) -> Obstacle:
        n = len(self.x_m)
        for name in ("y_m", "theta_rad"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"{name}: has {len(getattr(self, name))} samples, x_m has {n} "
                    "(the predicted trajectory arrays must have the same length)"
                )
        return self

    def centres(self, n_samples: int) -> FloatArray:
        """Circle centres ``(n_samples, n_circles, 2)`` (``n_samples == len(x_m)``)."""
        off = np.asarray(self.circle_offsets_m)
        del n_samples  # the trajectory fixes it; checked by check_horizon
        cx = self.x_m[:, None] + off[None, :] * np.cos(self.theta_rad)[:, None]
        cy = self.y_m[:, None] + off[None, :] * np.sin(self.theta_rad)[:, None]
        return np.stack([cx, cy], axis=-1)


def constant_velocity_obstacle(
    x_m: float,
    y_m: float,
    theta_rad: float,
    speed_mps: float,
    *,
    n_steps: int,
    dt_s: float,
    circle_offsets_m: Sequence[float] = (-1.0, 1.0, 3.0),
    radius_m: float = 1.1,
    yaw_rate_radps: float = 0.0,
) -> Obstacle:
    """Predict a vehicle at constant speed (and yaw rate) over ``n_steps`` steps of ``dt_s``."""
    t = np.arange(n_steps + 1) * dt_s
    if abs(yaw_rate_radps) < 1e-9:
        th = np.full_like(t, theta_rad)
        xs = x_m + speed_mps * t * math.cos(theta_rad)
        ys = y_m + speed_mps * t * math.sin(theta_rad)
    else:
        th = theta_rad + yaw_rate_radps * t
        r = speed_mps / yaw_rate_radps
        xs = x_m + r * (np.sin(th) - math.sin(theta_rad))
        ys = y_m - r * (np.cos(th) - math.cos(theta_rad))
    return Obstacle(
        x_m=xs, y_m=ys, theta_rad=th, circle_offsets_m=tuple(circle_offsets_m), radius_m=radius_m
    )


class RoadEdge(_Frozen):
    """A road edge: a polyline the ego's circles must stay on one side of.

    ``road_side`` says on which side of the polyline's direction the road is (``"left"`` for
    the right-hand edge of a road drawn in its driving direction). The solvers constrain every
    ego circle, at every step, to the road side of the edge segment nearest to it, its radius
    included: two half-planes per step and ego circle (the edges on its left and right), not
    rows of circles.
    """

    x_m: Vector
    y_m: Vector
    road_side: Literal["left", "right"]

    @model_validator(mode="after")
    def _consistent(self) -> RoadEdge:
        if len(self.x_m) != len(self.y_m) or len(self.x_m) < 2:
            raise ValueError(
                f"y_m: a road edge needs matching x_m and y_m with at least two points "
                f"(got {len(self.x_m)} and {len(self.y_m)})"
            )
        if np.any(np.hypot(np.diff(self.x_m), np.diff(self.y_m)) <= 1e-9):
            raise ValueError("x_m: a road edge's consecutive points must differ")
        return self

    def segments(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(start, end, inward normal)`` of every segment, each ``(S, 2)``."""
        pts = np.stack([self.x_m, self.y_m], axis=-1)
        a, b = pts[:-1], pts[1:]
        d = b - a
        d /= np.hypot(d[:, 0], d[:, 1])[:, None]
        left = np.stack([-d[:, 1], d[:, 0]], axis=-1)
        return a, b, left if self.road_side == "left" else -left


def road_edge_from_circle_row(
    x_m: float,
    y_m: float,
    theta_rad: float,
    circle_offsets_m: Sequence[float],
    *,
    radius_m: float,
    road_side: Literal["left", "right"],
) -> RoadEdge:
    """The edge a row of static circles stands for: the row moved by its radius to the road.

    A map or perception that sends a road edge as circles placed just outside it (circle ``k``
    at ``circle_offsets_m[k]`` along ``theta_rad`` from ``(x_m, y_m)``, their surfaces touching
    the edge) gives the polyline of the edge itself; ``road_side`` is relative to the row's
    heading. A row of one circle becomes its tangent, 1 m either side.
    """
    off = np.asarray(sorted(circle_offsets_m), dtype=float)
    if off.size == 1:
        off = np.array([off[0] - 1.0, off[0] + 1.0])
    else:
        keep = np.concatenate(([True], np.diff(off) > 1e-6))
        off = off[keep]
        if off.size == 1:
            off = np.array([off[0] - 1.0, off[0] + 1.0])
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    sign = 1.0 if road_side == "left" else -1.0
    nx, ny = -s * sign, c * sign
    return RoadEdge(
        x_m=x_m + off * c + radius_m * nx,
        y_m=y_m + off * s + radius_m * ny,
        road_side=road_side,
    )


class StaticCircles(_Frozen):
    """A static obstacle made of circles of one radius at given centres."""

    centre_x_m: Vector
    centre_y_m: Vector
    radius_m: float = Field(gt=0.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _consistent(self) -> StaticCircles:
        if len(self.centre_x_m) != len(self.centre_y_m):
            raise ValueError(
                f"centre_y_m: has {len(self.centre_y_m)} entries, centre_x_m has "
                f"{len(self.centre_x_m)} (the arrays must have the same length)"
            )
        return self

    def centres(self, n_samples: int) -> FloatArray:
        """Circle centres ``(n_samples, n_circles, 2)`` (the same at every sample)."""
        row = np.stack([self.centre_x_m, self.centre_y_m], axis=-1)
        return np.broadcast_to(row, (n_samples, *row.shape)).copy()


#: anything the planner avoids
AnyObstacle = Obstacle | StaticCircles | RoadEdge


def check_horizon(obstacles: Sequence[AnyObstacle], n_steps: int) -> None:
    """Raise if an obstacle's predicted trajectory does not cover the horizon ``[0..N]``."""
    from planner.errors import PlannerInputError

    for k, obs in enumerate(obstacles):
        if isinstance(obs, Obstacle) and len(obs.x_m) != n_steps + 1:
            raise PlannerInputError(
                f"obstacles[{k}].x_m: has {len(obs.x_m)} samples, the horizon needs "
                f"{n_steps + 1} (horizon_steps + 1)"
            )
