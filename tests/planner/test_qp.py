"""The dense QP backends against closed-form answers, and the condensed layers against the
states they stand for."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose
from planner_cases import EGO, GOAL_BEHIND_OBSTACLE, GOAL_CONFIG

from planner import PlannerConfig, RoadEdge, SolverSettings
from planner.am import ActiveSet, AngularLayer, VelocityLayer, constraint_keys
from planner.qp import DenseQP, solve_qp
from planner.scp import Rows, make_scene, roll

BACKENDS = ("daqp", "osqp")


def _qp() -> DenseQP:
    # min (x0 - 3)² + (x1 + 1)² + x0·x1  s.t.  x0 + x1 = 1,  x0 <= 1.5
    return DenseQP(
        h=np.array([[2.0, 1.0], [1.0, 2.0]]),
        f=np.array([-6.0, 2.0]),
        lb=np.array([-np.inf, -np.inf]),
        ub=np.array([1.5, np.inf]),
        a=np.array([[1.0, 1.0]]),
        lower=np.array([1.0]),
        upper=np.array([1.0]),
    )


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_backends_find_the_closed_form_optimum(backend: str) -> None:
    # on x0 + x1 = 1 the cost is x0² - 9x0 + const (minimum at 4.5), so x0 sits on 1.5
    res = solve_qp(_qp(), SolverSettings(qp_solver=backend))
    assert res.ok, res.status
    assert_allclose(res.x, [1.5, -0.5], atol=1e-6)
    assert res.objective == pytest.approx(_qp().objective(np.array([1.5, -0.5])), abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_infeasible_qp_is_reported(backend: str) -> None:
    qp = dataclasses.replace(_qp(), ub=np.array([0.0, 0.0]))  # x0 + x1 = 1 out of reach
    res = solve_qp(qp, SolverSettings(qp_solver=backend))
    assert res.infeasible and not res.ok


def test_a_warm_active_set_gives_the_same_optimum() -> None:
    cold = solve_qp(_qp(), SolverSettings())
    assert cold.active is not None
    assert cold.active[0] == 1  # x0 at its upper bound
    warm = solve_qp(dataclasses.replace(_qp(), sense=cold.active), SolverSettings())
    assert_allclose(warm.x, cold.x, atol=1e-12)
    # a wrong working set is corrected, not trusted
    wrong = np.array([0, 3, 0], dtype=np.int32)  # x1 at a lower bound it does not have
    fixed = solve_qp(dataclasses.replace(_qp(), sense=wrong), SolverSettings())
    assert fixed.ok
    assert_allclose(fixed.x, cold.x, atol=1e-9)


def test_active_sets_are_carried_by_what_a_row_constrains() -> None:
    rows = Rows(
        step=np.array([3, 7]),
        ego=np.array([0, 2]),
        source=np.array([5, 9]),
        normal=np.zeros((2, 2)),
        margin_m=np.zeros(2),
    )
    steps = np.arange(8)
    # 16 inputs (two blocks of 8 steps, as the joint QP's), the slack, one block, two rows
    keys = constraint_keys(16, 8, [(np.zeros((8, 16)), steps, steps, steps)], rows)
    assert len(np.unique(keys)) == keys.size == 16 + 1 + 8 + 2
    memory = ActiveSet()
    assert memory.sense(keys) is None
    active = np.zeros(keys.size, dtype=np.int32)
    active[-1] = 3  # the second row (step 7) was active at its lower bound
    active[10] = 1  # the second input block's step 2 at its upper bound
    memory.store(keys, active)
    # the same row in another QP, in another position, is found; unknown ones are inactive
    again = np.concatenate((keys[-1:], keys[:3], keys[10:11]))
    assert list(memory.sense(again)) == [3, 0, 0, 0, 1]
    # re-timed one step later: the row is at step 6, the input at step 1 of its own block
    memory.shift(1)
    later = Rows(
        step=np.array([6]),
        ego=np.array([2]),
        source=np.array([9]),
        normal=np.zeros((1, 2)),
        margin_m=np.zeros(1),
    )
    moved = constraint_keys(16, 8, [], later)
    sense = memory.sense(moved)
    assert sense is not None
    assert sense[-1] == 3
    assert sense[9] == 1 and sense[10] == 0  # block 1, step 1 (not leaking into block 0)
    assert sense[1] == 0


def _scene(config: PlannerConfig, obstacles: list) -> object:
    return make_scene(
        config, config.actuator.build(), ego=EGO, goal=GOAL_BEHIND_OBSTACLE, obstacles=obstacles
    )


def test_the_velocity_layer_positions_are_those_of_the_rollout() -> None:
    # the condensed velocity layer is exact: a step δv_c moves the last position by M δv_c,
    # as a rollout of the full model with the same heading does
    config = GOAL_CONFIG
    scene = _scene(config, [])
    traj = roll(scene, np.full(50, 0.02), np.full(50, 10.0))
    layer = VelocityLayer(config).build(scene, traj, 100.0)
    step = np.linspace(-1.0, 1.0, 50)
    moved = roll(scene, traj.theta_ddot_radps2, traj.v_cmd_mps + step)
    z = np.concatenate((step, [0.0]))
    zero = np.zeros(51)
    # the QP's objective is the true cost (jerk and terminal terms) up to a constant
    from planner.scp import cost_terms

    delta_qp = layer.qp.objective(z) - layer.qp.objective(zero)
    delta_true = cost_terms(scene, moved)["total"] - cost_terms(scene, traj)["total"]
    assert delta_qp == pytest.approx(delta_true, rel=1e-6, abs=1e-9)


def test_the_angular_layer_is_the_first_order_model_of_the_cost() -> None:
    config = GOAL_CONFIG
    scene = _scene(config, [])
    traj = roll(scene, np.zeros(50), np.full(50, 10.0))
    layer = AngularLayer(config).build(scene, traj, 100.0, 0.2)
    from planner.scp import cost_terms

    base = cost_terms(scene, traj)["total"]
    for scale in (1e-3, 1e-4):
        step = scale * np.sin(np.arange(50) / 7.0)
        moved = roll(scene, step, traj.v_cmd_mps)
        z = np.concatenate((step, [0.0]))
        delta_qp = layer.qp.objective(z) - layer.qp.objective(np.zeros(51))
        delta_true = cost_terms(scene, moved)["total"] - base
        # positions linearized in θ: the model error is of second order in the step
        assert abs(delta_qp - delta_true) <= 50.0 * scale**2 + 1e-12


def _lane_change_scene(config: PlannerConfig) -> object:
    from planner import Goal, constant_velocity_obstacle

    obstacles = [
        constant_velocity_obstacle(30.0, 0.0, 0.0, 7.0, n_steps=50, dt_s=0.1),
        constant_velocity_obstacle(-15.0, 3.5, 0.0, 14.0, n_steps=50, dt_s=0.1),
        RoadEdge(x_m=[-20.0, 400.0], y_m=[-1.75, -1.75], road_side="left"),
        RoadEdge(x_m=[-20.0, 400.0], y_m=[5.25, 5.25], road_side="right"),
        RoadEdge(x_m=[-20.0, 400.0], y_m=[-60.0, -60.0], road_side="left"),
    ]
    return make_scene(
        config,
        config.actuator.build(),
        ego=EGO,
        goal=Goal(x_m=70.0, y_m=3.5),
        obstacles=obstacles,
    )


@pytest.mark.parametrize("layer_cls", [AngularLayer, VelocityLayer])
def test_rows_left_out_of_a_layer_cannot_change_its_solution(
    layer_cls: type, monkeypatch: pytest.MonkeyPatch
) -> None:
    import planner.am

    config = GOAL_CONFIG
    scene = _lane_change_scene(config)
    # a guess that changes lanes gently: rows of every kind, some far, some close
    traj = roll(
        scene,
        np.concatenate((np.full(10, 0.05), np.full(10, -0.05), np.zeros(30))),
        np.full(50, 10.0),
    )

    def build(layer: object) -> object:
        if isinstance(layer, AngularLayer):
            return layer.build(scene, traj, 100.0, 0.2)
        return layer.build(scene, traj, 100.0)

    pruned = build(layer_cls(config))
    with monkeypatch.context() as m:
        everything = planner.am.collision_rows
        m.setattr(planner.am, "collision_rows", lambda s, t, reach=None: everything(s, t))
        m.setattr(planner.am, "motion_bound", lambda rows, *a: np.full(len(rows), np.inf))
        m.setattr(planner.am, "tightest_edge_rows", lambda rows, c: np.arange(len(rows)))
        full = build(layer_cls(config))
    assert len(pruned.rows) < len(full.rows)  # the bound left rows out
    # an edge 60 m away cannot bind: the pruned layer has no row of it
    far_edge = scene.obstacle_centres.shape[1] + 2
    assert not np.any(pruned.rows.source == far_edge)
    a, b = solve_qp(pruned.qp, config.solver), solve_qp(full.qp, config.solver)
    assert a.ok and b.ok
    assert_allclose(a.x, b.x, atol=1e-7)
    assert a.objective == pytest.approx(b.objective, rel=1e-9, abs=1e-12)


def test_every_bound_and_row_of_a_layer_has_its_key_in_the_qps_order() -> None:
    from planner import EgoState, Goal, PlannerConfig, RoadEdge, constant_velocity_obstacle
    from planner.am import AngularLayer, VelocityLayer
    from planner.mpc import MpcPlanner
    from planner.scp import roll, straight_guess

    config = PlannerConfig.model_validate(
        {"safety": {"following": True}, "solver": {"edge_margin_m": 0.3}}
    )
    lead = constant_velocity_obstacle(20.0, 0.0, 0.0, 5.0, n_steps=50, dt_s=0.1)
    edge = RoadEdge(x_m=[-10.0, 90.0], y_m=[-1.75, -1.75], road_side="left")
    ego = EgoState(x_m=0.0, y_m=-0.5, theta_rad=0.0, v_mps=10.0)
    scene = MpcPlanner(config).scene(ego, Goal(x_m=60.0, y_m=0.0), [lead, edge])
    traj = roll(scene, *straight_guess(scene))
    # slacks after the 50 inputs: collisions, following, road edges; the lead straight ahead
    # is kept by the gap (the longitudinal face), which the angular layer leaves to the speed
    for layer, kinds in (
        (AngularLayer(config).build(scene, traj, 100.0, 0.2), [11, 14]),
        (VelocityLayer(config).build(scene, traj, 100.0), [11, 12, 14]),
    ):
        qp = layer.qp
        assert layer.keys.size == qp.n + qp.a.shape[0]
        assert qp.n == 50 + len(kinds)
        assert sorted((layer.keys[50 : qp.n] >> 48).tolist()) == kinds
