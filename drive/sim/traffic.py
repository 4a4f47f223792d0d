"""Scripted other vehicles: piecewise speed and lane-offset profiles along a road path.

A vehicle starts at arc length ``s0_m`` and lateral offset ``d0_m`` on the scenario's
reference path at ``speed_mps``. :class:`SpeedEvent` ramps the speed to a target at a
constant acceleration from a time on (constant speed = no event; "brake hard at t" = a speed
event to 0 at a high deceleration); :class:`LaneEvent` moves it to another lateral offset
along a quintic smooth step (zero lateral speed and acceleration at both ends) — a lane
change or a pull-out. A later event replaces whatever ramp is in progress, from the state it
has reached. Vehicles never reverse. States are closed-form in time, so the ground truth at
any instant does not depend on how the simulator steps.

The speed is the rate of arc length along the reference path; on a curve the vehicle's own
speed at an offset ``d`` differs by the factor ``1 - curvature·d`` (a few percent on the
scenario roads), which is neglected.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drive.sim.errors import SimConfigError
from drive.sim.geometry import FloatArray, Footprint, Path


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class SpeedEvent(_Frozen):
    """From ``t_s`` on, ramp the speed to ``target_speed_mps`` at ``accel_mps2`` (magnitude)."""

    t_s: float = Field(ge=0.0)
    target_speed_mps: float = Field(ge=0.0)
    accel_mps2: float = Field(gt=0.0)


class LaneEvent(_Frozen):
    """From ``t_s`` on, move to lateral offset ``target_offset_m`` within ``duration_s``."""

    t_s: float = Field(ge=0.0)
    target_offset_m: float
    duration_s: float = Field(gt=0.0)


class TrafficVehicleSpec(_Frozen):
    """One scripted vehicle."""

    id: int = Field(ge=0)
    s0_m: float
    d0_m: float = 0.0
    speed_mps: float = Field(ge=0.0)
    footprint: Footprint = Footprint()
    speed_events: tuple[SpeedEvent, ...] = ()
    lane_events: tuple[LaneEvent, ...] = ()


@dataclass(frozen=True)
class TrafficState:
    """Ground truth of one vehicle at an instant."""

    id: int
    t_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    circles: FloatArray  # (n, 3) rows (x_m, y_m, radius_m)


class _SpeedProfile:
    """Piecewise-constant acceleration; segments ``(t0, s0, v0, a)``."""

    def __init__(self, s0: float, v0: float, events: tuple[SpeedEvent, ...]) -> None:
        self.t0: list[float] = [0.0]
        self.seg: list[tuple[float, float, float]] = [(s0, v0, 0.0)]
        for ev in sorted(events, key=lambda e: e.t_s):
            s, v = self.at(ev.t_s)
            k = bisect.bisect_right(self.t0, ev.t_s)
            del self.t0[k:], self.seg[k:]
            dv = ev.target_speed_mps - v
            if dv == 0.0:
                self.t0.append(ev.t_s)
                self.seg.append((s, v, 0.0))
                continue
            a = math.copysign(ev.accel_mps2, dv)
            dur = abs(dv) / ev.accel_mps2
            self.t0 += [ev.t_s, ev.t_s + dur]
            self.seg += [(s, v, a), (s + v * dur + 0.5 * a * dur * dur, ev.target_speed_mps, 0.0)]

    def at(self, t: float) -> tuple[float, float]:
        k = max(bisect.bisect_right(self.t0, t) - 1, 0)
        s0, v0, a = self.seg[k]
        dt = t - self.t0[k]
        return s0 + v0 * dt + 0.5 * a * dt * dt, v0 + a * dt


def _smoothstep(u: float) -> tuple[float, float]:
    """Quintic smooth step and its derivative on [0, 1]."""
    if u <= 0.0:
        return 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0
    return u**3 * (10.0 - 15.0 * u + 6.0 * u * u), 30.0 * u * u * (1.0 - u) ** 2


class _LaneProfile:
    def __init__(self, d0: float, events: tuple[LaneEvent, ...]) -> None:
        self.d0 = d0
        self.t0: list[float] = []
        self.seg: list[tuple[float, float, float]] = []  # (d_start, d_end, duration)
        for ev in sorted(events, key=lambda e: e.t_s):
            d, _ = self.at(ev.t_s)
            self.t0.append(ev.t_s)
            self.seg.append((d, ev.target_offset_m, ev.duration_s))

    def at(self, t: float) -> tuple[float, float]:
        k = bisect.bisect_right(self.t0, t) - 1
        if k < 0:
            return self.d0, 0.0
        d_start, d_end, dur = self.seg[k]
        f, df = _smoothstep((t - self.t0[k]) / dur)
        return d_start + (d_end - d_start) * f, (d_end - d_start) * df / dur


class TrafficVehicle:
    """A scripted vehicle on a path."""

    def __init__(self, spec: TrafficVehicleSpec, path: Path) -> None:
        self.spec = spec
        self.path = path
        self._speed = _SpeedProfile(spec.s0_m, spec.speed_mps, spec.speed_events)
        self._lane = _LaneProfile(spec.d0_m, spec.lane_events)

    def state(self, t_s: float) -> TrafficState:
        """Ground truth at time ``t_s``."""
        s, v = self._speed.at(t_s)
        d, d_dot = self._lane.at(t_s)
        x, y, h = self.path.to_xy(s, d)
        heading = h + math.atan2(d_dot, v) if v > 0.0 else h
        return TrafficState(
            id=self.spec.id,
            t_s=t_s,
            x_m=x,
            y_m=y,
            heading_rad=heading,
            speed_mps=math.hypot(v, d_dot),
            circles=self.spec.footprint.circles(x, y, heading),
        )


class Traffic:
    """All scripted vehicles of a scenario."""

    def __init__(
        self, specs: tuple[TrafficVehicleSpec, ...] | list[TrafficVehicleSpec], path: Path
    ) -> None:
        ids = [s.id for s in specs]
        if len(set(ids)) != len(ids):
            raise SimConfigError(f"traffic vehicle ids must be unique, got {ids}")
        self.vehicles = [TrafficVehicle(spec, path) for spec in specs]

    def states(self, t_s: float) -> list[TrafficState]:
        """Ground truth of every vehicle at ``t_s``."""
        return [v.state(t_s) for v in self.vehicles]

    def trajectories(self, t_s: FloatArray) -> FloatArray:
        """Poses ``(n_vehicles, len(t_s), 4)`` as ``(x_m, y_m, heading_rad, speed_mps)``."""
        out = np.empty((len(self.vehicles), len(t_s), 4))
        for i, veh in enumerate(self.vehicles):
            for k, t in enumerate(t_s):
                st = veh.state(float(t))
                out[i, k] = (st.x_m, st.y_m, st.heading_rad, st.speed_mps)
        return out
