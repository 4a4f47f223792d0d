"""Segmentation: find the command's step changes and cut one response window per step.

Each window starts at the first command sample with the new value and runs to the next command
change (or the end of the log), so the command is constant inside it. A window is rejected,
with the reason, when the step is too small, the window too short, the response or the command
has a gap in it, or the response was still moving before the step (it did not start settled).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from sysid.readers import FloatArray, StepLog


@dataclass(frozen=True)
class SegmentConfig:
    """Thresholds of the segmentation (SI units).

    Attributes
    ----------
    min_step_mps
        Smallest command change used as a step.
    min_window_s, min_samples
        Shortest usable window (time from the step to the next change; response samples).
    max_gap_s
        Longest allowed interval between consecutive samples inside a window (response and
        command); ``None`` means 10 times the median sample interval of each signal.
    settle_window_s
        How far before the step the response is checked to be settled.
    settle_tol
        Largest drift of the response before the step, as a fraction of the step size.
    command_deadband_mps
        Command changes within this band around the held level do not start a new window.
    """

    min_step_mps: float = 0.05
    min_window_s: float = 1.0
    min_samples: int = 20
    max_gap_s: float | None = None
    settle_window_s: float = 1.0
    settle_tol: float = 0.1
    command_deadband_mps: float = 0.0


@dataclass(frozen=True)
class StepWindow:
    """One command step and the response samples of its window.

    ``t_s`` and ``y`` are the response samples in ``[t_step_s, t_end_s)``; ``t_before_s`` and
    ``y_before`` the samples in the settle window before the step (at most
    ``settle_window_s``, and not before the previous command change). ``usable`` is False
    with ``reason`` when the window is rejected.
    """

    index: int
    source: str
    t_step_s: float
    t_end_s: float
    command_from: float
    command_to: float
    t_s: FloatArray
    y: FloatArray
    t_before_s: FloatArray
    y_before: FloatArray
    usable: bool
    reason: str | None = None

    @property
    def direction(self) -> Literal["accel", "decel"]:
        """``accel`` for a step up of the commanded speed, ``decel`` for a step down."""
        return "accel" if abs(self.command_to) > abs(self.command_from) else "decel"

    @property
    def step(self) -> float:
        """Size of the command change."""
        return self.command_to - self.command_from

    @property
    def speed_mps(self) -> float:
        """Speed the step is attributed to in τ(v): the mean of its two command levels."""
        return 0.5 * (abs(self.command_from) + abs(self.command_to))


def _max_gap(t_s: FloatArray, limit: float | None) -> float:
    if limit is not None:
        return limit
    dt = np.diff(t_s)
    return 10.0 * float(np.median(dt)) if dt.size else np.inf


def _drift(t_s: FloatArray, y: FloatArray) -> float:
    """Change of a straight line fitted to (t, y) over its time span (robust to white noise)."""
    if y.size < 3 or t_s[-1] <= t_s[0]:
        return 0.0
    slope = np.polyfit(t_s - t_s[0], y, 1)[0]
    return float(abs(slope) * (t_s[-1] - t_s[0]))


def command_changes(u: FloatArray, deadband: float = 0.0) -> NDArray[np.intp]:
    """Indices where the command takes a new level.

    With ``deadband`` 0 every change counts (down to float rounding); otherwise the level is
    held until the command leaves the band ``level +- deadband``, so a setpoint that flickers
    by a quantization step does not cut the window.
    """
    if u.size < 2:
        return np.zeros(0, dtype=np.intp)
    scale = max(float(np.max(np.abs(u))), 1.0)
    if deadband <= 0:
        return np.flatnonzero(np.abs(np.diff(u)) > 1e-9 * scale) + 1
    out = []
    level = float(u[0])
    for i in range(1, u.size):
        if abs(float(u[i]) - level) > deadband:
            out.append(i)
            level = float(u[i])
    return np.asarray(out, dtype=np.intp)


def find_steps(log: StepLog, config: SegmentConfig = SegmentConfig()) -> list[StepWindow]:
    """Cut ``log`` into one window per command change, usable or rejected with a reason.

    Parameters
    ----------
    log
        Command and response; timestamps strictly increasing.
    config
        Segmentation thresholds.

    Returns
    -------
    list of StepWindow
        In time order, rejected windows included (``usable`` False, ``reason`` set).
    """
    tc, uc = log.command.t_s, log.command.value
    tr, yr = log.response.t_s, log.response.value
    if tc.size < 2 or tr.size < 2:
        return []
    gap_r = _max_gap(tr, config.max_gap_s)
    gap_c = _max_gap(tc, config.max_gap_s)
    changes = command_changes(uc, config.command_deadband_mps)
    windows: list[StepWindow] = []
    for n, k in enumerate(changes):
        t_step = float(tc[k])
        t_end = float(tc[changes[n + 1]]) if n + 1 < changes.size else float(tr[-1]) + 1e-9
        t_prev = float(tc[changes[n - 1]]) if n > 0 else float(tc[0])
        lo, hi = np.searchsorted(tr, [t_step, t_end], side="left")
        before_lo = np.searchsorted(tr, max(t_prev, t_step - config.settle_window_s), "left")
        t_win, y_win = tr[lo:hi], yr[lo:hi]
        y_before = yr[before_lo:lo]
        # the levels are the held values: the sample before the change and the change itself
        u_from, u_to = float(uc[changes[n - 1]] if n > 0 else uc[0]), float(uc[k])
        step = abs(u_to - u_from)
        reason = None
        if step < config.min_step_mps:
            reason = f"step too small ({step:.3g} < {config.min_step_mps:.3g} m/s)"
        elif t_end - t_step < config.min_window_s or t_win.size < config.min_samples:
            reason = (
                f"window too short ({t_end - t_step:.3g} s, {t_win.size} samples; need "
                f"{config.min_window_s:.3g} s and {config.min_samples} samples)"
            )
        else:
            # Gaps: between response samples, from the step to the first sample, and in the
            # command stream (a silent command means we do not know it stayed constant).
            edges = np.concatenate(([t_step], t_win, [min(t_end, float(tr[-1]))]))
            worst_r = float(np.max(np.diff(edges)))
            c_lo, c_hi = np.searchsorted(tc, [t_step, t_end], side="left")
            c_edges = np.concatenate((tc[c_lo:c_hi], [min(t_end, float(tc[-1]))]))
            worst_c = float(np.max(np.diff(c_edges))) if c_edges.size > 1 else 0.0
            if worst_r > gap_r:
                reason = f"gap of {worst_r:.3g} s in the response (limit {gap_r:.3g} s)"
            elif worst_c > gap_c:
                reason = f"gap of {worst_c:.3g} s in the command (limit {gap_c:.3g} s)"
            elif y_before.size == 0:
                reason = "no response sample before the step (cannot check it started settled)"
            else:
                drift = _drift(tr[before_lo:lo], y_before)
                if drift > config.settle_tol * step:
                    reason = (
                        f"started unsettled: response drifted {drift:.3g} m/s "
                        f"({100 * drift / step:.0f} % of the step) in the "
                        f"{tr[lo - 1] - tr[before_lo]:.3g} s before it "
                        f"(limit {100 * config.settle_tol:.0f} %)"
                    )
        windows.append(
            StepWindow(
                index=n,
                source=log.source,
                t_step_s=t_step,
                t_end_s=t_end,
                command_from=u_from,
                command_to=u_to,
                t_s=t_win,
                y=y_win,
                t_before_s=tr[before_lo:lo],
                y_before=y_before,
                usable=reason is None,
                reason=reason,
            )
        )
    return windows
