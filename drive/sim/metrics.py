"""Metrics of a closed-loop run, computed from its logged time series (numpy arrays).

All functions take uniformly or non-uniformly sampled series (``t_s`` strictly increasing) of
the ground truth, never of the noisy sensors:

- :func:`gap_series_m` / :func:`min_gap` — surface-to-surface distance between the ego
  footprint and the other vehicles' (unions of circles); negative means a collision.
- :func:`step_overshoot_pct`, :func:`rise_time_s`, :func:`settling_time_s` — the speed's
  response to a demanded change (a step of the reference at ``t_step_s`` from the value the
  speed had then to ``target``), as in control textbooks.
- :func:`rms_jerk_mps3` and :func:`rms_theta_ddot_radps2` — RMS of the second derivative of
  speed and of the first derivative of yaw rate (``numpy.gradient``, second-order accurate).
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict

from drive.sim.errors import SimConfigError
from drive.sim.geometry import FloatArray, Footprint

ArrayLike = npt.ArrayLike


def _series(t_s: ArrayLike, y: ArrayLike) -> tuple[FloatArray, FloatArray]:
    t = np.asarray(t_s, dtype=np.float64)
    v = np.asarray(y, dtype=np.float64)
    if t.ndim != 1 or v.shape != t.shape or len(t) < 2:
        raise SimConfigError("a series needs matching 1-D time and value arrays of length >= 2")
    if not np.all(np.diff(t) > 0.0):
        raise SimConfigError("time stamps must be strictly increasing")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
        raise SimConfigError("series must be finite")
    return t, v


def gap_series_m(
    ego_pose: ArrayLike,
    ego_footprint: Footprint,
    other_poses: ArrayLike,
    other_footprints: list[Footprint],
) -> FloatArray:
    """Surface-to-surface gaps ``(n_others, T)`` between the ego and each other vehicle.

    Parameters
    ----------
    ego_pose
        ``(T, 3)`` rows ``(x_m, y_m, heading_rad)``.
    other_poses
        ``(n_others, T, >=3)``; the first three columns are ``(x_m, y_m, heading_rad)``.
    other_footprints
        One footprint per other vehicle.
    """
    ego = np.asarray(ego_pose, dtype=np.float64)
    others = np.asarray(other_poses, dtype=np.float64)
    if others.size == 0:
        return np.empty((0, len(ego)))
    if ego.ndim != 2 or others.ndim != 3 or others.shape[1] != len(ego):
        raise SimConfigError("ego_pose must be (T, 3) and other_poses (n, T, 3)")
    if len(other_footprints) != len(others):
        raise SimConfigError("one footprint per other vehicle")

    def centres(pose: FloatArray, fp: Footprint) -> FloatArray:  # (T, n_circles, 2)
        off = fp.offsets_m
        c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
        return np.stack(
            [pose[:, None, 0] + off * c[:, None], pose[:, None, 1] + off * s[:, None]], axis=-1
        )

    ego_c = centres(ego, ego_footprint)
    out = np.empty((len(others), len(ego)))
    for i, (pose, fp) in enumerate(zip(others, other_footprints, strict=True)):
        oc = centres(pose, fp)
        d = np.linalg.norm(ego_c[:, :, None, :] - oc[:, None, :, :], axis=-1)
        out[i] = d.min(axis=(1, 2)) - ego_footprint.radius_m - fp.radius_m
    return out


class GapResult(BaseModel):
    """The smallest gap of a run and where it happened."""

    model_config = ConfigDict(frozen=True)

    min_gap_m: float
    t_s: float
    vehicle_index: int
    collision: bool


def min_gap(t_s: ArrayLike, gaps: ArrayLike) -> GapResult:
    """Smallest gap over time and vehicles (``gaps`` as from :func:`gap_series_m`)."""
    t = np.asarray(t_s, dtype=np.float64)
    g = np.asarray(gaps, dtype=np.float64)
    if g.ndim != 2 or g.shape[1] != len(t):
        raise SimConfigError("gaps must be (n_others, T) matching t_s")
    if g.shape[0] == 0:
        return GapResult(min_gap_m=math.inf, t_s=math.nan, vehicle_index=-1, collision=False)
    i, k = np.unravel_index(int(np.argmin(g)), g.shape)
    value = float(g[i, k])
    return GapResult(min_gap_m=value, t_s=float(t[k]), vehicle_index=int(i), collision=value < 0.0)


def _step(t: FloatArray, y: FloatArray, t_step_s: float, target: float) -> tuple[int, float]:
    k0 = int(np.searchsorted(t, t_step_s, side="left"))
    if k0 >= len(t):
        raise SimConfigError(f"t_step_s={t_step_s} is after the end of the series")
    return k0, float(y[k0])


def step_overshoot_pct(t_s: ArrayLike, y: ArrayLike, t_step_s: float, target: float) -> float:
    """Largest excursion past ``target`` after ``t_step_s``, in % of the step's size.

    The step starts from the value at ``t_step_s``; excursions on the near side of the target
    do not count (0 when it never passes the target). A zero-size step has no overshoot.
    """
    t, v = _series(t_s, y)
    k0, y0 = _step(t, v, t_step_s, target)
    size = target - y0
    if size == 0.0:
        return 0.0
    past = (v[k0:] - target) * math.copysign(1.0, size)
    return max(float(np.max(past)), 0.0) / abs(size) * 100.0


def rise_time_s(
    t_s: ArrayLike,
    y: ArrayLike,
    t_step_s: float,
    target: float,
    *,
    low: float = 0.1,
    high: float = 0.9,
) -> float:
    """Time from ``low`` to ``high`` of the step (10-90 %); NaN when it never gets there."""
    t, v = _series(t_s, y)
    k0, y0 = _step(t, v, t_step_s, target)
    size = target - y0
    if size == 0.0:
        return 0.0
    frac = (v[k0:] - y0) / size
    t_after = t[k0:]

    def crossing(level: float) -> float:
        idx = np.nonzero(frac >= level)[0]
        if len(idx) == 0:
            return math.nan
        j = int(idx[0])
        if j == 0:
            return float(t_after[0])
        # Linear interpolation between the samples around the crossing.
        f0, f1 = frac[j - 1], frac[j]
        return float(t_after[j - 1] + (level - f0) / (f1 - f0) * (t_after[j] - t_after[j - 1]))

    return crossing(high) - crossing(low)


def settling_time_s(
    t_s: ArrayLike,
    y: ArrayLike,
    t_step_s: float,
    target: float,
    *,
    band_frac: float = 0.05,
    band_abs: float = 0.0,
) -> float:
    """Time after ``t_step_s`` from which ``y`` stays within the band around ``target``.

    The band is the larger of ``band_frac`` of the step size and ``band_abs``. NaN when the
    series ends outside the band (not settled within the log).
    """
    t, v = _series(t_s, y)
    k0, y0 = _step(t, v, t_step_s, target)
    band = max(band_frac * abs(target - y0), band_abs)
    outside = np.nonzero(np.abs(v[k0:] - target) > band)[0]
    if len(outside) == 0:
        return 0.0
    last = int(outside[-1]) + k0
    if last == len(t) - 1:
        return math.nan
    return float(t[last + 1] - t_step_s)


def rms_jerk_mps3(t_s: ArrayLike, speed_mps: ArrayLike) -> float:
    """RMS of the jerk, the second time derivative of the speed."""
    t, v = _series(t_s, speed_mps)
    jerk = np.gradient(np.gradient(v, t, edge_order=2), t, edge_order=2)
    return float(np.sqrt(np.mean(jerk * jerk)))


def rms_theta_ddot_radps2(t_s: ArrayLike, yaw_rate_radps: ArrayLike) -> float:
    """RMS of the angular acceleration, the time derivative of the yaw rate."""
    t, r = _series(t_s, yaw_rate_radps)
    acc = np.gradient(r, t, edge_order=2)
    return float(np.sqrt(np.mean(acc * acc)))


def edge_gap_series_m(
    ego_pose: ArrayLike, ego_footprint: Footprint, edges: list[ArrayLike]
) -> FloatArray:
    """Surface distance ``(T,)`` from the ego footprint to the nearest road-edge polyline
    (negative: the footprint crosses an edge)."""
    ego = np.asarray(ego_pose, dtype=np.float64)
    if not edges:
        return np.full(len(ego), math.inf)
    off = ego_footprint.offsets_m
    c, s = np.cos(ego[:, 2]), np.sin(ego[:, 2])
    pts = np.stack(
        [ego[:, None, 0] + off * c[:, None], ego[:, None, 1] + off * s[:, None]], axis=-1
    ).reshape(-1, 2)
    best = np.full(len(pts), math.inf)
    for edge in edges:
        e = np.asarray(edge, dtype=np.float64)
        a, seg = e[:-1], np.diff(e, axis=0)
        seg2 = np.einsum("ij,ij->i", seg, seg)
        for lo in range(0, len(pts), 512):  # chunks bound the (points x segments) temporaries
            p = pts[lo : lo + 512]
            rel = p[:, None, :] - a[None, :, :]
            u = np.clip(np.einsum("pij,ij->pi", rel, seg) / seg2, 0.0, 1.0)
            d = np.linalg.norm(rel - u[..., None] * seg[None, :, :], axis=-1).min(axis=1)
            best[lo : lo + 512] = np.minimum(best[lo : lo + 512], d)
    return best.reshape(len(ego), len(off)).min(axis=1) - ego_footprint.radius_m


class RunMetrics(BaseModel):
    """The per-run numbers of ``amdrive bench scenarios`` (NaN: not defined for the run)."""

    model_config = ConfigDict(frozen=True)

    min_gap_m: float
    min_gap_t_s: float
    collision: bool
    min_edge_gap_m: float
    overshoot_pct: float
    settling_time_s: float
    rms_jerk_mps3: float
    rms_theta_ddot_radps2: float


def summarize_run(
    t_s: ArrayLike,
    ego_pose: ArrayLike,
    speed_mps: ArrayLike,
    yaw_rate_radps: ArrayLike,
    ego_footprint: Footprint,
    *,
    other_poses: ArrayLike,
    other_footprints: list[Footprint],
    road_edges: list[ArrayLike],
    speed_step: tuple[float, float] | None,
    settling_band_mps: float = 0.5,
) -> RunMetrics:
    """All metrics of one run from its ground-truth log.

    ``speed_step`` is ``(t_step_s, target_speed_mps)``, the speed change the scenario demands;
    the settling band is 5 % of the step or ``settling_band_mps``, whichever is larger.
    """
    t, v = _series(t_s, speed_mps)
    gaps = gap_series_m(ego_pose, ego_footprint, other_poses, other_footprints)
    g = min_gap(t, gaps)
    edge = edge_gap_series_m(ego_pose, ego_footprint, road_edges)
    if speed_step is None:
        overshoot = settling = math.nan
    else:
        t_step, target = speed_step
        overshoot = step_overshoot_pct(t, v, t_step, target)
        settling = settling_time_s(t, v, t_step, target, band_abs=settling_band_mps)
    return RunMetrics(
        min_gap_m=g.min_gap_m,
        min_gap_t_s=g.t_s,
        collision=g.collision,
        min_edge_gap_m=float(np.min(edge)),
        overshoot_pct=overshoot,
        settling_time_s=settling,
        rms_jerk_mps3=rms_jerk_mps3(t, v),
        rms_theta_ddot_radps2=rms_theta_ddot_radps2(t, yaw_rate_radps),
    )


#: how far ahead of a plan's stamp its tracking is measured: the next tick's state (a plan
#: period and its latency) and half a second
TRACKING_HORIZONS_S = (0.2, 0.5)


def plan_tracking_m(
    plans: list[tuple[float, FloatArray, FloatArray, FloatArray, FloatArray]],
    t_s: ArrayLike,
    ego_pose: ArrayLike,
    horizons_s: tuple[float, ...] = TRACKING_HORIZONS_S,
) -> dict[str, float]:
    """How far the car was from its plans, across and along them: per horizon ``h`` the
    p95 and the largest offset of the car (ground truth) ``h`` after a plan's stamp from the
    plan's position then, to the side of the plan's heading (``lateral``) and along it.

    ``plans`` holds ``(stamp in the run's seconds, t_s, x_m, y_m, theta_rad)`` of every plan
    the car was given; keys ``tracking_<lateral|along>_<p95|max>_m_<h>s`` (NaN without plans).
    """
    t, pose = np.asarray(t_s, dtype=float), np.asarray(ego_pose, dtype=float)
    out: dict[str, float] = {}
    for h in horizons_s:
        lateral, along = [], []
        for stamp, pt, px, py, pth in plans:
            at = stamp + h
            if len(t) < 2 or at > t[-1] or stamp < t[0]:
                continue
            dx = float(np.interp(at, t, pose[:, 0])) - float(np.interp(h, pt, px))
            dy = float(np.interp(at, t, pose[:, 1])) - float(np.interp(h, pt, py))
            th = float(np.interp(h, pt, pth))
            along.append(abs(dx * math.cos(th) + dy * math.sin(th)))
            lateral.append(abs(-dx * math.sin(th) + dy * math.cos(th)))
        for name, errors in (("lateral", lateral), ("along", along)):
            stem = f"tracking_{name}"
            out[f"{stem}_p95_m_{h:g}s"] = float(np.percentile(errors, 95)) if errors else math.nan
            out[f"{stem}_max_m_{h:g}s"] = float(max(errors)) if errors else math.nan
    return out
