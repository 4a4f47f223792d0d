"""Alternating minimization (Algorithm 1 of Babu et al.): an angular and a velocity layer.

Each pass of the loop solves two QPs on the guess trajectory and rolls the full model out:

1. **Angular layer** over ``θ̈`` (``v`` fixed at the guess): heading exact, positions
   linearized in ``θ``; bounds on ``θ̈`` and on ``θ̇`` (``|θ̇| ≤ min(θ̇_max, κ_max v)`` with the
   current ``v``), a trust region ``|θ - θ̄| ≤ rho_theta`` and slacked collision rows.
2. **Velocity layer** over ``v_c`` (``θ`` fixed): body velocity and positions exactly affine in
   ``v_c`` (the actuator recursion, i.e. the closed form of eqn. 5), no trust region; bounds on
   ``v_c``, on the acceleration ``(v_c,i - v_{i-1})/Δt``, curvature on body ``v``
   (``v ≥ |θ̇|/κ_max``), slacked collision rows.

The collision slacks ``s_i ≥ 0`` (one per step, in metres) are penalized by ``w_s Σ s_i²``;
while any true collision constraint is violated the slack weight ``w_s`` grows by ``δ``
(``solver.slack_growth``). (A quadratic rather than an L1 penalty: with a large linear slack
cost OSQP's cost scaling drowns the real objective and ADMM needs thousands of iterations; the
growing weight still drives the true violation below ``solver.violation_tolerance_m``.)
An angular step is kept only if the true merit (cost plus slack penalty) does not grow
(:func:`~planner.scp.take_step`, shared with the joint SCP), else the trust region halves; the
velocity step is exact and always taken. The loop stops when the angular step and the whole
iteration change the true cost by at most ``ε = max(solver.cost_tolerance·|J|,
solver.cost_tolerance_abs)`` with no violation, or at ``solver.max_iterations``.

Both layers keep the states as QP variables tied by the (linearized) dynamics as equality
rows: the KKT system is banded, so OSQP's factorization stays cheap, and the sparsity pattern
is the same every iteration whichever obstacle fills a collision slot. Each layer is one
:class:`~planner.scp.FixedQP`: set up at the first solve, then updated in place every iteration
and every tick, warm-started.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from planner.errors import SolverError
from planner.models import Trajectory
from planner.plan import Plan
from planner.problem import PlannerConfig
from planner.qp import FixedQP, QpPattern, QpResult, osqp_settings
from planner.scp import (
    Scene,
    SlackSchedule,
    bound_violation,
    cold_guess,
    cost_terms,
    cost_tolerance,
    max_violation_m,
    reachable_guess,
    roll,
    select_slots,
    slot_coefficients,
    take_step,
    yaw_rate_limit,
)

FloatArray = NDArray[np.float64]

#: initial quadratic weight of the slacks in the P pattern (overwritten every solve)
SLACK_QUADRATIC = 1.0
#: regularization of variables without a cost of their own (positions, body velocity)
STATE_REGULARIZATION = 1e-8


def add_recursion(
    pattern: QpPattern, *, row0: int, cur: int, prev: int, n: int, prev_value: float = -1.0
) -> tuple[slice, slice]:
    """Entries ``+1·z[cur+i]`` and ``prev_value·z[prev+i-1]`` (``i >= 1``) of rows ``row0+i``."""
    i = np.arange(n)
    j = np.arange(1, n)
    return pattern.add(row0 + i, cur + i, 1.0), pattern.add(row0 + j, prev + j - 1, prev_value)


def add_slot_rows(
    pattern: QpPattern, *, n: int, k: int, x: int, y: int, theta: int | None, s: int
) -> tuple[int, slice, slice, slice | None]:
    """Slot rows: step ``r // k`` on ``x_i``, ``y_i`` (, ``θ_i``) and its slack ``s_i``."""
    row0 = pattern.new_rows(n * k, per_step=k)
    rows = row0 + np.arange(n * k)
    step = np.repeat(np.arange(n), k)
    sx = pattern.add(rows, x + step)
    sy = pattern.add(rows, y + step)
    st = pattern.add(rows, theta + step) if theta is not None else None
    pattern.add(rows, s + step, 1.0)
    return row0, sx, sy, st


