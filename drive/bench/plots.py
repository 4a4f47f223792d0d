"""PNG figures of ``amdrive bench scenarios`` (matplotlib, Agg backend).

Per scenario (from the traces of its first seed):

- ``<scenario>-topview.png``: the road (edges, lane line), the ego's path for every actuator
  model and the other vehicles' paths, with footprints drawn every ``snapshot_s`` and the
  point of the smallest gap marked;
- ``<scenario>-gap.png``: the smallest surface-to-surface gap to any vehicle over time, one
  line per actuator model (below 0 is a collision);
- ``<scenario>-velocity.png``: ego speed over time, one panel per actuator model side by side
  (the paper's figures), with the other vehicles' speeds and the scenario's target speed.

Over all runs: ``min-gaps.png``, the minimum gap per scenario and actuator model (bars: the
median over seeds, whiskers: min..max when there are several seeds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drive.bench.scenarios import RunTrace
from drive.sim.geometry import Footprint

COLOURS = {"linear": "#d62728", "first-order": "#1f77b4", "tau-v": "#2ca02c"}
_OTHER = "#555555"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(
    plt: Any, fig: Any, path: Path, *, legend_axes: Sequence[Any] = (), grid: bool = True
) -> None:
    """Legend and grid on ``legend_axes``, then lay out, write ``path`` and free the figure."""
    for ax in legend_axes:
        ax.legend(loc="best", fontsize=8)
        if grid:
            ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finite_gap(row: Mapping[str, Any]) -> bool:
    gap = row.get("min_gap_m")
    return gap is not None and math.isfinite(float(gap))


def _colour(actuator: str) -> str:
    return COLOURS.get(actuator, "#9467bd")


def _rectangle(fp: Footprint, x: float, y: float, h: float) -> np.ndarray:
    c, s = math.cos(h), math.sin(h)
    hl, hw = fp.length_m / 2.0, fp.width_m / 2.0
    corners = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw], [hl, hw]])
    return np.column_stack(
        [x + corners[:, 0] * c - corners[:, 1] * s, y + corners[:, 0] * s + corners[:, 1] * c]
    )


def topview(traces: Sequence[RunTrace], path: Path, *, snapshot_s: float = 2.0) -> Path:
    """Top view of one scenario's runs (one per actuator model)."""
    plt = _pyplot()
    sc = traces[0].scenario
    fig, ax = plt.subplots(figsize=(12, 4.8))
    for edge in sc.road_edges:
        e = np.asarray(edge)
        ax.plot(e[:, 0], e[:, 1], color="black", lw=1.5)
    ref = np.asarray(sc.road_reference)
    # the lane line between the two lanes: half a lane left of the right lane's centreline
    from drive.sim.geometry import Path as RoadPath

    lane_line = RoadPath(ref).offset(0.5 * sc.lane_width_m)
    ax.plot(lane_line[:, 0], lane_line[:, 1], color="#999999", lw=1.0, ls=(0, (6, 6)))
    first = traces[0]
    t = first.t_s
    snaps = [int(k) for k in np.searchsorted(t, np.arange(0.0, t[-1] + 1e-9, snapshot_s))]
    snaps = [k for k in snaps if k < len(t)]
    for i, veh in enumerate(sc.traffic):
        tr = first.traffic[i]
        ax.plot(tr[:, 0], tr[:, 1], color=_OTHER, lw=1.0, ls=":")
        for k in snaps:
            r = _rectangle(veh.footprint, tr[k, 0], tr[k, 1], tr[k, 2])
            ax.fill(r[:, 0], r[:, 1], color=_OTHER, alpha=0.25, lw=0)
            ax.plot(r[:, 0], r[:, 1], color=_OTHER, lw=0.6)
        ax.annotate(
            f"vehicle {veh.id}",
            (tr[0, 0], tr[0, 1]),
            textcoords="offset points",
            xytext=(0, 8),
            fontsize=8,
            color=_OTHER,
            ha="center",
        )
    for trace in traces:
        col = _colour(trace.actuator)
        ego = trace.ego
        ax.plot(ego[:, 0], ego[:, 1], color=col, lw=1.8, label=f"ego, {trace.actuator} model")
        for k in snaps:
            if k >= len(ego):
                continue
            r = _rectangle(sc.ego_footprint, ego[k, 0], ego[k, 1], ego[k, 2])
            ax.plot(r[:, 0], r[:, 1], color=col, lw=0.8)
        if trace.gaps_m.size:
            k = int(np.unravel_index(int(np.argmin(trace.gaps_m)), trace.gaps_m.shape)[1])
            gap = float(trace.gaps_m.min())
            ax.plot(ego[k, 0], ego[k, 1], marker="x", color=col, ms=9, mew=2)
            ax.annotate(
                f"{gap:.1f} m",
                (ego[k, 0], ego[k, 1]),
                textcoords="offset points",
                xytext=(4, -12),
                fontsize=8,
                color=col,
            )
    for k in snaps[1:]:
        ax.annotate(
            f"{t[k]:.0f} s",
            (first.ego[k, 0], first.ego[k, 1]),
            textcoords="offset points",
            xytext=(0, -16),
            fontsize=7,
            color="#333333",
            ha="center",
        )
    xs = np.concatenate([tr.ego[:, 0] for tr in traces] + [first.traffic[:, :, 0].ravel()])
    ys = np.concatenate([tr.ego[:, 1] for tr in traces] + [first.traffic[:, :, 1].ravel()])
    pad = 8.0
    ax.set_xlim(float(xs.min()) - pad, float(xs.max()) + pad)
    edges = np.concatenate([np.asarray(e) for e in sc.road_edges])
    in_view = edges[(edges[:, 0] >= xs.min() - pad) & (edges[:, 0] <= xs.max() + pad)]
    y_all = np.concatenate([ys, in_view[:, 1]]) if len(in_view) else ys
    span_x = float(xs.max() - xs.min()) + 2 * pad
    span_y = float(y_all.max() - y_all.min()) + 2.0
    if span_y < span_x / 4.0:
        # a straight road is a thin strip at true scale: stretch y (said in the label)
        ax.set_ylim(float(y_all.min()) - 1.0, float(y_all.max()) + 1.0)
        ax.set_ylabel("y (m, stretched)")
    else:
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_ylabel("y (m)")
    ax.set_xlabel("x (m)")
    ax.set_title(
        f"{sc.name}, seed {first.seed}: paths (outlines every {snapshot_s:g} s, x = smallest gap)"
    )
    _save(plt, fig, path, legend_axes=[ax])
    return path


