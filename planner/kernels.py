"""The planner's inner loops, compiled (numba): geometry, collision rows and their bounds.

Each SCP iteration looks at every (step, ego circle, obstacle circle or edge segment) once or
twice; in numpy that is a few dozen small-array operations whose dispatch, not their
arithmetic, took most of a tick. These kernels do the same arithmetic in one compiled loop each
and are tested against the plain formulas (``tests/planner/test_kernels.py``). Compiled code is
cached beside the module (``cache=True``; ``NUMBA_CACHE_DIR`` elsewhere), for a generic CPU;
:func:`warm_up` compiles or loads them before a planner's first tick.
"""

from __future__ import annotations

import math
import os

# The kernels are compiled for a generic x86-64 CPU unless NUMBA_CPU_NAME says otherwise, so
# that one cache serves every machine that runs the tree (an emulated guest's CPU, a car's
# computer installed from an image built elsewhere): numba keys its cache on the CPU it
# compiled for, and a cache miss costs a compile of seconds, minutes under emulation. The
# loops are scalar; the generic target costs them little (measured in the closing benchmarks).
# Read once, when numba is first imported.
os.environ.setdefault("NUMBA_CPU_NAME", "generic")

import numpy as np
from numba import njit
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]


@njit(cache=True, nogil=True)
def rollout_constant(
    x0: float,
    y0: float,
    theta0: float,
    rate0: float,
    v0: float,
    theta_ddot: FloatArray,
    v_cmd: FloatArray,
    m: float,
    dt: float,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The model's recursion (:mod:`planner.models`) for a constant actuator factor ``m``."""
    n = theta_ddot.size
    x = np.empty(n + 1)
    y = np.empty(n + 1)
    th = np.empty(n + 1)
    rate = np.empty(n + 1)
    v = np.empty(n + 1)
    x[0], y[0], th[0], rate[0], v[0] = x0, y0, theta0, rate0, v0
    for i in range(n):
        a = theta_ddot[i]
        th[i + 1] = th[i] + rate[i] * dt + 0.5 * a * dt * dt
        rate[i + 1] = rate[i] + a * dt
        v[i + 1] = m * v[i] + (1.0 - m) * v_cmd[i]
        x[i + 1] = x[i] + v[i + 1] * math.cos(th[i + 1]) * dt
        y[i + 1] = y[i] + v[i + 1] * math.sin(th[i + 1]) * dt
    return x, y, th, rate, v


@njit(cache=True, nogil=True)
def ego_centres(x: FloatArray, y: FloatArray, theta: FloatArray, offsets: FloatArray) -> FloatArray:
    """Ego circle centres ``(K, E, 2)`` of the states ``[0..K)``."""
    k, e = x.size, offsets.size
    out = np.empty((k, e, 2))
    for i in range(k):
        c, s = math.cos(theta[i]), math.sin(theta[i])
        for j in range(e):
            out[i, j, 0] = x[i] + offsets[j] * c
            out[i, j, 1] = y[i] + offsets[j] * s
    return out


@njit(cache=True, nogil=True)
def circle_clearance(ego: FloatArray, obs: FloatArray, radius: FloatArray) -> FloatArray:
    """``(N,)``: per step the smallest ``‖p - o‖ - R`` over ego circles ``ego (N, E, 2)`` and
    obstacle circles ``obs (N, C, 2)`` of combined radii ``radius (C,)``."""
    n, e, c = ego.shape[0], ego.shape[1], obs.shape[1]
    out = np.full(n, np.inf)
    for i in range(n):
        best = np.inf
        for j in range(e):
            px, py = ego[i, j, 0], ego[i, j, 1]
            for k in range(c):
                dx, dy = px - obs[i, k, 0], py - obs[i, k, 1]
                d = math.sqrt(dx * dx + dy * dy) - radius[k]
                best = min(best, d)
        out[i] = best
    return out


@njit(cache=True, nogil=True)
def edge_clearance(
    ego: FloatArray,
    start: FloatArray,
    direction: FloatArray,
    normal: FloatArray,
    inv_length2: FloatArray,
    end_reach: FloatArray,
    theta: FloatArray,
    ego_radius: float,
) -> tuple[FloatArray, IntArray]:
    """Signed clearance to the nearest edge segment on the right and on the left of the
    heading (see :func:`planner.scp.edge_clearance`): ``(N, E, 2)`` and the segments."""
    n, e, s = ego.shape[0], ego.shape[1], start.shape[0]
    clear = np.full((n, e, 2), np.inf)
    index = np.zeros((n, e, 2), dtype=np.intp)
    for i in range(n):
        c, sn = math.cos(theta[i]), math.sin(theta[i])
        for j in range(e):
            px, py = ego[i, j, 0], ego[i, j, 1]
            best0 = np.inf
            best1 = np.inf
            for k in range(s):
                rx, ry = px - start[k, 0], py - start[k, 1]
                dx, dy = direction[k, 0], direction[k, 1]
                along = (rx * dx + ry * dy) * inv_length2[k]
                if abs(along - 0.5) > 0.5 + end_reach[k]:
                    continue  # beyond the ends: the edge is not there
                t = min(max(along, 0.0), 1.0)
                ox, oy = rx - t * dx, ry - t * dy
                dist = math.sqrt(ox * ox + oy * oy)
                nx, ny = normal[k, 0], normal[k, 1]
                signed = -dist if ox * nx + oy * ny < 0.0 else dist
                # a right-hand edge's road side faces left of the heading: its normal points left
                side = 0 if c * ny - sn * nx >= 0.0 else 1
                if side == 0 and dist < best0:
                    best0 = dist
                    clear[i, j, 0] = signed - ego_radius
                    index[i, j, 0] = k
                elif side == 1 and dist < best1:
                    best1 = dist
                    clear[i, j, 1] = signed - ego_radius
                    index[i, j, 1] = k
    return clear, index


@njit(cache=True, nogil=True)
def circle_rows(
    ego_all: FloatArray,
    obs_all: FloatArray,
    radius: FloatArray,
    reach: FloatArray,
) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
    """The collision rows of every (step, ego circle, obstacle circle) whose clearance at the
    guess is within ``reach (N, E)`` (see :func:`planner.scp.collision_rows`).

    ``ego_all (N+1, E, 2)`` and ``obs_all (N+1, C, 2)`` include state 0; ``radius (C,)`` is
    the combined radius with the back-off. Returns step, ego, source, normal x, normal y and
    margin of each row.
    """
    n, e, c = ego_all.shape[0] - 1, ego_all.shape[1], obs_all.shape[1]
    size = n * e * c
    step = np.empty(size, dtype=np.intp)
    ego = np.empty(size, dtype=np.intp)
    src = np.empty(size, dtype=np.intp)
    nx = np.empty(size)
    ny = np.empty(size)
    margin = np.empty(size)
    r = 0
    for i in range(n):
        for j in range(e):
            px, py = ego_all[i + 1, j, 0], ego_all[i + 1, j, 1]
            for k in range(c):
                dx, dy = px - obs_all[i + 1, k, 0], py - obs_all[i + 1, k, 1]
                d = max(math.sqrt(dx * dx + dy * dy), 1e-6)
                rad = radius[k]
                # the paper's margin (d² - R²)/(2 d) outside, the tangent's d - R inside
                m = (d - rad) * (d + rad) / (2.0 * d) if d >= rad else d - rad
                if m > reach[i, j]:
                    continue
                ux, uy = dx / d, dy / d
                if d < 0.5 * rad:
                    # deep inside past the centre: the side the ego is on now (state 0), with
                    # the tangent half-plane n₀ᵀ(p - o) ≥ R
                    ex, ey = (
                        ego_all[0, j, 0] - obs_all[0, k, 0],
                        ego_all[0, j, 1] - obs_all[0, k, 1],
                    )
                    d0 = math.sqrt(ex * ex + ey * ey)
                    vx, vy = ex / max(d0, 1e-6), ey / max(d0, 1e-6)
                    if d0 >= rad and ux * vx + uy * vy < 0.0:
                        ux, uy = vx, vy
                        m = ux * dx + uy * dy - rad
                step[r], ego[r], src[r] = i, j, k
                nx[r], ny[r], margin[r] = ux, uy, m
                r += 1
    return step[:r], ego[:r], src[:r], nx[:r], ny[:r], margin[:r]


@njit(cache=True, nogil=True)
def edge_rows(
    ego: FloatArray,
    clear: FloatArray,
    segment: IntArray,
    start: FloatArray,
    normal: FloatArray,
    keep_out: float,
    reach: FloatArray,
    first_source: int,
) -> tuple[IntArray, IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
    """The road-edge rows ``nᵀ(p - a) ≥ keep_out`` of the nearest segment on each side
    (:func:`edge_clearance`'s ``clear``, ``segment``) whose margin is within ``reach``."""
    n, e = ego.shape[0], ego.shape[1]
    size = n * e * 2
    step = np.empty(size, dtype=np.intp)
    ego_i = np.empty(size, dtype=np.intp)
    src = np.empty(size, dtype=np.intp)
    nx = np.empty(size)
    ny = np.empty(size)
    margin = np.empty(size)
    r = 0
    for i in range(n):
        for j in range(e):
            for side in range(2):
                if not math.isfinite(clear[i, j, side]):
                    continue
                k = segment[i, j, side]
                ux, uy = normal[k, 0], normal[k, 1]
                m = ux * (ego[i, j, 0] - start[k, 0]) + uy * (ego[i, j, 1] - start[k, 1]) - keep_out
                if m > reach[i, j]:
                    continue
                step[r], ego_i[r], src[r] = i, j, first_source + k
                nx[r], ny[r], margin[r] = ux, uy, m
                r += 1
    return step[:r], ego_i[:r], src[:r], nx[:r], ny[:r], margin[:r]


@njit(cache=True, nogil=True)
def motion_bound(
    step: IntArray, nx: FloatArray, ny: FloatArray, directions: FloatArray, spread: FloatArray
) -> FloatArray:
    """``Σ_{j ≤ step} spread_j |nᵀ d_j|`` of every row (see :func:`planner.scp.motion_bound`)."""
    out = np.empty(step.size)
    for r in range(step.size):
        total = 0.0
        for j in range(step[r] + 1):
            total += spread[j] * abs(nx[r] * directions[j, 0] + ny[r] * directions[j, 1])
        out[r] = total
    return out


@njit(cache=True, nogil=True)
def fill_rows(
    a: FloatArray,
    first: int,
    step: IntArray,
    nx: FloatArray,
    ny: FloatArray,
    jx: FloatArray,
    jy: FloatArray,
    lever: FloatArray,
    t_theta: FloatArray,
    slack_col: int,
) -> None:
    """Rows ``first..`` of ``a``: ``nx jx[i] + ny jy[i] + lever t_theta[i]`` on the first
    ``jx.shape[1]`` columns (``lever`` 0 where the heading is fixed) and 1 on the slack."""
    cols = jx.shape[1]
    n_theta = t_theta.shape[1]
    for r in range(step.size):
        i = step[r]
        row = first + r
        for q in range(cols):
            a[row, q] = nx[r] * jx[i, q] + ny[r] * jy[i, q]
        if lever[r] != 0.0:
            for q in range(n_theta):
                a[row, q] += lever[r] * t_theta[i, q]
        a[row, slack_col] = 1.0


_WARM = False


def warm_up() -> None:
    """Compile (or load from the cache) every kernel on tiny inputs, once per process.

    The solvers call it when they are built, so that no solve's deadline pays for a compile
    (seconds the first time, milliseconds from the cache).
    """
    global _WARM  # noqa: PLW0603 - one compile per process
    if _WARM:
        return
    z1, z2 = np.zeros(2), np.zeros((2, 2))
    rollout_constant(0.0, 0.0, 0.0, 0.0, 1.0, np.zeros(1), np.ones(1), 0.5, 0.1)
    cen = ego_centres(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(1))
    circle_clearance(cen[1:], np.zeros((1, 1, 2)), np.ones(1))
    edge_clearance(cen[1:], np.zeros((1, 2)), np.ones((1, 2)), np.ones((1, 2)), np.ones(1),
                   np.ones(1), np.zeros(1), 1.0)  # fmt: skip
    rows = circle_rows(cen, np.ones((2, 1, 2)), np.ones(1), np.full((1, 1), 10.0))
    edge_rows(cen[1:], np.zeros((1, 1, 2)), np.zeros((1, 1, 2), dtype=np.intp), z2[:1], z2[:1],
              1.0, np.full((1, 1), 10.0), 1)  # fmt: skip
    motion_bound(rows[0], rows[3], rows[4], z2, z1)
    fill_rows(np.zeros((1, 3)), 0, np.zeros(1, dtype=np.intp), z1[:1], z1[:1], z2, z2,
              z1[:1], z2, 2)  # fmt: skip
    _WARM = True
