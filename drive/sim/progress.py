"""Whether a run made progress: safety is not bought by stalling.

Per run of ``amdrive bench scenarios`` (from its ground truth):

- ``travelled_m``: the ego's progress along the route; ``free_road_m``: what a car that
  starts at the ego's speed and follows the scenario's desired speed profile at most
  :data:`FREE_ACCEL_MPS2` up and :data:`FREE_DECEL_MPS2` down covers in the same time on an
  empty road; ``progress_pct`` the ratio;
- ``standstill_free_s``: time below :data:`STANDSTILL_MPS` with no vehicle ahead in the
  ego's lane within :data:`FREE_AHEAD_M` (stopped for nothing);
- ``maneuver``: ``lane-change``: ``"done"`` if the ego ends in the target lane, else
  ``"not done"``; ``occluded-overtake``: ``"done"`` (back in its lane ahead of the van),
  ``"aborted"`` (in its lane behind the van) or ``"not done"``; ``None`` for the others.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drive.sim.geometry import Path
from drive.sim.scenarios import Scenario

FREE_ACCEL_MPS2 = 2.0
FREE_DECEL_MPS2 = 3.0
STANDSTILL_MPS = 0.5
FREE_AHEAD_M = 30.0
#: "in a lane": the reference point within this of the lane's centreline
IN_LANE_M = 0.75


def free_road_m(scenario: Scenario, v0_mps: float, duration_s: float, dt_s: float = 0.01) -> float:
    """The distance of the free-road reference car (module docstring) in ``duration_s``."""
    s, v = 0.0, float(v0_mps)
    for _ in range(round(duration_s / dt_s)):
        target = scenario.desired_speed_mps(s)
        dv = float(np.clip(target - v, -FREE_DECEL_MPS2 * dt_s, FREE_ACCEL_MPS2 * dt_s))
        v += dv
        s += v * dt_s
    return s


def progress(
    scenario: Scenario, t_s: np.ndarray, ego: np.ndarray, traffic: np.ndarray
) -> dict[str, Any]:
    """The progress keys of a run's row; ``ego`` ``(T, >=4)`` x, y, heading, speed;
    ``traffic`` ``(n, T, >=2)`` x, y."""
    route, road = scenario.route_path(), Path(scenario.road_reference)
    if len(t_s) < 2:
        return {"travelled_m": 0.0, "free_road_m": 0.0, "progress_pct": float("nan"),
                "standstill_free_s": 0.0, "maneuver": None}  # fmt: skip
    s_start, _ = route.project(float(ego[0, 0]), float(ego[0, 1]))
    s_end, _ = route.project(float(ego[-1, 0]), float(ego[-1, 1]))
    travelled = s_end - s_start
    free = free_road_m(scenario, float(ego[0, 3]), float(t_s[-1] - t_s[0]))
    ego_sd = np.array([road.project(float(x), float(y)) for x, y in ego[:, :2]])
    dt = np.diff(t_s, append=t_s[-1])
    stopped = ego[:, 3] < STANDSTILL_MPS
    blocked = np.zeros(len(t_s), dtype=bool)
    others = []
    for k in range(traffic.shape[0]):
        sd = np.array([road.project(float(x), float(y)) for x, y in traffic[k, :, :2]])
        others.append(sd)
        ahead = sd[:, 0] - ego_sd[:, 0]
        same_lane = np.abs(sd[:, 1] - ego_sd[:, 1]) < scenario.lane_width_m / 2.0
        blocked |= same_lane & (ahead > 0.0) & (ahead <= FREE_AHEAD_M)
    standstill = float(np.sum(dt[stopped & ~blocked]))
    return {
        "travelled_m": travelled,
        "free_road_m": free,
        "progress_pct": 100.0 * travelled / free if free > 0 else float("nan"),
        "standstill_free_s": standstill,
        "maneuver": _maneuver(scenario, ego_sd[-1], [o[-1] for o in others]),
    }


def _maneuver(scenario: Scenario, ego_end: np.ndarray, others_end: list[np.ndarray]) -> str | None:
    s, d = float(ego_end[0]), float(ego_end[1])
    if scenario.name == "lane-change":
        return "done" if abs(d - scenario.lane_width_m) < IN_LANE_M else "not done"
    if scenario.name == "occluded-overtake" and others_end:
        van_s = float(others_end[0][0])
        if abs(d) >= IN_LANE_M:
            return "not done"
        return "done" if s > van_s else "aborted"
    return None