def gap_plot(traces: Sequence[RunTrace], path: Path) -> Path:
    """Smallest gap to any vehicle over time, one line per actuator model."""
    plt = _pyplot()
    sc = traces[0].scenario
    fig, ax = plt.subplots(figsize=(8, 4))
    for trace in traces:
        if not trace.gaps_m.size:
            continue
        g = trace.gaps_m.min(axis=0)
        ax.plot(
            trace.t_s,
            g,
            color=_colour(trace.actuator),
            lw=1.8,
            label=f"{trace.actuator}: min {g.min():.2f} m",
        )
    ax.axhline(0.0, color="black", lw=1.0)
    ax.axhspan(-100.0, 0.0, color="#d62728", alpha=0.08)
    ax.text(0.01, 0.02, "collision below 0", transform=ax.transAxes, fontsize=8, color="#d62728")
    if sc.speed_step is not None:
        ax.axvline(sc.speed_step.t_s, color="#999999", ls="--", lw=1.0)
    finite = [tr.gaps_m.min(axis=0) for tr in traces if tr.gaps_m.size]
    if finite:
        top = float(np.percentile(np.concatenate(finite), 98))
        bottom = min(-0.5, float(np.min(np.concatenate(finite))) - 0.5)
        ax.set_ylim(bottom, max(top, 2.0) * 1.1)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("gap, surface to surface (m)")
    ax.set_title(f"{sc.name}, seed {traces[0].seed}: smallest gap to another vehicle")
    _save(plt, fig, path, legend_axes=[ax])
    return path


def velocity_plot(traces: Sequence[RunTrace], path: Path) -> Path:
    """Ego speed over time, one panel per actuator model (shared axes)."""
    plt = _pyplot()
    sc = traces[0].scenario
    n = len(traces)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.8), sharey=True, squeeze=False)
    for ax, trace in zip(axes[0], traces, strict=True):
        for i, veh in enumerate(sc.traffic):
            ax.plot(
                trace.t_s,
                trace.traffic[i, :, 3],
                color=_OTHER,
                lw=1.0,
                ls=":",
                label=f"vehicle {veh.id}",
            )
        ax.plot(trace.t_s, trace.ego[:, 3], color=_colour(trace.actuator), lw=2.0, label="ego")
        if sc.speed_step is not None:
            ax.axhline(
                sc.speed_step.target_speed_mps, color="black", ls="--", lw=0.8, label="target"
            )
            ax.axvline(sc.speed_step.t_s, color="#999999", ls="--", lw=0.8)
        ax.set_title(f"{trace.actuator} actuator model")
        ax.set_xlabel("time (s)")
        ax.grid(True, alpha=0.3)
    axes[0][0].set_ylabel("speed (m/s)")
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle(f"{sc.name}, seed {traces[0].seed}: ego speed (simulated car)")
    _save(plt, fig, path)
    return path


