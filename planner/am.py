"""Alternating minimization (Algorithm 1 of Babu et al.): an angular and a velocity layer.

Each pass of the loop solves two condensed QPs on the guess trajectory and rolls the full model
out:

1. **Angular layer** over ``θ̈`` (``v`` fixed at the guess): heading and yaw rate exact affine
   maps of ``θ̈`` (:func:`planner.models.angular_maps`), positions linearized in ``θ``; bounds on
   ``θ̈`` and on ``θ̇`` (``|θ̇| ≤ min(θ̇_max, κ_max v)`` with the current ``v``), a trust region
   ``|θ - θ̄| ≤ rho_theta`` (and the heading bound about the road's direction,
   ``limits.heading_deviation_max_rad``, where set) and slacked collision and road-edge rows.
2. **Velocity layer** over ``v_c`` (``θ`` fixed): body velocity (eqn. 5,
   :meth:`~planner.models.ActuatorModel.velocity_map`) and positions exactly affine in ``v_c``,
   no trust region; bounds on ``v_c``, on the acceleration (``Limits.accel_bound``), curvature
   on body ``v`` (``v ≥ |θ̇|/κ_max``), slacked collision and road-edge rows.

The variables of a layer are its ``N`` inputs and one collision slack ``s ≥ 0`` (metres) that
relaxes every collision and road-edge row, penalized by ``w_s (s + s²)`` (an elastic
L-infinity relaxation, an exact penalty: above the rows' multipliers the QP keeps ``s = 0``
wherever its linearized rows can be met); while any true constraint is violated the slack
weight ``w_s`` grows by ``δ`` (``solver.slack_growth``). Each QP is dense and small (``N + 1``
variables) and solved exactly (``solver.qp_solver``, DAQP by default, warm-started from the
layer's previous active set).

An angular step is kept when the true merit (cost plus slack penalty) falls by at least
``solver.trust_region_accept_ratio`` of what the QP predicted, else the trust region halves;
it grows back after a step whose ratio reaches ``solver.trust_region_expand_ratio``. The
velocity step is exact for a fixed ``τ``; for ``tau-v`` (whose ``m_i`` is frozen at the
guess's speeds) it is checked on the merit too and halved until it passes. A layer is
stationary when its step changed the true cost by at most ``ε = max(solver.cost_tolerance·|J|,
solver.cost_tolerance_abs)``, or its QP predicts no more than that. The loop stops when a layer
is stationary right after the other was (a full cycle without change: the angular layer's
stop needs no velocity QP after it) with no violation, at ``solver.max_iterations`` or at
the deadline
(``solver.deadline_s``), where the best iterate that keeps every true constraint is returned
(status ``deadline``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from planner import kernels
from planner.errors import SolverError
from planner.models import FirstOrderActuator, LinearActuator, Trajectory
from planner.plan import USABLE_STATUSES, Plan
from planner.problem import PlannerConfig
from planner.qp import DenseQP, QpResult, solve_qp
from planner.scp import (
    Rows,
    Scene,
    SlackSchedule,
    bound_violation,
    cold_guess,
    collision_rows,
    cost_terms,
    following,
    heading_bounds,
    heading_directions,
    jerk_matrix,
    lever_bound,
    max_violation_m,
    motion_bound,
    reachable_guess,
    roll,
    slack_penalty,
    speed_envelope,
    take_step,
    terminal_terms,
    yaw_rate_limit,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: added to every Hessian's diagonal: keeps a QP strictly convex for the active-set solver
#: when a weight is zero (far below every cost term's curvature)
REGULARIZATION = 1e-7
#: step sizes the velocity layer's merit check tries, largest first
VELOCITY_STEP_FRACTIONS = (1.0, 0.5, 0.25)
#: the largest violation of the box, acceleration and curvature bounds (each in its unit) a
#: usable plan may have: the QPs keep them exactly; what is left is the linearization's
BOUND_TOLERANCE = 1e-3


@dataclass
class SolveStats:
    """Where one solve's time went."""

    qp_solves: int = 0
    qp_time_s: float = 0.0
    build_time_s: float = 0.0

    def add(self, res: QpResult, build_s: float) -> None:
        self.qp_solves += 1
        self.qp_time_s += res.solve_time_s
        self.build_time_s += build_s


@dataclass(frozen=True)
class LayerQP:
    """A condensed QP and what is needed to read its result."""

    qp: DenseQP
    #: the QP's objective at zero step (its merit model at the guess)
    objective_at_guess: float
    rows: Rows
    keys: NDArray[np.int64]


#: a block of input rows: matrix, lower, upper, and the step of each row
Block = tuple[FloatArray, FloatArray, FloatArray, IntArray]


