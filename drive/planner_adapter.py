"""The AM-MPC behind the daemon's planning requests: the ``"module:callable"`` of PlannerRunner.

:func:`make_planner` (``drive.planner_adapter:make_planner``) takes the ``[planner]`` table of
the daemon config, validates it with ``planner.PlannerConfig`` (errors name the field,
``planner.horizon_steps: must be > 0``) and builds one :class:`planner.MpcPlanner`, set up once
and warm-started from its previous plan. :meth:`MpcAdapter.plan` turns a
:class:`drive.core.PlanningRequest` (plain dicts, picklable) into ``planner.EgoState``,
``planner.Goal`` and ``planner.Obstacle`` and solves at the request's stamp.

A solve that does not succeed is returned as the planner's own ``Plan`` with ``ok == False``
(its ``status`` says why: ``max_iterations``, ``infeasible``, ``error``); the daemon hands such a
plan to the core as a planner failure (fallback on the previous plan), never as a plan to
follow. A request the planner rejects (a ``ValueError`` from its validation) raises: the runner
reports it as an error result, which is a failure as well.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

import planner
from drive.config import validate_section
from drive.realtime import leave_realtime

log = logging.getLogger(__name__)


class MpcAdapter:
    """One :class:`planner.MpcPlanner` answering :class:`drive.core.PlanningRequest` s."""

    def __init__(self, config: planner.PlannerConfig, solver: Literal["am", "joint"] = "am"):
        self.config = config
        self.mpc = planner.MpcPlanner(config, solver=solver)

    def plan(self, request: Any) -> planner.Plan:
        """Solve one ``PlanningRequest`` (``stamp_ns``, ``ego``, ``goal``, ``obstacles``).

        Raises
        ------
        ValueError
            The request does not validate as the planner's inputs (non-finite state, obstacle
            arrays not on the plan's grid, ...).
        """
        ego = planner.EgoState(**request.ego)
        goal = planner.Goal(**request.goal)
        obstacles = [planner_obstacle(o) for o in request.obstacles]
        return self.mpc.plan(ego, goal, obstacles, stamp_s=request.stamp_ns / 1e9)


def planner_obstacle(arrays: Mapping[str, Any]) -> planner.Obstacle | planner.RoadEdge:
    """A request's obstacle: a ``planner.Obstacle``, or for a road edge's row of circles (with
    ``road_side``) the ``planner.RoadEdge`` the row stands for, at its first sample."""
    side = arrays.get("road_side")
    if side is None:
        return planner.Obstacle(**arrays)
    x, y, theta = (np.asarray(arrays[k], dtype=float) for k in ("x_m", "y_m", "theta_rad"))
    if not (x.size and np.all(np.isfinite(x[:1])) and np.all(np.isfinite(y[:1]))):
        raise ValueError("road edge: x_m, y_m must be finite")
    return planner.road_edge_from_circle_row(
        float(x[0]),
        float(y[0]),
        float(theta[0]),
        arrays["circle_offsets_m"],
        radius_m=float(arrays["radius_m"]),
        road_side=side,
    )


def planner_config(section: Mapping[str, Any], *, source: str = "config") -> planner.PlannerConfig:
    """The validated ``[planner]`` section (:class:`drive.errors.ConfigError` naming the field)."""
    return validate_section(planner.PlannerConfig, dict(section), path="planner", source=source)


def make_planner(section: Mapping[str, Any]) -> MpcAdapter:
    """The factory PlannerRunner calls: ``"drive.planner_adapter:make_planner"``.

    Called in the planner process: it first leaves a real-time scheduling policy inherited from
    the daemon (``CPUSchedulingPolicy=fifo``), so a solve never competes with the control loop.
    """
    if leave_realtime():
        log.info("planner process: real-time policy dropped to SCHED_OTHER")
    return MpcAdapter(planner_config(section))


def make_joint_planner(section: Mapping[str, Any]) -> MpcAdapter:
    """The same with the joint SCP baseline (``"drive.planner_adapter:make_joint_planner"``)."""
    return MpcAdapter(planner_config(section), solver="joint")