def jerk_pattern(pattern: QpPattern, col0: int, n: int, scale: float) -> None:
    """Upper triangle of ``scale · DᵀD`` (second differences of ``u[col0 .. col0+n)``)."""
    d = np.zeros((max(n - 1, 0), n))
    j = np.arange(n - 1)
    d[j, j] = -2.0
    d[j, j + 1] = 1.0
    d[j[1:], j[1:] - 1] = 1.0
    gram = scale * (d.T @ d)
    for off in range(3):
        i = np.arange(n - off)
        pattern.add(col0 + i, col0 + i + off, gram[i, i + off])


def jerk_linear(n: int, v_cmd_prev: float, scale: float) -> FloatArray:
    """Linear term ``scale · Dᵀd`` of the jerk cost with the known previous command."""
    q = np.zeros(n)
    if n >= 2:
        # term 0: (v_prev - 2u_0 + u_1) -> d_0 = v_prev
        q[0] = -2.0 * v_cmd_prev
        q[1] = v_cmd_prev
    return scale * q


class AngularLayer:
    """QP over ``z = [θ̈, θ̇, θ, x, y, s]`` (``N`` each) with ``v`` fixed."""

    def __init__(self, config: PlannerConfig) -> None:
        n, k, dt = config.horizon_steps, config.solver.collision_slots_per_step, config.dt_s
        self.n, self.k = n, k
        self.u, self.r, self.t, self.x, self.y, self.s = (b * n for b in range(6))
        nv = 6 * n
        a = QpPattern(nv, n)
        i = np.arange(n)
        self.row_rate = a.new_rows(n)
        add_recursion(a, row0=self.row_rate, cur=self.r, prev=self.r, n=n)
        a.add(self.row_rate + i, self.u + i, -dt)
        self.row_theta = a.new_rows(n)
        add_recursion(a, row0=self.row_theta, cur=self.t, prev=self.t, n=n)
        a.add(self.row_theta + i[1:], self.r + i[1:] - 1, -dt)
        a.add(self.row_theta + i, self.u + i, -0.5 * dt**2)
        self.row_x = a.new_rows(n)
        add_recursion(a, row0=self.row_x, cur=self.x, prev=self.x, n=n)
        self.sl_x_theta = a.add(self.row_x + i, self.t + i)
        self.row_y = a.new_rows(n)
        add_recursion(a, row0=self.row_y, cur=self.y, prev=self.y, n=n)
        self.sl_y_theta = a.add(self.row_y + i, self.t + i)
        self.row_box = a.new_rows(nv)
        a.add(self.row_box + np.arange(nv), np.arange(nv), 1.0)
        self.row_slot, self.sl_sx, self.sl_sy, sl_st = add_slot_rows(
            a, n=n, k=k, x=self.x, y=self.y, theta=self.t, s=self.s
        )
        if sl_st is None:  # pragma: no cover - add_slot_rows returns it when given θ
            raise SolverError("slot rows without heading")
        self.sl_st = sl_st
        p = QpPattern(nv)
        w = config.weights
        diag = np.full(nv, STATE_REGULARIZATION)
        diag[self.u : self.u + n] = 2.0 * w.yaw_accel
        diag[self.s : self.s + n] = SLACK_QUADRATIC
        diag[self.x + n - 1] += 2.0 * w.terminal_x
        diag[self.y + n - 1] += 2.0 * w.terminal_y
        diag[self.t + n - 1] += 2.0 * w.terminal_theta
        p.add(np.arange(nv), np.arange(nv), diag)
        self.sl_p_slack = slice(self.s, self.s + n)
        self.p_vals = p.defaults()
        self.a_vals = a.defaults()
        self.m = a.m
        self.qp = FixedQP(p, a, osqp_settings(config))

    def solve(
        self,
        scene: Scene,
        traj: Trajectory,
        slack_weight: float,
        rho: float,
        dual0: FloatArray | None = None,
    ) -> QpResult:
        """Solve the layer around ``traj`` (trust region ``rho``); ``x[:N]`` is the new ``θ̈``.

        ``dual0``: dual warm start (see :meth:`FixedQP.shifted_dual`).
        """
        n, k, dt = self.n, self.k, scene.dt_s
        cfg = scene.config
        lim, w = cfg.limits, cfg.weights
        x0, y0, th0, thd0, _ = scene.state
        th_bar, v_bar = traj.theta_rad[1:], traj.v_mps[1:]
        sin_t, cos_t = np.sin(th_bar), np.cos(th_bar)
        vals = self.a_vals
        vals[self.sl_x_theta] = dt * v_bar * sin_t
        vals[self.sl_y_theta] = -dt * v_bar * cos_t
        slots = select_slots(scene, traj, k)
        nx, ny, ct, slot_lower = slot_coefficients(traj, slots, with_theta=True)
        vals[self.sl_sx], vals[self.sl_sy], vals[self.sl_st] = nx, ny, ct
        eq_rate = np.zeros(n)
        eq_rate[0] = thd0
        eq_theta = np.zeros(n)
        eq_theta[0] = th0 + dt * thd0
        eq_x = dt * v_bar * (cos_t + sin_t * th_bar)
        eq_x[0] += x0
        eq_y = dt * v_bar * (sin_t - cos_t * th_bar)
        eq_y[0] += y0
        inf = np.inf
        rate_lim = yaw_rate_limit(scene, v_bar)
        free = np.full(n, inf)
        box_lo = np.concatenate(
            (
                np.full(n, -lim.yaw_accel_max_radps2),
                -rate_lim,
                th_bar - rho,
                -free,
                -free,
                np.zeros(n),
            )
        )
        box_hi = np.concatenate(
            (np.full(n, lim.yaw_accel_max_radps2), rate_lim, th_bar + rho, free, free, free)
        )
        lower = np.concatenate((eq_rate, eq_theta, eq_x, eq_y, box_lo, slot_lower))
        upper = np.concatenate((eq_rate, eq_theta, eq_x, eq_y, box_hi, np.full(n * k, inf)))
        q = np.zeros(6 * n)
        xf, yf, thf = scene.goal
        q[self.x + n - 1] = -2.0 * w.terminal_x * xf
        q[self.y + n - 1] = -2.0 * w.terminal_y * yf
        q[self.t + n - 1] = -2.0 * w.terminal_theta * thf
        self.p_vals[self.sl_p_slack] = 2.0 * slack_weight
        guess = np.concatenate(
            (
                traj.theta_ddot_radps2,
                traj.theta_dot_radps[1:],
                th_bar,
                traj.x_m[1:],
                traj.y_m[1:],
                np.zeros(n),
            )
        )
        return self.qp.solve(
            p_vals=self.p_vals, q=q, a_vals=vals, lower=lower, upper=upper, x0=guess, dual0=dual0
        )


