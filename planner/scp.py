"""Pieces shared by the AM and joint SCP solvers: geometry, cost, OSQP with a fixed pattern.

Collision constraints. The ego is a union of circles on its axis, every obstacle a union of
circles. For an ego circle centre ``p`` and an obstacle circle centre ``o`` with combined radius
``R`` the true constraint is ``‖p - o‖² ≥ R²``. Around the guess ``p̄`` (``d̄ = ‖p̄ - o‖``,
``n̄ = (p̄ - o)/d̄``) its linearization ``n̄ᵀ(p - p̄) + (d̄² - R²)/(2 d̄) ≥ -s`` is the paper's
``2(p̄-o)ᵀ(p-p̄) + d̄² - R² ≥ 0`` scaled by ``1/(2 d̄)`` (so the slack ``s`` is in metres); since
``‖·‖²`` is convex it is a conservative restriction whenever ``p`` is affine in the variables.
For a guess inside the circle (``d̄ < R``) the tangent half-plane ``nᵀ(p - o) ≥ R`` is used
instead (the two agree at ``d̄ = R``; the paper's form is unbounded as ``d̄ → 0``); when the
guess is deep inside (``d̄ < R/2``) and on the other side of the obstacle than the ego is now,
the normal ``n`` of the current relative position (step 0) is used: a cold guess driving
through a lead vehicle would otherwise get a normal pointing through it. The QP radius carries
a small back-off (``solver.collision_backoff_m``) for inexact solves.

To keep the QP's sparsity fixed, each step has ``K`` collision *slots* (rows). Every iteration
the slots are filled with the ``K`` (ego circle, obstacle) pairs of smallest true clearance at
that step along the guess (per pair the obstacle's nearest circle); unused slots are disabled
by infinite bounds. The true violation is always checked over *all* circles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from planner.models import ActuatorModel, Trajectory, angular_maps, rollout
from planner.problem import (
    AnyObstacle,
    EgoState,
    Goal,
    Limits,
    PlannerConfig,
    SolverSettings,
    StaticCircles,
    check_horizon,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@dataclass(frozen=True)
class Scene:
    """Everything one solve needs, as arrays (built once per tick).

    Positions are relative to ``origin`` (the ego's position at the stamp), so the QP data
    stay of the size of the horizon however far the car has driven; plans add it back.
    """

    config: PlannerConfig
    actuator: ActuatorModel
    state: tuple[float, float, float, float, float]
    goal: tuple[float, float, float]
    v_cmd_prev_mps: float
    origin: tuple[float, float]
    obstacle_centres: FloatArray  # (N+1, C, 2)
    obstacle_radius_m: FloatArray  # (C,) obstacle radius + ego circle radius
    obstacle_group: IntArray  # (C,) index of the obstacle each circle belongs to
    group_slices: tuple[slice, ...]
    # a scipy cKDTree for static obstacles (in world coordinates, i.e. before subtracting
    # ``origin``, so one tree serves every tick), else None
    group_trees: tuple[Any, ...]
    free_side: FloatArray  # (C, 2) unit vector towards the drivable side, 0 if none
    ego_offsets_m: FloatArray  # (E,)
    t_theta: FloatArray
    t_rate: FloatArray
    #: nearest circles of the few trajectories an iteration looks at more than once
    #: (keyed by identity; a trajectory is immutable), see :func:`nearest_circles`
    _nearest: dict[int, tuple[Trajectory, tuple[FloatArray, IntArray]]] = field(
        default_factory=dict, init=False, compare=False, repr=False
    )

    @property
    def n_steps(self) -> int:
        return self.config.horizon_steps

    @property
    def dt_s(self) -> float:
        return self.config.dt_s


def make_scene(
    config: PlannerConfig,
    actuator: ActuatorModel,
    *,
    ego: EgoState,
    goal: Goal,
    obstacles: Sequence[AnyObstacle],
    v_cmd_prev_mps: float | None = None,
    maps: tuple[FloatArray, FloatArray] | None = None,
    tree_cache: dict[int, tuple[StaticCircles, Any]] | None = None,
) -> Scene:
    """Validate the horizon of the obstacles and flatten them into circle arrays.

    ``tree_cache`` (kept by the caller across ticks) holds the k-d tree of every static
    obstacle object seen, so a road edge passed again is not re-indexed every tick.
    """
    n = config.horizon_steps
    check_horizon(obstacles, n)
    centres, radii, groups, slices, trees, sides = [], [], [], [], [], []
    start = 0
    for k, obs in enumerate(obstacles):
        c = obs.centres(n + 1) - np.array([ego.x_m, ego.y_m])
        trees.append(_static_tree(obs, tree_cache) if isinstance(obs, StaticCircles) else None)
        if isinstance(obs, StaticCircles) and obs.free_side_x is not None:
            sides.append(np.stack([obs.free_side_x, np.asarray(obs.free_side_y)], axis=-1))
        else:
            sides.append(np.zeros((c.shape[1], 2)))
        centres.append(c)
        radii.append(np.full(c.shape[1], obs.radius_m))
        groups.append(np.full(c.shape[1], k))
        slices.append(slice(start, start + c.shape[1]))
        start += c.shape[1]
    if centres:
        all_centres = np.concatenate(centres, axis=1)
        all_radii = np.concatenate(radii)
        all_groups = np.concatenate(groups)
    else:
        all_centres = np.zeros((n + 1, 0, 2))
        all_radii = np.zeros(0)
        all_groups = np.zeros(0, dtype=np.intp)
    # the goal heading is taken as the representative nearest the current heading
    dth = math.remainder(goal.theta_rad - ego.theta_rad, 2 * math.pi)
    if maps is None:
        maps = angular_maps(n, config.dt_s)
    return Scene(
        config=config,
        actuator=actuator,
        state=(0.0, 0.0, ego.theta_rad, ego.theta_dot_radps, ego.v_mps),
        goal=(goal.x_m - ego.x_m, goal.y_m - ego.y_m, ego.theta_rad + dth),
        origin=(ego.x_m, ego.y_m),
        v_cmd_prev_mps=ego.v_mps if v_cmd_prev_mps is None else float(v_cmd_prev_mps),
        obstacle_centres=all_centres,
        obstacle_radius_m=all_radii + config.ego.circle_radius_m,
        obstacle_group=all_groups.astype(np.intp),
        group_slices=tuple(slices),
        group_trees=tuple(trees),
        free_side=np.concatenate(sides) if sides else np.zeros((0, 2)),
        ego_offsets_m=np.asarray(config.ego.circle_offsets_m, dtype=float),
        t_theta=maps[0],
        t_rate=maps[1],
    )


#: static obstacles whose trees a planner keeps (a scene has a handful: the road edges)
_TREE_CACHE = 64


def _static_tree(obs: StaticCircles, cache: dict[int, tuple[StaticCircles, Any]] | None) -> Any:
    """The k-d tree of a static obstacle's circle centres (world coordinates)."""
    hit = None if cache is None else cache.get(id(obs))
    if hit is not None and hit[0] is obs:
        return hit[1]
    tree = cKDTree(np.stack([obs.centre_x_m, obs.centre_y_m], axis=-1))
    if cache is not None:
        if len(cache) >= _TREE_CACHE:
            cache.pop(next(iter(cache)))
        cache[id(obs)] = (obs, tree)
    return tree


def ego_centres(traj: Trajectory, offsets_m: FloatArray) -> FloatArray:
    """Ego circle centres ``(N+1, E, 2)``."""
    c, s = np.cos(traj.theta_rad), np.sin(traj.theta_rad)
    cx = traj.x_m[:, None] + offsets_m[None, :] * c[:, None]
    cy = traj.y_m[:, None] + offsets_m[None, :] * s[:, None]
    return np.stack([cx, cy], axis=-1)


def nearest_per_group(scene: Scene, traj: Trajectory, k: int = 1) -> tuple[FloatArray, IntArray]:
    """The ``k`` nearest circles of every obstacle for every step ``1..N`` and ego circle.

    Returns ``(clearance, index)`` of shape ``(N, E, G, k)``: true clearance ``‖p - o‖ - R``
    and the circle's column in ``obstacle_centres`` (``+inf``/``0`` where a group has fewer
    than ``k`` circles). Static obstacles (road edges, hundreds of circles) are searched with a
    k-d tree built once per scene; moving ones (a few circles each) densely.
    """
    ego = ego_centres(traj, scene.ego_offsets_m)[1:]
    n, n_ego = ego.shape[:2]
    n_groups = len(scene.group_slices)
    clear = np.full((n, n_ego, n_groups, k), np.inf)
    index = np.zeros((n, n_ego, n_groups, k), dtype=np.intp)
    for g, (sl, tree) in enumerate(zip(scene.group_slices, scene.group_trees, strict=True)):
        size = sl.stop - sl.start
        kk = min(k, size)
        radius = scene.obstacle_radius_m[sl.start]
        if tree is not None:
            dist, idx = tree.query(ego.reshape(-1, 2) + np.asarray(scene.origin), k=kk)
            dist = np.asarray(dist, dtype=float).reshape(n, n_ego, kk)
            idx = np.asarray(idx, dtype=np.intp).reshape(n, n_ego, kk)
        else:
            obs = scene.obstacle_centres[1:, sl]  # (N, size, 2)
            diff = ego[:, :, None, :] - obs[:, None, :, :]
            all_dist = np.hypot(diff[..., 0], diff[..., 1])
            idx = np.argsort(all_dist, axis=2)[:, :, :kk]
            dist = np.take_along_axis(all_dist, idx, axis=2)
        clear[:, :, g, :kk] = dist - radius
        index[:, :, g, :kk] = idx + sl.start
    return clear, index


#: trajectories whose nearest circles a scene keeps (an SCP iteration needs two or three)
_NEAREST_CACHE = 4


def nearest_circles(scene: Scene, traj: Trajectory) -> tuple[FloatArray, IntArray]:
    """:func:`nearest_per_group` with ``k = 1``, computed once per trajectory and scene.

    Slot selection, the merit of a step and the violation check all look at the same few
    trajectories (the guess, the candidate); the k-d tree queries against the road edges were
    the largest Python cost of a tick before this cache.
    """
    hit = scene._nearest.get(id(traj))
    if hit is not None and hit[0] is traj:
        return hit[1]
    result = nearest_per_group(scene, traj)
    if len(scene._nearest) >= _NEAREST_CACHE:
        scene._nearest.pop(next(iter(scene._nearest)))
    scene._nearest[id(traj)] = (traj, result)
    return result


def max_violation_m(scene: Scene, traj: Trajectory) -> float:
    """Largest penetration of the true collision constraints (``0`` if none)."""
    if not scene.group_slices:
        return 0.0
    clear, _ = nearest_circles(scene, traj)
    return float(max(0.0, -np.min(clear)))


def merit(scene: Scene, traj: Trajectory, slack_weight: float) -> float:
    """True cost plus the slack penalty the QPs use, on the true per-step penetration."""
    total = cost_terms(scene, traj)["total"]
    if not scene.group_slices:
        return total
    clear, _ = nearest_circles(scene, traj)
    penetration = np.maximum(-clear.min(axis=(1, 2, 3)), 0.0)
    return total + slack_weight * float(penetration @ penetration)


@dataclass(frozen=True)
class Slots:
    """The filled collision slots, flattened to ``N*K`` rows (row ``r`` is step ``r // K``)."""

    active: NDArray[np.bool_]
    step: IntArray  # 0-based input index (state index step+1)
    ego_offset_m: FloatArray
    normal: FloatArray  # (N*K, 2)
    margin_m: FloatArray  # (d̄² - R²)/(2 d̄)


def select_slots(scene: Scene, traj: Trajectory, k_slots: int) -> Slots:
    """Fill each step's ``k_slots`` rows with the closest (ego circle, obstacle) pairs."""
    n = scene.n_steps
    n_ego = len(scene.ego_offsets_m)
    rows = n * k_slots
    active = np.zeros(rows, dtype=bool)
    step = np.repeat(np.arange(n), k_slots)
    ego_off = np.zeros(rows)
    normal = np.zeros((rows, 2))
    margin = np.zeros(rows)
    if not scene.group_slices:
        return Slots(active, step, ego_off, normal, margin)
    # nearest circle of every obstacle for every (step, ego circle): (N, E, G)
    best_clear, best_c = (a[..., 0] for a in nearest_circles(scene, traj))
    n_pairs = n_ego * len(scene.group_slices)
    flat_clear = best_clear.reshape(n, n_pairs)
    flat_c = best_c.reshape(n, n_pairs)
    flat_e = np.broadcast_to(np.arange(n_ego)[:, None], (n_ego, len(scene.group_slices)))
    flat_e = np.broadcast_to(flat_e.reshape(1, n_pairs), (n, n_pairs))
    take = min(k_slots, n_pairs)
    if n_pairs > k_slots:
        order = np.argpartition(flat_clear, take - 1, axis=1)[:, :take]
    else:
        order = np.broadcast_to(np.arange(n_pairs), (n, n_pairs))
    c_sel = np.take_along_axis(flat_c, order, axis=1)
    e_sel = np.take_along_axis(flat_e, order, axis=1)
    steps = np.broadcast_to(np.arange(n)[:, None], (n, take))
    all_ego = ego_centres(traj, scene.ego_offsets_m)
    p = all_ego[1:][steps, e_sel]  # (N, take, 2)
    o = scene.obstacle_centres[1:][steps, c_sel]
    # the QPs keep a small back-off so that the residual of an inexact (ADMM) solve and of the
    # quadratic slack penalty stays inside it; the true check uses the real radius
    radius = scene.obstacle_radius_m[c_sel] + scene.config.solver.collision_backoff_m
    diff = p - o
    dist = np.maximum(np.hypot(diff[..., 0], diff[..., 1]), 1e-6)
    unit = diff / dist[..., None]
    # A guess deep inside a circle (d̄ < R/2) past the obstacle's centre gives a normal pointing
    # *through* it (opposite to the side the ego is on now, step 0). There the current side is
    # kept instead, with the tangent half-plane n₀ᵀ(p - o) ≥ R (a valid restriction too).
    diff0 = all_ego[0][e_sel] - scene.obstacle_centres[0][c_sel]
    dist0 = np.hypot(diff0[..., 0], diff0[..., 1])
    unit0 = diff0 / np.maximum(dist0, 1e-6)[..., None]
    inside = dist < radius
    use0 = (dist < 0.5 * radius) & (dist0 >= radius) & (np.sum(unit * unit0, axis=-1) < 0.0)
    unit = np.where(use0[..., None], unit0, unit)
    # a guess beyond a road edge (on the far side of the wall of circles) keeps the normal
    # towards the road, so the restriction pulls it back instead of pushing it further out
    side = scene.free_side[c_sel]
    wrong_side = np.sum(unit * side, axis=-1) < 0.0
    unit = np.where(wrong_side[..., None], side, unit)
    row_idx = (steps * k_slots + np.arange(take)[None, :]).ravel()
    active[row_idx] = True
    ego_off[row_idx] = scene.ego_offsets_m[e_sel].ravel()
    normal[row_idx] = unit.reshape(-1, 2)
    # outside: the paper's linearization of -‖p - o‖² + R² ≤ 0 scaled by 1/(2 d̄); inside it
    # would demand (R² - d̄²)/(2 d̄) → ∞ as d̄ → 0, so the tangent half-plane is used (the two
    # agree at d̄ = R)
    paper = (dist**2 - radius**2) / (2 * dist)
    tangent = np.sum(unit * diff, axis=-1) - radius
    margin[row_idx] = np.where(inside | wrong_side, tangent, paper).ravel()
    return Slots(active, step, ego_off, normal, margin)


def jerk_matrix(n_steps: int) -> FloatArray:
    """Second difference ``D`` (``N-1 x N``); term ``j`` is ``u_{j-1} - 2u_j + u_{j+1}``."""
    d = np.zeros((max(n_steps - 1, 0), n_steps))
    j = np.arange(n_steps - 1)
    d[j, j] = -2.0
    d[j, j + 1] = 1.0
    d[j[1:], j[1:] - 1] = 1.0
    return d


def cost_terms(scene: Scene, traj: Trajectory) -> dict[str, float]:
    """The true cost of a trajectory, split into its terms."""
    w = scene.config.weights
    dt = scene.dt_s
    yaw = w.yaw_accel * float(np.sum(traj.theta_ddot_radps2**2))
    u = np.concatenate(([scene.v_cmd_prev_mps], traj.v_cmd_mps))
    jerk = w.jerk * float(np.sum(((u[:-2] - 2 * u[1:-1] + u[2:]) / dt**2) ** 2))
    xf, yf, thf = scene.goal
    terminal = (
        w.terminal_x * (traj.x_m[-1] - xf) ** 2
        + w.terminal_y * (traj.y_m[-1] - yf) ** 2
        + w.terminal_theta * (traj.theta_rad[-1] - thf) ** 2
    )
    return {
        "yaw_accel": yaw,
        "jerk": jerk,
        "terminal": float(terminal),
        "total": yaw + jerk + float(terminal),
    }


def bound_violation(scene: Scene, traj: Trajectory) -> float:
    """Largest violation of box, acceleration and curvature bounds (each in its unit)."""
    lim = scene.config.limits
    dt = scene.dt_s
    v_prev = traj.v_mps[:-1]
    bounded = traj.v_cmd_mps if lim.accel_bound == "command" else traj.v_mps[1:]
    accel = (bounded - v_prev) / dt
    rate = traj.theta_dot_radps[1:]
    # the bounds the solvers enforce, including the decay allowance for an initial yaw rate
    # above the limits (see yaw_rate_limit)
    rate_lim = yaw_rate_limit(scene, traj.v_mps[1:])
    parts = [
        np.abs(traj.theta_ddot_radps2) - lim.yaw_accel_max_radps2,
        traj.v_cmd_mps - lim.speed_max_mps,
        -traj.v_cmd_mps,
        accel - lim.accel_max_mps2,
        lim.accel_min_mps2 - accel,
        np.abs(rate) - rate_lim,
    ]
    return float(max(0.0, *(float(np.max(p)) for p in parts)))


def yaw_rate_limit(scene: Scene, v_mps: FloatArray) -> FloatArray:
    """``min(θ̇_max, κ_max v)`` at steps ``1..N``, widened to what is reachable from ``θ̇_0``.

    If the current yaw rate already exceeds the bound (a slow vehicle turning), the hardest
    possible yaw deceleration defines the bound until it is met, so the QP stays feasible.
    """
    lim = scene.config.limits
    base = np.minimum(lim.yaw_rate_max_radps, lim.curvature_max_1pm * np.maximum(v_mps, 0.0))
    steps = np.arange(1, scene.n_steps + 1)
    reach = abs(scene.state[3]) - steps * scene.dt_s * lim.yaw_accel_max_radps2
    return np.asarray(np.maximum(base, reach + 1e-9), dtype=float)


def straight_guess(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """Cold start: no angular acceleration, commanded velocity = current speed (clipped)."""
    v = min(max(scene.state[4], 0.0), scene.config.limits.speed_max_mps)
    return np.zeros(scene.n_steps), np.full(scene.n_steps, v)


def goal_arc_guess(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """Cold start along the circular arc from the current pose through the goal position.

    The arc tangent to the heading through the goal (``κ = 2 Δy / (Δx² + Δy²)`` in the ego
    frame, the pure-pursuit arc) at the current speed: its yaw rate ``κ v`` (clipped to the
    yaw-rate and curvature bounds) is reached from ``θ̇_0`` at the largest yaw acceleration.
    On a curved road with the goal on the lane centre ahead this follows the lane; with the
    goal straight ahead it is the straight line.
    """
    lim = scene.config.limits
    n, dt = scene.n_steps, scene.dt_s
    _, _, th0, rate0, v0 = scene.state
    gx, gy, _ = scene.goal  # relative to the ego (scene origin)
    c, s = math.cos(th0), math.sin(th0)
    ahead, left = c * gx + s * gy, -s * gx + c * gy
    dist2 = ahead * ahead + left * left
    kappa = 2.0 * left / dist2 if dist2 > 1e-6 else 0.0
    kappa = min(max(kappa, -lim.curvature_max_1pm), lim.curvature_max_1pm)
    v = min(max(v0, 0.0), lim.speed_max_mps)
    omega = min(max(kappa * v, -lim.yaw_rate_max_radps), lim.yaw_rate_max_radps)
    return yaw_accel_towards(float(rate0), np.full(n, omega), lim, dt), np.full(n, v)


def yaw_accel_towards(rate0: float, targets: FloatArray, lim: Limits, dt: float) -> FloatArray:
    """``θ̈`` taking the yaw rate from ``rate0`` to ``targets[i]`` after each step ``i``, at
    most ``yaw_accel_max`` per step (where it cannot get there in one step, as close as it can).
    """
    theta_ddot = np.empty(targets.size)
    rate = rate0
    for i, target in enumerate(targets):
        step = (float(target) - rate) / dt
        theta_ddot[i] = min(max(step, -lim.yaw_accel_max_radps2), lim.yaw_accel_max_radps2)
        rate += theta_ddot[i] * dt
    return theta_ddot


def reachable_guess(
    scene: Scene, theta_ddot: FloatArray, v_cmd: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The guess with every ``v_c,i`` moved into its acceleration bound and ``[0, v_max]``.

    A warm guess is the previous plan shifted, but the measured speed ``v_0`` moved meanwhile:
    its first commands can break ``a_min Δt <= (v_c,i or v_i) - v_{i-1} <= a_max Δt``. The
    joint SCP's trust region on ``v_c`` is centred on the guess, so once it has shrunk a QP
    around such a guess is infeasible (measured: 0.12 m/s outside at a trust region of 1/128).
    The commands are clipped forward along the actuator model, so a guess that keeps its bounds
    is returned unchanged. Both solvers start from this guess (the comparison stays fair).
    """
    lim, dt = scene.config.limits, scene.dt_s
    lo_a, hi_a = lim.accel_min_mps2 * dt, lim.accel_max_mps2 * dt
    body = lim.accel_bound == "body"
    v_cmd = np.array(v_cmd, dtype=float)
    v_prev = float(scene.state[4])
    for i in range(v_cmd.size):
        m = float(scene.actuator.decay(np.array([v_prev]), dt)[0])
        # "body": v_i = m v_{i-1} + (1 - m) v_c,i, so the bound on v_c,i is 1/(1 - m) wider
        gain = 1.0 / max(1.0 - m, 1e-9) if body else 1.0
        lo = min(max(v_prev + gain * lo_a, 0.0), lim.speed_max_mps)
        hi = max(min(v_prev + gain * hi_a, lim.speed_max_mps), lo)
        v_cmd[i] = min(max(v_cmd[i], lo), hi)
        v_prev = m * v_prev + (1.0 - m) * v_cmd[i]
    return np.asarray(theta_ddot, dtype=float), v_cmd


def cold_guess(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The cold-start guess chosen by ``solver.cold_guess`` (``straight`` or ``goal_arc``)."""
    if scene.config.solver.cold_guess == "goal_arc":
        return goal_arc_guess(scene)
    return straight_guess(scene)


def braking_guess(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The cold guess's heading with the hardest braking its acceleration bound allows.

    Every ``v_c,i`` at the bottom of its bound (:func:`reachable_guess` of zero commands): to a
    standstill at ``a_min`` where the bound is on the body speed, at ``(1 - exp(-Δt/τ)) a_min``
    where it is the paper's on the command step. The MPC tries it when a cold start from
    :func:`cold_guess` fails (``solver.cold_retry_braking``): with a slower car ahead inside
    the straight guess's reach, the SCP from that guess can end stuck in the car (measured:
    occluded overtake seed 6, a van 27 m ahead 8.4 m/s slower: 30 iterations, 1.0 m into it),
    while from the braking guess, which starts collision-free, it finds the plan behind it.
    """
    lim, dt = scene.config.limits, scene.dt_s
    cold_theta_ddot, _ = cold_guess(scene)
    _, v_cmd = reachable_guess(scene, cold_theta_ddot, np.zeros(scene.n_steps))
    speed = roll(scene, cold_theta_ddot, v_cmd).v_mps
    # the cold guess's yaw rate, held inside |θ̇| <= min(θ̇_max, κ_max v) as the car slows
    # (kept as it was, a car braking to a stop would still be turning: spinning on the spot);
    # the cap lowered ahead of time where the speed drops faster than θ̈_max can follow
    cap = np.minimum(lim.yaw_rate_max_radps, lim.curvature_max_1pm * speed[1:])
    for i in range(scene.n_steps - 2, -1, -1):
        cap[i] = min(cap[i], cap[i + 1] + lim.yaw_accel_max_radps2 * dt)
    rate0 = float(scene.state[3])
    cold_rate = np.empty(scene.n_steps)
    rate = rate0
    for i in range(scene.n_steps):
        rate += cold_theta_ddot[i] * dt
        cold_rate[i] = rate
    targets = np.clip(cold_rate, -cap, cap)
    return yaw_accel_towards(rate0, targets, lim, dt), v_cmd


def roll(scene: Scene, theta_ddot: FloatArray, v_cmd: FloatArray) -> Trajectory:
    """Rollout of the full model from the scene's state."""
    return rollout(scene.state, theta_ddot, v_cmd, scene.actuator, scene.dt_s)


def slot_coefficients(
    traj: Trajectory, slots: Slots, with_theta: bool
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Coefficients of the slot rows on ``(x_i, y_i, θ_i)`` and their lower bounds.

    Row: ``n̄x x_i + n̄y y_i + c_θ θ_i + s_i ≥ n̄ᵀ p̄_lin - h̄`` with ``c_θ`` the derivative of
    the ego circle's centre offset along the heading (zero when ``θ`` is fixed). Disabled slots
    have zero coefficients and a ``-inf`` bound.
    """
    i = slots.step + 1
    nx = slots.normal[:, 0] * slots.active
    ny = slots.normal[:, 1] * slots.active
    th = traj.theta_rad[i]
    if with_theta:
        ct = slots.ego_offset_m * (-nx * np.sin(th) + ny * np.cos(th))
    else:
        ct = np.zeros_like(nx)
    rhs = nx * traj.x_m[i] + ny * traj.y_m[i] + ct * th - slots.margin_m
    return nx, ny, ct, np.where(slots.active, rhs, -np.inf)


def cost_tolerance(settings: SolverSettings, cost: float) -> float:
    """The ε of Algorithm 1 at cost ``cost``: relative, with an absolute floor."""
    return max(settings.cost_tolerance * abs(cost), settings.cost_tolerance_abs)


@dataclass(frozen=True)
class Step:
    """The outcome of one QP step of an SCP (AM's angular layer or the joint QP)."""

    traj: Trajectory  # the trajectory kept: the candidate if accepted, else the guess
    accepted: bool
    #: accepted, and the true cost changed by at most ε: the SCP has converged in this layer
    stationary: bool


#: a violation that shrank by less than this fraction in an iteration counts as not shrinking
STALLED_FRACTION = 0.1
#: stationary iterations in a row with :func:`collision_unavoidable` before an SCP gives up (one
#: was measured too few: the joint SCP left a 2.1 m violation after one and solved the overtake)
UNAVOIDABLE_STALLS = 2


def collision_unavoidable(
    settings: SolverSettings, violation_m: float, previous_m: float, slack_weight: float
) -> bool:
    """Whether a stationary SCP iteration made no progress on a collision it cannot remove.

    Called when an iteration left a true violation and changed the cost by at most ε: the
    slack weight is already at ``solver.slack_weight_max``, the violation is larger than the
    QPs' back-off (``solver.collision_backoff_m``, what an inexact ADMM solve can leave and a
    few more iterations usually remove) and it shrank by less than 10 % in this iteration.
    After :data:`UNAVOIDABLE_STALLS` such iterations in a row the SCP stops (``infeasible``).
    A scene with no collision-free plan (a lead braking harder than the planner's model can)
    otherwise ran to ``solver.max_iterations`` with every QP at thousands of OSQP iterations
    (the penalty dominates the QP: measured 225 OSQP iterations at slack weight 10, 16 850 at
    100 on one such angular QP) and was reported as an OSQP failure.
    """
    return (
        slack_weight >= settings.slack_weight_max
        and violation_m > settings.collision_backoff_m
        and violation_m >= (1.0 - STALLED_FRACTION) * previous_m
    )


def unavoidable_message(violation_m: float, slack_weight: float) -> str:
    """The reason given for a solve stopped by :func:`collision_unavoidable`."""
    return (
        f"collision unavoidable near this guess: true violation {violation_m:.3f} m with the "
        f"slack weight at its maximum ({slack_weight:g}) and the iterations stationary"
    )


@dataclass
class SlackSchedule:
    """The outer loop's slack weight and its stop for an unavoidable collision (AM and joint).

    After each SCP iteration :meth:`after` grows the weight by ``solver.slack_growth`` (up to
    ``solver.slack_weight_max``) while a true collision constraint is violated, and returns the
    ``infeasible`` message once :func:`collision_unavoidable` held for
    :data:`UNAVOIDABLE_STALLS` stationary iterations in a row.
    """

    settings: SolverSettings
    violation_prev_m: float
    weight: float = field(init=False)
    stalls: int = 0

    def __post_init__(self) -> None:
        self.weight = self.settings.slack_weight

    def after(self, *, stationary: bool, violation_m: float) -> str | None:
        """``None``: go on; else the reason to stop as ``infeasible``."""
        s = self.settings
        stalled = stationary and collision_unavoidable(
            s, violation_m, self.violation_prev_m, self.weight
        )
        self.stalls = self.stalls + 1 if stalled else 0
        if self.stalls >= UNAVOIDABLE_STALLS:
            # stationary at the largest penalty with a collision left, twice in a row: more
            # iterations do not remove it (a lead braking harder than the model can follow)
            return unavoidable_message(violation_m, self.weight)
        self.violation_prev_m = violation_m
        if violation_m > s.violation_tolerance_m:
            self.weight = min(self.weight * s.slack_growth, s.slack_weight_max)
        return None


def take_step(scene: Scene, traj: Trajectory, candidate: Trajectory, slack_weight: float) -> Step:
    """Keep ``candidate`` if the true merit (cost + slack penalty) did not grow.

    The step acceptance of every QP solved on a linearized model (AM's angular layer, the
    joint QP); the caller shrinks its trust region when a step is rejected.
    """
    before = merit(scene, traj, slack_weight)
    accepted = merit(scene, candidate, slack_weight) <= before + 1e-9 * max(1.0, before)
    if not accepted:
        return Step(traj, False, False)
    j_before = cost_terms(scene, traj)["total"]
    j_after = cost_terms(scene, candidate)["total"]
    stationary = abs(j_after - j_before) <= cost_tolerance(scene.config.solver, j_before)
    return Step(candidate, True, stationary)
