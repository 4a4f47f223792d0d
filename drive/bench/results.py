"""``docs/results.md`` from the benches' JSON: the measured figures, never typed by hand.

``python -m drive.bench.results [--planner P] [--qp Q] [--scaling S] [--scenarios SUMMARY ...]
--out F`` renders the planner benchmark (``planner.json``), the QP solvers' comparison
(``planner_qp.json``), its scaling sweep (``planner_scaling.json``), the fault campaign
(``faults.json``)
and any number of closed-loop summaries (``summary.json`` of ``amdrive bench scenarios``, each
with the command that made it) as Markdown tables.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from drive.bench.scenario_summary import distribution


def _num(value: Any, fmt: str = "{:.2f}") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return fmt.format(value) if isinstance(value, int | float) else str(value)


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return [
        "| " + " | ".join(head) + " |",
        "|" + "|".join("---" for _ in head) + "|",
        *("| " + " | ".join(r) + " |" for r in rows),
    ]


def planner_section(doc: dict[str, Any], command: str) -> list[str]:
    """The per-solver and per-scene tables of ``amdrive bench planner``."""
    out = ["## Planner benchmark", "", f"`{command}`", ""]
    head = [
        "solver",
        "cold p50 ms",
        "cold p99 ms",
        "warm p50 ms",
        "warm p99 ms",
        "iterations cold / warm",
        "QPs warm",
        "QP solve / build / rest ms (warm)",
        "gap % (own chain)",
        "gap % (same guess)",
        "largest violation, solved plans m",
        "solved",
    ]
    rows = []
    for name, s in doc["solvers"].items():
        w, c = s["warm"], s["cold"]
        rows.append(
            [
                name,
                _num(c["p50_ms"]),
                _num(c["p99_ms"]),
                _num(w["p50_ms"]),
                _num(w["p99_ms"]),
                f"{_num(s['iterations_mean_cold'])} / {_num(s['iterations_mean_warm'])}",
                _num(w.get("qp_solves_mean")),
                " / ".join(
                    _num(w.get(k))
                    for k in ("qp_solve_ms_mean", "qp_build_ms_mean", "python_ms_mean")
                ),
                _num(s["cost_gap_pct"]),
                _num(s.get("cost_gap_same_guess_pct")),
                _num(s["max_violation_ok_m"], "{:.4f}"),
                f"{c['ok'] + w['ok']}/{c['solves'] + w['solves']}",
            ]
        )
    out += _table(head, rows)
    out += ["", "Per scene (warm):", ""]
    head = ["scene", "am p50 ms", "joint p50 ms", "ipopt p50 ms", "am / joint / ipopt solved"]
    head += ["am gap % (same guess)", "joint gap % (same guess)"]
    rows = []
    for p in doc["problems"]:
        rows.append(
            [
                p["name"],
                *(_num(p[s]["warm"]["p50_ms"]) for s in ("am", "joint", "ipopt")),
                " / ".join(f"{p[s]['warm']['ok']}" for s in ("am", "joint", "ipopt"))
                + f" of {p['ticks']}",
                f"{_num(p['am']['warm']['cost_gap_pct'])} "
                f"({_num(p['am']['warm'].get('cost_gap_same_guess_pct'))})",
                f"{_num(p['joint']['warm']['cost_gap_pct'])} "
                f"({_num(p['joint']['warm'].get('cost_gap_same_guess_pct'))})",
            ]
        )
    out += _table(head, rows)
    return [*out, ""]


def qp_section(doc: dict[str, Any], command: str) -> list[str]:
    """DAQP against OSQP on the same QPs."""
    out = ["## The layers' QP solvers", "", f"`{command}`", ""]
    head = ["layer", "QPs", "rows (mean)", "DAQP p50 ms", "OSQP p50 ms", "DAQP / OSQP solved"]
    head.append("largest difference of the solutions")
    rows = [
        [
            layer,
            str(r["qps"]),
            _num(r["rows_mean"], "{:.0f}"),
            _num(r["daqp_ms_p50"], "{:.3f}"),
            _num(r["osqp_ms_p50"], "{:.3f}"),
            f"{r['daqp_solved']} / {r['osqp_solved']}",
            _num(r["max_abs_difference"], "{:.2e}"),
        ]
        for layer, r in doc.items()
    ]
    return [*out, *_table(head, rows), ""]


def scaling_section(doc: dict[str, Any], command: str) -> list[str]:
    """The scaling sweep and its fitted growth."""
    out = ["## How the planner's time grows", "", f"`{command}`", ""]
    head = ["N", "vehicles", "am p50 ms", "am p99 ms", "joint p50 ms", "joint p99 ms"]
    rows = [
        [
            str(r["horizon_steps"]),
            str(r["vehicles"]),
            _num(r["am"]["p50_ms"]),
            _num(r["am"]["p99_ms"]),
            _num(r["joint"]["p50_ms"]),
            _num(r["joint"]["p99_ms"]),
        ]
        for r in doc["rows"]
    ]
    out += _table(head, rows)
    out.append("")
    for name, g in doc["growth"].items():
        v, n = g["vs_vehicles"], g["vs_horizon"]
        out.append(
            f"- {name}: {_num(v['slope_ms'])} ms per vehicle at N = {g['horizon_steps']} "
            f"(log-log exponent {_num(v['loglog_exponent'])}); in N at {g['vehicles']} "
            f"vehicles log-log exponent {_num(n['loglog_exponent'])}"
        )
    return [*out, ""]


#: a closed-loop summary with more runs than this gets its seed statistics, not every row
MAX_RUN_ROWS = 40


def _stat(dist: dict[str, Any], key: str, which: str, fmt: str = "{:.2f}") -> str:
    stats = dist.get(key)
    return _num(stats.get(which), fmt) if isinstance(stats, dict) else "-"


def distribution_section(doc: dict[str, Any]) -> list[str]:
    """Per scenario x actuator x AEB over its seeds: safety, progress and tracking."""
    head = ["scenario", "actuator", "AEB", "runs", "collisions", "off road", "runs AEB braked"]
    head += ["maneuver", "min gap m (min / median)", "progress % (min / median)"]
    head += ["stalled s (max)", "tracking across / along m (max, 0.2 s)", "solve p99 ms (max)"]
    rows = []
    for d in distribution(doc["runs"]):  # from the runs: the statistics of this version
        maneuver = d.get("maneuver") or {}
        rows.append(
            [
                str(d["scenario"]),
                str(d["actuator"]),
                _num(d.get("aeb")),
                str(d["runs"]),
                str(d["collisions"]),
                _num(d.get("off_road"), "{}"),
                _num(d.get("aeb_runs"), "{}"),
                ", ".join(f"{k} {v}" for k, v in maneuver.items()) or "-",
                f"{_stat(d, 'min_gap_m', 'min')} / {_stat(d, 'min_gap_m', 'median')}",
                f"{_stat(d, 'progress_pct', 'min', '{:.0f}')} / "
                f"{_stat(d, 'progress_pct', 'median', '{:.0f}')}",
                _stat(d, "standstill_free_s", "max", "{:.1f}"),
                f"{_stat(d, 'tracking_lateral_max_m_0.2s', 'max')} / "
                f"{_stat(d, 'tracking_along_max_m_0.2s', 'max')}",
                _stat(d, "solve_ms_p99", "max", "{:.0f}"),
            ]
        )
    return _table(head, rows)


def scenarios_section(doc: dict[str, Any], command: str) -> list[str]:
    """One closed-loop summary: its seed statistics, and every run's row if there are few."""
    out = ["## Closed loop", "", f"`{command}`", ""]
    if any(r.get("randomized") for r in doc["runs"]) or len(doc["runs"]) > MAX_RUN_ROWS:
        out += [*distribution_section(doc), ""]
    if len(doc["runs"]) > MAX_RUN_ROWS:
        return out
    head = ["scenario", "actuator", "seed", "AEB", "engaged %", "min gap m", "collision"]
    head += ["edge gap m", "solve p50 ms", "solve p99 ms", "overruns", "AEB brakes"]
    rows = [
        [
            str(r["scenario"]),
            str(r["actuator"]),
            str(r["seed"]),
            _num(r.get("aeb")),
            _num(r.get("engaged_pct"), "{:.0f}"),
            _num(r.get("min_gap_m")),
            _num(r.get("collision")),
            _num(r.get("min_edge_gap_m")),
            _num(r.get("solve_ms_p50"), "{:.1f}"),
            _num(r.get("solve_ms_p99"), "{:.1f}"),
            _num(r.get("planner_overruns"), "{}"),
            _num(r.get("aeb_interventions"), "{}"),
        ]
        for r in doc["runs"]
    ]
    out += _table(head, rows)
    return [*out, ""]


