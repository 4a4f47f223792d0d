"""Pieces shared by the AM and joint SCP solvers: geometry, cost, collision rows, steps.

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
a small back-off (``solver.collision_backoff_m``).

Every (ego circle, obstacle circle) pair at every step gets its row unless it provably cannot
bind: each layer bounds how far an ego circle can move from the guess within its own
constraints (:func:`collision_rows`' ``reach_m``), and a row whose clearance at the guess is
larger is redundant in that QP. Road edges (:class:`~planner.problem.RoadEdge`) are half-planes:
per step and ego circle the nearest edge segment on its left and on its right.
The true violation is always checked against every circle and every edge segment.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from planner import kernels
from planner.models import (
    ActuatorModel,
    FirstOrderActuator,
    LinearActuator,
    Trajectory,
    angular_maps,
    rollout,
)
from planner.problem import (
    AnyObstacle,
    EgoState,
    Goal,
    Limits,
    Obstacle,
    PlannerConfig,
    RoadEdge,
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
    # W of the terminal position cost eᵀ W e (planner.problem.Weights.terminal_matrix)
    terminal_w: FloatArray
    v_cmd_prev_mps: float
    origin: tuple[float, float]
    obstacle_centres: FloatArray  # (N+1, C, 2)
    obstacle_radius_m: FloatArray  # (C,) obstacle radius + ego circle radius
    obstacle_group: IntArray  # (C,) index of the obstacle each circle belongs to
    group_slices: tuple[slice, ...]
    # a scipy cKDTree for static obstacles (in world coordinates, i.e. before subtracting
    # ``origin``, so one tree serves every tick), else None
    group_trees: tuple[Any, ...]
    # road edge segments relative to ``origin``: start, end, unit normal towards the road
    # (each (S, 2)) and the edge each belongs to (S,)
    edge_start: FloatArray
    edge_end: FloatArray
    edge_normal: FloatArray
    edge_dir: FloatArray  # (S, 2) end - start
    edge_inv_length2: FloatArray  # (S,)
    edge_end_reach: FloatArray  # (S,) EDGE_END_M as a fraction of each segment's length
    ego_offsets_m: FloatArray  # (E,)
    ego_radius_m: float
    # the moving obstacles as vehicles, for the following distance (planner.problem.Safety):
    # reference point relative to ``origin`` and unit heading at every sample ((N+1, V, 2)),
    # speed ((N+1, V), from the predicted trajectory), distance of the rear and front bumper
    # from the reference point along the heading and radius ((V,))
    vehicle_pos: FloatArray
    vehicle_dir: FloatArray
    vehicle_speed: FloatArray
    vehicle_rear_m: FloatArray
    vehicle_front_m: FloatArray
    vehicle_radius_m: FloatArray
    # the ego braking at Safety.ego_brake_mps2 from now: body speed and distance travelled at
    # steps 1..N ((N,)), the profile whose following shortfall every plan may keep
    brake_speed: FloatArray
    brake_distance: FloatArray
    #: how far any plan's ego circle can be from any other plan's at the same step
    reach_m: float
    t_theta: FloatArray
    t_rate: FloatArray
    #: per-trajectory values (ego centres, clearances, cost) of the few trajectories an
    #: iteration looks at more than once, keyed by identity (a trajectory is not changed once
    #: made), see :func:`_cached`
    _cache: dict[tuple[str, int], tuple[Trajectory, Any]] = field(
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
    """Validate the horizon of the obstacles and flatten them into circle and segment arrays.

    ``tree_cache`` (kept by the caller across ticks) holds the k-d tree of every static
    obstacle object seen, so a large static obstacle passed again is not re-indexed every tick.
    Road edge segments farther from the ego than it can travel within the horizon are left out
    (they cannot bind).
    """
    n = config.horizon_steps
    check_horizon(obstacles, n)
    origin = np.array([ego.x_m, ego.y_m])
    centres, radii, groups, slices, trees = [], [], [], [], []
    seg_a: list[FloatArray] = []
    seg_b: list[FloatArray] = []
    seg_n: list[FloatArray] = []
    reach = travel_bound_m(config, ego.v_mps) + float(np.max(np.abs(config.ego.circle_offsets_m)))
    start = 0
    k = 0
    vehicles: list[Obstacle] = []
    for obs in obstacles:
        if isinstance(obs, Obstacle):
            vehicles.append(obs)
        if isinstance(obs, RoadEdge):
            a, b, normal = obs.segments()
            a, b = a - origin, b - origin
            # an ego circle's centre gets within `reach`; the circle and its margins further
            solver = config.solver
            keep_out = (
                config.ego.circle_radius_m + solver.collision_backoff_m + solver.edge_margin_m
            )
            near = _segment_distance(np.zeros((1, 2)), a, b)[0] <= reach + keep_out + 1.0
            seg_a.append(a[near])
            seg_b.append(b[near])
            seg_n.append(normal[near])
            continue
        c = obs.centres(n + 1) - origin
        trees.append(_static_tree(obs, tree_cache) if isinstance(obs, StaticCircles) else None)
        centres.append(c)
        radii.append(np.full(c.shape[1], obs.radius_m))
        groups.append(np.full(c.shape[1], k))
        slices.append(slice(start, start + c.shape[1]))
        start += c.shape[1]
        k += 1
    if centres:
        all_centres = np.concatenate(centres, axis=1)
        all_radii = np.concatenate(radii)
        all_groups = np.concatenate(groups)
    else:
        all_centres = np.zeros((n + 1, 0, 2))
        all_radii = np.zeros(0)
        all_groups = np.zeros(0, dtype=np.intp)

    def cat(parts: list[FloatArray], shape: tuple[int, ...]) -> FloatArray:
        return np.concatenate(parts) if parts else np.zeros(shape)

    edge_a, edge_b = cat(seg_a, (0, 2)), cat(seg_b, (0, 2))
    length2 = np.maximum(np.sum((edge_b - edge_a) ** 2, axis=-1), 1e-18)
    # the goal heading is taken as the representative nearest the current heading
    dth = math.remainder(goal.theta_rad - ego.theta_rad, 2 * math.pi)
    if maps is None:
        maps = angular_maps(n, config.dt_s)
    veh = _vehicle_arrays(vehicles, origin, n, config.dt_s)
    brake_speed, brake_distance = _braking_profile(config, actuator, ego.v_mps)
    return Scene(
        config=config,
        actuator=actuator,
        state=(0.0, 0.0, ego.theta_rad, ego.theta_dot_radps, ego.v_mps),
        goal=(goal.x_m - ego.x_m, goal.y_m - ego.y_m, ego.theta_rad + dth),
        terminal_w=config.weights.terminal_matrix(goal.theta_rad),
        origin=(ego.x_m, ego.y_m),
        v_cmd_prev_mps=ego.v_mps if v_cmd_prev_mps is None else float(v_cmd_prev_mps),
        obstacle_centres=all_centres,
        obstacle_radius_m=all_radii + config.ego.circle_radius_m,
        obstacle_group=all_groups.astype(np.intp),
        group_slices=tuple(slices),
        group_trees=tuple(trees),
        edge_start=edge_a,
        edge_end=edge_b,
        edge_normal=cat(seg_n, (0, 2)),
        edge_dir=edge_b - edge_a,
        edge_inv_length2=1.0 / length2,
        edge_end_reach=EDGE_END_M / np.sqrt(length2),
        ego_offsets_m=np.asarray(config.ego.circle_offsets_m, dtype=float),
        ego_radius_m=config.ego.circle_radius_m,
        vehicle_pos=veh[0],
        vehicle_dir=veh[1],
        vehicle_speed=veh[2],
        vehicle_rear_m=veh[3],
        vehicle_front_m=veh[4],
        vehicle_radius_m=veh[5],
        brake_speed=brake_speed,
        brake_distance=brake_distance,
        reach_m=2.0 * reach,
        t_theta=maps[0],
        t_rate=maps[1],
    )


def _vehicle_arrays(
    vehicles: Sequence[Obstacle], origin: FloatArray, n: int, dt: float
) -> tuple[FloatArray, ...]:
    """The :class:`Scene`'s ``vehicle_*`` arrays of the moving obstacles."""
    count = len(vehicles)
    pos = np.zeros((n + 1, count, 2))
    heading = np.zeros((n + 1, count, 2))
    speed = np.zeros((n + 1, count))
    rear, front, radius = np.zeros(count), np.zeros(count), np.zeros(count)
    for j, obs in enumerate(vehicles):
        pos[:, j, 0] = obs.x_m - origin[0]
        pos[:, j, 1] = obs.y_m - origin[1]
        heading[:, j, 0] = np.cos(obs.theta_rad)
        heading[:, j, 1] = np.sin(obs.theta_rad)
        step = np.hypot(np.diff(obs.x_m), np.diff(obs.y_m)) / dt
        speed[:, j] = np.concatenate((step, step[-1:])) if step.size else 0.0
        off = np.asarray(obs.circle_offsets_m, dtype=float)
        rear[j], front[j], radius[j] = (
            off.min() - obs.radius_m,
            off.max() + obs.radius_m,
            obs.radius_m,
        )
    return pos, heading, speed, rear, front, radius


