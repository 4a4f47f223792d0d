"""Segmentation: windows run to the next command change; rejections say why."""

from __future__ import annotations

import numpy as np

from sysid.readers import Signal, StepLog
from sysid.steps import SegmentConfig, find_steps


def _log(
    cmd: list[tuple[float, float]], t_end: float = 20.0, dt: float = 0.01, tau: float = 0.3
) -> StepLog:
    """Command levels from (time, level) pairs and a noiseless first-order response."""
    t = np.arange(0.0, t_end, dt)
    times = np.array([c[0] for c in cmd])
    levels = np.array([c[1] for c in cmd])
    u = levels[np.searchsorted(times, t, side="right") - 1]
    y = np.full(t.shape, levels[0])
    for t_k, du in zip(times[1:], np.diff(levels), strict=True):
        y += du * (1 - np.exp(-np.clip(t - t_k, 0.0, None) / tau))
    return StepLog("test", Signal("u", t, u), Signal("y", t, y))


def test_each_window_runs_to_the_next_command_change() -> None:
    windows = find_steps(_log([(0, 1.0), (3, 4.0), (8, 2.0)]))
    assert [(w.command_from, w.command_to) for w in windows] == [(1.0, 4.0), (4.0, 2.0)]
    assert [w.direction for w in windows] == ["accel", "decel"]
    assert windows[0].t_step_s == 3.0
    assert windows[0].t_end_s == 8.0
    assert windows[0].t_s[0] >= 3.0
    assert windows[0].t_s[-1] < 8.0
    assert all(w.usable for w in windows)


def test_too_small_a_step_is_rejected() -> None:
    (w,) = find_steps(_log([(0, 1.0), (3, 1.02)]))
    assert not w.usable
    assert w.reason is not None and w.reason.startswith("step too small")


def test_too_short_a_window_is_rejected() -> None:
    windows = find_steps(_log([(0, 1.0), (3, 4.0), (3.5, 2.0)]))
    assert windows[0].reason is not None and windows[0].reason.startswith("window too short")
    assert "0.5 s" in windows[0].reason


def test_a_gap_in_the_response_is_rejected() -> None:
    log = _log([(0, 1.0), (3, 4.0)])
    keep = ~((log.response.t_s > 5.0) & (log.response.t_s < 5.5))
    gappy = StepLog(
        "test", log.command, Signal("y", log.response.t_s[keep], log.response.value[keep])
    )
    (w,) = find_steps(gappy)
    assert w.reason is not None and w.reason.startswith("gap of 0.5")
    assert "response" in w.reason


def test_a_gap_in_the_command_is_rejected() -> None:
    log = _log([(0, 1.0), (3, 4.0)])
    keep = ~((log.command.t_s > 6.0) & (log.command.t_s < 7.0))
    gappy = StepLog(
        "test", Signal("u", log.command.t_s[keep], log.command.value[keep]), log.response
    )
    (w,) = find_steps(gappy)
    assert w.reason is not None and "in the command" in w.reason


def test_a_step_before_the_response_settled_is_rejected() -> None:
    # tau 2 s: 1.5 s after the first step the response still moves fast.
    windows = find_steps(_log([(0, 1.0), (3, 4.0), (4.5, 6.0)], tau=2.0))
    assert windows[1].reason is not None and windows[1].reason.startswith("started unsettled")
    assert windows[0].usable


def test_a_step_at_the_first_sample_cannot_be_checked_for_settling() -> None:
    log = _log([(0, 1.0), (0.0, 3.0)])
    shifted = StepLog(
        "test",
        Signal("u", np.concatenate(([-0.01], log.command.t_s)), np.r_[1.0, log.command.value]),
        log.response,
    )
    (w,) = find_steps(shifted)
    assert w.reason is not None and w.reason.startswith("no response sample before")


def test_thresholds_are_configurable() -> None:
    log = _log([(0, 1.0), (3, 4.0), (3.5, 2.0)])
    windows = find_steps(log, SegmentConfig(min_window_s=0.4, min_samples=10))
    assert windows[0].usable


def test_a_flickering_setpoint_is_one_step_within_the_deadband() -> None:
    log = _log([(0, 1.0), (3, 4.0)])
    u = log.command.value.copy()
    u[(log.command.t_s > 5.0) & (np.arange(u.size) % 7 == 0)] += 0.01  # quantization flicker
    flicker = StepLog("test", Signal("u", log.command.t_s, u), log.response)
    assert len(find_steps(flicker)) > 10
    (w,) = find_steps(flicker, SegmentConfig(command_deadband_mps=0.015))
    assert w.usable
    assert (w.command_from, w.command_to) == (1.0, 4.0)
    assert w.t_end_s > 19.0
