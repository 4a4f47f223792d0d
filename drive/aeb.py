"""Autonomous emergency braking: is a collision imminent even if the car brakes now?

The check of Autoware's ``autonomous_emergency_braking``, independent of the planner: every
command tick, the ego is moved along its predicted path under the hypothesis *"keep the
current speed for ``response_time_s``, then brake at ``decel_mps2`` to a standstill"*, and its
circles are compared, time step by time step, with the predicted circles of every obstacle of
the validated ``input/obstacles`` message (vehicles and road edges alike). A collision is
imminent when, before the ego would be stopped, an ego circle comes within
``lateral_margin_m`` of an obstacle circle *ahead* of it. The ego is placed
``longitudinal_margin_m`` further along its path than the hypothesis says, so that it stops that
far short; moved *along the path* (not as a rigid circle ahead of the car), so a tight swerve
the plan makes around an obstacle does not sweep the margin into it.

The predicted paths (Autoware's AEB checks its MPC trajectory and its IMU path) are the plan
being followed (from the ego's current position on, extended straight beyond its end) and the
arc of the current speed and yaw rate; the caller says which (:meth:`DriveCore.aeb_check
<drive.core.DriveCore.aeb_check>`: the plan alone while the gate steers along a fresh plan,
both in its fallback and while emergency braking is under way, the arc alone in a controlled
stop) and a contact on any of them is imminent. The plan's path is where the car goes only
while the plan is followed: a gate that gives up a stale plan and stops with the steering held
goes along the arc (bench, sudden braking, seed 30: the last plan swerved round the braking
lead, the planner then failed, the gate followed the swerve for the fallback second and stopped
with the steering held into the lead; the plan's path said "clear" to the contact). The arc is
not checked while a fresh plan is followed: entering a bend it runs straight into the road
edge, an emergency brake at every curve. An
obstacle moving our way is assumed to brake at ``obstacle_decel_mps2`` from now (RSS's
assumption about the car in front; its prediction is usually constant velocity). Only
obstacles ahead count (the circle's centre in front of the ego's reference point, along the
ego's heading at that time): braking cannot help against a vehicle running into the back of
the car, and must not be provoked by one.

Pure: :meth:`EmergencyBrakeCheck.check` takes numbers and returns an :class:`AebVerdict`; the
safety gate (:mod:`drive.safety`) decides what to do with it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drive.config import AebConfig

FloatArray = NDArray[np.float64]

# a path point closer than this to the previous one is dropped (the plan at standstill)
_MIN_SEGMENT_M = 1e-3
# below this speed the constant-yaw-rate path is straight (no curvature from ~0 / ~0)
_ARC_MIN_SPEED_MPS = 0.5


@dataclass(frozen=True, slots=True)
class AebObstacle:
    """One obstacle on the check's time grid (``x_m``, ``y_m``, ``theta_rad``: shape ``(K,)``),
    as circles of ``radius_m`` at ``circle_offsets_m`` along its heading."""

    id: str
    x_m: FloatArray
    y_m: FloatArray
    theta_rad: FloatArray
    circle_offsets_m: tuple[float, ...]
    radius_m: float


@dataclass(frozen=True, slots=True)
class AebVerdict:
    """The result of one check.

    ``imminent``: braking now at the AEB deceleration is the last chance (with the margins).
    ``obstacle_id``, ``time_to_collision_s``: the first contact found under the braking
    hypothesis (``None``/inf when none). ``stopping_distance_m``: the ego's travel until it
    would be stopped. ``path``: ``"plan"`` or ``"constant_yaw_rate"`` (the path of the contact,
    else the first checked), ``"none"`` when nothing was checked (no obstacle, too slow,
    non-finite values).
    """

    imminent: bool
    obstacle_id: str | None
    time_to_collision_s: float
    stopping_distance_m: float
    path: str
    obstacles_checked: int


class EmergencyBrakeCheck:
    """The collision check (module docstring).

    Parameters
    ----------
    cfg
        The ``safety.aeb`` section.
    ego_circle_offsets_m, ego_circle_radius_m
        The ego's footprint (the planner's ``[planner.ego]`` circles).
    """

    def __init__(
        self,
        cfg: AebConfig,
        *,
        ego_circle_offsets_m: Sequence[float],
        ego_circle_radius_m: float,
    ) -> None:
        if not ego_circle_offsets_m or not ego_circle_radius_m > 0.0:
            raise ValueError("the ego footprint needs circles of radius > 0")
        self.cfg = cfg
        offsets = [float(o) for o in ego_circle_offsets_m]
        self._ego_offsets: FloatArray = np.asarray(offsets, dtype=np.float64)
        self._ego_radius = float(ego_circle_radius_m)
        k = math.floor(cfg.horizon_s / cfg.time_step_s + 1e-9)
        self.t_grid_s: FloatArray = np.arange(k + 1, dtype=np.float64) * cfg.time_step_s

    def travel_m(self, speed_mps: float) -> FloatArray:
        """The ego's travel along its path on :attr:`t_grid_s` under the braking hypothesis."""
        cfg = self.cfg
        v0 = max(speed_mps, 0.0)
        t = self.t_grid_s
        tb = np.clip(t - cfg.response_time_s, 0.0, v0 / cfg.decel_mps2)
        return v0 * np.minimum(t, cfg.response_time_s) + v0 * tb - 0.5 * cfg.decel_mps2 * tb * tb

    def check(
        self,
        *,
        x_m: float,
        y_m: float,
        theta_rad: float,
        speed_mps: float,
        yaw_rate_radps: float,
        plan_xy_m: FloatArray | None,
        obstacles: Sequence[AebObstacle],
        braking: bool = True,
        with_arc: bool = False,
    ) -> AebVerdict:
        """Check the ego at a pose and speed against ``obstacles`` (on :attr:`t_grid_s`).

        ``plan_xy_m`` is the plan's path ahead of the ego, ``(P, 2)`` (the ego's position is
        prepended), or ``None`` for the arc of the current speed and yaw rate. With
        ``with_arc`` the arc is checked as well as the plan's path: a contact on either is
        imminent (the verdict names the path with the earlier contact). Non-finite ego values
        give a verdict that is not imminent (the gate faults on them anyway).

        ``braking=False`` checks the hypothesis "constant speed over the whole horizon"
        instead: whether the paths are clear at all, the release test of an emergency braking
        under way (under the braking hypothesis the check clears while the car brakes harder
        than it assumes, which would release the brake only to trigger again).
        """
        cfg = self.cfg
        v0 = speed_mps
        none = AebVerdict(False, None, math.inf, 0.0, "none", len(obstacles))
        if not all(math.isfinite(q) for q in (x_m, y_m, theta_rad, v0)):
            return none
        stop_m = float(self.travel_m(v0)[-1])
        travel = self.travel_m(v0) if braking else max(v0, 0.0) * self.t_grid_s
        if not obstacles or (braking and v0 < cfg.min_speed_mps):
            return AebVerdict(False, None, math.inf, stop_m, "none", len(obstacles))
        reach_m = float(travel[-1]) + cfg.longitudinal_margin_m + float(self._ego_offsets.max())
        paths: list[tuple[str, FloatArray]] = []
        if plan_xy_m is not None and len(plan_xy_m) > 0:
            paths.append(("plan", np.vstack([[x_m, y_m], np.asarray(plan_xy_m, dtype=float)])))
        if with_arc or not paths:
            yaw = yaw_rate_radps if math.isfinite(yaw_rate_radps) else 0.0
            arc = _arc(x_m, y_m, theta_rad, speed_mps=v0, yaw_rate_radps=yaw, length_m=reach_m)
            paths.append(("constant_yaw_rate", arc))
        # only the steps while the ego still moves (after that braking has done what it can)
        n = len(self.t_grid_s)
        if braking:
            k_stop = cfg.response_time_s + v0 / cfg.decel_mps2 + cfg.time_step_s
            n = int(np.searchsorted(self.t_grid_s, k_stop, side="right"))
        circles = self._obstacle_circles(x_m, y_m, theta_rad, obstacles, n=n, reach_m=reach_m)
        kind = paths[0][0]
        if circles is None:
            return AebVerdict(False, None, math.inf, stop_m, kind, len(obstacles))
        first: tuple[int, int, str] | None = None
        for path_kind, path in paths:
            # the ego a margin further along its path: it stops that far short
            ex, ey, eth = _along(path, travel + cfg.longitudinal_margin_m, theta_rad)
            contact = self._first_contact(ex[:n], ey[:n], eth[:n], circles)
            if contact is not None and (first is None or contact[0] < first[0]):
                first = (*contact, path_kind)
        if first is None:
            return AebVerdict(False, None, math.inf, stop_m, kind, len(obstacles))
        k, owner, path_kind = first
        obstacle = obstacles[owner].id
        return AebVerdict(
            True, obstacle, float(self.t_grid_s[k]), stop_m, path_kind, len(obstacles)
        )

    def _obstacle_circles(
        self,
        x_m: float,
        y_m: float,
        theta_rad: float,
        obstacles: Sequence[AebObstacle],
        *,
        n: int,
        reach_m: float,
    ) -> tuple[FloatArray, FloatArray, FloatArray, list[int]] | None:
        """Every obstacle circle ahead of the ego now and within its reach, over the first
        ``n`` steps: x and y ``(n, C)``, radii ``(C,)`` and each circle's obstacle index."""
        k = len(self.t_grid_s)
        if any(len(ob.x_m) != k or len(ob.y_m) != k or len(ob.theta_rad) != k for ob in obstacles):
            raise ValueError(f"obstacle trajectories must be on the check's time grid ({k} steps)")
        xs, ys, ths = self._braking_obstacles(
            np.array([ob.x_m for ob in obstacles], dtype=np.float64),
            np.array([ob.y_m for ob in obstacles], dtype=np.float64),
            np.array([ob.theta_rad for ob in obstacles], dtype=np.float64),
            theta_rad,
        )
        counts = [len(ob.circle_offsets_m) for ob in obstacles]
        owner = np.repeat(np.arange(len(obstacles)), counts)
        offsets = np.array([o for ob in obstacles for o in ob.circle_offsets_m], dtype=np.float64)
        radii = np.repeat(np.array([ob.radius_m for ob in obstacles], dtype=np.float64), counts)
        th = ths[owner, :n].T  # (n, C)
        ox = xs[owner, :n].T + offsets[None, :] * np.cos(th)
        oy = ys[owner, :n].T + offsets[None, :] * np.sin(th)
        c0, s0 = math.cos(theta_rad), math.sin(theta_rad)
        reach_m += self._ego_radius + float(np.abs(self._ego_offsets).max())
        ahead_now = (ox[0] - x_m) * c0 + (oy[0] - y_m) * s0 > 0.0
        near = np.hypot(ox - x_m, oy - y_m).min(axis=0) <= reach_m + radii
        use = ahead_now & near
        if not use.any():
            return None
        return ox[:, use], oy[:, use], radii[use], [int(i) for i in owner[use]]

    def _first_contact(
        self,
        ex: FloatArray,
        ey: FloatArray,
        eth: FloatArray,
        circles: tuple[FloatArray, FloatArray, FloatArray, list[int]],
    ) -> tuple[int, int] | None:
        """The first step at which an ego circle (reference point at ``ex``, ``ey``, heading
        ``eth``) touches an obstacle circle still ahead of it, and that circle's obstacle."""
        ox_all, oy_all, r_all, owner = circles
        cos_e, sin_e = np.cos(eth), np.sin(eth)
        cx = ex[:, None] + self._ego_offsets[None, :] * cos_e[:, None]  # (n, E)
        cy = ey[:, None] + self._ego_offsets[None, :] * sin_e[:, None]
        dist = np.hypot(ox_all[:, None, :] - cx[:, :, None], oy_all[:, None, :] - cy[:, :, None])
        touch = dist - self._ego_radius - r_all[None, None, :] < self.cfg.lateral_margin_m
        # and still ahead of the ego's reference point at that time, along its heading
        ahead = (ox_all - ex[:, None]) * cos_e[:, None] + (oy_all - ey[:, None]) * sin_e[
            :, None
        ] > 0.0
        hit = touch.any(axis=1) & ahead  # (n, C)
        if not hit.any():
            return None
        k = int(np.argmax(hit.any(axis=1)))
        return k, owner[int(np.argmax(hit[k]))]

    def _braking_obstacles(
        self, xs: FloatArray, ys: FloatArray, ths: FloatArray, ego_theta_rad: float
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """The obstacles' trajectories (rows of ``(M, K)``) re-timed as if each braked at
        ``obstacle_decel_mps2`` from now, if it moves our way (RSS's assumption about the car
        in front: its prediction is usually constant velocity, which a hard-braking lead
        belies); as sent otherwise."""
        a = self.cfg.obstacle_decel_mps2
        t = self.t_grid_s
        if a <= 0.0 or len(t) < 2:
            return xs, ys, ths
        dt = float(t[1])
        speed = np.hypot(xs[:, 1] - xs[:, 0], ys[:, 1] - ys[:, 0]) / dt
        moving = np.flatnonzero((speed >= 0.1) & (np.cos(ths[:, 0] - ego_theta_rad) > 0.0))
        if len(moving) == 0:
            return xs, ys, ths
        v = speed[moving, None]
        # where it would be at t under braking = where the prediction has it at tau(t)
        tau = np.where(t < v / a, t - 0.5 * a * t * t / v, 0.5 * v / a)
        # linear interpolation on the uniform grid (np.interp's, row by row)
        f = np.clip(tau / dt, 0.0, len(t) - 1.0)
        i = np.minimum(f.astype(np.intp), len(t) - 2)
        w = f - i
        rows = moving[:, None]
        out = []
        for sent in (xs, ys, ths):
            braked = sent.copy()
            braked[moving] = sent[rows, i] * (1.0 - w) + sent[rows, i + 1] * w
            out.append(braked)
        return out[0], out[1], out[2]


def _arc(
    x_m: float,
    y_m: float,
    theta_rad: float,
    *,
    speed_mps: float,
    yaw_rate_radps: float,
    length_m: float,
) -> FloatArray:
    """Points of the constant-curvature path of the current speed and yaw rate."""
    s = np.linspace(0.0, max(length_m, 1.0), 64)
    kappa = yaw_rate_radps / speed_mps if speed_mps >= _ARC_MIN_SPEED_MPS else 0.0
    if abs(kappa) < 1e-6:
        return np.column_stack([x_m + s * math.cos(theta_rad), y_m + s * math.sin(theta_rad)])
    th = theta_rad + kappa * s
    return np.column_stack(
        [
            x_m + (np.sin(th) - math.sin(theta_rad)) / kappa,
            y_m - (np.cos(th) - math.cos(theta_rad)) / kappa,
        ]
    )


def _along(
    path: FloatArray, travel_m: FloatArray, theta0_rad: float
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Positions and headings at arc lengths ``travel_m`` along a polyline, extended straight
    beyond its end (along its last segment, or ``theta0_rad`` for a single point)."""
    seg = np.diff(path, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    keep = lengths > _MIN_SEGMENT_M
    seg, lengths = seg[keep], lengths[keep]
    x0, y0 = float(path[0, 0]), float(path[0, 1])
    if len(lengths) == 0:
        c, s = math.cos(theta0_rad), math.sin(theta0_rad)
        th = np.full_like(travel_m, theta0_rad)
        return x0 + travel_m * c, y0 + travel_m * s, th
    heads = np.arctan2(seg[:, 1], seg[:, 0])
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    px = np.concatenate([[x0], x0 + np.cumsum(seg[:, 0])])
    py = np.concatenate([[y0], y0 + np.cumsum(seg[:, 1])])
    i = np.clip(np.searchsorted(cum, travel_m, side="right") - 1, 0, len(lengths) - 1)
    along = travel_m - cum[i]
    th = heads[i]
    return px[i] + along * np.cos(th), py[i] + along * np.sin(th), th