class VelocityLayer:
    """QP over ``z = [v_c, v, x, y, s]`` (``N`` each) with ``θ`` fixed."""

    def __init__(self, config: PlannerConfig) -> None:
        n, k, dt = config.horizon_steps, config.solver.collision_slots_per_step, config.dt_s
        self.n, self.k = n, k
        self.c, self.v, self.x, self.y, self.s = (b * n for b in range(5))
        nv = 5 * n
        a = QpPattern(nv, n)
        i = np.arange(n)
        self.row_v = a.new_rows(n)
        _, self.sl_v_prev = add_recursion(a, row0=self.row_v, cur=self.v, prev=self.v, n=n)
        self.sl_v_cmd = a.add(self.row_v + i, self.c + i)
        self.row_x = a.new_rows(n)
        add_recursion(a, row0=self.row_x, cur=self.x, prev=self.x, n=n)
        self.sl_x_v = a.add(self.row_x + i, self.v + i)
        self.row_y = a.new_rows(n)
        add_recursion(a, row0=self.row_y, cur=self.y, prev=self.y, n=n)
        self.sl_y_v = a.add(self.row_y + i, self.v + i)
        self.row_acc = a.new_rows(n)
        # a_min Δt ≤ (v_c,i or v_i) - v_{i-1} ≤ a_max Δt (Limits.accel_bound)
        bounded = self.c if config.limits.accel_bound == "command" else self.v
        add_recursion(a, row0=self.row_acc, cur=bounded, prev=self.v, n=n)
        self.row_box = a.new_rows(nv)
        a.add(self.row_box + np.arange(nv), np.arange(nv), 1.0)
        self.row_slot, self.sl_sx, self.sl_sy, _ = add_slot_rows(
            a, n=n, k=k, x=self.x, y=self.y, theta=None, s=self.s
        )
        w = config.weights
        self.jerk_scale = 2.0 * w.jerk / dt**4
        p = QpPattern(nv)
        jerk_pattern(p, self.c, n, self.jerk_scale)  # its first n entries are the diagonal
        rest = np.arange(self.v, nv)
        diag = np.full(len(rest), STATE_REGULARIZATION)
        diag[rest == self.x + n - 1] += 2.0 * w.terminal_x
        diag[rest == self.y + n - 1] += 2.0 * w.terminal_y
        diag[rest >= self.s] = SLACK_QUADRATIC
        sl = p.add(rest, rest, diag)
        self.sl_p_slack = slice(sl.start + self.s - self.v, sl.stop)
        self.p_vals = p.defaults()
        self.p_prox = np.zeros_like(self.p_vals)
        self.p_prox[:n] = config.solver.velocity_proximal_weight
        self.a_vals = a.defaults()
        self.m = a.m
        self.qp = FixedQP(p, a, osqp_settings(config))

    def solve(
        self, scene: Scene, traj: Trajectory, slack_weight: float, dual0: FloatArray | None = None
    ) -> QpResult:
        """Solve the layer around ``traj``; ``x[:N]`` of the result is the new ``v_c``."""
        n, k, dt = self.n, self.k, scene.dt_s
        cfg = scene.config
        lim, w = cfg.limits, cfg.weights
        x0, y0, _, thd0, v0 = scene.state
        th = traj.theta_rad[1:]
        # τ(v) (tau-v) is re-evaluated along the guess: m_i at v_{i-1} of the guess
        m = scene.actuator.decay(traj.v_mps[:-1], dt)
        vals = self.a_vals
        vals[self.sl_v_prev] = -m[1:]
        vals[self.sl_v_cmd] = -(1.0 - m)
        vals[self.sl_x_v] = -dt * np.cos(th)
        vals[self.sl_y_v] = -dt * np.sin(th)
        slots = select_slots(scene, traj, k)
        nx, ny, _, slot_lower = slot_coefficients(traj, slots, with_theta=False)
        vals[self.sl_sx], vals[self.sl_sy] = nx, ny
        eq_v = np.zeros(n)
        eq_v[0] = m[0] * v0
        eq_x = np.zeros(n)
        eq_x[0] = x0
        eq_y = np.zeros(n)
        eq_y[0] = y0
        acc_lo = np.full(n, lim.accel_min_mps2 * dt)
        acc_hi = np.full(n, lim.accel_max_mps2 * dt)
        acc_lo[0] += v0
        acc_hi[0] += v0
        # curvature on body v: κ v ≥ |θ̇| (less the decay allowance of an initial yaw rate)
        steps = np.arange(1, n + 1)
        allowance = np.maximum(abs(thd0) - steps * dt * lim.yaw_accel_max_radps2, 0.0)
        floor = np.maximum(np.abs(traj.theta_dot_radps[1:]) - allowance, 0.0)
        floor /= lim.curvature_max_1pm
        inf = np.inf
        free = np.full(n, inf)
        box_lo = np.concatenate((np.zeros(n), floor, -free, -free, np.zeros(n)))
        box_hi = np.concatenate((np.full(n, lim.speed_max_mps), free, free, free, free))
        lower = np.concatenate((eq_v, eq_x, eq_y, acc_lo, box_lo, slot_lower))
        upper = np.concatenate((eq_v, eq_x, eq_y, acc_hi, box_hi, np.full(n * k, inf)))
        q = np.zeros(5 * n)
        q[self.c : self.c + n] = jerk_linear(n, scene.v_cmd_prev_mps, self.jerk_scale)
        xf, yf, _ = scene.goal
        q[self.x + n - 1] = -2.0 * w.terminal_x * xf
        q[self.y + n - 1] = -2.0 * w.terminal_y * yf
        self.p_vals[self.sl_p_slack] = 2.0 * slack_weight
        guess = np.concatenate(
            (traj.v_cmd_mps, traj.v_mps[1:], traj.x_m[1:], traj.y_m[1:], np.zeros(n))
        )
        origin = np.zeros(5 * n)
        # Speeds are solved for relative to the previous command: the jerk cost then has no
        # linear term (Σ((Δ²v_c)/Δt²)² does not see a constant), so OSQP's relative tolerances
        # (eps_rel·max(‖Pz‖, ‖q‖, ‖Aᵀy‖)) scale with the speed *changes* instead of with
        # 2·w_jerk/Δt⁴·v_prev ≈ 5000. In absolute speeds a QP stopped ~10x short of its optimum
        # and the SCP crawled (measured: 28 velocity QPs of 8 % cost decrease each on one
        # straight-road tick, 2 with this origin).
        origin[self.c : self.c + 2 * n] = scene.v_cmd_prev_mps
        return self.qp.solve(
            p_vals=self.p_vals,
            q=q,
            a_vals=vals,
            lower=lower,
            upper=upper,
            x0=guess,
            p_prox=self.p_prox,
            origin=origin,
            dual0=dual0,
        )


