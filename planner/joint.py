"""Joint SCP baseline: ``θ̈`` and ``v_c`` optimized together in one QP per iteration.

The paper's comparison for AM, condensed as AM's layers are: the variables are ``[δθ̈, δv_c,
s]``, heading and yaw rate exact affine maps of ``θ̈``, body velocity of ``v_c`` (eqn. 5), and
the positions linearized in both (``v cos θ`` and ``v sin θ``). Trust regions on ``θ``
(``rho_theta``, the same as AM's) and ``v`` (``rho_v``), curvature ``|θ̇| ≤ κ_max v`` as two
exact linear rows, acceleration bounds, the same collision and road-edge rows, slack schedule,
step acceptance (actual vs predicted decrease), stopping rule, QP solver and deadline as
:mod:`planner.am` — so the two differ only in how the problem is split.
"""

from __future__ import annotations

import time

import numpy as np
from numpy.typing import NDArray

from planner import kernels
from planner.am import (
    CondensedQP,
    Incumbent,
    LayerQP,
    SolveStats,
    accel_rows,
    assemble,
    deadline_from,
    finish,
    following_rows,
    heading_box,
    jerk_terms,
    row_jacobian,
    velocity_map,
    velocity_spread,
)
from planner.errors import SolverError
from planner.models import Trajectory
from planner.plan import Plan
from planner.problem import PlannerConfig
from planner.qp import solve_qp
from planner.scp import (
    Scene,
    SlackSchedule,
    cold_guess,
    collision_rows,
    heading_directions,
    lever_bound,
    max_violation_m,
    motion_bound,
    reachable_guess,
    roll,
    take_step,
    terminal_terms,
)

FloatArray = NDArray[np.float64]


class JointQP(CondensedQP):
    """The condensed QP over ``z = [δθ̈, δv_c, s]``."""

    def build(self, scene: Scene, traj: Trajectory, slack_weight: float, scale: float) -> LayerQP:
        """The QP around ``traj`` with both trust regions scaled by ``scale``."""
        n, dt = scene.n_steps, scene.dt_s
        cfg = scene.config
        lim, w, sv = cfg.limits, cfg.weights, cfg.solver
        t_theta, t_rate = scene.t_theta, scene.t_rate
        th, v = traj.theta_rad[1:], traj.v_mps[1:]
        gain, free = velocity_map(scene, traj)
        u, v_cmd = traj.theta_ddot_radps2, traj.v_cmd_mps
        v_lin = gain @ v_cmd + free
        sin_t, cos_t = np.sin(th), np.cos(th)
        zeros = np.zeros((n, n))
        # positions linearized in θ and v: δx_i = Σ_j≤i Δt (cos θ̄ δv - v̄ sin θ̄ δθ)_j
        jx = np.hstack(
            (
                np.cumsum((-dt * v * sin_t)[:, None] * t_theta, axis=0),
                np.cumsum((dt * cos_t)[:, None] * gain, axis=0),
            )
        )
        jy = np.hstack(
            (
                np.cumsum((dt * v * cos_t)[:, None] * t_theta, axis=0),
                np.cumsum((dt * sin_t)[:, None] * gain, axis=0),
            )
        )
        x_off = np.cumsum(dt * cos_t * (v_lin - v))
        y_off = np.cumsum(dt * sin_t * (v_lin - v))
        xf, yf, thf = scene.goal
        ex = traj.x_m[-1] + x_off[-1] - xf
        ey = traj.y_m[-1] + y_off[-1] - yf
        eth = traj.theta_rad[-1] - thf
        t_end = np.concatenate((t_theta[-1], np.zeros(n)))
        h_jerk, f_jerk = jerk_terms(scene, v_cmd)
        h, f = terminal_terms(scene, ex, ey, jx[-1], jy[-1])
        h += 2.0 * w.terminal_theta * np.outer(t_end, t_end)
        h[:n, :n] += 2.0 * w.yaw_accel * np.eye(n)
        h[n:, n:] += h_jerk
        f += 2.0 * w.terminal_theta * eth * t_end
        f[:n] += 2.0 * w.yaw_accel * u
        f[n:] += f_jerk
        rate = traj.theta_dot_radps[1:]
        steps = np.arange(1, n + 1)
        reach_rate = np.maximum(abs(scene.state[3]) - steps * dt * lim.yaw_accel_max_radps2, 0.0)
        reach_rate += 1e-9
        rate_max = np.maximum(lim.yaw_rate_max_radps, reach_rate)
        kappa = lim.curvature_max_1pm
        rho_t, rho_v = sv.trust_region_theta_rad * scale, sv.trust_region_v_mps * scale
        acc_mat, acc_lo, acc_hi = accel_rows(scene, gain, v_lin, v_cmd)
        inf = np.full(n, np.inf)
        k = self.steps
        blocks = [
            (np.hstack((t_rate, zeros)), -rate_max - rate, rate_max - rate, k),
            # |θ̇_i| ≤ κ v_i as  θ̇_i - κ v_i ≤ allowance  and  -θ̇_i - κ v_i ≤ allowance
            (np.hstack((t_rate, -kappa * gain)), -inf, reach_rate - rate + kappa * v_lin, k),
            (np.hstack((-t_rate, -kappa * gain)), -inf, reach_rate + rate + kappa * v_lin, k),
            (np.hstack((zeros, acc_mat)), acc_lo, acc_hi, k),
            (np.hstack((t_theta, zeros)), *heading_box(scene, traj, rho_t), k),
            (np.hstack((zeros, gain)), -rho_v - (v_lin - v), rho_v - (v_lin - v), k),
        ]
        # how far a circle can move: speed within its trust region (or the speed envelope,
        # if tighter) along the heading, the heading within its trust region across it
        along, perp = heading_directions(traj)
        spread = np.minimum(dt * rho_v, velocity_spread(scene, traj))
        scalar = np.cumsum(spread)[:, None] + rho_t * (
            np.cumsum(dt * np.abs(v))[:, None] + np.abs(scene.ego_offsets_m)
        )
        rows = collision_rows(scene, traj, scalar)
        reach = motion_bound(rows, along, spread) + rho_t * (
            motion_bound(rows, perp, dt * np.abs(v)) + lever_bound(scene, traj, rows)
        )
        rows = rows.select(rows.margin_m <= reach)
        coef = row_jacobian(scene, traj, rows, jx, jy, with_theta=True)
        i = rows.step
        shift = rows.normal[:, 0] * x_off[i] + rows.normal[:, 1] * y_off[i]
        return assemble(
            h_inputs=h,
            f_inputs=f,
            lb_inputs=np.concatenate((-lim.yaw_accel_max_radps2 - u, -v_cmd)),
            ub_inputs=np.concatenate((lim.yaw_accel_max_radps2 - u, lim.speed_max_mps - v_cmd)),
            blocks=blocks,
            rows=rows,
            row_jacobian=coef,
            row_lower=-rows.margin_m - shift,
            slack_weight=slack_weight,
            active=self.active,
            n_steps=n,
            n_circles=scene.obstacle_centres.shape[1],
            edge_weight=scene.config.solver.edge_margin_weight,
            soft=following_rows(
                scene, traj, jx, jy, np.hstack((zeros, gain)), shift=(x_off, y_off, v_lin - v)
            ),
        )