def min_gap_bars(rows: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Minimum gap per scenario and actuator model (median over seeds, min..max whiskers)."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    actuators = list(dict.fromkeys(r["actuator"] for r in rows))
    fig, ax = plt.subplots(figsize=(max(6.0, 2.2 * len(scenarios)), 4.2))
    width = 0.8 / max(len(actuators), 1)
    for j, act in enumerate(actuators):
        med, lo, hi, xs, labels = [], [], [], [], []
        for i, sc in enumerate(scenarios):
            gaps = [
                float(r["min_gap_m"])
                for r in rows
                if r["scenario"] == sc and r["actuator"] == act and _finite_gap(r)
            ]
            if not gaps:
                continue
            m = float(np.median(gaps))
            med.append(m)
            lo.append(m - min(gaps))
            hi.append(max(gaps) - m)
            xs.append(i + (j - (len(actuators) - 1) / 2) * width)
            group = [
                r
                for r in rows
                if r["scenario"] == sc and r["actuator"] == act and not r.get("error")
            ]
            collided = sum(bool(r.get("collision")) for r in group)
            idle = sum(float(r.get("engaged_pct") or 0.0) < 1.0 for r in group)
            text = f"{m:.1f}" + (f"\n(n={len(gaps)})" if len(gaps) > 1 else "")
            if collided:
                text += f"\n{collided} coll." if len(group) > 1 else "\ncoll."
            if idle:
                text += f"\n{idle} idle" if len(group) > 1 else "\nidle"
            labels.append(text)
        if not xs:
            continue
        bars = ax.bar(xs, med, width * 0.95, color=_colour(act), label=f"{act} model")
        if any(lo) or any(hi):
            ax.errorbar(xs, med, yerr=[lo, hi], fmt="none", ecolor="black", capsize=3, lw=1)
        for b, text in zip(bars, labels, strict=True):
            ax.annotate(
                text,
                (b.get_x() + b.get_width() / 2, b.get_height()),
                textcoords="offset points",
                xytext=(0, 3),
                ha="center",
                fontsize=7,
            )
    ax.axhline(0.0, color="black", lw=1.0)
    lo_y, hi_y = ax.get_ylim()
    ax.set_ylim(lo_y - 0.15 * (hi_y - lo_y), hi_y + 0.15 * (hi_y - lo_y))
    ax.text(
        0.01,
        0.01,
        "coll.: collision (gap < 0); idle: amdrive never engaged",
        transform=ax.transAxes,
        fontsize=7,
        color="#444444",
    )
    ax.set_xticks(range(len(scenarios)))
    ax.set_xticklabels(scenarios)
    ax.set_ylabel("minimum gap, surface to surface (m)")
    n_seeds = max(
        (
            sum(1 for r in rows if r["scenario"] == s and r["actuator"] == a)
            for s in scenarios
            for a in actuators
        ),
        default=1,
    )
    ax.set_title(
        "Minimum gap to other vehicles"
        + (f" (median of up to {n_seeds} seeds, whiskers min..max)" if n_seeds > 1 else "")
    )
    ax.grid(True, axis="y", alpha=0.3)
    _save(plt, fig, path, legend_axes=[ax], grid=False)
    return path


def write_plots(
    traces: Sequence[RunTrace], rows: Sequence[Mapping[str, Any]], folder: Path
) -> list[Path]:
    """Every figure into ``folder``; return the files written."""
    folder.mkdir(parents=True, exist_ok=True)
    by_scenario: dict[str, list[RunTrace]] = {}
    for tr in traces:
        by_scenario.setdefault(tr.scenario.name, []).append(tr)
    written = []
    for name, group in by_scenario.items():
        written.append(topview(group, folder / f"{name}-topview.png"))
        if group[0].scenario.traffic:
            written.append(gap_plot(group, folder / f"{name}-gap.png"))
        written.append(velocity_plot(group, folder / f"{name}-velocity.png"))
    with_gaps = [r for r in rows if _finite_gap(r)]
    if with_gaps:
        written.append(min_gap_bars(with_gaps, folder / "min-gaps.png"))
    return written
