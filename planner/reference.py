"""Reference solver: the exact NLP in CasADi + IPOPT (bench and test extras only).

The same problem as :mod:`planner.am` without any linearization: the full nonlinear dynamics
(multiple shooting: states are variables tied by equality constraints), the collision
constraints as true circles ``‖p - o‖² ≥ R²``, the exact Hessian from CasADi's automatic
differentiation, warm-started from the same guess the SCP solvers get.

To keep the NLP small the solver keeps, for every step, ego circle and obstacle, the
``circles_per_pair`` obstacle circles nearest to the guess, and for every road edge side the
half-plane of the segment nearest to the guess (as the SCPs do); after the solve the true
violation is checked against *all* circles and segments and, if any is violated or the solution
reaches into the road edges' back-off and margin band (a tangent half-plane chosen on a curve
at the guess lets the solution through the edge further along), the selection is redone around
the solution and the NLP solved again (``max_rounds``, or until the selection repeats). The
radii carry the SCPs' back-off (``solver.collision_backoff_m``), so all three solve the same
problem. The NLP is built once per obstacle count and reused with new parameters, as a user of
CasADi would.

Warm start (:meth:`ReferenceSolver.solve` with ``warm``): the primal guess, and the multipliers
of the previous solve re-timed by the elapsed steps, with ``warm_start_init_point`` and a small
``mu_init`` so that IPOPT starts near the central path instead of from scratch.

``casadi`` is imported lazily: it is not a runtime dependency of the planner.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planner.am import make_plan
from planner.errors import PlannerInputError, SolverError
from planner.models import FirstOrderActuator, LinearActuator, TauOfSpeedActuator
from planner.plan import Plan
from planner.problem import PlannerConfig
from planner.scp import (
    Scene,
    cold_guess,
    edge_clearance,
    edge_margin_depth_m,
    heading_bounds,
    max_violation_m,
    nearest_per_group,
    roll,
)

FloatArray = NDArray[np.float64]

_FAR_M = 1e4  # where unused obstacle parameters are parked

_STATUS = {
    "Solve_Succeeded": "solved",
    "Solved_To_Acceptable_Level": "solved_inaccurate",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Infeasible_Problem_Detected": "infeasible",
    "Restoration_Failed": "infeasible",
}


#: (nlpsol function, its warm-start twin, lbx, ubx, lbg, ubg, constraints per step)
_Built = tuple[Any, Any, FloatArray, FloatArray, FloatArray, FloatArray, int]


def _import_casadi() -> Any:
    try:
        import casadi
    except ImportError as e:  # pragma: no cover - casadi is in the test and bench extras
        raise SolverError("the reference solver needs casadi (pip install 'amdrive[bench]')") from e
    return casadi


class ReferenceSolver:
    """IPOPT on the exact NLP for one :class:`PlannerConfig`."""

    name = "ipopt"

    def __init__(
        self,
        config: PlannerConfig,
        *,
        circles_per_pair: int = 1,
        max_rounds: int = 3,
        tol: float = 1e-6,
        max_iter: int = 500,
    ) -> None:
        self.config = config
        self.circles_per_pair = circles_per_pair
        self.max_rounds = max_rounds
        self._options = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": tol,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.max_iter": max_iter,
            "ipopt.mu_strategy": "adaptive",
            "ipopt.linear_solver": "mumps",
            "ipopt.hessian_approximation": "exact",
        }
        self._cache: dict[tuple[int, str], _Built] = {}
        self._warm_options = {
            **self._options,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-4,
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
        }
        #: (lam_x, lam_g) of the last solve, for the next warm start
        self._duals: tuple[FloatArray, FloatArray] | None = None

    # ------------------------------------------------------------------ NLP
    def _build(self, scene: Scene, n_groups: int) -> _Built:
        key = (n_groups, scene.actuator.name)
        if key in self._cache:
            return self._cache[key]
        ca = _import_casadi()
        cfg = self.config
        n, dt = cfg.horizon_steps, cfg.dt_s
        lim, w = cfg.limits, cfg.weights
        body_bound = lim.accel_bound == "body"
        offsets = np.asarray(cfg.ego.circle_offsets_m, dtype=float)
        n_ego, per = len(offsets), self.circles_per_pair
        n_obs = n_groups * per
        u = ca.SX.sym("theta_ddot", n)
        vc = ca.SX.sym("v_cmd", n)
        rate = ca.SX.sym("theta_dot", n)
        th = ca.SX.sym("theta", n)
        v = ca.SX.sym("v", n)
        x = ca.SX.sym("x", n)
        y = ca.SX.sym("y", n)
        z = ca.vertcat(u, vc, rate, th, v, x, y)
        # parameters: state(5), goal(3), v_cmd_prev, reach allowance (n), obstacle circles
        p_state = ca.SX.sym("state", 5)
        p_goal = ca.SX.sym("goal", 3)
        p_vprev = ca.SX.sym("v_cmd_prev")
        p_reach = ca.SX.sym("reach", n)
        p_ox = ca.SX.sym("ox", n * n_ego * n_obs)
        p_oy = ca.SX.sym("oy", n * n_ego * n_obs)
        p_or = ca.SX.sym("orad", n * n_ego * n_obs)
        # road edges: per step, ego circle and side the half-plane ex·p_x + ey·p_y ≥ ec
        p_ex = ca.SX.sym("ex", n * n_ego * 2)
        p_ey = ca.SX.sym("ey", n * n_ego * 2)
        p_ec = ca.SX.sym("ec", n * n_ego * 2)
        params = ca.vertcat(p_state, p_goal, p_vprev, p_reach, p_ox, p_oy, p_or, p_ex, p_ey, p_ec)
        actuator = scene.actuator

        def decay(speed: Any) -> Any:
            if isinstance(actuator, LinearActuator):
                return 0.0
            if isinstance(actuator, FirstOrderActuator):
                return math.exp(-dt / actuator.tau_s)
            if isinstance(actuator, TauOfSpeedActuator):
                centres = np.asarray(actuator.speed_centres_mps, dtype=float)
                weights = np.asarray(actuator.tau_weights_s, dtype=float)
                tau = actuator.tau_offset_s
                for c_k, w_k in zip(centres, weights, strict=True):
                    tau = tau + w_k * ca.exp(-(((speed - c_k) / actuator.rbf_width_mps) ** 2))
                tau = ca.fmax(tau, actuator.tau_min_s)
                return ca.exp(-dt / tau)
            raise PlannerInputError(f"actuator.model: no NLP form for {actuator.name!r}")

        g, lbg, ubg = [], [], []
        prev = [p_state[i] for i in range(5)]  # x, y, θ, θ̇, v
        for i in range(n):
            px, py, pth, prate, pv = prev
            m_i = decay(pv)
            g += [
                rate[i] - (prate + dt * u[i]),
                th[i] - (pth + dt * prate + 0.5 * dt**2 * u[i]),
                v[i] - (m_i * pv + (1 - m_i) * vc[i]),
                x[i] - (px + dt * v[i] * ca.cos(th[i])),
                y[i] - (py + dt * v[i] * ca.sin(th[i])),
            ]
            lbg += [0.0] * 5
            ubg += [0.0] * 5
            g.append((v[i] if body_bound else vc[i]) - pv)  # Limits.accel_bound
            lbg.append(lim.accel_min_mps2 * dt)
            ubg.append(lim.accel_max_mps2 * dt)
            kappa = lim.curvature_max_1pm
            g += [rate[i] - kappa * v[i] - p_reach[i], -rate[i] - kappa * v[i] - p_reach[i]]
            lbg += [-ca.inf, -ca.inf]
            ubg += [0.0, 0.0]
            for e in range(n_ego):
                cx = x[i] + offsets[e] * ca.cos(th[i])
                cy = y[i] + offsets[e] * ca.sin(th[i])
                for j in range(n_obs):
                    k = (i * n_ego + e) * n_obs + j
                    g.append((cx - p_ox[k]) ** 2 + (cy - p_oy[k]) ** 2 - p_or[k] ** 2)
                    lbg.append(0.0)
                    ubg.append(ca.inf)
                for side in range(2):
                    k = (i * n_ego + e) * 2 + side
                    g.append(p_ex[k] * cx + p_ey[k] * cy - p_ec[k])
                    lbg.append(0.0)
                    ubg.append(ca.inf)
            prev = [x[i], y[i], th[i], rate[i], v[i]]
        d2 = ca.vertcat(p_vprev, vc)
        jerk = ca.sumsqr((d2[:-2] - 2 * d2[1:-1] + d2[2:]) / dt**2)
        ex, ey = x[-1] - p_goal[0], y[-1] - p_goal[1]
        if w.terminal_frame == "goal":  # along and across the goal's heading
            c, sn = ca.cos(p_goal[2]), ca.sin(p_goal[2])
            ex, ey = c * ex + sn * ey, -sn * ex + c * ey
        cost = (
            w.yaw_accel * ca.sumsqr(u)
            + w.jerk * jerk
            + w.terminal_x * ex**2
            + w.terminal_y * ey**2
            + w.terminal_theta * (th[-1] - p_goal[2]) ** 2
        )
        nlp = {"x": z, "p": params, "f": cost, "g": ca.vertcat(*g)}
        try:
            solver = ca.nlpsol("reference", "ipopt", nlp, self._options)
            warm = ca.nlpsol("reference_warm", "ipopt", nlp, self._warm_options)
        except RuntimeError as e:
            raise SolverError(f"casadi could not build the NLP: {e}") from e
        inf = np.inf
        big = np.full(n, inf)
        lbx = np.concatenate(
            (
                np.full(n, -lim.yaw_accel_max_radps2),
                np.zeros(n),
                -big,  # θ̇ box is applied through p_reach-widened bounds below
                -big,
                np.zeros(n),
                -big,
                -big,
            )
        )
        ubx = np.concatenate(
            (
                np.full(n, lim.yaw_accel_max_radps2),
                np.full(n, lim.speed_max_mps),
                big,
                big,
                big,
                big,
                big,
            )
        )
        built = (
            solver,
            warm,
            lbx,
            ubx,
            np.asarray(lbg, dtype=float),
            np.asarray(ubg, dtype=float),
            len(g) // n,
        )
        self._cache[key] = built
        return built

    def _select(self, scene: Scene, traj_x: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per (step, ego circle, obstacle) the nearest ``circles_per_pair`` circles."""
        n, per = scene.n_steps, self.circles_per_pair
        n_ego = len(scene.ego_offsets_m)
        n_groups = len(scene.group_slices)
        ox = np.full((n, n_ego, n_groups * per), _FAR_M)
        oy = np.full((n, n_ego, n_groups * per), _FAR_M)
        orad = np.zeros((n, n_ego, n_groups * per))
        if n_groups == 0:
            return ox.ravel(), oy.ravel(), orad.ravel()
        clear, index = nearest_per_group(scene, traj_x, per)  # (N, E, G, per)
        centres = scene.obstacle_centres[1:]
        steps = np.arange(n)[:, None, None, None]
        valid = np.isfinite(clear)
        shape = (n, n_ego, n_groups * per)
        ox = np.where(valid, centres[steps, index, 0], _FAR_M).reshape(shape)
        oy = np.where(valid, centres[steps, index, 1], _FAR_M).reshape(shape)
        backoff = scene.config.solver.collision_backoff_m
        orad = np.where(valid, scene.obstacle_radius_m[index] + backoff, 0.0).reshape(shape)
        return ox.ravel(), oy.ravel(), orad.ravel()

    def _rows(self, scene: Scene, traj: Any) -> tuple[FloatArray, ...]:
        """The NLP's obstacle and edge parameters selected around ``traj``."""
        return (*self._select(scene, traj), *self._select_edges(scene, traj))

    @staticmethod
    def _keeps_rows(scene: Scene, traj: Any) -> bool:
        """Whether ``traj`` keeps what the SCPs' rows keep: no circle or edge penetrated, and
        the road edges' back-off and margin band kept (the cost's ``edge_margin`` term)."""
        tol = scene.config.solver.violation_tolerance_m
        return max_violation_m(scene, traj) <= tol and edge_margin_depth_m(scene, traj) <= tol

    def _select_edges(self, scene: Scene, traj: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Per (step, ego circle, side) the half-plane of the nearest edge segment."""
        n, n_ego = scene.n_steps, len(scene.ego_offsets_m)
        ex = np.zeros((n, n_ego, 2))
        ey = np.zeros((n, n_ego, 2))
        ec = np.full((n, n_ego, 2), -_FAR_M)
        if len(scene.edge_start):
            clear, seg = edge_clearance(scene, traj)
            found = np.isfinite(clear)
            normal = scene.edge_normal[seg]
            offset = np.sum(normal * scene.edge_start[seg], axis=-1)
            solver = scene.config.solver
            offset += scene.ego_radius_m + solver.collision_backoff_m + solver.edge_margin_m
            ex = np.where(found, normal[..., 0], 0.0)
            ey = np.where(found, normal[..., 1], 0.0)
            ec = np.where(found, offset, -_FAR_M)
        return ex.ravel(), ey.ravel(), ec.ravel()

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None = None,
        *,
        shift_steps: int | None = None,
    ) -> Plan:
        """Solve the exact NLP from ``guess = (θ̈, v_c)`` (``solver.cold_guess`` if ``None``).

        ``shift_steps``: the guess is the previous solve's plan shifted by that many steps;
        its multipliers, shifted alike, warm-start IPOPT's duals (``None``: a cold start).
        """
        if scene.config != self.config:
            raise SolverError("the scene was made for another PlannerConfig than this solver")
        t_start = time.perf_counter()
        n, dt = scene.n_steps, scene.dt_s
        lim = scene.config.limits
        n_groups = len(scene.group_slices)
        cold_solver, warm_solver, lbx, ubx, lbg, ubg, per_step = self._build(scene, n_groups)
        theta_ddot, v_cmd = cold_guess(scene) if guess is None else guess
        traj = roll(scene, np.asarray(theta_ddot, float), np.asarray(v_cmd, float))
        steps = np.arange(1, n + 1)
        reach = np.maximum(abs(scene.state[3]) - steps * dt * lim.yaw_accel_max_radps2, 0.0)
        rate_max = np.maximum(lim.yaw_rate_max_radps, reach + 1e-9)
        lbx = lbx.copy()
        ubx = ubx.copy()
        lbx[2 * n : 3 * n] = -rate_max
        ubx[2 * n : 3 * n] = rate_max
        duals = None
        if shift_steps is not None and self._duals is not None:
            duals = _shift_duals(self._duals, shift_steps, n, per_step)
        status, message, iterations = "error", "", 0
        rows = self._rows(scene, traj)
        for _ in range(self.max_rounds):
            heading = heading_bounds(scene, traj)
            if heading is not None:  # about the road's direction at this round's iterate
                lbx[3 * n : 4 * n] = heading[0]
                ubx[3 * n : 4 * n] = heading[1]
            ox, oy, orad, ex, ey, ec = rows
            params = np.concatenate(
                (
                    np.asarray(scene.state),
                    np.asarray(scene.goal),
                    [scene.v_cmd_prev_mps],
                    reach + 1e-9,
                    ox,
                    oy,
                    orad,
                    ex,
                    ey,
                    ec,
                )
            )
            x0 = np.concatenate(
                (
                    traj.theta_ddot_radps2,
                    traj.v_cmd_mps,
                    traj.theta_dot_radps[1:],
                    traj.theta_rad[1:],
                    traj.v_mps[1:],
                    traj.x_m[1:],
                    traj.y_m[1:],
                )
            )
            args: dict[str, Any] = {"x0": x0, "p": params, "lbx": lbx, "ubx": ubx}
            args.update(lbg=lbg, ubg=ubg)
            solver = cold_solver
            if duals is not None:
                solver = warm_solver
                args.update(lam_x0=duals[0], lam_g0=duals[1])
            try:
                sol = solver(**args)
            except RuntimeError as e:
                raise SolverError(f"IPOPT failed: {e}") from e
            stats = solver.stats()
            iterations += int(stats.get("iter_count", 0))
            ret = str(stats.get("return_status", "unknown"))
            status = _STATUS.get(ret, "error")
            message = "" if status == "solved" else f"IPOPT {ret}"
            z = np.asarray(sol["x"], dtype=float).ravel()
            if not np.all(np.isfinite(z)):
                status, message = "error", "IPOPT returned non-finite values"
                break
            duals = (
                np.asarray(sol["lam_x"], dtype=float).ravel(),
                np.asarray(sol["lam_g"], dtype=float).ravel(),
            )
            traj = roll(scene, z[:n], z[n : 2 * n])
            if self._keeps_rows(scene, traj):
                break
            # a selection made around the guess: the circles and edge segments nearest to the
            # solution are others, so the NLP is solved again with those (until they repeat)
            again = self._rows(scene, traj)
            if all(np.array_equal(a, b) for a, b in zip(again, rows, strict=True)):
                break
            rows = again
        self._duals = duals if status in ("solved", "solved_inaccurate") else None
        return make_plan(
            scene,
            traj,
            status=status,
            it_ang=iterations,
            it_vel=iterations,
            t_start=t_start,
            solver=self.name,
            message=message,
        )


def _shift_duals(
    duals: tuple[FloatArray, FloatArray], steps: int, n: int, per_step: int
) -> tuple[FloatArray, FloatArray] | None:
    """Multipliers re-timed ``steps`` later: each per-step block moved up, its last kept."""
    lam_x, lam_g = duals
    if lam_x.size % n or lam_g.size != n * per_step:
        return None
    src = np.minimum(np.arange(n) + steps, n - 1)
    lam_x = lam_x.reshape(-1, n)[:, src].ravel()
    lam_g = lam_g.reshape(n, per_step)[src].ravel()
    return lam_x, lam_g
