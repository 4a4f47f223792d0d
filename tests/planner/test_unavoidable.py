"""A scene with no collision-free plan: the SCPs stop and say so instead of running to the cap.

The known-unavoidable scene: the ego at 15 m/s in a single lane between two road edges, a
stopped car 10 m ahead. It cannot stop in time (15²/(2·6) = 18.75 m at the hardest braking)
and cannot pass (the lane leaves its circles 0.65 m each side of the centre, passing needs
2.2 m). ``tests/data/planner/sudden_braking_unavoidable.npz`` is a planning request of the
closed-loop bench (``amdrive bench scenarios --scenario sudden-braking --actuator first-order
--latency 0.1 --aeb off``, seed 0, 4.1 s in): the lead 21.5 m ahead braking at 8.4 m/s, the ego
at 14.9 m/s, the other lane free. It is *not* unavoidable: a change into the free lane misses
the lead, which IPOPT confirms. A planner that constrained only a fixed number of nearest circle
pairs per step (the road edges filled them) reported it as unavoidable.
"""

from __future__ import annotations

from typing import Any

import pytest
from planner_cases import saved_request

from planner import EgoState, Goal, MpcPlanner, PlannerConfig, RoadEdge, constant_velocity_obstacle
from planner.am import AmSolver
from planner.joint import JointSolver
from planner.problem import SolverSettings
from planner.scp import Scene, collision_unavoidable


def _saved_scene() -> tuple[PlannerConfig, Scene, tuple[Any, Any]]:
    d, config, ego, goal, obstacles = saved_request("sudden_braking_unavoidable.npz")
    scene = MpcPlanner(config).scene(ego, goal, obstacles, float(d["v_cmd_prev_mps"]))
    return config, scene, (d["guess_theta_ddot"], d["guess_v_cmd"])


def _boxed_in() -> tuple[PlannerConfig, Scene]:
    config = PlannerConfig(solver=SolverSettings(deadline_s=None))
    obstacles = [
        constant_velocity_obstacle(10.0, 0.0, 0.0, 0.0, n_steps=50, dt_s=0.1),
        RoadEdge(x_m=[-20.0, 200.0], y_m=[-1.75, -1.75], road_side="left"),
        RoadEdge(x_m=[-20.0, 200.0], y_m=[1.75, 1.75], road_side="right"),
    ]
    ego = EgoState(x_m=0.0, y_m=0.0, theta_rad=0.0, v_mps=15.0)
    scene = MpcPlanner(config).scene(ego, Goal(x_m=75.0, y_m=0.0), obstacles)
    return config, scene


@pytest.mark.parametrize("solver_cls", [AmSolver, JointSolver])
def test_an_unavoidable_collision_is_reported_as_such_before_the_cap(solver_cls: type) -> None:
    config, scene = _boxed_in()
    plan = solver_cls(config).solve(scene)
    assert plan.status == "infeasible"
    assert not plan.ok
    assert plan.message.startswith("collision unavoidable"), plan.message
    assert plan.iterations < config.solver.max_iterations
    # the plan's own check agrees: a real collision of metres, not a solver residual
    assert plan.max_violation_m > 1.0


def test_the_captured_braking_lead_is_avoided_in_the_free_lane() -> None:
    pytest.importorskip("casadi")
    from planner.reference import ReferenceSolver

    config, scene, guess = _saved_scene()
    for plan in (AmSolver(config).solve(scene, guess), ReferenceSolver(config).solve(scene, guess)):
        assert plan.ok, plan.message
        assert plan.max_violation_m <= config.solver.violation_tolerance_m
        assert plan.y_m.max() > 1.5  # out of the lead's lane (its centre y = 0)


def test_unavoidable_needs_max_weight_a_real_violation_and_no_progress() -> None:
    s = SolverSettings()
    top = s.slack_weight_max
    assert collision_unavoidable(s, 2.0, 2.0, top)
    assert collision_unavoidable(s, 2.0, 2.1, top)  # shrank < 10 %
    assert not collision_unavoidable(s, 2.0, 2.0, top / s.slack_growth)  # penalty can grow
    assert not collision_unavoidable(s, 1.5, 2.0, top)  # still shrinking
    # a few mm (inside the QPs' back-off) is what inexact ADMM solves leave: more iterations
    # remove it (measured on the suite's overtake: violations of 5-13 mm solved later)
    assert not collision_unavoidable(s, 0.5 * s.collision_backoff_m, 0.5, top)
