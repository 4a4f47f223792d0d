"""The numbers of ``amdrive bench scenarios``: one row per run, the table, the seed statistics.

A row (:func:`run_row`) is the run's ground-truth metrics (:class:`drive.sim.metrics.RunMetrics`)
beside the planner's solve times and the safety gate's counters; ``summary.json`` is
``{"runs": [row, ...], "distribution": [...], ...}``. Non-finite numbers (a metric that is not
defined for a run, e.g. the overshoot of a scenario without a speed step) are written as
``null``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from drive.sim.metrics import RunMetrics

#: the columns of the printed table: (row key, header, format)
TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("scenario", "scenario", "{}"),
    ("actuator", "actuator", "{}"),
    ("seed", "seed", "{}"),
    ("engaged_s", "eng at s", "{:.2f}"),
    ("engaged_pct", "eng %", "{:.0f}"),
    ("min_gap_m", "min gap m", "{:.2f}"),
    ("min_gap_at_end", "gap@end", "{}"),
    ("collision", "coll", "{}"),
    ("min_edge_gap_m", "edge m", "{:.2f}"),
    ("progress_pct", "progress %", "{:.0f}"),
    ("standstill_free_s", "stalled s", "{:.1f}"),
    ("maneuver", "maneuver", "{}"),
    ("overshoot_pct", "overshoot %", "{:.1f}"),
    ("settling_time_s", "settle s", "{:.2f}"),
    ("rms_jerk_mps3", "jerk rms", "{:.2f}"),
    ("rms_theta_ddot_radps2", "θ̈ rms", "{:.3f}"),
    ("solve_ms_p50", "solve p50 ms", "{:.0f}"),
    ("solve_ms_p99", "solve p99 ms", "{:.0f}"),
    ("gate_interventions", "gate", "{}"),
    ("aeb", "AEB", "{}"),
    ("aeb_interventions", "AEB brakes", "{}"),
)

#: the metrics whose distribution over seeds is reported
DISTRIBUTION_KEYS = (
    "min_gap_m",
    "min_edge_gap_m",
    "progress_pct",
    "standstill_free_s",
    "tracking_lateral_max_m_0.2s",
    "tracking_along_max_m_0.2s",
    "tracking_lateral_max_m_0.5s",
    "tracking_along_max_m_0.5s",
    "overshoot_pct",
    "settling_time_s",
    "rms_jerk_mps3",
    "rms_theta_ddot_radps2",
    "solve_ms_p50",
    "solve_ms_p99",
)


def percentile_ms(solve_times_s: Sequence[float], q: float) -> float:
    """The ``q``-th percentile of solve times, in ms (NaN without solves)."""
    if not solve_times_s:
        return math.nan
    return float(np.percentile(np.asarray(solve_times_s) * 1e3, q))


def run_row(
    *,
    scenario: str,
    actuator: str,
    seed: int,
    randomized: bool,
    metrics: RunMetrics,
    solve_times_s: Sequence[float],
    extra: Mapping[str, Any],
) -> dict[str, Any]:
    """One run's row of ``summary.json``."""
    m = metrics.model_dump()
    return {
        "scenario": scenario,
        "actuator": actuator,
        "seed": seed,
        "randomized": randomized,
        "min_gap_m": m.pop("min_gap_m"),
        "collision": m.pop("collision"),
        "overshoot_pct": m.pop("overshoot_pct"),
        "solve_ms_p50": percentile_ms(solve_times_s, 50),
        "solve_ms_p99": percentile_ms(solve_times_s, 99),
        "solve_ms_max": max(solve_times_s) * 1e3 if solve_times_s else math.nan,
        "solves": len(solve_times_s),
        "engaged_pct": 100.0 * float(extra.get("engaged_fraction", math.nan)),
        **m,
        **extra,
        # the smallest gap fell on the last sample: the gap was still closing when the run
        # ended, so the run is too short to tell the minimum (or whether it would collide)
        "min_gap_at_end": _at_end(m.get("min_gap_t_s"), extra.get("duration_s")),
    }


def _at_end(t_s: Any, duration_s: Any, tol_s: float = 0.05) -> bool:
    if not isinstance(t_s, int | float) or not isinstance(duration_s, int | float):
        return False
    return math.isfinite(t_s) and math.isfinite(duration_s) and t_s >= duration_s - tol_s


