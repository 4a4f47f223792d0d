"""A scene with no collision-free plan: the SCPs stop and say so instead of running to the cap.

``tests/data/planner/sudden_braking_unavoidable.npz`` is one planning request of the closed-loop
bench (``amdrive bench scenarios --scenario sudden-braking --actuator first-order --latency 0.1
--aeb off``, seed 0, tick at 4.1 s after the start, tau 0.93 s identified by the bench): the
lead 21.5 m ahead, braking, is at 8.4 m/s, the ego at 14.9 m/s, and the first-order
model with the acceleration bound on ``(v_c,i - v_{i-1})/Δt`` cannot decelerate enough. The
exact NLP (IPOPT, :mod:`planner.reference`) reports ``Infeasible_Problem_Detected`` on it with
a 2.49 m violation left. Before: AM ran all 30 iterations (most QPs at thousands of OSQP
iterations) and returned ``max_iterations: angular layer: OSQP maximum iterations reached``;
the joint SCP stops on a QP that OSQP (and qpOASES) find primal infeasible at a trust region of
1/128: a hard bound the warm-start guess breaks (the acceleration row at step 0, by 0.12 m/s)
that the small trust region does not let it repair; it still does (not changed here). The
guess is the warm start the daemon's planner used (the last good plan, 0.2 s old, shifted).
"""

from __future__ import annotations

from typing import Any

from planner_cases import saved_request

from planner import MpcPlanner, PlannerConfig
from planner.am import AmSolver
from planner.problem import SolverSettings
from planner.scp import Scene, collision_unavoidable


def _saved_scene() -> tuple[PlannerConfig, Scene, tuple[Any, Any]]:
    d, config, ego, goal, obstacles = saved_request("sudden_braking_unavoidable.npz")
    scene = MpcPlanner(config).scene(ego, goal, obstacles, float(d["v_cmd_prev_mps"]))
    return config, scene, (d["guess_theta_ddot"], d["guess_v_cmd"])


def test_am_reports_an_unavoidable_collision_as_such_before_the_cap() -> None:
    config, scene, guess = _saved_scene()
    plan = AmSolver(config).solve(scene, guess)
    assert plan.status == "infeasible"
    assert not plan.ok
    assert plan.message.startswith("collision unavoidable"), plan.message
    assert plan.iterations < config.solver.max_iterations
    # the plan's own check agrees: a real collision of metres, not an ADMM residual
    assert plan.max_violation_m > 1.0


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
