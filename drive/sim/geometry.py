"""Plane geometry shared by traffic, perception, scenarios and metrics.

Vehicles are unions of circles (as the planner models them): a :class:`Footprint` places
``n_circles`` equal circles along the body axis so that their union covers the
``length_m`` x ``width_m`` rectangle. Roads and routes are :class:`Path` polylines with
arc length, mapping road coordinates (s along the path, d to the left of it) to the plane.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

from drive.sim.errors import SimConfigError

FloatArray = npt.NDArray[np.float64]


class Footprint(BaseModel):
    """A rectangle covered by ``n_circles`` equal circles on its long axis.

    The pose of a vehicle is the centre of the rectangle; circle ``i`` sits at body offset
    ``offsets_m[i]`` along the heading.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    length_m: float = Field(4.7, gt=0.0)
    width_m: float = Field(1.85, gt=0.0)
    n_circles: int = Field(3, ge=1, le=10)

    @property
    def radius_m(self) -> float:
        """Radius of each circle: the half-diagonal of the rectangle's 1/n slice."""
        half_slice = self.length_m / (2.0 * self.n_circles)
        return math.hypot(half_slice, self.width_m / 2.0)

    @property
    def offsets_m(self) -> FloatArray:
        """Body-axis offsets of the circle centres from the rectangle centre, rear to front."""
        half_slice = self.length_m / (2.0 * self.n_circles)
        i = np.arange(self.n_circles, dtype=np.float64)
        return -self.length_m / 2.0 + half_slice * (2.0 * i + 1.0)

    def circles(self, x_m: float, y_m: float, heading_rad: float) -> FloatArray:
        """World circles ``(n_circles, 3)`` as rows ``(x_m, y_m, radius_m)`` for a pose."""
        off = self.offsets_m
        out = np.empty((self.n_circles, 3))
        out[:, 0] = x_m + off * math.cos(heading_rad)
        out[:, 1] = y_m + off * math.sin(heading_rad)
        out[:, 2] = self.radius_m
        return out


def surface_gap_m(circles_a: FloatArray, circles_b: FloatArray) -> float:
    """Smallest surface-to-surface distance between two unions of circles.

    Negative when they overlap (the depth of the deepest pair overlap).
    """
    d = np.hypot(
        circles_a[:, None, 0] - circles_b[None, :, 0],
        circles_a[:, None, 1] - circles_b[None, :, 1],
    )
    return float(np.min(d - circles_a[:, None, 2] - circles_b[None, :, 2]))


def segment_hits_circles(
    p0: tuple[float, float], p1: tuple[float, float], circles: FloatArray
) -> bool:
    """True when the segment ``p0``-``p1`` passes through (or touches) any of the circles."""
    x0, y0 = p0
    dx, dy = p1[0] - x0, p1[1] - y0
    seg2 = dx * dx + dy * dy
    cx = circles[:, 0] - x0
    cy = circles[:, 1] - y0
    if seg2 == 0.0:
        u = np.zeros(len(circles))
    else:
        u = np.clip((cx * dx + cy * dy) / seg2, 0.0, 1.0)
    ex = cx - u * dx
    ey = cy - u * dy
    return bool(np.any(ex * ex + ey * ey <= circles[:, 2] ** 2))


class Path:
    """A polyline with arc length: road coordinates ``(s, d)`` to plane coordinates.

    ``s`` is the distance along the polyline (extrapolated linearly past both ends), ``d``
    the signed offset to the left of it.
    """

    def __init__(self, points_m: npt.ArrayLike) -> None:
        pts = np.asarray(points_m, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise SimConfigError("a path needs at least two (x, y) points")
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(seg_len <= 0.0) or not np.all(np.isfinite(pts)):
            raise SimConfigError("path points must be finite and distinct")
        self.points_m = pts
        self.s_m = np.concatenate([[0.0], np.cumsum(seg_len)])
        self._heading = np.arctan2(seg[:, 1], seg[:, 0])

    @property
    def length_m(self) -> float:
        """Total arc length."""
        return float(self.s_m[-1])

    def _segment(self, s_m: float) -> int:
        i = int(np.searchsorted(self.s_m, s_m, side="right")) - 1
        return min(max(i, 0), len(self._heading) - 1)

    def heading_at(self, s_m: float) -> float:
        """Heading of the path at arc length ``s_m`` (of the segment holding it)."""
        return float(self._heading[self._segment(s_m)])

    def to_xy(self, s_m: float, d_m: float = 0.0) -> tuple[float, float, float]:
        """Plane point ``(x_m, y_m, path_heading_rad)`` at road coordinates ``(s, d)``."""
        i = self._segment(s_m)
        h = float(self._heading[i])
        ds = s_m - float(self.s_m[i])
        c, sn = math.cos(h), math.sin(h)
        x = float(self.points_m[i, 0]) + ds * c - d_m * sn
        y = float(self.points_m[i, 1]) + ds * sn + d_m * c
        return x, y, h

    def project(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Road coordinates ``(s, d)`` of the nearest point of the polyline to ``(x, y)``."""
        a = self.points_m[:-1]
        seg = self.points_m[1:] - a
        seg_len = np.diff(self.s_m)
        rel = np.array([x_m, y_m]) - a
        u = np.clip(np.einsum("ij,ij->i", rel, seg) / seg_len**2, 0.0, 1.0)
        foot = a + u[:, None] * seg
        dist = np.hypot(x_m - foot[:, 0], y_m - foot[:, 1])
        i = int(np.argmin(dist))
        cross = seg[i, 0] * rel[i, 1] - seg[i, 1] * rel[i, 0]
        s = float(self.s_m[i] + u[i] * seg_len[i])
        return s, math.copysign(float(dist[i]), cross)

    def offset(self, d_m: float) -> FloatArray:
        """The polyline offset by ``d_m`` to the left (vertex normals averaged at corners)."""
        n = len(self.points_m)
        normals = np.empty((n, 2))
        h = self._heading
        hv = np.concatenate([[h[0]], h])
        hn = np.concatenate([h, [h[-1]]])
        for k in range(n):
            # Bisector normal, scaled so that both adjacent segments are offset by d_m.
            mid = math.atan2(math.sin(hv[k]) + math.sin(hn[k]), math.cos(hv[k]) + math.cos(hn[k]))
            half = 0.5 * (hn[k] - hv[k])
            scale = 1.0 / max(math.cos(half), 1e-3)
            normals[k] = (-math.sin(mid) * scale, math.cos(mid) * scale)
        return self.points_m + d_m * normals


def arc_points(
    start: tuple[float, float, float], radius_m: float, angle_rad: float, step_m: float = 1.0
) -> FloatArray:
    """Points of a circular arc starting at pose ``(x, y, heading)`` turning ``angle_rad``
    (positive to the left) with radius ``radius_m``, sampled about every ``step_m``."""
    x0, y0, h0 = start
    n = max(2, math.ceil(abs(angle_rad) * radius_m / step_m) + 1)
    sign = 1.0 if angle_rad >= 0.0 else -1.0
    cx = x0 - sign * radius_m * math.sin(h0)
    cy = y0 + sign * radius_m * math.cos(h0)
    phi = np.linspace(0.0, angle_rad, n)
    headings = h0 + phi
    xs = cx + sign * radius_m * np.sin(headings)
    ys = cy - sign * radius_m * np.cos(headings)
    return np.column_stack([xs, ys])
