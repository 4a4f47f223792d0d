"""Shared planner problems with known answers (imported by the planner tests)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from planner import EgoState, Goal, PlannerConfig, Weights, constant_velocity_obstacle
from planner.problem import Obstacle, RoadEdge, road_edge_from_circle_row

#: captured planning requests of the closed-loop bench (``.npz``)
DATA = Path(__file__).resolve().parents[1] / "data" / "planner"

#: terminal weights high enough that a reachable goal is reached (the answer is known)
GOAL_CONFIG = PlannerConfig(weights=Weights(terminal_x=100, terminal_y=100, terminal_theta=100))
EGO = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=10.0)
REACHABLE_GOAL = Goal(x_m=52.0, y_m=1.5, theta_rad=0.0)
GOAL_BEHIND_OBSTACLE = Goal(x_m=50.0, y_m=0.0, theta_rad=0.0)


def static_obstacle() -> Obstacle:
    """A static round obstacle slightly left of the straight path to the goal."""
    return constant_velocity_obstacle(
        25.0, 0.3, 0.0, 0.0, n_steps=50, dt_s=0.1, circle_offsets_m=(0.0,), radius_m=1.0
    )


def saved_request(
    name: str,
) -> tuple[Any, PlannerConfig, EgoState, Goal, list[Obstacle | RoadEdge]]:
    """A captured request ``DATA/name``: the arrays, its config, ego state, goal and obstacles
    (``obstacle_offsets`` padded with NaN to a common length). A row of road-edge circles
    (``obstacle_road_side`` set) is the :class:`RoadEdge` it stands for, as the daemon's
    adapter makes it."""
    d = np.load(DATA / name)
    config = PlannerConfig.model_validate_json(str(d["config_json"]))
    sides = d["obstacle_road_side"] if "obstacle_road_side" in d else [""] * len(d["obstacle_x"])
    obstacles: list[Obstacle | RoadEdge] = []
    for x, y, th, off, r, side in zip(
        d["obstacle_x"],
        d["obstacle_y"],
        d["obstacle_theta"],
        d["obstacle_offsets"],
        d["obstacle_radius"],
        sides,
        strict=True,
    ):
        offsets = tuple(float(v) for v in off[~np.isnan(off)])
        if side:
            edge = road_edge_from_circle_row(
                float(x[0]), float(y[0]), float(th[0]), offsets, radius_m=float(r), road_side=side
            )
            obstacles.append(edge)
        else:
            obstacles.append(
                Obstacle(x_m=x, y_m=y, theta_rad=th, circle_offsets_m=offsets, radius_m=float(r))
            )
    x, y, th, rate, v = (float(a) for a in d["ego"])
    ego = EgoState(x_m=x, y_m=y, theta_rad=th, theta_dot_radps=rate, v_mps=v)
    goal = Goal(x_m=float(d["goal"][0]), y_m=float(d["goal"][1]), theta_rad=float(d["goal"][2]))
    return d, config, ego, goal, obstacles