#: the key fields: kind (bits 48..), step (32..47), ego circle or input block (24..31), source
_STEP_SHIFT, _STEP_MASK = 32, np.int64(0xFFFF) << 32
_EDGE_SLACK_KIND = 11
_FOLLOW_SLACK_KIND = 12
_FOLLOW_KIND = 13
_SLACK_KIND = 14
_ROW_KIND = 15


@dataclass(frozen=True)
class SoftRows:
    """The following-distance rows ``matrix z + s_f ≥ lower`` of a QP, relaxed by their own
    slack ``s_f ≥ 0`` at the price ``weight (s_f + s_f²)`` (the cost's ``following`` term)."""

    matrix: FloatArray  # (R, n_inputs)
    lower: FloatArray
    steps: IntArray
    weight: float


def following_rows(
    scene: Scene,
    traj: Trajectory,
    jx: FloatArray,
    jy: FloatArray,
    speed_jac: FloatArray | None,
    *,
    shift: tuple[FloatArray, FloatArray, FloatArray] | None = None,
) -> SoftRows | None:
    """The following distance (:func:`~planner.scp.following`) linearized around ``traj``.

    ``jx, jy, speed_jac`` (``(N, n_inputs)``): the Jacobians of the reference point's position
    and of the body speed at steps ``1..N`` in the QP's inputs (``speed_jac`` ``None``: the
    speed is fixed); ``shift``: where the QP's model puts ``x, y, v`` at zero step, less the
    guess's (zero but for ``tau-v``). Each row is its face's half-plane, the required
    distance's ``v²`` linearized (a restriction for a vehicle behind, where it enters with a
    minus sign; ahead the true check of the next iterate corrects it). With the speed fixed
    (the angular layer) only the lateral faces enter: a gap is the speed's to keep, and the
    one way a heading change has to lengthen it is to swerve (a turn shortens the distance
    travelled), which would buy centimetres of gap with a dodge out of the lead's lane.
    ``None`` where the rule applies nowhere.
    """
    rule = following(scene, traj)
    if speed_jac is None:
        rule = rule.select(~rule.longitudinal)
    if not len(rule):
        return None
    i = rule.step
    nx, ny = rule.normal[:, 0], rule.normal[:, 1]
    matrix = nx[:, None] * jx[i] + ny[:, None] * jy[i]
    lower = rule.penetration_m.copy()
    if speed_jac is not None:
        matrix -= rule.slope[:, None] * speed_jac[i]
    if shift is not None:
        x_shift, y_shift, v_shift = shift
        lower -= nx * x_shift[i] + ny * y_shift[i] - rule.slope * v_shift[i]
    return SoftRows(matrix, lower, i, scene.config.safety.weight)


def constraint_keys(
    n_inputs: int,
    n_steps: int,
    blocks: list[Block],
    rows: Rows,
    soft: SoftRows | None = None,
    *,
    edge_slack: bool = False,
) -> NDArray[np.int64]:
    """One integer per bound and row naming what it constrains (kind, step, ego, source).

    Rows of two QPs with the same key constrain the same thing, so the active set of one
    warm-starts the other (:class:`ActiveSet`); the step field lets it be re-timed.
    """
    index = np.arange(n_inputs, dtype=np.int64)
    step, block = index % n_steps, index // n_steps
    # the variables' bounds first (inputs, then the slacks in the QP's order), then the rows
    parts = [(step << _STEP_SHIFT) | (block << 24), np.array([np.int64(_SLACK_KIND) << 48])]
    if soft is not None:
        parts.append(np.array([np.int64(_FOLLOW_SLACK_KIND) << 48]))
    if edge_slack:
        parts.append(np.array([np.int64(_EDGE_SLACK_KIND) << 48]))
    for kind, (_, _, _, steps) in enumerate(blocks, start=1):
        parts.append((np.int64(kind) << 48) | (steps.astype(np.int64) << 32))
    if soft is not None:
        parts.append((np.int64(_FOLLOW_KIND) << 48) | (soft.steps.astype(np.int64) << 32))
    if len(rows):
        parts.append(
            (np.int64(_ROW_KIND) << 48)
            | (rows.step.astype(np.int64) << _STEP_SHIFT)
            | (rows.ego.astype(np.int64) << 24)
            | rows.source.astype(np.int64)
        )
    return np.concatenate(parts)


