"""The compiled inner loops against the plain formulas they stand for."""

from __future__ import annotations

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal

from planner import kernels
from planner.models import FirstOrderActuator, rollout_heading, rollout_positions

RNG = np.random.default_rng(7)


def test_rollout_is_the_model_recursion() -> None:
    actuator = FirstOrderActuator(tau_s=0.6)
    theta_ddot, v_cmd = RNG.uniform(-1, 1, 30), RNG.uniform(0, 20, 30)
    x, y, th, rate, v = kernels.rollout_constant(
        1.0, -2.0, 0.3, 0.05, 8.0, theta_ddot, v_cmd, float(np.exp(-0.1 / 0.6)), 0.1
    )
    want_th, want_rate = rollout_heading(0.3, 0.05, theta_ddot, 0.1)
    want_v = actuator.rollout(8.0, v_cmd, 0.1)
    want_x, want_y = rollout_positions(1.0, -2.0, want_th, want_v, 0.1)
    for got, want in ((x, want_x), (y, want_y), (th, want_th), (rate, want_rate), (v, want_v)):
        assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_circle_clearance_is_the_smallest_distance_less_the_radius() -> None:
    ego = RNG.uniform(-5, 5, (6, 3, 2))
    obs = RNG.uniform(-5, 5, (6, 4, 2))
    radius = RNG.uniform(1, 2, 4)
    d = np.linalg.norm(ego[:, :, None, :] - obs[:, None, :, :], axis=-1) - radius
    assert_allclose(kernels.circle_clearance(ego, obs, radius), d.min(axis=(1, 2)))


def _edge_reference(ego, a, b, normal, theta, radius, end_m):  # type: ignore[no-untyped-def]  # noqa: PLR0917
    n, e = ego.shape[:2]
    clear = np.full((n, e, 2), np.inf)
    index = np.zeros((n, e, 2), dtype=np.intp)
    for i in range(n):
        h = np.array([np.cos(theta[i]), np.sin(theta[i])])
        for j in range(e):
            best = [np.inf, np.inf]
            for k in range(len(a)):
                d = b[k] - a[k]
                length = np.linalg.norm(d)
                along = (ego[i, j] - a[k]) @ d / length**2
                if along < -end_m / length or along > 1 + end_m / length:
                    continue
                closest = a[k] + np.clip(along, 0, 1) * d
                off = ego[i, j] - closest
                dist = np.linalg.norm(off)
                side = 0 if h[0] * normal[k, 1] - h[1] * normal[k, 0] >= 0 else 1
                if dist < best[side]:
                    best[side] = dist
                    clear[i, j, side] = (dist if off @ normal[k] >= 0 else -dist) - radius
                    index[i, j, side] = k
    return clear, index


def test_edge_clearance_is_the_signed_distance_to_the_nearest_segment_each_side() -> None:
    # two edges of a bending road and a short piece beyond the end of one
    a = np.array([[0.0, -1.75], [10.0, -1.75], [0.0, 5.25], [10.0, 5.25], [40.0, -1.75]])
    b = np.array([[10.0, -1.75], [20.0, -1.0], [10.0, 5.25], [20.0, 6.0], [44.0, -1.75]])
    d = (b - a) / np.linalg.norm(b - a, axis=1)[:, None]
    left = np.stack([-d[:, 1], d[:, 0]], axis=1)
    normal = np.where(np.array([1, 1, 0, 0, 1])[:, None] == 1, left, -left)
    ego = np.stack([RNG.uniform(-5, 50, (20, 3)), RNG.uniform(-4, 7, (20, 3))], axis=-1)
    theta = RNG.uniform(-0.5, 0.5, 20)
    length2 = np.sum((b - a) ** 2, axis=1)
    got = kernels.edge_clearance(
        ego, a, b - a, normal, 1.0 / length2, 2.5 / np.sqrt(length2), theta, 1.1
    )
    want = _edge_reference(ego, a, b, normal, theta, 1.1, 2.5)
    assert_allclose(got[0], want[0])
    found = np.isfinite(want[0])
    assert_array_equal(got[1][found], want[1][found])
    assert np.any(~found) and np.any(found)


