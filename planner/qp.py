"""The condensed QPs and the solvers behind them: DAQP (dense, exact active set) or OSQP.

Every layer of AM and the joint SCP is a small dense QP in its inputs (and the collision
slacks), the states following by affine maps::

    min ½ zᵀHz + fᵀz   s.t.   lb ≤ z ≤ ub,   lower ≤ A z ≤ upper

:func:`solve_qp` solves one with the backend named by ``solver.qp_solver``: ``"daqp"``, a dual
active-set method that returns the exact optimum of the QP (Arnström et al., 2022), or
``"osqp"`` (ADMM, to ``solver.osqp_eps_*``). Both report a :class:`QpResult`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.errors import SolverError
from planner.problem import SolverSettings

FloatArray = NDArray[np.float64]

#: what DAQP takes for an absent bound
_DAQP_INF = 1e30
#: DAQP exit flags: 1 optimal, 2 optimal with soft constraints violated; negative: failed
_DAQP_STATUS = {
    1: "solved",
    2: "solved",
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration_limit",
    -5: "nonconvex",
    -6: "initial_active_set_overdetermined",
}


@dataclass(frozen=True)
class DenseQP:
    """``min ½zᵀHz + fᵀz`` s.t. ``lb ≤ z ≤ ub`` and ``lower ≤ A z ≤ upper`` (dense)."""

    h: FloatArray
    f: FloatArray
    lb: FloatArray
    ub: FloatArray
    a: FloatArray
    lower: FloatArray
    upper: FloatArray
    #: DAQP's working set to start from, one flag per bound and row (0 inactive, 1 at the
    #: upper bound, 3 at the lower): the active set of a similar QP solved before
    sense: NDArray[np.int32] | None = None

    @property
    def n(self) -> int:
        return int(self.f.size)

    @property
    def m(self) -> int:
        return int(self.a.shape[0])

    def objective(self, z: FloatArray) -> float:
        """``½zᵀHz + fᵀz``."""
        return float(0.5 * z @ self.h @ z + self.f @ z)


@dataclass(frozen=True)
class QpResult:
    """One QP solve."""

    x: FloatArray
    status: str
    iterations: int
    objective: float
    solve_time_s: float
    #: the active set at the optimum in :attr:`DenseQP.sense`'s flags (DAQP only)
    active: NDArray[np.int32] | None = None

    @property
    def ok(self) -> bool:
        return self.status == "solved"

    @property
    def infeasible(self) -> bool:
        return self.status == "infeasible"


def solve_qp(qp: DenseQP, settings: SolverSettings) -> QpResult:
    """Solve ``qp`` with ``settings.qp_solver``; a backend crash raises :class:`SolverError`."""
    t0 = time.perf_counter()
    active = None
    if settings.qp_solver == "daqp":
        x, status, iterations, active = _solve_daqp(qp)
        if status in ("initial_active_set_overdetermined", "cycling") and qp.sense is not None:
            # the warm working set was linearly dependent or degenerate: start from none
            x, status, more, active = _solve_daqp(dataclasses.replace(qp, sense=None))
            iterations += more
    else:
        x, status, iterations = _solve_osqp(qp, settings)
    if status == "solved" and not np.all(np.isfinite(x)):
        status = "non_finite"
    objective = qp.objective(x) if np.all(np.isfinite(x)) else float("nan")
    return QpResult(x, status, iterations, objective, time.perf_counter() - t0, active)


def _solve_daqp(qp: DenseQP) -> tuple[FloatArray, str, int, NDArray[np.int32]]:
    import daqp

    upper = np.concatenate((qp.ub, qp.upper))
    lower = np.concatenate((qp.lb, qp.lower))
    upper = np.minimum(upper, _DAQP_INF)
    lower = np.maximum(lower, -_DAQP_INF)
    if qp.sense is None:
        sense = np.zeros(upper.size, dtype=np.int32)
    else:
        sense = np.array(qp.sense, dtype=np.int32)
    try:
        x, _, exitflag, info = daqp.solve(
            np.ascontiguousarray(qp.h),
            np.ascontiguousarray(qp.f),
            np.ascontiguousarray(qp.a),
            upper,
            lower,
            sense,
        )
    except (ValueError, RuntimeError, TypeError) as e:
        raise SolverError(f"DAQP failed: {e}") from e
    status = _DAQP_STATUS.get(int(exitflag), f"daqp_exit_{int(exitflag)}")
    lam = np.asarray(info.get("lam", np.zeros(upper.size)), dtype=float)
    # DAQP's multipliers: positive at an upper bound, negative at a lower one
    active = np.where(lam > 0.0, 1, np.where(lam < 0.0, 3, 0)).astype(np.int32)
    return np.asarray(x, dtype=float), status, int(info.get("iterations", 0)), active


def _solve_osqp(qp: DenseQP, settings: SolverSettings) -> tuple[FloatArray, str, int]:
    import osqp
    from scipy import sparse

    p = sparse.triu(sparse.csc_matrix(qp.h), format="csc")
    a = sparse.vstack((sparse.identity(qp.n, format="csc"), sparse.csc_matrix(qp.a)), "csc")
    lower = np.concatenate((qp.lb, qp.lower))
    upper = np.concatenate((qp.ub, qp.upper))
    options: dict[str, Any] = {
        "verbose": False,
        "eps_abs": settings.osqp_eps_abs,
        "eps_rel": settings.osqp_eps_rel,
        "max_iter": settings.osqp_max_iter,
        "polishing": settings.osqp_polishing,
    }
    try:
        solver = osqp.OSQP()
        solver.setup(p, qp.f, a, lower, upper, **options)
        res = solver.solve(raise_error=False)
    except (ValueError, RuntimeError, osqp.OSQPException) as e:
        raise SolverError(f"OSQP failed: {e}") from e
    status_val = int(res.info.status_val)
    if status_val == osqp.SolverStatus.OSQP_SOLVED:
        status = "solved"
    elif status_val in (
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
        osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE,
    ):
        status = "infeasible"
    else:
        status = f"osqp_{res.info.status}".replace(" ", "_")
    x = np.asarray(res.x, dtype=float) if res.x is not None else np.full(qp.n, np.nan)
    return x, status, int(res.info.iter)