class JointSolver:
    """Joint SCP for one :class:`PlannerConfig`; same stopping rule and slacks as AM."""

    name = "joint"

    def __init__(self, config: PlannerConfig) -> None:
        kernels.warm_up()
        self.config = config
        self.qp = JointQP(config)

    def solve(
        self,
        scene: Scene,
        guess: tuple[FloatArray, FloatArray] | None = None,
        *,
        deadline_at: float | None = None,
        shift_steps: int = 0,
    ) -> Plan:
        """Iterate joint QPs from ``guess = (θ̈, v_c)`` (``solver.cold_guess`` if ``None``);
        ``deadline_at`` and ``shift_steps`` as for :meth:`planner.am.AmSolver.solve`."""
        if scene.config != self.config:
            raise SolverError("the scene was made for another PlannerConfig than this solver")
        t_start = time.perf_counter()
        deadline = deadline_from(scene, t_start, deadline_at)
        n = self.config.horizon_steps
        s = scene.config.solver
        # a cold start keeps nothing of an earlier solve; a warm one its active sets re-timed
        if guess is None:
            self.qp.active.clear()
        else:
            self.qp.active.shift(shift_steps)
        theta_ddot, v_cmd = reachable_guess(scene, *(cold_guess(scene) if guess is None else guess))
        traj = roll(scene, np.asarray(theta_ddot, float), np.asarray(v_cmd, float))
        best = Incumbent(scene)
        best.offer(traj)
        scale = 1.0
        status, message = "max_iterations", ""
        iterations = 0
        slack = 0.0
        stats = SolveStats()
        schedule = SlackSchedule(s, violation_prev_m=max_violation_m(scene, traj))
        longest = 0.0  # the longest iteration so far: the next is not started past the deadline
        for _ in range(s.max_iterations):
            t_iter = time.perf_counter()
            if t_iter + longest >= deadline:
                status = "deadline"
                break
            t_build = time.perf_counter()
            layer = self.qp.build(scene, traj, schedule.weight, scale)
            build_s = time.perf_counter() - t_build
            res = solve_qp(layer.qp, s)
            stats.add(res, build_s)
            self.qp.active.store(layer.keys, res.active)
            iterations += 1
            if res.infeasible:
                status, message = "infeasible", "joint QP: QP infeasible"
                break
            done = False
            if res.ok:
                slack = float(res.x[2 * n])
                candidate = roll(
                    scene, traj.theta_ddot_radps2 + res.x[:n], traj.v_cmd_mps + res.x[n : 2 * n]
                )
                predicted = layer.objective_at_guess - res.objective
                step = take_step(scene, traj, candidate, schedule.weight, predicted)
                traj, done = step.traj, step.stationary
                if step.accepted:
                    best.offer(traj)
                    if step.ratio >= s.trust_region_expand_ratio:
                        scale = min(scale / s.trust_region_shrink, 1.0)
                else:
                    scale *= s.trust_region_shrink
            else:
                message = f"joint QP: QP {res.status}"
                scale *= s.trust_region_shrink
            done |= scale < s.trust_region_min_fraction
            violation = max_violation_m(scene, traj)
            violated = violation > s.violation_tolerance_m
            if done and not violated:
                status = "solved"
                break
            stop = schedule.after(stationary=done, violation_m=violation)
            if stop is not None:
                status, message = "infeasible", stop
                break
            longest = max(longest, time.perf_counter() - t_iter)
        return finish(
            scene,
            traj,
            best,
            status=status,
            message=message,
            it_ang=iterations,
            it_vel=iterations,
            t_start=t_start,
            solver=self.name,
            max_slack_m=slack,
            stats=stats,
        )