def _cell(row: Mapping[str, Any], key: str, fmt: str) -> str:
    value = row.get(key)
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-" if not (isinstance(value, float) and math.isinf(value)) else "inf"
    if isinstance(value, bool):
        return "YES" if value else "no"
    return fmt.format(value)


def format_table(rows: Iterable[Mapping[str, Any]]) -> str:
    """The runs as an aligned text table."""
    rows = list(rows)
    header = [h for _, h, _ in TABLE_COLUMNS]
    body = [[_cell(r, k, f) for k, _, f in TABLE_COLUMNS] for r in rows]
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)
    ]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def _finite(values: Iterable[Any]) -> list[float]:
    return [float(v) for v in values if isinstance(v, int | float) and math.isfinite(float(v))]


def distribution(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per scenario x actuator (x AEB on/off) over its seeds: runs, collisions, AEB brakings,
    and min/p5/median/p95/max of each metric of :data:`DISTRIBUTION_KEYS` (over the runs where
    it is defined)."""
    groups: dict[tuple[str, str, Any], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["scenario"], r["actuator"], r.get("aeb")), []).append(r)
    out = []
    for (scenario, actuator, aeb), runs in groups.items():
        entry: dict[str, Any] = {
            "scenario": scenario,
            "actuator": actuator,
            "aeb": aeb,
            "runs": len(runs),
            "failed": sum(bool(r.get("error")) for r in runs),
            "collisions": sum(bool(r["collision"]) for r in runs),
            "aeb_interventions": sum(int(r.get("aeb_interventions") or 0) for r in runs),
            "aeb_runs": sum(bool(r.get("aeb_interventions")) for r in runs),
            "off_road": sum(
                isinstance(r.get("min_edge_gap_m"), int | float) and r["min_edge_gap_m"] < 0.0
                for r in runs
            ),
            "maneuver": {
                str(m): sum(r.get("maneuver") == m for r in runs)
                for m in sorted({str(r.get("maneuver")) for r in runs if r.get("maneuver")})
            },
        }
        for key in DISTRIBUTION_KEYS:
            vals = _finite(r.get(key) for r in runs)
            if not vals:
                entry[key] = None
                continue
            a = np.asarray(vals)
            entry[key] = {
                "n": len(vals),
                "min": float(a.min()),
                "p5": float(np.percentile(a, 5)),
                "median": float(np.median(a)),
                "p95": float(np.percentile(a, 95)),
                "max": float(a.max()),
            }
        out.append(entry)
    return out


def format_distribution(dist: Sequence[Mapping[str, Any]]) -> str:
    """The seed distribution as text: collisions, min gap and overshoot (min / median / max)."""

    def mmm(stats: Mapping[str, float] | None, fmt: str) -> str:
        if not stats:
            return "-"
        return " / ".join(fmt.format(stats[k]) for k in ("min", "median", "max"))

    header = (
        "scenario",
        "actuator",
        "AEB",
        "runs",
        "failed",
        "collisions",
        "AEB brakes",
        "AEB runs",
        "off road",
        "maneuver",
        "min gap m (min/med/max)",
        "progress % (min/med/max)",
        "overshoot % (min/med/max)",
        "solve p99 ms (min/med/max)",
    )
    body = [
        (
            str(d["scenario"]),
            str(d["actuator"]),
            "-" if d.get("aeb") is None else ("on" if d["aeb"] else "off"),
            str(d["runs"]),
            str(d.get("failed", 0)),
            str(d["collisions"]),
            str(d.get("aeb_interventions", "-")),
            str(d.get("aeb_runs", "-")),
            str(d.get("off_road", "-")),
            " ".join(f"{k} {v}" for k, v in (d.get("maneuver") or {}).items()) or "-",
            mmm(d.get("min_gap_m"), "{:.2f}"),
            mmm(d.get("progress_pct"), "{:.0f}"),
            mmm(d.get("overshoot_pct"), "{:.1f}"),
            mmm(d.get("solve_ms_p99"), "{:.0f}"),
        )
        for d in dist
    ]
    widths = [
        max(len(h), *(len(b[i]) for b in body)) if body else len(h) for i, h in enumerate(header)
    ]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)


def json_clean(obj: Any) -> Any:
    """``obj`` with non-finite floats replaced by ``None`` (strict JSON)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): json_clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return json_clean(obj.item())
    return obj