class AmSolver:
    """The AM solver for one :class:`PlannerConfig` (horizon and slot count fix the pattern)."""

    name = "am"

    def __init__(self, config: PlannerConfig) -> None:
        self.config = config
        self.angular = AngularLayer(config)
        self.velocity = VelocityLayer(config)

    def solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None = None,
        shift_steps: int | None = None,
    ) -> Plan:
        """Run Algorithm 1 from ``guess = (θ̈, v_c)`` (``solver.cold_guess`` if ``None``).

        ``shift_steps``: the guess is the previous tick's plan shifted by that many steps; each
        layer's first QP then starts from its previous dual shifted alike
        (``solver.dual_warm_start``), not only from the shifted primal.
        """
        if scene.config != self.config:
            raise SolverError("the scene was made for another PlannerConfig than this solver")
        t_start = time.perf_counter()
        n = self.config.horizon_steps
        s = scene.config.solver
        theta_ddot, v_cmd = reachable_guess(scene, *(cold_guess(scene) if guess is None else guess))
        traj = roll(scene, np.asarray(theta_ddot, float), np.asarray(v_cmd, float))
        j_vel_prev = cost_terms(scene, traj)["total"]
        rho_max = s.trust_region_theta_rad
        rho_min = rho_max * s.trust_region_min_fraction
        rho = rho_max
        status, message = "max_iterations", ""
        inaccurate = False
        it_ang = it_vel = 0
        slack = 0.0
        failures = 0
        y_ang = y_vel = None
        if shift_steps is not None and s.dual_warm_start:
            y_ang = self.angular.qp.shifted_dual(shift_steps)
            y_vel = self.velocity.qp.shifted_dual(shift_steps)
        schedule = SlackSchedule(s, violation_prev_m=max_violation_m(scene, traj))
        for _ in range(s.max_iterations):
            res = self.angular.solve(scene, traj, schedule.weight, rho, y_ang)
            it_ang += 1
            if res.infeasible:
                status, message = "infeasible", f"angular layer: OSQP {res.status}"
                break
            angular_done = False
            if res.ok:
                inaccurate |= res.inaccurate
                slack = float(res.x[self.angular.s :].max(initial=0.0))
                # positions are only linearized in θ: keep the step if the true merit did not
                # grow, else halve the trust region
                step = take_step(
                    scene, traj, roll(scene, res.x[:n], traj.v_cmd_mps), schedule.weight
                )
                traj, angular_done = step.traj, step.stationary
                if step.accepted:
                    rho = min(rho / s.trust_region_shrink, rho_max)
                else:
                    rho *= s.trust_region_shrink
            else:
                # an unsolved QP (iteration cap) is a rejected step: counted and reported
                failures += 1
                message = f"angular layer: OSQP {res.status} ({failures} unsolved QPs)"
                rho *= s.trust_region_shrink
            angular_done |= rho < rho_min
            res = self.velocity.solve(scene, traj, schedule.weight, y_vel)
            y_ang = y_vel = None  # later iterations continue from the QPs' own duals
            it_vel += 1
            if res.infeasible:
                status, message = "infeasible", f"velocity layer: OSQP {res.status}"
                break
            if res.ok:
                inaccurate |= res.inaccurate
                slack = max(slack, float(res.x[self.velocity.s :].max(initial=0.0)))
                # exact in v_c: no trust region, the step is always taken (Algorithm 1)
                traj = roll(scene, traj.theta_ddot_radps2, res.x[:n])
            else:
                failures += 1
                message = f"velocity layer: OSQP {res.status} ({failures} unsolved QPs)"
            # the outer iteration (both layers) changed the true cost by at most ε
            j_vel = cost_terms(scene, traj)["total"]
            velocity_done = res.ok and abs(j_vel - j_vel_prev) <= cost_tolerance(s, j_vel_prev)
            j_vel_prev = j_vel
            violation = max_violation_m(scene, traj)
            violated = violation > s.violation_tolerance_m
            if angular_done and velocity_done and not violated:
                status = "solved_inaccurate" if inaccurate or failures else "solved"
                break
            stop = schedule.after(stationary=angular_done and velocity_done, violation_m=violation)
            if stop is not None:
                status, message = "infeasible", stop
                break
        return make_plan(
            scene,
            traj,
            status=status,
            it_ang=it_ang,
            it_vel=it_vel,
            t_start=t_start,
            solver=self.name,
            message=message,
            max_slack_m=slack,
        )


