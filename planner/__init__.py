"""Planner: motion and actuator models, the optimal-control problem, AM and joint SCP, MPC.

Pure computation: numbers in, numbers out. Imports nothing from drive/, sysid/ or python-can.

Typical use (the daemon)::

    planner = MpcPlanner(PlannerConfig())
    plan = planner.plan(EgoState(...), Goal(...), obstacles, stamp_s=now_s)
    if plan.ok:
        ...  # execute plan.v_cmd_mps[0], plan.theta_ddot_radps2[0]
"""

from planner.errors import PlannerError, PlannerInputError, SolverError
from planner.models import (
    ACTUATOR_MODELS,
    ActuatorModel,
    FirstOrderActuator,
    LinearActuator,
    TauOfSpeedActuator,
    actuator_class,
)
from planner.mpc import MpcPlanner
from planner.plan import Plan
from planner.problem import (
    ActuatorConfig,
    EgoState,
    Footprint,
    Goal,
    Limits,
    Obstacle,
    PlannerConfig,
    RoadEdge,
    SolverSettings,
    StaticCircles,
    Weights,
    constant_velocity_obstacle,
    road_edge_from_circle_row,
)

__all__ = [
    "ACTUATOR_MODELS",
    "ActuatorConfig",
    "ActuatorModel",
    "EgoState",
    "FirstOrderActuator",
    "Footprint",
    "Goal",
    "Limits",
    "LinearActuator",
    "MpcPlanner",
    "Obstacle",
    "Plan",
    "PlannerConfig",
    "PlannerError",
    "PlannerInputError",
    "RoadEdge",
    "SolverError",
    "SolverSettings",
    "StaticCircles",
    "TauOfSpeedActuator",
    "Weights",
    "actuator_class",
    "constant_velocity_obstacle",
    "road_edge_from_circle_row",
]
