"""``amdrive-sysid bench``: accuracy, interval coverage, model choice, real data, speed.

Four parts, printed and written to ``DIR/sysid.json``:

1. ``accuracy``: synthetic logs with a known first-order-plus-dead-time truth (tau 0.2-3 s
   log-uniform, dead time 0-0.3 s, 0.05 m/s noise on each wheel, 0.01 km/h quantization,
   +-2 ms timestamp jitter, 2 % dropped frames): median |tau error| (target <= 3 %) and how
   often the 95 % interval covers the truth (target >= 90 %), from the FOPDT fit.
   ``accuracy_noisy`` repeats it with six times the noise and steps down to 0.3 m/s.
2. ``second_order``: second-order truth (zeta 0.4-1.2): how often the AICc choice says so.
3. ``real``: the f1tenth runs of ``shared/data/f1tenth-steps``: tau, dead time and fit % per
   run and their spread.
4. ``speed``: one hour of 100 Hz wheel speeds and 50 Hz commands in a candump ``.log``
   (about 540 000 frames) through the whole ``fit`` (read, segment, fit, render, write);
   target <= 30 s. The machine is shared: timings are indicative.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from sysid.identify import CanSpec, identify, read_inputs
from sysid.report import actuator_toml, fit_json, step_png, tau_v_png, write_outputs
from sysid.synth import SYNTH_DBC, Plant, simulate, write_can_log
from sysid.tables import read_shared_layout


def default_data_dir() -> Path:
    """``$AMDRIVE_SHARED_DATA``, else ``shared/data`` beside the repository."""
    env = os.environ.get("AMDRIVE_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, float)
    if a.size == 0:
        return {"n": 0}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "mean": float(np.mean(a)),
        "std": float(np.std(a, ddof=1)) if a.size > 1 else 0.0,
        "min": float(np.min(a)),
        "max": float(np.max(a)),
    }


def bench_accuracy(
    trials: int, seed: int = 2026, *, noise_mps: float = 0.05, min_step_mps: float = 1.0
) -> dict[str, Any]:
    """First-order-plus-dead-time truth: tau error and 95 % interval coverage per step."""
    rng = np.random.default_rng(seed)
    rel_err: list[float] = []
    covered_tau: list[bool] = []
    covered_dead: list[bool] = []
    chosen: dict[str, int] = {}
    rejected = 0
    t0 = time.perf_counter()
    for trial in range(trials):
        tau = float(np.exp(rng.uniform(np.log(0.2), np.log(3.0))))
        dead = float(rng.uniform(0.0, 0.3))
        levels = [float(rng.uniform(1.0, 10.0))]
        while len(levels) < 5:
            nxt = float(rng.uniform(1.0, 10.0))
            if abs(nxt - levels[-1]) >= min_step_mps:
                levels.append(nxt)
        plant = Plant(tau_s=tau, dead_time_s=dead)
        log = simulate(levels, 8 * tau + 2, plant, seed=trial, noise_mps=noise_mps)
        ident = identify([log.step_log(f"trial {trial}")])
        rejected += len(ident.rejected)
        for f in ident.fits:
            m = f.models["fopdt"]
            rel_err.append(abs(m.tau_s - tau) / tau)
            lo, hi = m.ci95["tau_s"]
            covered_tau.append(lo <= tau <= hi)
            lo, hi = m.ci95["dead_time_s"]
            covered_dead.append(lo <= dead <= hi)
            chosen[str(f.chosen)] = chosen.get(str(f.chosen), 0) + 1
    elapsed = time.perf_counter() - t0
    err = np.asarray(rel_err)
    return {
        "truth": f"fopdt, tau 0.2-3 s log-uniform, dead time 0-0.3 s, noise {noise_mps:g} m/s "
        f"per wheel, steps >= {min_step_mps:g} m/s between 1 and 10 m/s, 0.01 km/h "
        "quantization, +-2 ms jitter, 2 % dropped frames, 4 steps per log",
        "trials": trials,
        "steps": int(err.size),
        "rejected_windows": rejected,
        "median_abs_tau_err_pct": float(100 * np.median(err)),
        "p90_abs_tau_err_pct": float(100 * np.quantile(err, 0.9)),
        "max_abs_tau_err_pct": float(100 * np.max(err)),
        "ci95_tau_coverage_pct": float(100 * np.mean(covered_tau)),
        "ci95_dead_time_coverage_pct": float(100 * np.mean(covered_dead)),
        "chosen": chosen,
        "target_median_err_pct": 3.0,
        "target_coverage_pct": 90.0,
        "elapsed_s": elapsed,
    }


def bench_second_order(trials: int, seed: int = 7) -> dict[str, Any]:
    """Second-order truth: share of steps (and of logs) where AICc chooses second order."""
    rng = np.random.default_rng(seed)
    per_step: list[bool] = []
    per_log: list[bool] = []
    by_zeta: dict[str, list[bool]] = {"0.4-0.7": [], "0.7-1.0": [], "1.0-1.2": []}
    zeta_err: list[float] = []
    for trial in range(trials):
        zeta = float(rng.uniform(0.4, 1.2))
        tau_eq = float(rng.uniform(0.3, 2.0))
        wn = 2 * zeta / tau_eq
        dead = float(rng.uniform(0.0, 0.2))
        levels = [2.0, 7.0, 3.0, 9.0, 4.0]
        log = simulate(
            levels, 10 * tau_eq + 2, Plant(wn_radps=wn, zeta=zeta, dead_time_s=dead), seed=trial
        )
        ident = identify([log.step_log(f"trial {trial}")])
        key = "0.4-0.7" if zeta < 0.7 else "0.7-1.0" if zeta < 1.0 else "1.0-1.2"
        for f in ident.fits:
            ok = f.chosen == "second_order"
            per_step.append(ok)
            by_zeta[key].append(ok)
            zeta_err.append(abs(f.models["second_order"].params["zeta"] - zeta) / zeta)
        per_log.append(ident.summary["model"] == "second_order")
    return {
        "truth": "second order, zeta 0.4-1.2, 2 zeta/wn 0.3-2 s, dead time 0-0.2 s, same "
        "noise/quantization/jitter/drops as accuracy",
        "trials": trials,
        "steps": len(per_step),
        "second_order_chosen_steps_pct": float(100 * np.mean(per_step)),
        "second_order_chosen_logs_pct": float(100 * np.mean(per_log)),
        "by_zeta_pct": {k: float(100 * np.mean(v)) if v else None for k, v in by_zeta.items()},
        "median_abs_zeta_err_pct": float(100 * np.median(zeta_err)),
    }


def bench_real(data_dir: Path) -> dict[str, Any]:
    """The f1tenth runs: per-run tau, dead time, fit % and their spread."""
    folder = data_dir / "f1tenth-steps"
    if not folder.is_dir():
        return {"skipped": f"{folder} not found"}
    runs: list[dict[str, Any]] = []
    for run in sorted(folder.glob("measurement_*"), key=lambda p: int(p.name.split("_")[-1])):
        log = read_shared_layout(run)
        if np.ptp(log.command.value) == 0:
            runs.append({"run": run.name, "usable": False, "reason": "constant command"})
            continue
        ident = identify([log])
        for f in ident.fits:
            fo, fd = f.models["first_order"], f.models["fopdt"]
            ch = f.models[f.chosen or "fopdt"]
            runs.append(
                {
                    "run": run.name,
                    "usable": True,
                    "step": [f.window.command_from, f.window.command_to],
                    "first_order_tau_s": fo.tau_s,
                    "first_order_fit_pct": fo.fit_pct,
                    "fopdt_tau_s": fd.tau_s,
                    "fopdt_dead_time_s": fd.dead_time_s,
                    "fopdt_fit_pct": fd.fit_pct,
                    "chosen": f.chosen,
                    "chosen_tau_s": ch.tau_s,
                    "chosen_dead_time_s": ch.dead_time_s,
                    "chosen_fit_pct": ch.fit_pct,
                }
            )
    usable = [r for r in runs if r["usable"]]
    keys = (
        "first_order_tau_s",
        "first_order_fit_pct",
        "fopdt_tau_s",
        "fopdt_dead_time_s",
        "fopdt_fit_pct",
        "chosen_tau_s",
        "chosen_dead_time_s",
        "chosen_fit_pct",
    )
    return {
        "runs": runs,
        "usable_runs": len(usable),
        "spread": {k: _stats([r[k] for r in usable]) for k in keys},
    }


def bench_speed(hours: float, seed: int = 3) -> dict[str, Any]:
    """A long candump log through the whole fit: wall time per stage."""
    rng = np.random.default_rng(seed)
    hold_s = 20.0
    n_steps = int(hours * 3600 / hold_s)
    levels = [float(rng.uniform(1.0, 10.0))]
    while len(levels) < n_steps + 1:
        nxt = float(rng.uniform(1.0, 10.0))
        if abs(nxt - levels[-1]) >= 1.0:
            levels.append(nxt)
    plant = Plant(tau_of_step=lambda a, b: 0.3 + 0.05 * (a + b), dead_time_s=0.1)
    with tempfile.TemporaryDirectory(prefix="sysid-bench-") as tmp:
        tmp_path = Path(tmp)
        dbc = tmp_path / "bench.dbc"
        dbc.write_text(SYNTH_DBC)
        path = tmp_path / "hour.log"
        t0 = time.perf_counter()
        log = simulate(levels, hold_s, plant, seed=seed, lead_s=hold_s)
        frames = write_can_log(path, log, dbc)
        t_write = time.perf_counter() - t0
        size = path.stat().st_size
        t0 = time.perf_counter()
        logs = read_inputs([path], can_spec=CanSpec(dbc=dbc), progress=False)
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        ident = identify(logs)
        t_fit = time.perf_counter() - t0
        # accuracy through the whole CAN path: FOPDT tau of each step against its truth
        rel_err, covered = [], []
        for f in ident.fits:
            k = int(np.argmin(np.abs(log.step_times_s - f.window.t_step_s)))
            truth = float(log.step_tau_s[k])
            m = f.models["fopdt"]
            rel_err.append(abs(m.tau_s - truth) / truth)
            covered.append(m.ci95["tau_s"][0] <= truth <= m.ci95["tau_s"][1])
        t0 = time.perf_counter()
        files = {f"step_{k:03d}.png": step_png(f) for k, f in enumerate(ident.fits[:20])}
        files["tau_v.png"] = tau_v_png(ident.tau_v, ident.summary)
        files["actuator.toml"] = actuator_toml(ident.summary, ident.tau_v)[0]
        files["fit.json"] = fit_json(
            ident.fits,
            ident.rejected,
            ident.summary,
            ident.tau_v,
            sources=ident.sources,
            warnings=ident.warnings,
        )
        write_outputs(tmp_path / "out", files)
        t_out = time.perf_counter() - t0
    total = t_read + t_fit + t_out
    return {
        "log": f"candump .log, {hours:g} h, wheels 100 Hz + command 50 Hz, steps every "
        f"{hold_s:g} s",
        "frames": frames,
        "log_mb": size / 1e6,
        "steps_fitted": len(ident.fits),
        "windows_rejected": len(ident.rejected),
        "generate_and_write_log_s": t_write,
        "read_decode_s": t_read,
        "segment_fit_s": t_fit,
        "render_write_s": t_out,
        "figures": min(20, len(ident.fits)),
        "fit_total_s": total,
        "target_s": 30.0,
        "tau_v_better_than_constant": ident.tau_v.better_than_constant,
        "median_abs_tau_err_pct": float(100 * np.median(rel_err)),
        "ci95_tau_coverage_pct": float(100 * np.mean(covered)),
    }


def run_bench(out_dir: Path, *, quick: bool = False, data_dir: Path | None = None) -> int:
    """Run every part, print a summary and write ``out_dir/sysid.json``; exit status 0."""
    result: dict[str, Any] = {
        "machine": f"{platform.node()} ({os.cpu_count()} cores, shared: timings indicative)",
        "quick": quick,
    }
    print("sysid bench" + (" (quick)" if quick else ""), flush=True)
    acc = bench_accuracy(8 if quick else 60)
    result["accuracy"] = acc
    print(
        f"accuracy: {acc['steps']} steps, median |tau err| {acc['median_abs_tau_err_pct']:.2f} % "
        f"(target <= 3), p90 {acc['p90_abs_tau_err_pct']:.2f} %, 95 % CI coverage "
        f"{acc['ci95_tau_coverage_pct']:.1f} % (target >= 90), dead-time CI coverage "
        f"{acc['ci95_dead_time_coverage_pct']:.1f} %, chosen {acc['chosen']}",
        flush=True,
    )
    hard = bench_accuracy(4 if quick else 30, seed=99, noise_mps=0.3, min_step_mps=0.3)
    result["accuracy_noisy"] = hard
    print(
        f"accuracy, 6x noise (0.3 m/s per wheel) and small steps (>= 0.3 m/s): "
        f"{hard['steps']} steps, median |tau err| {hard['median_abs_tau_err_pct']:.2f} %, p90 "
        f"{hard['p90_abs_tau_err_pct']:.2f} %, 95 % CI coverage "
        f"{hard['ci95_tau_coverage_pct']:.1f} %, rejected windows {hard['rejected_windows']}",
        flush=True,
    )
    so = bench_second_order(4 if quick else 20)
    result["second_order"] = so
    print(
        f"second order truth: {so['steps']} steps, AICc chose second_order in "
        f"{so['second_order_chosen_steps_pct']:.1f} % of steps, "
        f"{so['second_order_chosen_logs_pct']:.1f} % of logs; by zeta {so['by_zeta_pct']}",
        flush=True,
    )
    real = bench_real(data_dir or default_data_dir())
    result["real"] = real
    if "skipped" in real:
        print(f"real data: skipped ({real['skipped']})")
    else:
        print(f"real data: {real['usable_runs']} runs with a step")
        print(f"  {'run':<16} {'tau1':>6} {'fit1%':>6} {'tau':>6} {'dead':>6} {'fit%':>6} chosen")
        for r in real["runs"]:
            if r["usable"]:
                print(
                    f"  {r['run']:<16} {r['first_order_tau_s']:>6.3f} "
                    f"{r['first_order_fit_pct']:>6.1f} {r['fopdt_tau_s']:>6.3f} "
                    f"{r['fopdt_dead_time_s']:>6.3f} {r['chosen_fit_pct']:>6.1f} {r['chosen']}"
                )
        for key, s in real["spread"].items():
            print(
                f"  {key:<22} median {s['median']:.4g}  std {s['std']:.3g}  "
                f"range {s['min']:.4g}..{s['max']:.4g}"
            )
    speed = bench_speed(0.1 if quick else 1.0)
    result["speed"] = speed
    print(
        f"speed: {speed['frames']} frames ({speed['log_mb']:.1f} MB), {speed['steps_fitted']} "
        f"steps: read {speed['read_decode_s']:.1f} s + fit {speed['segment_fit_s']:.1f} s + "
        f"outputs {speed['render_write_s']:.1f} s = {speed['fit_total_s']:.1f} s (target <= 30); "
        f"through CAN: median |tau err| {speed['median_abs_tau_err_pct']:.2f} %, CI coverage "
        f"{speed['ci95_tau_coverage_pct']:.1f} %",
        flush=True,
    )
    write_outputs(out_dir, {"sysid.json": (json.dumps(result, indent=2) + "\n").encode()})
    print(f"wrote {out_dir / 'sysid.json'}")
    return 0
