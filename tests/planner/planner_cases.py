"""Shared planner problems with known answers (imported by the planner tests)."""

from __future__ import annotations

from planner import EgoState, Goal, PlannerConfig, Weights, constant_velocity_obstacle
from planner.problem import Obstacle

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
