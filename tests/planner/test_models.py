"""Motion and actuator models: the closed form (eqn. 5) equals the recursion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from planner import (
    ACTUATOR_MODELS,
    FirstOrderActuator,
    LinearActuator,
    PlannerInputError,
    TauOfSpeedActuator,
    actuator_class,
)
from planner.models import angular_maps, rollout, rollout_heading

DT = 0.1


def _tau_v() -> TauOfSpeedActuator:
    return TauOfSpeedActuator(
        speed_centres_mps=(0.0, 10.0, 20.0),
        tau_weights_s=(0.3, 0.5, 0.8),
        rbf_width_mps=6.0,
        tau_offset_s=0.1,
    )


@settings(max_examples=40, derandomize=True, deadline=None)
@given(
    tau_s=st.floats(0.05, 3.0),
    v0=st.floats(0.0, 25.0),
    cmds=st.lists(st.floats(0.0, 25.0), min_size=1, max_size=60),
)
def test_first_order_closed_form_equals_recursion(
    tau_s: float, v0: float, cmds: list[float]
) -> None:
    model = FirstOrderActuator(tau_s=tau_s)
    v_cmd = np.array(cmds)
    gain, free = model.velocity_map(v0, len(v_cmd), DT)
    recursion = model.rollout(v0, v_cmd, DT)
    assert_allclose(gain @ v_cmd + free, recursion[1:], rtol=1e-10, atol=1e-10)
    # the paper's closed form entry by entry: G[i, j] = (1 - m) m^(i-j)
    m = np.exp(-DT / tau_s)
    i, j = np.tril_indices(len(v_cmd))
    assert_allclose(gain[i, j], (1 - m) * m ** (i - j), rtol=1e-12)
    assert_allclose(np.triu(gain, 1), 0.0)


def test_linear_actuator_reaches_command_in_one_step() -> None:
    v_cmd = np.array([3.0, 5.0, 5.0, 1.0])
    gain, free = LinearActuator().velocity_map(7.0, 4, DT)
    assert_allclose(gain, np.eye(4))
    assert_allclose(free, 0.0)
    assert_allclose(LinearActuator().rollout(7.0, v_cmd, DT)[1:], v_cmd)


@settings(max_examples=30, derandomize=True, deadline=None)
@given(v0=st.floats(0.0, 25.0), cmds=st.lists(st.floats(0.0, 25.0), min_size=1, max_size=50))
def test_tau_v_closed_form_along_the_true_speed_equals_recursion(
    v0: float, cmds: list[float]
) -> None:
    model = _tau_v()
    v_cmd = np.array(cmds)
    truth = model.rollout(v0, v_cmd, DT)
    gain, free = model.velocity_map(v0, len(v_cmd), DT, v_guess_mps=truth)
    assert_allclose(gain @ v_cmd + free, truth[1:], rtol=1e-9, atol=1e-9)


def test_tau_v_evaluates_the_rbf() -> None:
    model = _tau_v()
    v = np.array([0.0, 10.0, 20.0])
    expected = 0.1 + np.exp(-(((v[:, None] - [0.0, 10.0, 20.0]) / 6.0) ** 2)) @ [0.3, 0.5, 0.8]
    assert_allclose(model.tau(v), expected, rtol=1e-12)


def test_heading_maps_match_the_recursion() -> None:
    rng = np.random.default_rng(1)
    u = rng.normal(size=50)
    t_theta, t_rate = angular_maps(50, DT)
    theta, rate = rollout_heading(0.3, -0.1, u, DT)
    steps = np.arange(1, 51)
    assert_allclose(theta[1:], 0.3 - 0.1 * DT * steps + t_theta @ u, atol=1e-12)
    assert_allclose(rate[1:], -0.1 + t_rate @ u, atol=1e-12)


def test_rollout_goes_straight_at_constant_command() -> None:
    traj = rollout(
        (1.0, 2.0, 0.0, 0.0, 10.0),
        np.zeros(10),
        np.full(10, 10.0),
        FirstOrderActuator(tau_s=0.5),
        DT,
    )
    assert_allclose(traj.x_m, 1.0 + 10.0 * DT * np.arange(11))
    assert_allclose(traj.y_m, 2.0)


def test_registry_is_lazy_and_names_unknown_models() -> None:
    assert set(ACTUATOR_MODELS) == {"linear", "first-order", "tau-v"}
    assert actuator_class("tau-v") is TauOfSpeedActuator
    with pytest.raises(PlannerInputError, match=r"actuator.model: unknown actuator model 'second'"):
        actuator_class("second")


@pytest.mark.parametrize("tau_s", [-0.1, 0.0, float("nan")])
def test_bad_tau_is_rejected(tau_s: float) -> None:
    with pytest.raises(PlannerInputError, match=r"actuator\.tau_s"):
        FirstOrderActuator(tau_s=tau_s)


def test_tau_v_rejects_negative_tau_and_mismatched_weights() -> None:
    with pytest.raises(PlannerInputError, match="tau_weights_s"):
        TauOfSpeedActuator(speed_centres_mps=(0.0, 5.0), tau_weights_s=(0.3,))
    with pytest.raises(PlannerInputError, match=r"tau\(v\) must be > 0"):
        TauOfSpeedActuator(speed_centres_mps=(5.0,), tau_weights_s=(-1.0,), tau_offset_s=0.2)
