"""The optimal-control problem: configuration, ego state, goal and obstacles (pydantic).

:class:`PlannerConfig` is the ``[planner]`` section of the daemon's config (frozen, validated
once); its ``actuator`` section is the one ``sysid`` writes as ``actuator.toml``::

    [planner.actuator]
    model = "first-order"      # "linear" | "first-order" | "tau-v"
    tau_s = 0.45

Per tick the planner gets an :class:`EgoState`, a :class:`Goal` and a tuple of
:class:`Obstacle` (circles with a predicted trajectory over the horizon; see
:func:`constant_velocity_obstacle` and :func:`road_edge_obstacles`). Every model is frozen and a
bad value raises a ``ValidationError`` (a ``ValueError``) naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Literal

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


class Weights(_Frozen):
    """Cost weights: ``Σθ̈²``, velocity jerk, terminal goal."""

    yaw_accel: float = Field(10.0, ge=0.0, allow_inf_nan=False)
    jerk: float = Field(0.01, ge=0.0, allow_inf_nan=False)
    terminal_x: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    terminal_y: float = Field(1.0, ge=0.0, allow_inf_nan=False)
    terminal_theta: float = Field(10.0, ge=0.0, allow_inf_nan=False)


class Footprint(_Frozen):
    """The ego vehicle as circles on its longitudinal axis (offsets from the reference point)."""

    circle_offsets_m: tuple[FiniteFloat, ...] = Field((-1.0, 1.0, 3.0), min_length=1)
    circle_radius_m: float = Field(1.1, gt=0.0, allow_inf_nan=False)


class SolverSettings(_Frozen):
    """Settings of the SCP solvers (AM and joint share them, so the comparison is fair)."""

    max_iterations: int = Field(30, gt=0)
    # cold start (no previous plan): "straight" = a straight line at the current speed (the
    # brief's); "goal_arc" = the arc from the current pose through the goal, which on a curved
    # road follows the lane (see planner.scp.goal_arc_guess)
    cold_guess: Literal["straight", "goal_arc"] = "straight"
    # a cold start that fails from that guess is solved once more from the braking guess
    # (planner.scp.braking_guess): the same tick, so a failing cold tick takes both solves
    cold_retry_braking: bool = True
    # MPC warm start only while the previous plan still describes the car: its speed and
    # position at the elapsed time within these of the measured state (else a cold start;
    # inf: no check). NaN is refused by gt.
    warm_start_max_speed_error_mps: float = Field(2.0, gt=0.0)
    warm_start_max_position_error_m: float = Field(2.0, gt=0.0)
    # ε of Algorithm 1: converged when a step changes the true cost J by at most
    # max(cost_tolerance·|J|, cost_tolerance_abs). A smaller absolute floor (1e-4, 1e-6) was
    # measured: on scenes of small cost (J ~ 1e-2) the ADMM-accurate velocity QPs then crawl a
    # few % per iteration up to max_iterations instead of reaching IPOPT's cost
    cost_tolerance: float = Field(1e-3, gt=0.0, allow_inf_nan=False)
    cost_tolerance_abs: float = Field(1e-3, gt=0.0, allow_inf_nan=False)
    trust_region_theta_rad: float = Field(0.2, gt=0.0, allow_inf_nan=False)
    trust_region_v_mps: float = Field(3.0, gt=0.0, allow_inf_nan=False)
    # MPC warm start of the QPs' duals too: each QP's first solve of a tick starts from its
    # previous dual re-timed by the elapsed steps (the primal guess is the shifted plan)
    dual_warm_start: bool = False
    # MPC warm start: the shifted plan's θ̈ re-aligned to the measured heading and yaw rate by a
    # critically damped feedback of this bandwidth onto the previous plan's heading (0: the
    # plain shift). Replayed from a different θ̇₀ the plain shift keeps the yaw-rate error for
    # the whole horizon (measured in the bench's curve: 0.045 rad/s behind the plan, the guess
    # ran 5 m wide into the road edge and the tick failed from it)
    warm_start_heading_bandwidth_radps: float = Field(3.0, ge=0.0, allow_inf_nan=False)
    velocity_proximal_weight: float = Field(0.0, ge=0.0, allow_inf_nan=False)
    trust_region_shrink: float = Field(0.5, gt=0.0, lt=1.0, allow_inf_nan=False)
    trust_region_min_fraction: float = Field(1.0 / 64.0, gt=0.0, le=1.0, allow_inf_nan=False)
    slack_weight: float = Field(100.0, gt=0.0, allow_inf_nan=False)
    slack_growth: float = Field(10.0, gt=1.0, allow_inf_nan=False)
    slack_weight_max: float = Field(1e4, gt=0.0, allow_inf_nan=False)
    collision_slots_per_step: int = Field(6, gt=0)
    violation_tolerance_m: float = Field(1e-3, gt=0.0, allow_inf_nan=False)
    collision_backoff_m: float = Field(0.02, ge=0.0, allow_inf_nan=False)
    # ADMM tolerances: looser ones (1e-3, with polishing) were measured faster but stop the SCP
    # early at visibly worse plans (the steps crawl), so accuracy comes first
    osqp_eps_abs: float = Field(1e-4, gt=0.0, allow_inf_nan=False)
    osqp_eps_rel: float = Field(1e-4, gt=0.0, allow_inf_nan=False)
    osqp_max_iter: int = Field(4000, gt=0)
    osqp_polishing: bool = False
    # how often OSQP checks its termination criteria (OSQP's default)
    osqp_check_termination: int = Field(25, gt=0)
    osqp_step_form: bool = False
    osqp_scaled_termination: bool = False


class PlannerConfig(_Frozen):
    """``[planner]``: horizon, bounds, weights, footprint, actuator and solver settings."""

    horizon_steps: int = Field(50, gt=0)
    dt_s: float = Field(0.1, gt=0.0, allow_inf_nan=False)
    limits: Limits = Limits()
    weights: Weights = Weights()
    ego: Footprint = Footprint()
    actuator: ActuatorConfig = ActuatorConfig()
    solver: SolverSettings = SolverSettings()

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


def road_edge_obstacles(
    edge_x_m: Sequence[float] | FloatArray,
    edge_y_m: Sequence[float] | FloatArray,
    *,
    outward_normal_sign: float,
    radius_m: float = 2.0,
    spacing_m: float = 1.0,
) -> StaticCircles:
    """A road edge as one static obstacle: a row of imaginary circles just outside the edge.

    The polyline ``(edge_x_m, edge_y_m)`` is resampled every ``spacing_m``; each circle is
    centred ``radius_m`` beyond the edge along the outward normal (``+1``: left of the
    polyline's direction, ``-1``: right), so its boundary touches the edge.
    """
    ex = np.asarray(edge_x_m, dtype=float)
    ey = np.asarray(edge_y_m, dtype=float)
    if ex.shape != ey.shape or ex.ndim != 1 or ex.size < 2:
        raise ValueError("edge_y_m: must match edge_x_m, with at least two points")
    seg = np.hypot(np.diff(ex), np.diff(ey))
    s = np.concatenate(([0.0], np.cumsum(seg)))
    s_new = np.arange(0.0, s[-1] + 1e-9, spacing_m)
    px, py = np.interp(s_new, s, ex), np.interp(s_new, s, ey)
    tx, ty = np.gradient(px), np.gradient(py)
    norm = np.hypot(tx, ty)
    nx, ny = -ty / norm * outward_normal_sign, tx / norm * outward_normal_sign
    cx, cy = px + radius_m * nx, py + radius_m * ny
    return StaticCircles(
        centre_x_m=cx, centre_y_m=cy, radius_m=radius_m, free_side_x=-nx, free_side_y=-ny
    )


class StaticCircles(_Frozen):
    """A static obstacle made of circles of one radius at given centres (e.g. a road edge).

    ``free_side_x/_y`` (optional, one unit vector per circle) point from each circle towards
    the drivable side: a road edge is a wall, and a guess that left the road through it must be
    pulled back, not pushed further out (see :func:`planner.scp.select_slots`).
    """

    centre_x_m: Vector
    centre_y_m: Vector
    radius_m: float = Field(gt=0.0, allow_inf_nan=False)
    free_side_x: Vector | None = None
    free_side_y: Vector | None = None

    @model_validator(mode="after")
    def _consistent(self) -> StaticCircles:
        if len(self.centre_x_m) != len(self.centre_y_m):
            raise ValueError(
                f"centre_y_m: has {len(self.centre_y_m)} entries, centre_x_m has "
                f"{len(self.centre_x_m)} (the arrays must have the same length)"
            )
        if (self.free_side_x is None) != (self.free_side_y is None):
            raise ValueError("free_side_y: give both free_side_x and free_side_y, or neither")
        if self.free_side_x is not None and self.free_side_y is not None:
            for name in ("free_side_x", "free_side_y"):
                if len(getattr(self, name)) != len(self.centre_x_m):
                    raise ValueError(f"{name}: needs one entry per circle")
        return self

    def centres(self, n_samples: int) -> FloatArray:
        """Circle centres ``(n_samples, n_circles, 2)`` (the same at every sample)."""
        row = np.stack([self.centre_x_m, self.centre_y_m], axis=-1)
        return np.broadcast_to(row, (n_samples, *row.shape)).copy()


#: anything the planner avoids
AnyObstacle = Obstacle | StaticCircles


def check_horizon(obstacles: Sequence[AnyObstacle], n_steps: int) -> None:
    """Raise if an obstacle's predicted trajectory does not cover the horizon ``[0..N]``."""
    from planner.errors import PlannerInputError

    for k, obs in enumerate(obstacles):
        if isinstance(obs, Obstacle) and len(obs.x_m) != n_steps + 1:
            raise PlannerInputError(
                f"obstacles[{k}].x_m: has {len(obs.x_m)} samples, the horizon needs "
                f"{n_steps + 1} (horizon_steps + 1)"
            )
