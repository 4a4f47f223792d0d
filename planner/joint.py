"""Joint SCP baseline: ``θ̈`` and ``v_c`` optimized together in one QP per iteration.

The paper's comparison for AM. Every iteration linearizes the full model around the guess
(``v cos θ`` and ``v sin θ`` in both ``v`` and ``θ``; heading and actuator dynamics are exact),
with trust regions on both ``θ`` (``rho_theta``, the same as AM's) and ``v`` (``rho_v``), curvature
``|θ̇| ≤ κ_max v`` as two exact linear rows, acceleration bounds, and the same slacked collision
slots, slack schedule and stopping rule as :mod:`planner.am` — so the two differ only in how
the problem is split. Like each AM layer it is one :class:`~planner.scp.FixedQP`, set up once
and updated in place, warm-started.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from planner.am import (
    SLACK_QUADRATIC,
    STATE_REGULARIZATION,
    add_recursion,
    add_slot_rows,
    jerk_linear,
    jerk_pattern,
    make_plan,
)
from planner.errors import SolverError
from planner.models import Trajectory
from planner.plan import Plan
from planner.problem import PlannerConfig
from planner.qp import FixedQP, QpPattern, QpResult, osqp_settings
from planner.scp import (
    Scene,
    SlackSchedule,
    cold_guess,
    max_violation_m,
    reachable_guess,
    roll,
    select_slots,
    slot_coefficients,
    take_step,
)

FloatArray = NDArray[np.float64]


class JointQP:
    """QP over ``z = [θ̈, θ̇, θ, v_c, v, x, y, s]`` (``N`` each)."""

    def __init__(self, config: PlannerConfig) -> None:
        n, k, dt = config.horizon_steps, config.solver.collision_slots_per_step, config.dt_s
        lim = config.limits
        self.n, self.k = n, k
        self.u, self.r, self.t, self.c, self.v, self.x, self.y, self.s = (b * n for b in range(8))
        nv = 8 * n
        a = QpPattern(nv, n)
        i = np.arange(n)
        self.row_rate = a.new_rows(n)
        add_recursion(a, row0=self.row_rate, cur=self.r, prev=self.r, n=n)
        a.add(self.row_rate + i, self.u + i, -dt)
        self.row_theta = a.new_rows(n)
        add_recursion(a, row0=self.row_theta, cur=self.t, prev=self.t, n=n)
        a.add(self.row_theta + i[1:], self.r + i[1:] - 1, -dt)
        a.add(self.row_theta + i, self.u + i, -0.5 * dt**2)
        self.row_v = a.new_rows(n)
        _, self.sl_v_prev = add_recursion(a, row0=self.row_v, cur=self.v, prev=self.v, n=n)
        self.sl_v_cmd = a.add(self.row_v + i, self.c + i)
        self.row_x = a.new_rows(n)
        add_recursion(a, row0=self.row_x, cur=self.x, prev=self.x, n=n)
        self.sl_x_v = a.add(self.row_x + i, self.v + i)
        self.sl_x_t = a.add(self.row_x + i, self.t + i)
        self.row_y = a.new_rows(n)
        add_recursion(a, row0=self.row_y, cur=self.y, prev=self.y, n=n)
        self.sl_y_v = a.add(self.row_y + i, self.v + i)
        self.sl_y_t = a.add(self.row_y + i, self.t + i)
        self.row_acc = a.new_rows(n)
        # a_min Δt ≤ (v_c,i or v_i) - v_{i-1} ≤ a_max Δt (Limits.accel_bound)
        bounded = self.c if config.limits.accel_bound == "command" else self.v
        add_recursion(a, row0=self.row_acc, cur=bounded, prev=self.v, n=n)
        # curvature |θ̇_i| ≤ κ v_i as  θ̇_i - κ v_i ≤ .. and -θ̇_i - κ v_i ≤ ..
        kappa = lim.curvature_max_1pm
        self.row_curv_pos = a.new_rows(n)
        a.add(self.row_curv_pos + i, self.r + i, 1.0)
        a.add(self.row_curv_pos + i, self.v + i, -kappa)
        self.row_curv_neg = a.new_rows(n)
        a.add(self.row_curv_neg + i, self.r + i, -1.0)
        a.add(self.row_curv_neg + i, self.v + i, -kappa)
        self.row_box = a.new_rows(nv)
        a.add(self.row_box + np.arange(nv), np.arange(nv), 1.0)
        self.row_slot, self.sl_sx, self.sl_sy, sl_st = add_slot_rows(
            a, n=n, k=k, x=self.x, y=self.y, theta=self.t, s=self.s
        )
        if sl_st is None:  # pragma: no cover - add_slot_rows returns it when given θ
            raise SolverError("slot rows without heading")
        self.sl_st = sl_st
        w = config.weights
        self.jerk_scale = 2.0 * w.jerk / dt**4
        p = QpPattern(nv)
        jerk_pattern(p, self.c, n, self.jerk_scale)
        rest = np.concatenate((np.arange(self.u, self.c), np.arange(self.v, nv)))
        diag = np.full(len(rest), STATE_REGULARIZATION)
        diag[rest < self.u + n] = 2.0 * w.yaw_accel
        diag[rest == self.t + n - 1] += 2.0 * w.terminal_theta
        diag[rest == self.x + n - 1] += 2.0 * w.terminal_x
        diag[rest == self.y + n - 1] += 2.0 * w.terminal_y
        diag[rest >= self.s] = SLACK_QUADRATIC
        sl = p.add(rest, rest, diag)
        n_before_s = int(np.count_nonzero(rest < self.s))
        self.sl_p_slack = slice(sl.start + n_before_s, sl.stop)
        self.p_vals = p.defaults()
        self.a_vals = a.defaults()
        self.m = a.m
        self.qp = FixedQP(p, a, osqp_settings(config))

    def solve(
        self,
        scene: Scene,
        traj: Trajectory,
        slack_weight: float,
        scale: float = 1.0,
        dual0: FloatArray | None = None,
    ) -> QpResult:
        """Solve around ``traj``; ``x[:N]`` is the new ``θ̈``, ``x[3N:4N]`` the new ``v_c``."""
        n, k, dt = self.n, self.k, scene.dt_s
        cfg = scene.config
        lim, w, sv = cfg.limits, cfg.weights, cfg.solver
        x0, y0, th0, thd0, v0 = scene.state
        th_bar, v_bar = traj.theta_rad[1:], traj.v_mps[1:]
        sin_t, cos_t = np.sin(th_bar), np.cos(th_bar)
        m = scene.actuator.decay(traj.v_mps[:-1], dt)
        vals = self.a_vals
        vals[self.sl_v_prev] = -m[1:]
        vals[self.sl_v_cmd] = -(1.0 - m)
        vals[self.sl_x_v] = -dt * cos_t
        vals[self.sl_x_t] = dt * v_bar * sin_t
        vals[self.sl_y_v] = -dt * sin_t
        vals[self.sl_y_t] = -dt * v_bar * cos_t
        slots = select_slots(scene, traj, k)
        nx, ny, ct, slot_lower = slot_coefficients(traj, slots, with_theta=True)
        vals[self.sl_sx], vals[self.sl_sy], vals[self.sl_st] = nx, ny, ct
        first = np.zeros(n)
        first[0] = 1.0
        eq_rate = thd0 * first
        eq_theta = (th0 + dt * thd0) * first
        eq_v = m[0] * v0 * first
        eq_x = dt * v_bar * sin_t * th_bar + x0 * first
        eq_y = -dt * v_bar * cos_t * th_bar + y0 * first
        acc_lo = lim.accel_min_mps2 * dt + v0 * first
        acc_hi = lim.accel_max_mps2 * dt + v0 * first
        steps = np.arange(1, n + 1)
        reach = np.maximum(abs(thd0) - steps * dt * lim.yaw_accel_max_radps2, 0.0) + 1e-9
        inf = np.inf
        free = np.full(n, inf)
        rate_max = np.maximum(lim.yaw_rate_max_radps, reach)
        rho_t, rho_v = sv.trust_region_theta_rad * scale, sv.trust_region_v_mps * scale
        box_lo = np.concatenate(
            (
                np.full(n, -lim.yaw_accel_max_radps2),
                -rate_max,
                th_bar - rho_t,
                np.zeros(n),
                np.maximum(v_bar - rho_v, 0.0),
                -free,
                -free,
                np.zeros(n),
            )
        )
        box_hi = np.concatenate(
            (
                np.full(n, lim.yaw_accel_max_radps2),
                rate_max,
                th_bar + rho_t,
                np.full(n, lim.speed_max_mps),
                v_bar + rho_v,
                free,
                free,
                free,
            )
        )
        lower = np.concatenate(
            (eq_rate, eq_theta, eq_v, eq_x, eq_y, acc_lo, -free, -free, box_lo, slot_lower)
        )
        upper = np.concatenate(
            (eq_rate, eq_theta, eq_v, eq_x, eq_y, acc_hi, reach, reach, box_hi, np.full(n * k, inf))
        )
        q = np.zeros(8 * n)
        q[self.c : self.c + n] = jerk_linear(n, scene.v_cmd_prev_mps, self.jerk_scale)
        xf, yf, thf = scene.goal
        q[self.t + n - 1] = -2.0 * w.terminal_theta * thf
        q[self.x + n - 1] = -2.0 * w.terminal_x * xf
        q[self.y + n - 1] = -2.0 * w.terminal_y * yf
        self.p_vals[self.sl_p_slack] = 2.0 * slack_weight
        guess = np.concatenate(
            (
                traj.theta_ddot_radps2,
                traj.theta_dot_radps[1:],
                th_bar,
                traj.v_cmd_mps,
                v_bar,
                traj.x_m[1:],
                traj.y_m[1:],
                np.zeros(n),
            )
        )
        origin = np.zeros(8 * n)
        origin[self.c : self.c + 2 * n] = scene.v_cmd_prev_mps  # v_c and v, as AM's layer
        return self.qp.solve(
            p_vals=self.p_vals,
            q=q,
            a_vals=vals,
            lower=lower,
            upper=upper,
            x0=guess,
            origin=origin,
            dual0=dual0,
        )


class JointSolver:
    """Joint SCP for one :class:`PlannerConfig`; same stopping rule and slacks as AM."""

    name = "joint"

    def __init__(self, config: PlannerConfig) -> None:
        self.config = config
        self.qp = JointQP(config)

    def solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None = None,
        shift_steps: int | None = None,
    ) -> Plan:
        """Iterate joint QPs from ``guess = (θ̈, v_c)`` (``solver.cold_guess`` if ``None``).

        ``shift_steps``: as for :meth:`planner.am.AmSolver.solve` (the dual warm start).
        """
        if scene.config != self.config:
            raise SolverError("the scene was made for another PlannerConfig than this solver")
        t_start = time.perf_counter()
        n = self.config.horizon_steps
        s = scene.config.solver
        theta_ddot, v_cmd = reachable_guess(scene, *(cold_guess(scene) if guess is None else guess))
        traj = roll(scene, np.asarray(theta_ddot, float), np.asarray(v_cmd, float))
        scale = 1.0
        status, message = "max_iterations", ""
        inaccurate = False
        iterations = 0
        slack = 0.0
        failures = 0
        dual0 = None
        if shift_steps is not None and s.dual_warm_start:
            dual0 = self.qp.qp.shifted_dual(shift_steps)
        schedule = SlackSchedule(s, violation_prev_m=max_violation_m(scene, traj))
        for _ in range(s.max_iterations):
            res = self.qp.solve(scene, traj, schedule.weight, scale, dual0)
            dual0 = None
            iterations += 1
            if res.infeasible:
                status, message = "infeasible", f"joint QP: OSQP {res.status}"
                break
            done = False
            if res.ok:
                inaccurate |= res.inaccurate
                slack = float(res.x[self.qp.s :].max(initial=0.0))
                # the same step acceptance as AM's layers, on both trust regions
                candidate = roll(scene, res.x[:n], res.x[3 * n : 4 * n])
                step = take_step(scene, traj, candidate, schedule.weight)
                traj, done = step.traj, step.stationary
                if step.accepted:
                    scale = min(scale / s.trust_region_shrink, 1.0)
                else:
                    scale *= s.trust_region_shrink
            else:
                # an unsolved QP (iteration cap) is a rejected step: counted and reported
                failures += 1
                message = f"joint QP: OSQP {res.status} ({failures} unsolved QPs)"
                scale *= s.trust_region_shrink
            done |= scale < s.trust_region_min_fraction
            violation = max_violation_m(scene, traj)
            violated = violation > s.violation_tolerance_m
            if done and not violated:
                status = "solved_inaccurate" if inaccurate or failures else "solved"
                break
            stop = schedule.after(stationary=done, violation_m=violation)
            if stop is not None:
                status, message = "infeasible", stop
                break
        return make_plan(
            scene,
            traj,
            status=status,
            it_ang=iterations,
            it_vel=iterations,
            t_start=t_start,
            solver=self.name,
            message=message,
            max_slack_m=slack,
        )
