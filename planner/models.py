"""Motion and actuator models of the paper (Babu et al.), discretised with step ``dt_s``.

State ``(x, y, θ, θ̇, v)``, inputs ``θ̈`` (angular acceleration) and ``v_c`` (commanded
velocity), for steps ``i = 1..N``::

    θ̇_i = θ̇_{i-1} + θ̈_i Δt
    θ_i = θ_{i-1} + θ̇_{i-1} Δt + ½ θ̈_i Δt²
    v_i = actuator(v_{i-1}, v_c,i)
    x_i = x_{i-1} + v_i cos θ_i Δt,   y_i = y_{i-1} + v_i sin θ_i Δt

The heading is affine in ``θ̈`` (:func:`angular_maps`), the body velocity affine in ``v_c``
(:meth:`ActuatorModel.velocity_map`, the closed form of the paper's eqn. 5), so the positions are
exactly affine in ``v_c`` for a fixed heading — the property the alternating minimization uses.

Actuator models are looked up by name through a lazy registry (as python-can does for its
interfaces): :data:`ACTUATOR_MODELS` maps a name to ``(module, class)``; the module is imported
only when the model is first asked for (:func:`actuator_class`).
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray

from planner import kernels
from planner.errors import PlannerInputError

FloatArray = NDArray[np.float64]

#: name -> (module, class) of every actuator model; imported on first use.
ACTUATOR_MODELS: dict[str, tuple[str, str]] = {
    "linear": ("planner.models", "LinearActuator"),
    "first-order": ("planner.models", "FirstOrderActuator"),
    "tau-v": ("planner.models", "TauOfSpeedActuator"),
}


def actuator_class(name: str) -> type[ActuatorModel]:
    """Return the actuator model class registered under ``name``.

    Raises
    ------
    PlannerInputError
        If no model of that name is registered (the message lists the known names).
    """
    try:
        module_name, class_name = ACTUATOR_MODELS[name]
    except KeyError:
        known = ", ".join(sorted(ACTUATOR_MODELS))
        raise PlannerInputError(
            f"actuator.model: unknown actuator model {name!r} (known: {known})"
        ) from None
    cls = getattr(importlib.import_module(module_name), class_name)
    if not (isinstance(cls, type) and issubclass(cls, ActuatorModel)):
        raise PlannerInputError(f"actuator.model: {module_name}.{class_name} is not a model")
    return cls


class ActuatorModel(ABC):
    """The map from commanded to body velocity over one horizon.

    ``velocity_map`` returns ``(G, g)`` with ``v[1..N] = G @ v_c[1..N] + g``. Models whose
    dynamics depend on the speed (``tau-v``) linearise around ``v_guess_mps`` (the body velocity
    of the current guess, ``v[0..N]``), which the solvers re-evaluate every iteration.
    """

    name: ClassVar[str]

    @abstractmethod
    def decay(self, speed_mps: FloatArray, dt_s: float) -> FloatArray:
        """Per-step factor ``m`` of ``v_i = m v_{i-1} + (1-m) v_c,i`` at the given speeds."""

    def step(self, v_prev_mps: float, v_cmd_mps: float, dt_s: float) -> float:
        """Advance the body velocity by one step (the plant recursion)."""
        m = float(self.decay(np.array([v_prev_mps]), dt_s)[0])
        return m * v_prev_mps + (1.0 - m) * v_cmd_mps

    def rollout(self, v0_mps: float, v_cmd_mps: FloatArray, dt_s: float) -> FloatArray:
        """Body velocity ``v[0..N]`` by the recursion (the model's ground truth)."""
        v = np.empty(len(v_cmd_mps) + 1)
        v[0] = v0_mps
        for i, vc in enumerate(v_cmd_mps):
            v[i + 1] = self.step(float(v[i]), float(vc), dt_s)
        return v

    def velocity_map(
        self, v0_mps: float, n_steps: int, dt_s: float, v_guess_mps: FloatArray | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Closed form (eqn. 5): ``v[1..N] = G v_c + g``, ``G`` lower triangular.

        With per-step factors ``m_i`` (evaluated at ``v_{i-1}`` of the guess),
        ``G[i, j] = (1 - m_j) Π_{k=j+1..i} m_k`` and ``g_i = v_0 Π_{k=1..i} m_k``.
        """
        if v_guess_mps is None:
            v_prev = np.full(n_steps, v0_mps)
        else:
            v_prev = np.asarray(v_guess_mps, dtype=float)[:n_steps].copy()
            v_prev[0] = v0_mps
        m = self.decay(v_prev, dt_s)
        # prod[i] = Π_{k<=i} m_k; G[i, j] = (1 - m_j) prod[i] / prod[j] computed in log space so
        # that a factor m = 0 (linear actuator) stays exact.
        if np.all(m > 0.0):
            log_prod = np.cumsum(np.log(m))
            ratio = np.exp(np.minimum(log_prod[:, None] - log_prod[None, :], 0.0))
            gain = np.tril(ratio * (1.0 - m)[None, :])
            free = v0_mps * np.exp(log_prod)
        else:
            gain = np.zeros((n_steps, n_steps))
            free = np.zeros(n_steps)
            acc = 1.0
            for i in range(n_steps):
                gain[i, :i] = gain[i - 1, :i] * m[i] if i > 0 else gain[i, :i]
                gain[i, i] = 1.0 - m[i]
                acc *= m[i]
                free[i] = v0_mps * acc
        return gain, free


class LinearActuator(ActuatorModel):
    """``v_i = v_c,i``: the body velocity reaches the command within one step (eqn. 2)."""

    name = "linear"

    def decay(self, speed_mps: FloatArray, dt_s: float) -> FloatArray:
        return np.zeros_like(np.asarray(speed_mps, dtype=float))


@dataclass(frozen=True)
class FirstOrderActuator(ActuatorModel):
    """``v_i = m v_{i-1} + (1-m) v_c,i`` with ``m = exp(-Δt/τ)``."""

    tau_s: float
    name: ClassVar[str] = "first-order"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tau_s) and self.tau_s > 0.0):
            raise PlannerInputError(f"actuator.tau_s: must be finite and > 0, got {self.tau_s}")

    def decay(self, speed_mps: FloatArray, dt_s: float) -> FloatArray:
        return np.full(np.shape(speed_mps), math.exp(-dt_s / self.tau_s))


def gaussian_rbf(speed_mps: FloatArray, centres_mps: FloatArray, width_mps: float) -> FloatArray:
    """The radial basis of the ``tau-v`` model: ``exp(-((v - c) / width)²)``.

    The one definition of ``rbf_width_mps`` in ``[planner.actuator]``: the planner evaluates
    ``τ(v)`` with it and ``sysid`` fits the curve with it, so the ``actuator.toml`` that
    ``amdrive-sysid fit`` writes means the same curve here. (A Gaussian of standard deviation
    ``sigma`` has ``width = sigma·√2``.)

    Returns the design matrix: ``speed_mps``'s shape plus one axis over the centres.
    """
    v = np.asarray(speed_mps, dtype=float)[..., None]
    z = (v - np.asarray(centres_mps, dtype=float)) / width_mps
    return np.asarray(np.exp(-(z**2)), dtype=float)


@dataclass(frozen=True)
class TauOfSpeedActuator(ActuatorModel):
    """First-order actuator whose ``τ`` depends on speed through Gaussian radial basis functions.

    ``τ(v) = tau_offset_s + Σ_k w_k exp(-((v - c_k) / width)²)`` (:func:`gaussian_rbf`), floored
    at ``tau_min_s``.
    """

    speed_centres_mps: Sequence[float]
    tau_weights_s: Sequence[float]
    rbf_width_mps: float = 2.0
    tau_offset_s: float = 0.0
    tau_min_s: float = 0.02
    name: ClassVar[str] = "tau-v"

    def __post_init__(self) -> None:
        centres = np.asarray(self.speed_centres_mps, dtype=float)
        weights = np.asarray(self.tau_weights_s, dtype=float)
        if centres.ndim != 1 or centres.size == 0 or centres.shape != weights.shape:
            raise PlannerInputError(
                "actuator.tau_weights_s: needs one weight per entry of speed_centres_mps "
                f"(got {weights.size} weights for {centres.size} centres)"
            )
        if not (np.all(np.isfinite(centres)) and np.all(np.isfinite(weights))):
            raise PlannerInputError("actuator.speed_centres_mps/tau_weights_s: must be finite")
        if not (math.isfinite(self.rbf_width_mps) and self.rbf_width_mps > 0.0):
            raise PlannerInputError(
                f"actuator.rbf_width_mps: must be > 0, got {self.rbf_width_mps}"
            )
        grid = np.linspace(0.0, max(40.0, float(centres.max()) + 3 * self.rbf_width_mps), 400)
        raw = self._raw_tau(grid)
        if np.any(raw <= 0.0):
            v_bad = float(grid[np.argmax(raw <= 0.0)])
            raise PlannerInputError(
                f"actuator.tau_weights_s: tau(v) must be > 0, is {raw.min():.3g} s near "
                f"{v_bad:.1f} m/s"
            )

    def _raw_tau(self, speed_mps: FloatArray) -> FloatArray:
        basis = gaussian_rbf(speed_mps, np.asarray(self.speed_centres_mps), self.rbf_width_mps)
        weights = np.asarray(self.tau_weights_s, dtype=float)
        return np.asarray(self.tau_offset_s + basis @ weights, dtype=float)

    def tau(self, speed_mps: FloatArray) -> FloatArray:
        """``τ`` in seconds at each speed."""
        return np.maximum(self._raw_tau(speed_mps), self.tau_min_s)

    def decay(self, speed_mps: FloatArray, dt_s: float) -> FloatArray:
        return np.asarray(np.exp(-dt_s / self.tau(speed_mps)), dtype=float)


def angular_maps(n_steps: int, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Matrices ``(T_theta, T_rate)`` of the heading recursion, lower triangular ``N x N``.

    ``θ[1..N] = θ_0 + Δt θ̇_0 (1..N) + T_theta θ̈`` and ``θ̇[1..N] = θ̇_0 + T_rate θ̈`` with
    ``T_theta[i, j] = Δt² (i - j + ½)`` and ``T_rate[i, j] = Δt`` for ``j <= i``.
    """
    idx = np.arange(n_steps)
    diff = idx[:, None] - idx[None, :]
    lower = diff >= 0
    t_theta = np.where(lower, dt_s**2 * (diff + 0.5), 0.0)
    t_rate = np.where(lower, dt_s, 0.0)
    return t_theta, t_rate


@dataclass(frozen=True)
class Trajectory:
    """States ``[0..N]`` and inputs ``[1..N]`` (stored ``[0..N-1]``) of one rollout."""

    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    theta_dot_radps: FloatArray
    v_mps: FloatArray
    theta_ddot_radps2: FloatArray
    v_cmd_mps: FloatArray


def rollout_heading(
    theta0_rad: float, theta_dot0_radps: float, theta_ddot_radps2: FloatArray, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Heading and yaw rate ``[0..N]`` from the angular accelerations (vectorised recursion)."""
    rate = theta_dot0_radps + np.concatenate(([0.0], np.cumsum(theta_ddot_radps2) * dt_s))
    theta = theta0_rad + np.concatenate(
        ([0.0], np.cumsum(rate[:-1] * dt_s + 0.5 * theta_ddot_radps2 * dt_s**2))
    )
    return theta, rate


def rollout_positions(
    x0_m: float, y0_m: float, theta_rad: FloatArray, v_mps: FloatArray, dt_s: float
) -> tuple[FloatArray, FloatArray]:
    """Positions ``[0..N]`` from heading and body velocity ``[0..N]``."""
    x = x0_m + np.concatenate(([0.0], np.cumsum(v_mps[1:] * np.cos(theta_rad[1:]) * dt_s)))
    y = y0_m + np.concatenate(([0.0], np.cumsum(v_mps[1:] * np.sin(theta_rad[1:]) * dt_s)))
    return x, y


def rollout(
    state: Sequence[float],
    theta_ddot_radps2: FloatArray,
    v_cmd_mps: FloatArray,
    actuator: ActuatorModel,
    dt_s: float,
) -> Trajectory:
    """Roll the full nonlinear model out from ``state = (x, y, θ, θ̇, v)``."""
    x0, y0, th0, thd0, v0 = (float(s) for s in state)
    theta_ddot = np.ascontiguousarray(theta_ddot_radps2, dtype=float)
    v_cmd = np.ascontiguousarray(v_cmd_mps, dtype=float)
    if isinstance(actuator, TauOfSpeedActuator):
        theta, rate = rollout_heading(th0, thd0, theta_ddot, dt_s)
        v = actuator.rollout(v0, v_cmd, dt_s)
    else:
        # a constant factor m: the whole recursion in one compiled loop
        m = float(actuator.decay(np.array([v0]), dt_s)[0])
        x, y, th, rate, v = kernels.rollout_constant(
            x0, y0, th0, thd0, v0, theta_ddot, v_cmd, m, dt_s
        )
        return Trajectory(x, y, th, rate, v, theta_ddot.copy(), v_cmd.copy())
    x, y = rollout_positions(x0, y0, theta, v, dt_s)
    return Trajectory(x, y, theta, rate, v, theta_ddot.copy(), v_cmd.copy())
