"""What the ego car's perception stack would publish, and the ground truth beside it.

:class:`PerceptionModel` turns the traffic's ground truth into an object list: a vehicle is
detected when one of its circle centres is within ``range_m`` (70 m) of the sensor and in line
of sight — the segment from the sensor to that centre passes through no other vehicle's
footprint (union of circles). A vehicle entirely behind another is hidden; one partly out
from behind it is seen, as a lidar sees the points on its visible part. Optional Gaussian
noise (seeded) perturbs the reported pose and speed; the circles follow the noisy pose.

Ground truth for metrics: :func:`ground_truth_gaps` gives the surface-to-surface distance
between the ego footprint and every vehicle (negative = overlap = collision).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drive.sim.geometry import FloatArray, segment_hits_circles, surface_gap_m
from drive.sim.traffic import TrafficState


class PerceptionParams(BaseModel):
    """Range, line-of-sight occlusion and noise of the perception model."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    range_m: float = Field(70.0, gt=0.0)
    occlusion: bool = True
    sensor_offset_m: float = 0.0  # along the ego heading from its pose (a roof lidar: 0)
    position_noise_std_m: float = Field(0.0, ge=0.0)
    heading_noise_std_rad: float = Field(0.0, ge=0.0)
    speed_noise_std_mps: float = Field(0.0, ge=0.0)


class PerceivedObject(BaseModel):
    """One object of the published list (world frame, SI units)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    id: int
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    circles: tuple[tuple[float, float, float], ...]  # (x_m, y_m, radius_m)
    stamp_ns: int


class PerceptionModel:
    """Range- and occlusion-limited detection of the traffic, seeded noise."""

    def __init__(self, params: PerceptionParams | None = None, seed: int = 0) -> None:
        self.params = params or PerceptionParams()
        # Its own stream: the plant draws from default_rng(seed), the sensors from its spawns.
        self._rng = np.random.default_rng([seed, 1])

    def visible(
        self, sensor_xy: tuple[float, float], target: TrafficState, others: Sequence[TrafficState]
    ) -> bool:
        """Whether ``target`` is within range and in line of sight past ``others``."""
        sx, sy = sensor_xy
        centres = target.circles[:, :2]
        in_range = np.hypot(centres[:, 0] - sx, centres[:, 1] - sy) <= self.params.range_m
        if not np.any(in_range):
            return False
        if not self.params.occlusion:
            return True
        blockers = [o.circles for o in others if o.id != target.id]
        for (cx, cy), ok in zip(centres, in_range, strict=True):
            if ok and not any(
                segment_hits_circles(sensor_xy, (float(cx), float(cy)), b) for b in blockers
            ):
                return True
        return False

    def observe(
        self,
        ego_x_m: float,
        ego_y_m: float,
        ego_heading_rad: float,
        traffic: Sequence[TrafficState],
        stamp_ns: int,
    ) -> list[PerceivedObject]:
        """The object list the perception stack publishes at ``stamp_ns``."""
        p = self.params
        sensor = (
            ego_x_m + p.sensor_offset_m * math.cos(ego_heading_rad),
            ego_y_m + p.sensor_offset_m * math.sin(ego_heading_rad),
        )
        out = []
        for target in traffic:
            if not self.visible(sensor, target, traffic):
                continue
            x, y, h, v = target.x_m, target.y_m, target.heading_rad, target.speed_mps
            circles = target.circles
            if p.position_noise_std_m or p.heading_noise_std_rad or p.speed_noise_std_mps:
                z = self._rng.standard_normal(4)
                dx = p.position_noise_std_m * float(z[0])
                dy = p.position_noise_std_m * float(z[1])
                dh = p.heading_noise_std_rad * float(z[2])
                x, y, h = x + dx, y + dy, h + dh
                v = max(v + p.speed_noise_std_mps * float(z[3]), 0.0)
                circles = _move_circles(target, dx, dy, dh)
            out.append(
                PerceivedObject(
                    id=target.id,
                    x_m=x,
                    y_m=y,
                    heading_rad=h,
                    speed_mps=v,
                    circles=tuple((float(c[0]), float(c[1]), float(c[2])) for c in circles),
                    stamp_ns=stamp_ns,
                )
            )
        return out


def _move_circles(target: TrafficState, dx: float, dy: float, dh: float) -> FloatArray:
    """The target's circles after moving its pose by (dx, dy) and rotating it by dh."""
    rel = target.circles[:, :2] - np.array([target.x_m, target.y_m])
    c, s = math.cos(dh), math.sin(dh)
    rot = np.column_stack([c * rel[:, 0] - s * rel[:, 1], s * rel[:, 0] + c * rel[:, 1]])
    out = target.circles.copy()
    out[:, :2] = rot + np.array([target.x_m + dx, target.y_m + dy])
    return out


def ground_truth_gaps(ego_circles: FloatArray, traffic: Sequence[TrafficState]) -> dict[int, float]:
    """Surface-to-surface distance from the ego footprint to each vehicle (< 0: collision)."""
    return {t.id: surface_gap_m(ego_circles, t.circles) for t in traffic}