def test_circle_rows_keep_exactly_the_pairs_within_reach() -> None:
    ego = RNG.uniform(-6, 6, (11, 3, 2))
    obs = RNG.uniform(-6, 6, (11, 2, 2))
    radius = np.array([2.2, 1.7])
    reach = RNG.uniform(0, 4, (10, 3))
    step, ego_i, src, nx, ny, margin = kernels.circle_rows(ego, obs, radius, reach)
    diff = ego[1:, :, None, :] - obs[1:, None, :, :]
    dist = np.linalg.norm(diff, axis=-1)
    ref = np.where(dist >= radius, (dist**2 - radius**2) / (2 * dist), dist - radius)
    assert len(step) == int(np.sum(ref <= reach[:, :, None]))
    for r in range(len(step)):
        i, e, c = step[r], ego_i[r], src[r]
        assert ref[i, e, c] <= reach[i, e]
        if dist[i, e, c] >= 0.5 * radius[c]:  # away from the deep-inside rule
            assert np.isclose(margin[r], ref[i, e, c])
            assert_allclose([nx[r], ny[r]], diff[i, e, c] / dist[i, e, c])
        assert np.isclose(np.hypot(nx[r], ny[r]), 1.0)


def test_motion_bound_is_the_projected_cumulative_spread() -> None:
    step = np.array([0, 4, 9], dtype=np.intp)
    nx, ny = np.array([1.0, 0.6, 0.0]), np.array([0.0, 0.8, 1.0])
    theta = RNG.uniform(-1, 1, 10)
    dirs = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    spread = RNG.uniform(0, 1, 10)
    want = [
        np.sum(spread[: i + 1] * np.abs(dirs[: i + 1] @ np.array([x, y])))
        for i, x, y in zip(step, nx, ny, strict=True)
    ]
    assert_allclose(kernels.motion_bound(step, nx, ny, dirs, spread), want)


def test_fill_rows_writes_the_projected_jacobians_and_the_slack() -> None:
    jx, jy, t_theta = RNG.normal(size=(5, 4)), RNG.normal(size=(5, 4)), RNG.normal(size=(5, 3))
    step = np.array([1, 3], dtype=np.intp)
    nx, ny, lever = np.array([0.6, -1.0]), np.array([0.8, 0.0]), np.array([2.0, 0.0])
    a = np.zeros((4, 5))
    kernels.fill_rows(a, 2, step, nx, ny, jx, jy, lever, t_theta, 4)
    want = nx[:, None] * jx[step] + ny[:, None] * jy[step]
    want[:, :3] += lever[:, None] * t_theta[step]
    assert_allclose(a[2:, :4], want)
    assert_allclose(a[2:, 4], 1.0)
    assert_allclose(a[:2], 0.0)


def test_edge_rows_are_the_nearest_segments_half_planes_within_reach() -> None:
    ego = RNG.uniform(-3, 3, (8, 3, 2))
    start = np.array([[-10.0, -1.75], [-10.0, 5.25]])
    normal = np.array([[0.0, 1.0], [0.0, -1.0]])
    segment = np.zeros((8, 3, 2), dtype=np.intp)
    segment[..., 1] = 1
    clear = np.ones((8, 3, 2))
    clear[0, 0, 1] = np.inf  # no edge on that side there: no row
    reach = np.full((8, 3), 2.0)
    step, ego_i, src, nx, ny, margin = kernels.edge_rows(
        ego, clear, segment, start, normal, 1.2, reach, 10
    )
    want = np.stack(
        (ego[..., 1] + 1.75 - 1.2, 5.25 - ego[..., 1] - 1.2), axis=-1
    )  # nᵀ(p - a) - keep_out per side
    keep = np.isfinite(clear) & (want <= 2.0)
    assert len(step) == int(keep.sum())
    for r in range(len(step)):
        side = src[r] - 10
        assert keep[step[r], ego_i[r], side]
        assert np.isclose(margin[r], want[step[r], ego_i[r], side])
        assert_allclose([nx[r], ny[r]], normal[side])