def comparison_section(docs: Sequence[tuple[dict[str, Any], str]]) -> list[str]:
    """The actuator models on paired seeds: per scenario, each model against first-order on
    the same seeds (the runs of every summary given, AEB off or on alike)."""
    out = ["## The actuator models on paired seeds", ""]
    out += [f"`{command}`" for _, command in docs]
    out.append("")
    runs: dict[tuple[str, str, Any], dict[int, dict[str, Any]]] = {}
    for doc, _ in docs:
        for r in doc["runs"]:
            runs.setdefault((r["scenario"], r["actuator"], r.get("aeb")), {})[r["seed"]] = r
    head = ["scenario", "model", "AEB", "paired seeds", "collisions (model / first-order)"]
    head += ["min gap m, median (model / first-order)", "seeds first-order's gap is larger"]
    head += ["overshoot %, median (model / first-order)"]
    rows = []
    for (scenario, actuator, aeb), by_seed in sorted(runs.items(), key=lambda kv: str(kv[0])):
        base = runs.get((scenario, "first-order", aeb))
        if actuator == "first-order" or not base:
            continue
        seeds = sorted(set(by_seed) & set(base))
        if not seeds:
            continue

        def median(key: str, src: dict[int, dict[str, Any]], pick: list[int] = seeds) -> str:
            vals = [
                float(src[k][key])
                for k in pick
                if isinstance(src[k].get(key), int | float) and math.isfinite(src[k][key])
            ]
            return _num(float(sorted(vals)[len(vals) // 2]) if vals else None, "{:.2f}")

        finite = [
            k
            for k in seeds
            if all(
                isinstance(src[k].get("min_gap_m"), int | float)
                and math.isfinite(src[k]["min_gap_m"])
                for src in (by_seed, base)
            )
        ]
        larger = sum(base[k]["min_gap_m"] > by_seed[k]["min_gap_m"] for k in finite)
        rows.append(
            [
                scenario,
                actuator,
                _num(aeb),
                str(len(seeds)),
                f"{sum(bool(by_seed[k]['collision']) for k in seeds)} / "
                f"{sum(bool(base[k]['collision']) for k in seeds)}",
                f"{median('min_gap_m', by_seed)} / {median('min_gap_m', base)}",
                f"{larger} of {len(finite)}" if finite else "-",
                f"{median('overshoot_pct', by_seed)} / {median('overshoot_pct', base)}",
            ]
        )
    return [*out, *_table(head, rows), ""]


def faults_section(doc: dict[str, Any], command: str) -> list[str]:
    """The fault campaign: how many rows came out as expected, and every row that did not."""
    rows = doc["faults"]
    out = ["## Fault campaign", "", f"`{command}`", ""]
    out.append(
        f"{doc['passed']} of {len(rows)} rows as expected, {doc['failed']} not, "
        f"{doc['not_run']} not run, in {_num(doc.get('wall_s'), '{:.0f}')} s."
    )
    bad = [r for r in rows if not r["passed"]]
    if bad:
        out.append("")
        out += _table(
            ["group", "fault", "expected", "seen"],
            [[r["group"], r["fault"], r["expected"], r["seen"]] for r in bad],
        )
    return [*out, ""]


def _load(spec: str) -> tuple[dict[str, Any], str]:
    """``PATH`` or ``PATH=COMMAND`` (the command that produced it, shown above its table)."""
    path, _, command = spec.partition("=")
    return json.loads(Path(path).read_text()), command or f"(from {path})"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m drive.bench.results",
        description="Write docs/results.md from the benches' JSON (each PATH[=COMMAND]).",
    )
    parser.add_argument("--planner", help="planner.json of amdrive bench planner")
    parser.add_argument("--scaling", help="planner_scaling.json of --scaling")
    parser.add_argument("--qp", help="planner_qp.json of --qp-solvers")
    parser.add_argument("--faults", help="faults.json of amdrive bench faults")
    parser.add_argument("--scenarios", action="append", default=[], help="a summary.json")
    parser.add_argument(
        "--compare",
        action="append",
        default=[],
        help="a summary.json whose actuator models are compared on paired seeds (repeatable)",
    )
    parser.add_argument("--machine", default="", help="what the figures were measured on")
    parser.add_argument("--out", type=Path, default=Path("docs/results.md"))
    args = parser.parse_args(argv)
    lines = ["# Measured results", ""]
    lines += [
        "Generated by `python -m drive.bench.results` from the benches' JSON; every table "
        "names the command that produced it.",
        "",
    ]
    if args.machine:
        lines += [f"Machine: {args.machine}", ""]
    try:
        if args.planner:
            lines += planner_section(*_load(args.planner))
        if args.qp:
            lines += qp_section(*_load(args.qp))
        if args.scaling:
            lines += scaling_section(*_load(args.scaling))
        for spec in args.scenarios:
            lines += scenarios_section(*_load(spec))
        if args.compare:
            lines += comparison_section([_load(spec) for spec in args.compare])
        if args.faults:
            lines += faults_section(*_load(args.faults))
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