class ActiveSet:
    """The active set of a layer's last QP, by constraint key, to warm-start the next one."""

    def __init__(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)
        self._sense = np.zeros(0, dtype=np.int32)

    def clear(self) -> None:
        self._keys = np.zeros(0, dtype=np.int64)
        self._sense = np.zeros(0, dtype=np.int32)

    def shift(self, steps: int) -> None:
        """Re-time the stored set ``steps`` steps later (a warm start from the shifted plan):
        what was active at step ``i`` is taken as active at ``i - steps``."""
        if steps <= 0 or not self._keys.size:
            return
        step = (self._keys & _STEP_MASK) >> _STEP_SHIFT
        unstepped = (_SLACK_KIND, _FOLLOW_SLACK_KIND, _EDGE_SLACK_KIND)
        stepped = ~np.isin(self._keys >> 48, unstepped)
        keep = ~stepped | (step >= steps)
        moved = np.where(stepped, self._keys - (np.int64(steps) << _STEP_SHIFT), self._keys)
        order = np.argsort(moved[keep], kind="stable")
        self._keys, self._sense = moved[keep][order], self._sense[keep][order]

    def sense(self, keys: NDArray[np.int64]) -> NDArray[np.int32] | None:
        """The stored flags of ``keys`` (0 where unknown), ``None`` if nothing is stored."""
        if not self._keys.size:
            return None
        pos = np.minimum(np.searchsorted(self._keys, keys), self._keys.size - 1)
        hit = self._keys[pos] == keys
        return np.where(hit, self._sense[pos], 0).astype(np.int32)

    def store(self, keys: NDArray[np.int64], active: NDArray[np.int32] | None) -> None:
        if active is None:
            return
        on = active != 0
        order = np.argsort(keys[on], kind="stable")
        self._keys = keys[on][order]
        self._sense = active[on][order]


def _slack_model(weight: float, slack_m: float) -> float:
    """A slack's term in a layer QP's objective: its penalty and the Hessian's regularization."""
    return slack_penalty(weight, slack_m) + 0.5 * REGULARIZATION * slack_m * slack_m


def assemble(
    *,
    h_inputs: FloatArray,
    f_inputs: FloatArray,
    lb_inputs: FloatArray,
    ub_inputs: FloatArray,
    blocks: list[Block],
    rows: Rows,
    row_jacobian: RowJacobian,
    row_lower: FloatArray,
    slack_weight: float,
    active: ActiveSet,
    n_steps: int,
    soft: SoftRows | None = None,
    n_circles: int | None = None,
    edge_weight: float = 0.0,
) -> LayerQP:
    """A layer QP over ``[inputs, s]``: input rows ``blocks`` and the collision rows
    ``n̄ᵀ(∂p/∂z) z + s ≥ row_lower`` (:class:`RowJacobian`), all relaxed by one slack
    ``s ≥ 0`` (an elastic L-infinity relaxation: the QP pays :func:`~planner.scp.slack_penalty`
    ``w_s (s + s²)`` for the largest linearized penetration, an exact penalty once ``w_s``
    exceeds the rows' multipliers), warm-started from the layer's last active set. ``soft``:
    the following-distance rows, relaxed by a second slack ``s_f`` after ``s``. With
    ``n_circles`` (the scene's obstacle circles: a row of a larger ``source`` is a road edge's)
    and ``edge_weight``, the road-edge rows have a slack ``s_e`` of their own, last, at
    ``edge_weight (s_e + s_e²)``: the cost's ``edge_margin`` term, so that the margin inside the
    road is not eaten as cheaply as the collision back-off at the schedule's first weight."""
    n_in = f_inputs.size
    edge = (
        rows.source >= n_circles
        if n_circles is not None and edge_weight > 0.0
        else np.zeros(len(rows), dtype=bool)
    )
    split = bool(edge.any())
    n = n_in + 1 + (soft is not None) + split
    h = np.zeros((n, n))
    h[:n_in, :n_in] = h_inputs
    h[n_in, n_in] = 2.0 * slack_weight  # the penalty w_s (s + s²): exact, strictly convex
    f = np.concatenate((f_inputs, [slack_weight]))
    n_soft = 0
    if soft is not None:
        h[n_in + 1, n_in + 1] = 2.0 * soft.weight
        f = np.concatenate((f, [soft.weight]))
        n_soft = soft.lower.size
    if split:
        h[n - 1, n - 1] = 2.0 * edge_weight
        f = np.concatenate((f, [edge_weight]))
    h[np.diag_indices(n)] += REGULARIZATION
    m = sum(b[0].shape[0] for b in blocks) + n_soft + len(rows)
    a = np.zeros((m, n))
    lower = np.empty(m)
    upper = np.empty(m)
    r = 0
    for mat, lo, hi, _ in blocks:
        k = mat.shape[0]
        a[r : r + k, :n_in] = mat
        lower[r : r + k] = lo
        upper[r : r + k] = hi
        r += k
    soft_at_guess = 0.0
    if soft is not None:
        a[r : r + n_soft, :n_in] = soft.matrix
        a[r : r + n_soft, n_in + 1] = 1.0
        lower[r : r + n_soft] = soft.lower
        upper[r : r + n_soft] = np.inf
        r += n_soft
        sf0 = max(float(soft.lower.max(initial=0.0)), 0.0)
        soft_at_guess = _slack_model(soft.weight, sf0)
    if len(rows):
        jac = row_jacobian
        normal = rows.normal
        kernels.fill_rows(
            a,
            r,
            rows.step,
            np.ascontiguousarray(normal[:, 0]),
            np.ascontiguousarray(normal[:, 1]),
            jac.jx,
            jac.jy,
            jac.lever,
            jac.t_theta,
            n_in,
        )
        lower[r:] = row_lower
        upper[r:] = np.inf
        if split:
            moved = r + np.nonzero(edge)[0]
            a[moved, n_in] = 0.0
            a[moved, n - 1] = 1.0
    keys = constraint_keys(n_in, n_steps, blocks, rows, soft, edge_slack=split)
    s0 = max(float(row_lower[~edge].max(initial=0.0)), 0.0)
    se0 = max(float(row_lower[edge].max(initial=0.0)), 0.0)
    edge_at_guess = _slack_model(edge_weight, se0)
    slacks = n - n_in
    qp = DenseQP(
        h=h,
        f=f,
        lb=np.concatenate((lb_inputs, np.zeros(slacks))),
        ub=np.concatenate((ub_inputs, np.full(slacks, np.inf))),
        a=a,
        lower=lower,
        upper=upper,
        sense=active.sense(keys),
    )
    at_guess = _slack_model(slack_weight, s0) + soft_at_guess
    at_guess += edge_at_guess if split else 0.0
    return LayerQP(qp, at_guess, rows, keys)