def make_plan(
    scene: Scene,
    traj: Trajectory,
    *,
    status: str,
    it_ang: int,
    it_vel: int,
    t_start: float,
    solver: str,
    message: str = "",
    max_slack_m: float = 0.0,
) -> Plan:
    """Package a trajectory as a :class:`Plan` with its true cost and violations."""
    n = scene.n_steps
    violation = max_violation_m(scene, traj)
    if status in ("solved", "solved_inaccurate") and violation > (
        scene.config.solver.violation_tolerance_m
    ):
        status, message = "infeasible", f"collision constraint violated by {violation:.3f} m"
    return Plan(
        t_s=np.arange(n + 1, dtype=float) * scene.dt_s,
        x_m=traj.x_m + scene.origin[0],
        y_m=traj.y_m + scene.origin[1],
        theta_rad=traj.theta_rad,
        theta_dot_radps=traj.theta_dot_radps,
        v_mps=traj.v_mps,
        theta_ddot_radps2=traj.theta_ddot_radps2,
        v_cmd_mps=traj.v_cmd_mps,
        status=status,
        iterations_angular=it_ang,
        iterations_velocity=it_vel,
        solve_time_s=time.perf_counter() - t_start,
        max_violation_m=violation,
        max_bound_violation=bound_violation(scene, traj),
        cost_terms=cost_terms(scene, traj),
        solver=solver,
        message=message,
        max_slack_m=max_slack_m,
    )
