"""The fixed-pattern OSQP wrapper against closed-form answers."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from planner import PlannerConfig
from planner.qp import FixedQP, QpPattern, osqp_settings


def _qp() -> tuple[FixedQP, dict[str, np.ndarray]]:
    # min (x0 - 3)² + (x1 + 1)² + x0·x1  s.t.  x0 + x1 = 1,  x0 <= 1.5
    p = QpPattern(2)
    p.add([0, 0, 1], [0, 1, 1])
    a = QpPattern(2)
    a.new_rows(2)
    a.add([0, 0, 1], [0, 1, 0], 1.0)
    data = {
        "p_vals": np.array([2.0, 1.0, 2.0]),
        "q": np.array([-6.0, 2.0]),
        "a_vals": np.ones(3),
        "lower": np.array([1.0, -np.inf]),
        "upper": np.array([1.0, 1.5]),
    }
    return FixedQP(p, a, osqp_settings(PlannerConfig())), data


@pytest.mark.parametrize("origin", [None, np.array([20.0, -7.0])])
def test_solution_does_not_depend_on_the_origin(origin: np.ndarray | None) -> None:
    # on x0 + x1 = 1 the cost is x0² - 9x0 + const (minimum at 4.5), so x0 sits on 1.5
    qp, data = _qp()
    res = qp.solve(**data, x0=np.array([0.5, 0.5]), origin=origin)
    assert res.ok
    assert_allclose(res.x, [1.5, -0.5], atol=1e-3)


@pytest.mark.parametrize("origin", [None, np.array([20.0, -7.0])])
def test_proximal_term_is_centred_on_the_guess(origin: np.ndarray | None) -> None:
    # a proximal term around the solution itself leaves the solution where it is
    qp, data = _qp()
    prox = np.array([50.0, 0.0, 50.0])
    res = qp.solve(**data, x0=np.array([1.5, -0.5]), p_prox=prox, origin=origin)
    assert res.ok
    assert_allclose(res.x, [1.5, -0.5], atol=1e-3)