@dataclass(frozen=True)
class RowJacobian:
    """What the collision rows' coefficients are made of: ``n̄ᵀ ∂p/∂z`` for the position
    Jacobians ``jx, jy`` (``(N, n_inputs)``), plus ``lever`` times ``T_θ`` on the first ``N``
    columns where the heading moves the circle about the reference point."""

    jx: FloatArray
    jy: FloatArray
    lever: FloatArray  # (R,)
    t_theta: FloatArray


def row_jacobian(
    scene: Scene, traj: Trajectory, rows: Rows, jx: FloatArray, jy: FloatArray, *, with_theta: bool
) -> RowJacobian:
    """The collision rows' :class:`RowJacobian` (with ``with_theta`` the ego circle's offset
    along the heading adds ``off (-sin θ̄, cos θ̄) T_θ``)."""
    lever = lever_bound(scene, traj, rows, signed=True) if with_theta else np.zeros(len(rows))
    return RowJacobian(np.ascontiguousarray(jx), np.ascontiguousarray(jy), lever, scene.t_theta)


def velocity_map(scene: Scene, traj: Trajectory) -> tuple[FloatArray, FloatArray]:
    """``(G, g)`` with ``v[1..N] = G v_c + g`` (``tau-v``: its ``m_i`` at the guess's speeds)."""
    v0 = float(scene.state[4])
    if isinstance(scene.actuator, LinearActuator | FirstOrderActuator):
        # a constant factor m: G depends on (m, N) only, g = v_0 m^i
        m = float(scene.actuator.decay(np.zeros(1), scene.dt_s)[0])
        key = (m, scene.n_steps)
        if key not in _CONSTANT_MAPS:
            _CONSTANT_MAPS[key] = scene.actuator.velocity_map(1.0, scene.n_steps, scene.dt_s)
        gain, free = _CONSTANT_MAPS[key]
        return gain, v0 * free
    return scene.actuator.velocity_map(v0, scene.n_steps, scene.dt_s, traj.v_mps)


#: (G, g at v_0 = 1) of the constant-factor actuators, by (m, N)
_CONSTANT_MAPS: dict[tuple[float, int], tuple[FloatArray, FloatArray]] = {}