def _braking_profile(
    config: PlannerConfig, actuator: ActuatorModel, v0_mps: float
) -> tuple[FloatArray, FloatArray]:
    """Body speed and distance at steps ``1..N`` of the ego braking at
    ``safety.ego_brake_mps2`` from ``v0_mps``, or as hard as the plan's own bounds let it where
    they allow less: the acceleration bound (on the command step, the body follows by
    ``1 - m`` of it) and ``v_c >= 0``."""
    n, dt = config.horizon_steps, config.dt_s
    lim = config.limits
    brake = config.safety.ego_brake_mps2
    speed = np.empty(n)
    v = float(v0_mps)
    for i in range(n):
        m = float(actuator.decay(np.array([v]), dt)[0])
        bound = lim.accel_min_mps2 * dt * (1.0 if lim.accel_bound == "body" else 1.0 - m)
        v = max(v - brake * dt, v + bound, m * v, 0.0)
        speed[i] = v
    return speed, np.cumsum(speed) * dt


def travel_bound_m(config: PlannerConfig, v0_mps: float) -> float:
    """How far the ego's reference point can get within the horizon under the speed bounds."""
    lim = config.limits
    t = np.arange(1, config.horizon_steps + 1) * config.dt_s
    speed = np.minimum(max(lim.speed_max_mps, v0_mps), v0_mps + lim.accel_max_mps2 * t)
    return float(np.sum(speed) * config.dt_s)