def accel_rows(
    scene: Scene, gain: FloatArray, v_lin: FloatArray, v_cmd: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The acceleration bound's rows on ``δv_c``: ``(matrix, lower, upper)``.

    ``a_min Δt ≤ (v_c,i or v_i) - v_{i-1} ≤ a_max Δt`` (``Limits.accel_bound``) around the
    guess's commands ``v_cmd`` and linear-model speeds ``v_lin``.
    """
    lim, dt = scene.config.limits, scene.dt_s
    n = scene.n_steps
    prev_gain = np.vstack((np.zeros((1, n)), gain[:-1]))
    prev = np.concatenate(([scene.state[4]], v_lin[:-1]))
    if lim.accel_bound == "body":
        mat, now = gain - prev_gain, v_lin
    else:
        mat, now = np.eye(n) - prev_gain, v_cmd
    return mat, lim.accel_min_mps2 * dt - (now - prev), lim.accel_max_mps2 * dt - (now - prev)


def jerk_terms(scene: Scene, v_cmd: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Hessian and gradient of the jerk cost in ``δv_c`` around ``v_cmd``."""
    n, dt = scene.n_steps, scene.dt_s
    d = jerk_matrix(n)
    residual = d @ v_cmd
    if n >= 2:
        residual[0] += scene.v_cmd_prev_mps
    scale = 2.0 * scene.config.weights.jerk / dt**4
    return scale * (d.T @ d), scale * (d.T @ residual)


def velocity_spread(scene: Scene, traj: Trajectory) -> FloatArray:
    """``(N,)``: how far any plan's body speed can be from the guess's at each step, times Δt
    (the speed envelope of the acceleration bounds)."""
    lo, hi = speed_envelope(scene)
    v_bar = traj.v_mps[1:]
    return np.asarray(np.maximum(np.maximum(hi - v_bar, v_bar - lo), 0.0) * scene.dt_s)


def tightest_edge_rows(rows: Rows, n_circles: int) -> IntArray:
    """Indices of the rows to keep when every ego circle moves alike (the velocity layer).

    With the heading fixed all ego circles of a step translate by the same vector, so the
    road-edge rows of one step and one edge segment are parallel half-planes: only the one of
    least clearance can bind.
    """
    edge = rows.source >= n_circles
    keep = np.nonzero(~edge)[0]
    idx = np.nonzero(edge)[0]
    if idx.size:
        order = np.lexsort((rows.margin_m[idx], rows.source[idx], rows.step[idx]))
        idx = idx[order]
        first = np.ones(idx.size, dtype=bool)
        first[1:] = (rows.step[idx][1:] != rows.step[idx][:-1]) | (
            rows.source[idx][1:] != rows.source[idx][:-1]
        )
        keep = np.concatenate((keep, idx[first]))
    return keep


def heading_box(scene: Scene, traj: Trajectory, rho: float) -> tuple[FloatArray, FloatArray]:
    """The bounds on ``δθ`` at steps ``1..N``: the trust region ``|δθ| ≤ rho`` and the heading
    bound (:func:`~planner.scp.heading_bounds`) about ``traj``; where ``traj`` breaks the
    heading bound a step may not make it worse (a QP is never asked for more than it can)."""
    n = scene.n_steps
    lower, upper = np.full(n, -rho), np.full(n, rho)
    bounds = heading_bounds(scene, traj)
    if bounds is not None:
        th = traj.theta_rad[1:]
        lower = np.maximum(lower, np.minimum(bounds[0] - th, 0.0))
        upper = np.minimum(upper, np.maximum(bounds[1] - th, 0.0))
    return lower, upper


class CondensedQP:
    """A QP of one SCP step: its config, the step of every per-step row, and the active set
    of its last solve (which warm-starts the next)."""

    def __init__(self, config: PlannerConfig) -> None:
        self.config = config
        self.steps = np.arange(config.horizon_steps)
        self.active = ActiveSet()


class AngularLayer(CondensedQP):
    """The condensed QP over ``z = [δθ̈, s]`` with ``v`` fixed at the guess."""

    def build(self, scene: Scene, traj: Trajectory, slack_weight: float, rho: float) -> LayerQP:
        """The layer around ``traj`` with trust region ``rho`` on the heading."""
        n, dt = scene.n_steps, scene.dt_s
        lim, w = scene.config.limits, scene.config.weights
        t_theta, t_rate = scene.t_theta, scene.t_rate
        th, v = traj.theta_rad[1:], traj.v_mps[1:]
        jx = np.cumsum((-dt * v * np.sin(th))[:, None] * t_theta, axis=0)
        jy = np.cumsum((dt * v * np.cos(th))[:, None] * t_theta, axis=0)
        xf, yf, thf = scene.goal
        ex, ey, eth = traj.x_m[-1] - xf, traj.y_m[-1] - yf, traj.theta_rad[-1] - thf
        u = traj.theta_ddot_radps2
        h, f = terminal_terms(scene, ex, ey, jx[-1], jy[-1])
        h += 2.0 * (w.yaw_accel * np.eye(n) + w.terminal_theta * np.outer(t_theta[-1], t_theta[-1]))
        f += 2.0 * (w.yaw_accel * u + w.terminal_theta * eth * t_theta[-1])
        rate = traj.theta_dot_radps[1:]
        rate_lim = yaw_rate_limit(scene, v)
        scalar = rho * (np.cumsum(dt * np.abs(v))[:, None] + np.abs(scene.ego_offsets_m))
        rows = collision_rows(scene, traj, scalar)
        _, perp = heading_directions(traj)
        reach = rho * (motion_bound(rows, perp, dt * np.abs(v)) + lever_bound(scene, traj, rows))
        rows = rows.select(rows.margin_m <= reach)
        coef = row_jacobian(scene, traj, rows, jx, jy, with_theta=True)
        return assemble(
            h_inputs=h,
            f_inputs=f,
            lb_inputs=-lim.yaw_accel_max_radps2 - u,
            ub_inputs=lim.yaw_accel_max_radps2 - u,
            blocks=[
                (t_rate, -rate_lim - rate, rate_lim - rate, self.steps),
                (t_theta, *heading_box(scene, traj, rho), self.steps),
            ],
            rows=rows,
            row_jacobian=coef,
            row_lower=-rows.margin_m,
            slack_weight=slack_weight,
            active=self.active,
            n_steps=n,
            n_circles=scene.obstacle_centres.shape[1],
            edge_weight=scene.config.solver.edge_margin_weight,
            soft=following_rows(scene, traj, jx, jy, None),
        )


class VelocityLayer(CondensedQP):
    """The condensed QP over ``z = [δv_c, s]`` with ``θ`` fixed at the guess."""

    def build(self, scene: Scene, traj: Trajectory, slack_weight: float) -> LayerQP:
        """The layer around ``traj``."""
        n, dt = scene.n_steps, scene.dt_s
        lim = scene.config.limits
        th = traj.theta_rad[1:]
        gain, free = velocity_map(scene, traj)
        v_cmd = traj.v_cmd_mps
        v_lin = gain @ v_cmd + free
        cx, cy = dt * np.cos(th), dt * np.sin(th)
        mx = np.cumsum(cx[:, None] * gain, axis=0)
        my = np.cumsum(cy[:, None] * gain, axis=0)
        # the linear model's positions at zero step (the guess's, unless τ(v) moved them)
        x_lin = np.cumsum(cx * v_lin)
        y_lin = np.cumsum(cy * v_lin)
        xf, yf, _ = scene.goal
        h_jerk, f_jerk = jerk_terms(scene, v_cmd)
        h, f = terminal_terms(scene, x_lin[-1] - xf, y_lin[-1] - yf, mx[-1], my[-1])
        h += h_jerk
        f += f_jerk
        acc = (*accel_rows(scene, gain, v_lin, v_cmd), self.steps)
        # curvature on body v: κ v ≥ |θ̇| (less the decay allowance of an initial yaw rate)
        steps = np.arange(1, n + 1)
        allowance = np.maximum(abs(scene.state[3]) - steps * dt * lim.yaw_accel_max_radps2, 0.0)
        floor = np.maximum(np.abs(traj.theta_dot_radps[1:]) - allowance, 0.0)
        floor /= lim.curvature_max_1pm
        need = floor > 0.0
        blocks: list[Block] = [acc]
        if np.any(need):
            blocks.append(
                (
                    gain[need],
                    floor[need] - v_lin[need],
                    np.full(int(need.sum()), np.inf),
                    self.steps[need],
                )
            )
        spread = velocity_spread(scene, traj)
        rows = collision_rows(scene, traj, np.cumsum(spread)[:, None])
        along, _ = heading_directions(traj)
        rows = rows.select(rows.margin_m <= motion_bound(rows, along, spread))
        rows = rows.select(tightest_edge_rows(rows, scene.obstacle_centres.shape[1]))
        coef = row_jacobian(scene, traj, rows, mx, my, with_theta=False)
        i = rows.step
        moved = (x_lin - traj.x_m[1:], y_lin - traj.y_m[1:], v_lin - traj.v_mps[1:])
        shift = rows.normal[:, 0] * moved[0][i] + rows.normal[:, 1] * moved[1][i]
        return assemble(
            h_inputs=h,
            f_inputs=f,
            lb_inputs=-v_cmd,
            ub_inputs=lim.speed_max_mps - v_cmd,
            blocks=blocks,
            rows=rows,
            row_jacobian=coef,
            row_lower=-rows.margin_m - shift,
            slack_weight=slack_weight,
            active=self.active,
            n_steps=n,
            n_circles=scene.obstacle_centres.shape[1],
            edge_weight=scene.config.solver.edge_margin_weight,
            soft=following_rows(scene, traj, mx, my, gain, shift=moved),
        )


class Incumbent:
    """The best iterate so far that keeps every true constraint (returned at the deadline)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        self.traj: Trajectory | None = None
        self.cost = np.inf

    def offer(self, traj: Trajectory) -> None:
        s = self.scene
        if max_violation_m(s, traj) > s.config.solver.violation_tolerance_m:
            return
        if bound_violation(s, traj) > BOUND_TOLERANCE:
            return  # a guess need not keep the bounds (a yaw rate held from θ̇_0, say)
        cost = cost_terms(s, traj)["total"]
        if cost < self.cost:
            self.traj, self.cost = traj, cost


def deadline_from(scene: Scene, t_start: float, deadline_at: float | None) -> float:
    """The absolute ``time.perf_counter`` deadline of a solve (``inf``: none)."""
    own = scene.config.solver.deadline_s
    limit = np.inf if own is None else t_start + own
    return float(min(limit, np.inf if deadline_at is None else deadline_at))


class AmSolver:
    """The AM solver for one :class:`PlannerConfig`."""

    name = "am"

    def __init__(self, config: PlannerConfig) -> None:
        kernels.warm_up()
        self.config = config
        self.angular = AngularLayer(config)
        self.velocity = VelocityLayer(config)

    def solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None = None,
        *,
        deadline_at: float | None = None,
        shift_steps: int = 0,
    ) -> Plan:
        """Run Algorithm 1 from ``guess = (θ̈, v_c)`` (``solver.cold_guess`` if ``None``).

        ``deadline_at`` (``time.perf_counter`` seconds) caps the solve below its own
        ``solver.deadline_s``; ``shift_steps``: the guess is the previous solve's plan shifted
        by that many steps, and so are the layers' active sets it warm-starts from.
        """
        if scene.config != self.config:
            raise SolverError("the scene was made for another PlannerConfig than this solver")
        t_start = time.perf_counter()
        deadline = deadline_from(scene, t_start, deadline_at)
        n = self.config.horizon_steps
        s = scene.config.solver
        # a cold start keeps nothing of an earlier solve; a warm one its active sets re-timed
        if guess is None:
            self.angular.active.clear()
        else:
            self.angular.active.shift(shift_steps)
        if guess is None:
            self.velocity.active.clear()
        else:
            self.velocity.active.shift(shift_steps)
        theta_ddot, v_cmd = reachable_guess(scene, *(cold_guess(scene) if guess is None else guess))
        traj = roll(scene, np.asarray(theta_ddot, float), np.asarray(v_cmd, float))
        best = Incumbent(scene)
        best.offer(traj)
        rho_max = s.trust_region_theta_rad
        rho_min = rho_max * s.trust_region_min_fraction
        rho = rho_max
        status, message = "max_iterations", ""
        it_ang = it_vel = 0
        slack = 0.0
        stats = SolveStats()
        schedule = SlackSchedule(s, violation_prev_m=max_violation_m(scene, traj))
        velocity_done = False  # the last velocity layer's, and its slack
        velocity_slack = 0.0
        longest = 0.0  # the longest iteration so far: the next is not started past the deadline
        for _ in range(s.max_iterations):
            t_iter = time.perf_counter()
            if t_iter + longest >= deadline:
                status = "deadline"
                break
            t_build = time.perf_counter()
            layer = self.angular.build(scene, traj, schedule.weight, rho)
            build_s = time.perf_counter() - t_build
            res = solve_qp(layer.qp, s)
            stats.add(res, build_s)
            self.angular.active.store(layer.keys, res.active)
            it_ang += 1
            if res.infeasible:
                status, message = "infeasible", "angular layer: QP infeasible"
                break
            angular_done = False
            if res.ok:
                slack = float(res.x[n])
                candidate = roll(scene, traj.theta_ddot_radps2 + res.x[:n], traj.v_cmd_mps)
                predicted = layer.objective_at_guess - res.objective
                step = take_step(scene, traj, candidate, schedule.weight, predicted)
                traj, angular_done = step.traj, step.stationary
                if step.accepted:
                    best.offer(traj)
                    if step.ratio >= s.trust_region_expand_ratio:
                        rho = min(rho / s.trust_region_shrink, rho_max)
                else:
                    rho *= s.trust_region_shrink
            else:
                message = f"angular layer: QP {res.status}"
                rho *= s.trust_region_shrink
            angular_done |= rho < rho_min
            if (
                angular_done
                and velocity_done
                and max_violation_m(scene, traj) <= s.violation_tolerance_m
            ):
                # the velocity layer was stationary on this θ already (the angular layer
                # left it within ε): a full cycle without change, converged
                status = "solved"
                slack = max(slack, velocity_slack)
                break
            t_build = time.perf_counter()
            layer = self.velocity.build(scene, traj, schedule.weight)
            build_s = time.perf_counter() - t_build
            res = solve_qp(layer.qp, s)
            stats.add(res, build_s)
            self.velocity.active.store(layer.keys, res.active)
            it_vel += 1
            if res.infeasible:
                status, message = "infeasible", "velocity layer: QP infeasible"
                break
            velocity_done = False
            if res.ok:
                velocity_slack = float(res.x[n])
                slack = max(slack, velocity_slack)
                predicted = layer.objective_at_guess - res.objective
                for fraction in VELOCITY_STEP_FRACTIONS:
                    candidate = roll(
                        scene, traj.theta_ddot_radps2, traj.v_cmd_mps + fraction * res.x[:n]
                    )
                    step = take_step(scene, traj, candidate, schedule.weight, fraction * predicted)
                    if step.accepted or step.stationary:
                        break  # a stationary step is kept only if no worse: no smaller one
                traj, velocity_done = step.traj, step.stationary or not step.accepted
                if step.accepted:
                    best.offer(traj)
            else:
                message = f"velocity layer: QP {res.status}"
            violation = max_violation_m(scene, traj)
            violated = violation > s.violation_tolerance_m
            if angular_done and velocity_done and not violated:
                status = "solved"
                break
            stop = schedule.after(stationary=angular_done and velocity_done, violation_m=violation)
            if stop is not None:
                status, message = "infeasible", stop
                break
            longest = max(longest, time.perf_counter() - t_iter)
        return finish(
            scene,
            traj,
            best,
            status=status,
            message=message,
            it_ang=it_ang,
            it_vel=it_vel,
            t_start=t_start,
            solver=self.name,
            max_slack_m=slack,
            stats=stats,
        )


def finish(
    scene: Scene,
    traj: Trajectory,
    best: Incumbent,
    *,
    status: str,
    message: str,
    it_ang: int,
    it_vel: int,
    t_start: float,
    solver: str,
    max_slack_m: float,
    stats: SolveStats,
) -> Plan:
    """The plan of a stopped SCP; at the deadline its best feasible iterate, if it has one."""
    if status == "deadline":
        if best.traj is not None:
            traj = best.traj
            message = "deadline: the best iterate that keeps every constraint"
        else:
            status, message = "max_iterations", "deadline reached with no feasible iterate"
    return make_plan(
        scene,
        traj,
        status=status,
        it_ang=it_ang,
        it_vel=it_vel,
        t_start=t_start,
        solver=solver,
        message=message,
        max_slack_m=max_slack_m,
        stats=stats,
    )


def make_plan(
    scene: Scene,
    traj: Trajectory,
    *,
    status: str,
    it_ang: int,
    it_vel: int,
    t_start: float,
    solver: str,
    message: str = "",
    max_slack_m: float = 0.0,
    stats: SolveStats | None = None,
) -> Plan:
    """Package a trajectory as a :class:`Plan` with its true cost and violations."""
    n = scene.n_steps
    violation = max_violation_m(scene, traj)
    bounds = bound_violation(scene, traj)
    usable = status in USABLE_STATUSES
    if usable and violation > scene.config.solver.violation_tolerance_m:
        status, message = "infeasible", f"collision constraint violated by {violation:.3f} m"
    elif usable and bounds > BOUND_TOLERANCE:
        status, message = "infeasible", f"a bound violated by {bounds:.4f} (its own unit)"
    stats = SolveStats() if stats is None else stats
    return Plan(
        t_s=np.arange(n + 1, dtype=float) * scene.dt_s,
        x_m=traj.x_m + scene.origin[0],
        y_m=traj.y_m + scene.origin[1],
        theta_rad=traj.theta_rad,
        theta_dot_radps=traj.theta_dot_radps,
        v_mps=traj.v_mps,
        theta_ddot_radps2=traj.theta_ddot_radps2,
        v_cmd_mps=traj.v_cmd_mps,
        status=status,
        iterations_angular=it_ang,
        iterations_velocity=it_vel,
        solve_time_s=time.perf_counter() - t_start,
        max_violation_m=violation,
        max_bound_violation=bounds,
        cost_terms=cost_terms(scene, traj),
        solver=solver,
        message=message,
        max_slack_m=max_slack_m,
        qp_solves=stats.qp_solves,
        qp_time_s=stats.qp_time_s,
        build_time_s=stats.build_time_s,
    )