def speed_envelope(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """Lowest and highest body speed ``v[1..N]`` any plan can have (the acceleration bounds).

    Under either acceleration bound the body speed changes by at most ``[a_min, a_max] Δt`` a
    step (with the bound on the command, by ``1 - m`` of that), and it stays in
    ``[0, max(v_max, v_0)]``.
    """
    lim = scene.config.limits
    v0 = float(scene.state[4])
    t = np.arange(1, scene.n_steps + 1) * scene.dt_s
    lo = np.maximum(v0 + lim.accel_min_mps2 * t, 0.0)
    hi = np.minimum(v0 + lim.accel_max_mps2 * t, max(lim.speed_max_mps, v0))
    return lo, hi


def _segment_distance(p: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distance of each point ``p[..., 2]`` to each segment ``a→b`` (``(S, 2)``): ``(..., S)``."""
    d = b - a
    length2 = np.maximum(np.sum(d * d, axis=-1), 1e-18)
    rel = p[..., None, :] - a
    t = np.clip(np.sum(rel * d, axis=-1) / length2, 0.0, 1.0)
    closest = rel - t[..., None] * d
    return np.asarray(np.hypot(closest[..., 0], closest[..., 1]), dtype=float)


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
    return kernels.ego_centres(traj.x_m, traj.y_m, traj.theta_rad, offsets_m)


def scene_ego_centres(scene: Scene, traj: Trajectory) -> FloatArray:
    """:func:`ego_centres` of ``traj``, computed once per trajectory and scene."""
    return _cached(scene, "ego", traj, lambda: ego_centres(traj, scene.ego_offsets_m))


#: per-trajectory values a scene keeps: an SCP iteration looks at two or three trajectories
#: (the guess, the candidates), each for its ego centres, clearances and cost
_CACHE_ENTRIES = 32


def _cached(scene: Scene, name: str, traj: Trajectory, make: Any) -> Any:
    """A per-trajectory value kept by the scene (keyed by identity: trajectories are not
    changed once made); the few an SCP iteration looks at more than once."""
    key = (name, id(traj))
    hit = scene._cache.get(key)
    if hit is not None and hit[0] is traj:
        return hit[1]
    value = make()
    if len(scene._cache) >= _CACHE_ENTRIES:
        scene._cache.pop(next(iter(scene._cache)))
    scene._cache[key] = (traj, value)
    return value


def circle_clearance(scene: Scene, traj: Trajectory) -> FloatArray:
    """``(N,)``: the smallest true clearance ``‖p - o‖ - R`` of any ego and obstacle circle
    at each step ``1..N`` (``+inf`` without obstacles). Computed once per trajectory."""

    def make() -> FloatArray:
        ego = scene_ego_centres(scene, traj)[1:]
        return kernels.circle_clearance(ego, scene.obstacle_centres[1:], scene.obstacle_radius_m)

    clearance: FloatArray = _cached(scene, "circles", traj, make)
    return clearance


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


def edge_clearance(scene: Scene, traj: Trajectory) -> tuple[FloatArray, IntArray]:
    """Signed clearance of every ego circle to the nearest road edge on its right and left.

    A segment counts where the circle's projection falls on it or within ``EDGE_END_M`` of its
    ends. Returns ``(clearance, segment)`` of shape ``(N, E, 2)`` for steps ``1..N``: the
    distance of the circle to the nearest edge segment whose road side faces it from the
    right (``[..., 0]``) or the left (``[..., 1]``) of its heading, negative on the wrong side,
    less the ego radius; ``+inf``/``0`` where there is no such edge. Computed once per
    trajectory.
    """

    def make() -> tuple[FloatArray, IntArray]:
        return kernels.edge_clearance(
            scene_ego_centres(scene, traj)[1:],
            scene.edge_start,
            scene.edge_dir,
            scene.edge_normal,
            scene.edge_inv_length2,
            scene.edge_end_reach,
            np.ascontiguousarray(traj.theta_rad[1:]),
            scene.ego_radius_m,
        )

    return _cached(scene, "edges", traj, make)


#: a vehicle drives the ego's way when its heading is within 60° of the ego's
SAME_DIRECTION_COS = 0.5


@dataclass(frozen=True)
class Following:
    """The following-distance rule (:class:`~planner.problem.Safety`) at one trajectory.

    Each vehicle driving the ego's way keeps a box free of the ego's reference point: behind
    it (ahead of the ego), ``required`` long along the vehicle's heading and ``half`` wide
    about its axis; for a vehicle behind that the plan merges in front of, the box ahead of
    it. The ego is outside when either its gap along the vehicle's heading is at least the
    distance (the longitudinal face) or its offset from the vehicle's axis at least the half
    width (the lateral face): a lane change that leaves the vehicle's lane keeps the rule as
    well as a gap does. One entry per (step ``1..N``, vehicle): ``step`` (index into steps
    ``1..N``), ``vehicle``, ``ahead``, and the face of least penetration (the nearest way
    out, as a collision row takes the nearest circle's normal; the lateral face only once
    the ego is beside the vehicle's body, else the gap): its ``normal`` (``(R, 2)``, in
    which the ego's reference point moves out), ``slope`` (how the required distance grows
    with the ego's speed, zero on the lateral face) and ``penetration_m`` (negative outside;
    on the longitudinal face, less the ``allowed`` shortfall of braking at ``ego_brake_mps2``
    from now). ``shortfall_m = max(penetration, 0)`` is by how much the rule is broken.
    """

    step: IntArray
    vehicle: IntArray
    ahead: NDArray[np.bool_]
    normal: FloatArray
    slope: FloatArray
    penetration_m: FloatArray
    longitudinal: NDArray[np.bool_]  # the face is the gap (else the lateral offset)

    def __len__(self) -> int:
        return int(self.step.size)

    @property
    def shortfall_m(self) -> FloatArray:
        return np.asarray(np.maximum(self.penetration_m, 0.0), dtype=float)

    def select(self, keep: NDArray[np.bool_]) -> Following:
        """The entries where ``keep`` holds."""
        return Following(
            self.step[keep],
            self.vehicle[keep],
            self.ahead[keep],
            self.normal[keep],
            self.slope[keep],
            self.penetration_m[keep],
            self.longitudinal[keep],
        )


def following(scene: Scene, traj: Trajectory) -> Following:
    """Where the following distance applies along ``traj`` and by how much it is kept.

    A vehicle counts when it drives the ego's way (:data:`SAME_DIRECTION_COS`): ahead of the
    ego always, behind only if the ego's reference point was outside its corridor (the two
    radii and ``safety.corridor_margin_m`` about its axis) at the plan's start, so the plan
    merges in front of it. Computed once per trajectory.
    """

    result: Following = _cached(scene, "following", traj, lambda: _following(scene, traj))
    return result


def _following(scene: Scene, traj: Trajectory) -> Following:
    safety = scene.config.safety
    n_veh = scene.vehicle_pos.shape[1]
    if not safety.following or n_veh == 0:
        none_i, none_f = np.zeros(0, dtype=np.intp), np.zeros(0)
        none_b = np.zeros(0, bool)
        return Following(none_i, none_i, none_b, np.zeros((0, 2)), none_f, none_f, none_b)
    th = traj.theta_rad
    ego_dir = np.stack((np.cos(th), np.sin(th)), axis=-1)  # (N+1, 2)
    ego = np.stack((traj.x_m, traj.y_m), axis=-1)
    t_v = scene.vehicle_dir  # (N+1, V, 2)
    rel = scene.vehicle_pos - ego[:, None, :]  # vehicle from ego
    along = np.einsum("ivk,ivk->iv", rel, t_v)  # > 0: the vehicle is ahead
    lateral = t_v[..., 0] * rel[..., 1] - t_v[..., 1] * rel[..., 0]  # of the vehicle, left of ego
    same_way = np.einsum("ivk,ik->iv", t_v, ego_dir) >= SAME_DIRECTION_COS
    half = scene.ego_radius_m + scene.vehicle_radius_m + safety.corridor_margin_m
    inside_now = np.abs(lateral[0]) < half
    ahead = along > 0.0
    applies = (same_way & (ahead | ~inside_now[None, :]))[1:]
    step, vehicle = np.nonzero(applies)
    i = step + 1
    a = ahead[i, vehicle]
    off = scene.ego_offsets_m
    ego_front = float(off.max()) + scene.ego_radius_m
    ego_rear = float(off.min()) - scene.ego_radius_m
    gap = np.where(
        a,
        along[i, vehicle] + scene.vehicle_rear_m[vehicle] - ego_front,
        -along[i, vehicle] + ego_rear - scene.vehicle_front_m[vehicle],
    )
    v_veh = scene.vehicle_speed[i, vehicle]

    def distance(v: FloatArray) -> tuple[FloatArray, FloatArray]:
        d = np.where(a, safety.lead_distance_m(v, v_veh), safety.rear_distance_m(v_veh, v))
        slope = np.where(
            a, safety.response_time_s + v / safety.ego_brake_mps2, -v / safety.lead_brake_mps2
        )
        return d, np.where(d > safety.distance_margin_m, slope, 0.0)

    required, slope = distance(traj.v_mps[i])
    # braking at ego_brake from now: the shortfall that even that leaves is allowed
    travelled = np.cumsum(traj.v_mps[1:]) * scene.dt_s
    brake_gap = gap + travelled[step] - scene.brake_distance[step]
    brake_required, _ = distance(scene.brake_speed[step])
    allowed = np.where(a, np.maximum(brake_required - brake_gap, 0.0), 0.0)
    long_pen = required - gap - allowed
    lat = lateral[i, vehicle]
    lat_pen = half[vehicle] - np.abs(lat)
    # sideways out only once the ego is beside the vehicle's body (their circles would pass):
    # from behind it, the way out of a lane the road edges may close is the gap
    beside = np.abs(lat) >= scene.ego_radius_m + scene.vehicle_radius_m[vehicle]
    longitudinal = (long_pen <= lat_pen) | ~beside
    tv = t_v[i, vehicle]
    left = np.stack((-tv[:, 1], tv[:, 0]), axis=-1)
    # out of the box: backwards (ahead) or forwards (behind) along the vehicle's heading, or
    # sideways away from its axis (the side the ego is on)
    away = np.where(lat > 0.0, -1.0, 1.0)[:, None] * left
    normal = np.where(longitudinal[:, None], np.where(a, -1.0, 1.0)[:, None] * tv, away)
    return Following(
        step,
        vehicle,
        a,
        normal,
        np.where(longitudinal, slope, 0.0),
        np.where(longitudinal, long_pen, lat_pen),
        longitudinal,
    )


def following_shortfall_m(scene: Scene, traj: Trajectory) -> float:
    """The largest shortfall of the following distance along ``traj`` (``0`` if kept)."""
    return float(following(scene, traj).shortfall_m.max(initial=0.0))


#: how far past the ends of its segments a road edge still constrains the ego (bridges the
#: gaps between the pieces of an edge sent as rows of circles, 2 m apart in the simulator)
EDGE_END_M = 2.5


def edge_margin_depth_m(scene: Scene, traj: Trajectory) -> float:
    """How deep ``traj`` reaches into the band the road-edge rows keep free inside the road
    (``solver.collision_backoff_m + solver.edge_margin_m``; beyond the edge included): the
    largest over steps and ego circles, ``0`` when it keeps the band or there is no edge."""
    if not len(scene.edge_start):
        return 0.0
    solver = scene.config.solver
    band = solver.collision_backoff_m + solver.edge_margin_m
    clearance, _ = edge_clearance(scene, traj)
    return float(np.maximum(band - clearance, 0.0).max(initial=0.0))


def step_penetration_m(scene: Scene, traj: Trajectory) -> FloatArray:
    """Largest penetration of any true constraint (circles, road edges) at each step ``1..N``."""
    worst = np.zeros(scene.n_steps)
    if scene.group_slices:
        worst = np.maximum(worst, -circle_clearance(scene, traj))
    if len(scene.edge_start):
        edge, _ = edge_clearance(scene, traj)
        worst = np.maximum(worst, -edge.min(axis=(1, 2)))
    return worst


def max_violation_m(scene: Scene, traj: Trajectory) -> float:
    """Largest penetration of the true collision and road-edge constraints (``0`` if none)."""
    return float(step_penetration_m(scene, traj).max(initial=0.0))


def merit(scene: Scene, traj: Trajectory, slack_weight: float) -> float:
    """True cost plus the slack penalty the QPs use, on the largest true penetration."""
    return cost_terms(scene, traj)["total"] + slack_penalty(
        slack_weight, max_violation_m(scene, traj)
    )


def slack_penalty(weight: float, slack_m: float) -> float:
    """``w_s (s + s²)``: the price of a penetration ``s`` (an exact L-infinity penalty: its slope at
    zero is ``w_s``, so once ``w_s`` exceeds the constraints' multipliers a solution keeps
    them; the square keeps the QPs strictly convex)."""
    return weight * (slack_m + slack_m * slack_m)


@dataclass(frozen=True)
class Rows:
    """Linearized collision and road-edge rows: ``normalᵀ(p - p̄) + s ≥ -margin``.

    ``p`` is the centre of ego circle ``ego`` at state ``step + 1``; ``margin`` is the row's
    clearance at the guess (back-off included); ``source`` the obstacle circle's column, or
    ``C +`` the edge segment's index for a road-edge row.
    """

    step: IntArray
    ego: IntArray
    source: IntArray
    normal: FloatArray  # (R, 2)
    margin_m: FloatArray

    def __len__(self) -> int:
        return int(self.step.size)

    def select(self, keep: NDArray[np.bool_] | IntArray) -> Rows:
        """The rows where ``keep`` (a mask or indices)."""
        return Rows(
            self.step[keep],
            self.ego[keep],
            self.source[keep],
            self.normal[keep],
            self.margin_m[keep],
        )


def motion_bound(rows: Rows, directions: FloatArray, spread: FloatArray) -> FloatArray:
    """A bound on ``|normalᵀ(p - p̄)|`` of every row within a QP's own constraints.

    The ego circle's linearized displacement at step ``i`` is ``Σ_{j≤i} d_j δ_j`` with unit
    directions ``d_j`` (``directions``, ``(N, 2)``) and ``|δ_j| ≤ spread_j`` (``(N,)``,
    metres); projected on each row's normal this is at most ``Σ_{j≤i} spread_j |nᵀd_j|``.
    """
    return kernels.motion_bound(
        rows.step,
        np.ascontiguousarray(rows.normal[:, 0]),
        np.ascontiguousarray(rows.normal[:, 1]),
        np.ascontiguousarray(directions),
        np.ascontiguousarray(spread, dtype=float),
    )


def lever_bound(scene: Scene, traj: Trajectory, rows: Rows, *, signed: bool = False) -> FloatArray:
    """``|off| |nᵀ d⊥_i|``: how much a unit heading change moves each row's circle about the
    reference point (its offset along the heading); ``signed``: ``off nᵀ d⊥_i`` itself, the
    row's coefficient on ``θ_i``."""
    th = traj.theta_rad[1:][rows.step]
    off = scene.ego_offsets_m[rows.ego]
    lever = off * (-rows.normal[:, 0] * np.sin(th) + rows.normal[:, 1] * np.cos(th))
    return np.asarray(lever if signed else np.abs(lever), dtype=float)


def heading_directions(traj: Trajectory) -> tuple[FloatArray, FloatArray]:
    """Unit vectors along and to the left of the guess's heading at steps ``1..N``."""
    th = traj.theta_rad[1:]
    c, s = np.cos(th), np.sin(th)
    return np.stack([c, s], axis=-1), np.stack([-s, c], axis=-1)


def collision_rows(scene: Scene, traj: Trajectory, reach_m: FloatArray | None = None) -> Rows:
    """The collision and road-edge rows of the guess ``traj``, with their clearances.

    Every (ego circle, obstacle circle) pair at every step gets its own row, road edges one
    row per side, except where the clearance exceeds ``reach_m`` (``(N, E)``: how far the
    circle can move in the QP at hand; default: anywhere within the horizon's travel). A QP
    refines that with :func:`motion_bound`: a row it leaves out provably cannot be active.
    """
    backoff = scene.config.solver.collision_backoff_m
    reach = np.full((scene.n_steps, len(scene.ego_offsets_m)), scene.reach_m)
    if reach_m is not None:
        reach = np.minimum(reach, reach_m)
    all_ego = scene_ego_centres(scene, traj)
    n_circles = scene.obstacle_centres.shape[1]
    parts = []
    if n_circles:
        # every pair, the paper's margin (d̄² - R²)/(2 d̄) outside, the tangent's d̄ - R inside;
        # a guess deep inside a circle (d̄ < R/2) past its centre keeps the side the ego is on
        # now (state 0), with the tangent half-plane n₀ᵀ(p - o) ≥ R (a valid restriction too)
        parts.append(
            kernels.circle_rows(
                all_ego, scene.obstacle_centres, scene.obstacle_radius_m + backoff, reach
            )
        )
    if len(scene.edge_start):
        # the half-plane of the nearest segment's line on each side: nᵀ(p - a) ≥ r + back-off
        clear, seg = edge_clearance(scene, traj)
        keep_out = scene.ego_radius_m + backoff + scene.config.solver.edge_margin_m
        parts.append(
            kernels.edge_rows(
                all_ego[1:],
                clear,
                seg,
                scene.edge_start,
                scene.edge_normal,
                keep_out,
                reach,
                n_circles,
            )
        )
    if not parts:
        empty = np.zeros(0, dtype=np.intp)
        return Rows(empty, empty, empty, np.zeros((0, 2)), np.zeros(0))
    if len(parts) == 1:
        i, e, c, ux, uy, m = parts[0]
    else:
        i, e, c, ux, uy, m = (np.concatenate(col) for col in zip(*parts, strict=True))
    return Rows(i, e, c, np.stack((ux, uy), axis=-1), m)


#: a collision row faces the ego head-on when its normal (from the obstacle circle to the
#: ego's) is within 10° of the ego's reverse heading
HEAD_ON_COS = math.cos(math.radians(10.0))
#: ... and binds a plan that keeps at most this clearance to it (its back-off included)
BINDING_M = 0.01


def held_head_on(scene: Scene, traj: Trajectory) -> bool:
    """Whether an obstacle circle ahead holds ``traj`` back head-on: a binding collision row
    whose half-plane faces the ego's heading (:data:`HEAD_ON_COS`, :data:`BINDING_M`).

    Linearized at a plan in line behind a circle, the row has no lateral component, and the
    cost is symmetric about the line: every QP of either SCP keeps the plan on it. It is a
    fixed point of the SCP but a saddle of the NLP, which IPOPT's second-order steps leave by
    passing. Road edges do not count (a road edge ahead is the road's end, not a car to pass).
    """
    n_circles = scene.obstacle_centres.shape[1]
    if not n_circles:
        return False
    rows = collision_rows(scene, traj)
    binding = (rows.source < n_circles) & (rows.margin_m <= BINDING_M)
    if not binding.any():
        return False
    rows = rows.select(binding)
    theta = traj.theta_rad[1:][rows.step]
    facing = -(rows.normal[:, 0] * np.cos(theta) + rows.normal[:, 1] * np.sin(theta))
    return bool(np.any(facing >= HEAD_ON_COS))


def jerk_matrix(n_steps: int) -> FloatArray:
    """Second difference ``D`` (``N-1 x N``); term ``j`` is ``u_{j-1} - 2u_j + u_{j+1}``."""
    d = np.zeros((max(n_steps - 1, 0), n_steps))
    j = np.arange(n_steps - 1)
    d[j, j] = -2.0
    d[j, j + 1] = 1.0
    d[j[1:], j[1:] - 1] = 1.0
    return d


def terminal_terms(
    scene: Scene, ex: float, ey: float, ax: FloatArray, ay: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Hessian and gradient of the terminal position cost ``eᵀ W e`` in a QP's variables
    ``z``, where ``e = (ex, ey) + (ax·z, ay·z)`` (``ax``, ``ay``: the terminal rows of the
    position maps)."""
    w = scene.terminal_w
    h = w[0, 0] * np.outer(ax, ax) + w[1, 1] * np.outer(ay, ay)
    if w[0, 1] != 0.0:
        cross = np.outer(ax, ay)
        h += w[0, 1] * (cross + cross.T)
    f = (w[0, 0] * ex + w[0, 1] * ey) * ax + (w[0, 1] * ex + w[1, 1] * ey) * ay
    return 2.0 * h, 2.0 * f


def cost_terms(scene: Scene, traj: Trajectory) -> dict[str, float]:
    """The true cost of a trajectory, split into its terms (computed once per trajectory)."""

    def make() -> dict[str, float]:
        w = scene.config.weights
        dt = scene.dt_s
        yaw = w.yaw_accel * float(np.sum(traj.theta_ddot_radps2**2))
        u = np.concatenate(([scene.v_cmd_prev_mps], traj.v_cmd_mps))
        jerk = w.jerk * float(np.sum(((u[:-2] - 2 * u[1:-1] + u[2:]) / dt**2) ** 2))
        xf, yf, thf = scene.goal
        e = np.array([traj.x_m[-1] - xf, traj.y_m[-1] - yf])
        terminal = float(
            e @ scene.terminal_w @ e + w.terminal_theta * (traj.theta_rad[-1] - thf) ** 2
        )
        # the following distance's exact penalty (planner.problem.Safety): part of the cost,
        # so every step, iterate and guess is judged with it
        keep = slack_penalty(scene.config.safety.weight, following_shortfall_m(scene, traj))
        # and the road edges' margin (solver.edge_margin_weight): the same kind of penalty
        margin = slack_penalty(
            scene.config.solver.edge_margin_weight, edge_margin_depth_m(scene, traj)
        )
        return {
            "yaw_accel": yaw,
            "jerk": jerk,
            "terminal": terminal,
            "following": keep,
            "edge_margin": margin,
            "total": yaw + jerk + terminal + keep + margin,
        }

    return dict(_cached(scene, "cost", traj, make))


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
    heading = heading_bounds(scene, traj)
    if heading is not None:
        lower, upper = heading
        th = traj.theta_rad[1:]
        parts.append(np.maximum(lower - th, th - upper))
    return float(max(0.0, *(float(np.max(p)) for p in parts)))


#: an edge segment further than this off the heading is not the road's direction there (a side
#: street's edge, a stray short segment): a step with no other edge in reach is unbounded
ROAD_ALIGN_RAD = math.pi / 4


def heading_bounds(scene: Scene, traj: Trajectory) -> tuple[FloatArray, FloatArray] | None:
    """``(lower, upper)`` of the heading at steps ``1..N`` (``limits.heading_deviation_max_rad``
    about the road's direction), ``None`` where there is no such bound.

    The road's direction at a step is that of the nearest edge segment on the right or the
    left of the ego circle closest to the reference point at ``traj``'s pose there, whichever
    runs closer to ``traj``'s heading (the way along it nearest to the heading), if within
    :data:`ROAD_ALIGN_RAD` of it; steps with no such edge in reach are unbounded. A car
    turned further than the bound now (its yaw rate carrying it ``θ̇_0|θ̇_0|/(2 θ̈_max)`` on)
    has the bound widened on that side only, to where it is: a plan may not turn it further
    out, and each tick's widening is what the car has not yet turned back (a ratchet: how
    fast it can turn back depends on the speeds of a plan not made yet).
    """
    dev = scene.config.limits.heading_deviation_max_rad
    if dev is None or not len(scene.edge_start):
        return None
    bounds: tuple[FloatArray, FloatArray] | None = _cached(
        scene, "heading", traj, lambda: _heading_bounds(scene, traj, dev)
    )
    return bounds


def _heading_bounds(
    scene: Scene, traj: Trajectory, dev: float
) -> tuple[FloatArray, FloatArray] | None:
    """:func:`heading_bounds` about the road's direction ``dev`` wide (once per trajectory)."""
    lim = scene.config.limits
    clear, seg = edge_clearance(scene, traj)
    ref = int(np.argmin(np.abs(scene.ego_offsets_m)))
    th = traj.theta_rad[1:]
    offs = []
    for side in (0, 1):
        d = scene.edge_dir[seg[:, ref, side]]
        raw = np.arctan2(d[:, 1], d[:, 0])
        # the segment's direction either way: the one within π/2 of the heading
        off = np.mod(th - raw + 0.5 * np.pi, np.pi) - 0.5 * np.pi
        offs.append(np.where(np.isfinite(clear[:, ref, side]), off, np.inf))
    off = np.where(np.abs(offs[0]) <= np.abs(offs[1]), offs[0], offs[1])
    known = np.abs(off) <= ROAD_ALIGN_RAD
    if not known.any():
        return None
    road = th - np.where(known, off, 0.0)
    k0 = int(np.argmax(known))
    theta0, rate0 = float(scene.state[2]), float(scene.state[3])
    first = float(np.mod(theta0 - road[k0] + 0.5 * np.pi, np.pi) - 0.5 * np.pi)
    reach = first + rate0 * abs(rate0) / (2.0 * lim.yaw_accel_max_radps2)
    excess = max(max(abs(reach), abs(first)) - dev, 0.0) + 1e-6
    above = excess if reach > 0.0 else 1e-6
    below = excess if reach < 0.0 else 1e-6
    lower = np.where(known, road - dev - below, -np.inf)
    upper = np.where(known, road + dev + above, np.inf)
    return lower, upper


def yaw_rate_limit(scene: Scene, v_mps: FloatArray) -> FloatArray:
    """``min(θ̇_max, κ_max v)`` at steps ``1..N``, widened by what is reachable from ``θ̇_0``.

    If the current yaw rate already exceeds the bound (a slow vehicle turning), it can come
    down at most at ``θ̈_max``: each bound is widened by that decaying allowance ``r_i =
    max(|θ̇_0| - i Δt θ̈_max, 0)``, as ``min(max(θ̇_max, r_i), κ_max v + r_i)``. These are the
    bounds every solver enforces (the curvature rows of the QPs and of the NLP carry the same
    allowance), so the check and the constraints agree.
    """
    lim = scene.config.limits
    steps = np.arange(1, scene.n_steps + 1)
    allowance = np.maximum(abs(scene.state[3]) - steps * scene.dt_s * lim.yaw_accel_max_radps2, 0.0)
    allowance += 1e-9
    curvature = lim.curvature_max_1pm * np.maximum(v_mps, 0.0) + allowance
    return np.asarray(
        np.minimum(np.maximum(lim.yaw_rate_max_radps, allowance), curvature), dtype=float
    )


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
    is returned unchanged. Its yaw rate is brought inside its bound the same way
    (:func:`yaw_rate_within_bounds`). Both solvers start from this guess (the comparison stays
    fair).
    """
    lim, dt = scene.config.limits, scene.dt_s
    lo_a, hi_a = lim.accel_min_mps2 * dt, lim.accel_max_mps2 * dt
    body = lim.accel_bound == "body"
    out = np.asarray(v_cmd, dtype=float).tolist()
    v_prev = float(scene.state[4])
    constant = isinstance(scene.actuator, LinearActuator | FirstOrderActuator)
    m = float(scene.actuator.decay(np.array([v_prev]), dt)[0])
    v_max = lim.speed_max_mps
    for i, wanted in enumerate(out):
        if not constant:
            m = float(scene.actuator.decay(np.array([v_prev]), dt)[0])
        # "body": v_i = m v_{i-1} + (1 - m) v_c,i, so the bound on v_c,i is 1/(1 - m) wider
        gain = 1.0 / max(1.0 - m, 1e-9) if body else 1.0
        lo = min(max(v_prev + gain * lo_a, 0.0), v_max)
        hi = max(min(v_prev + gain * hi_a, v_max), lo)
        out[i] = vc = min(max(wanted, lo), hi)
        v_prev = m * v_prev + (1.0 - m) * vc
    v_cmd_out = np.asarray(out, dtype=float)
    return yaw_rate_within_bounds(scene, np.asarray(theta_ddot, dtype=float), v_cmd_out), v_cmd_out


def yaw_rate_within_bounds(scene: Scene, theta_ddot: FloatArray, v_cmd: FloatArray) -> FloatArray:
    """``θ̈`` with the yaw rate brought inside :func:`yaw_rate_limit` along the guess's speeds
    where it is not (unchanged where it is): a guess that holds a slow car's yaw rate above
    ``κ_max v`` is one the trust region cannot repair, and its QP is infeasible."""
    traj = roll(scene, theta_ddot, v_cmd)
    limit = yaw_rate_limit(scene, traj.v_mps[1:])
    rate = traj.theta_dot_radps[1:]
    if np.all(np.abs(rate) <= limit):
        return theta_ddot
    lim, dt = scene.config.limits, scene.dt_s
    return yaw_accel_towards(float(scene.state[3]), np.clip(rate, -limit, limit), lim, dt)


def cold_guess(scene: Scene) -> tuple[FloatArray, FloatArray]:
    """The cold-start guess chosen by ``solver.cold_guess`` (``straight`` or ``goal_arc``)."""
    if scene.config.solver.cold_guess == "goal_arc":
        return goal_arc_guess(scene)
    return straight_guess(scene)


def lateral_guess(scene: Scene, offset_m: float) -> tuple[FloatArray, FloatArray]:
    """A lane change by ``offset_m`` (left positive) at the current speed, then straight on.

    The heading follows ``θ(t) = θ_0 + (d π / (2 v T)) sin(π t / T)`` over ``T`` (3 s or the
    horizon), which moves the car sideways by ``d`` (its yaw rate reached from ``θ̇_0`` within
    the yaw-acceleration bound, as the other guesses do). A basin the SCP cannot reach from a
    guess behind a slower car: around it, a tangent half-plane of the car's circles faces the
    guess, and the first-order model of a straight path sees no gain in turning.
    """
    lim = scene.config.limits
    n, dt = scene.n_steps, scene.dt_s
    v = min(max(scene.state[4], 1.0), lim.speed_max_mps)
    span = min(3.0, n * dt)
    t = (np.arange(n) + 1) * dt
    rate = np.where(
        t < span, offset_m * np.pi**2 / (2.0 * v * span**2) * np.cos(np.pi * t / span), 0.0
    )
    cap = min(lim.yaw_rate_max_radps, lim.curvature_max_1pm * v)
    targets = np.clip(rate, -cap, cap)
    v_cmd = np.full(n, min(max(scene.state[4], 0.0), lim.speed_max_mps))
    return yaw_accel_towards(float(scene.state[3]), targets, lim, dt), v_cmd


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


def cost_tolerance(settings: SolverSettings, cost: float) -> float:
    """The ε of Algorithm 1 at cost ``cost``: relative, with an absolute floor."""
    return max(settings.cost_tolerance * abs(cost), settings.cost_tolerance_abs)


@dataclass(frozen=True)
class Step:
    """The outcome of one QP step of an SCP (a layer of AM or the joint QP)."""

    traj: Trajectory  # the trajectory kept: the candidate if accepted, else the guess
    accepted: bool
    #: accepted, and the true cost changed by at most ε: the SCP has converged in this layer
    stationary: bool
    #: actual over predicted decrease of the merit (1 where the model predicts none)
    ratio: float = 1.0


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


def take_step(
    scene: Scene,
    traj: Trajectory,
    candidate: Trajectory,
    slack_weight: float,
    predicted_decrease: float | None = None,
) -> Step:
    """Keep ``candidate`` if the true merit (cost + slack penalty) fell as the QP predicted.

    ``predicted_decrease`` is the QP model's decrease of the merit from the guess to its
    optimum. A step whose actual decrease is below ``solver.trust_region_accept_ratio`` of it
    is rejected (the caller shrinks its trust region); where the model predicts no decrease
    (or none is given) the step is kept if the merit did not grow. The step acceptance of
    every QP solved on a linearized model (AM's angular layer, the joint QP) and the merit
    check of the velocity layer (exact for a fixed ``τ``, frozen at the guess for ``tau-v``).
    """
    before = merit(scene, traj, slack_weight)
    actual = before - merit(scene, candidate, slack_weight)
    tiny = 1e-9 * max(1.0, abs(before))
    j_before = cost_terms(scene, traj)["total"]
    eps = cost_tolerance(scene.config.solver, j_before)
    if predicted_decrease is not None and predicted_decrease < -tiny:
        # the model's optimum is worse than the guess: the guess breaks the QP's hard rows (a
        # bound) and the QP had to restore them. Kept if it breaks them less; never stationary
        restores = bound_violation(scene, candidate) < bound_violation(scene, traj) - 1e-12
        return Step(candidate if restores else traj, restores, False, 0.0)
    if predicted_decrease is not None and predicted_decrease <= eps:
        # the model itself sees less than ε to gain: the layer is stationary at the guess
        # (a step is still kept if it does not make the merit worse)
        accepted = actual >= -tiny
        return Step(candidate if accepted else traj, accepted, True, 1.0)
    if predicted_decrease is None:
        accepted = actual >= -tiny
        ratio = 1.0 if accepted else 0.0
    else:
        ratio = actual / predicted_decrease
        accepted = actual >= -tiny and ratio >= scene.config.solver.trust_region_accept_ratio
    if not accepted:
        return Step(traj, False, False, ratio)
    j_after = cost_terms(scene, candidate)["total"]
    return Step(candidate, True, abs(j_after - j_before) <= eps, ratio)
