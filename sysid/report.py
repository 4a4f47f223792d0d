"""Outputs of an identification: ``fit.json``, ``actuator.toml`` and PNG figures.

Everything is rendered in memory first and then written file by file through a temporary file
in the output folder and an atomic rename (:func:`sysid.files.write_atomic`), so a failure
never leaves a half-written file (and a failure before writing leaves the folder untouched).
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from sysid.errors import OutputError
from sysid.files import write_atomic
from sysid.fit import StepFit
from sysid.models import MODELS
from sysid.steps import StepWindow
from sysid.tau_v import TauVFit

ActuatorChoice = Literal["auto", "first-order", "tau-v"]
PLOT_POINTS = 600
_COLOURS = {"first_order": "tab:blue", "fopdt": "tab:orange", "second_order": "tab:green"}


def _clean(obj: Any) -> Any:
    """JSON-safe copy: NaN/inf become null, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def fit_json(
    fits: Sequence[StepFit],
    rejected: Sequence[StepWindow],
    summary: Mapping[str, Any],
    tau_v: TauVFit,
    *,
    sources: Sequence[str],
    warnings: Sequence[str],
) -> bytes:
    """The ``fit.json`` document: every step, the rejected windows, the summary and tau(v)."""
    doc = {
        "tool": "amdrive-sysid fit",
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "sources": list(sources),
        "steps": [f.to_dict() for f in fits],
        "rejected": [
            {
                "index": w.index,
                "source": w.source,
                "t_start_s": w.t_step_s,
                "command_from": w.command_from,
                "command_to": w.command_to,
                "direction": w.direction,
                "reason": w.reason,
            }
            for w in rejected
        ],
        "summary": dict(summary),
        "tau_v": tau_v.to_dict(),
        "warnings": list(warnings),
    }
    return (json.dumps(_clean(doc), indent=2, allow_nan=False) + "\n").encode()


def _toml_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


#: inputs named in the header of actuator.toml (fit.json lists every step's)
_HEADER_SOURCES = 20


def actuator_toml(
    summary: Mapping[str, Any],
    tau_v: TauVFit,
    choice: ActuatorChoice = "auto",
    *,
    sources: Sequence[str] = (),
) -> tuple[bytes, str]:
    """The planner's ``[planner.actuator]`` section and the model written; ``sources`` are the
    inputs whose steps were fitted, named in its header.

    ``auto`` writes ``tau-v`` only when the cross-validated RBF curve predicts held-out steps
    at least 10 % better than a constant tau, else ``first-order``.

    Raises
    ------
    OutputError
        ``tau-v`` was asked for but no curve could be fitted, or there is no tau at all.
    """
    planner = summary.get("planner", {})
    tau_s = planner.get("tau_s")
    if tau_s is None or not math.isfinite(tau_s) or tau_s <= 0:
        raise OutputError("no first-order tau to write into actuator.toml")
    model = choice
    if choice == "auto":
        model = "tau-v" if tau_v.better_than_constant else "first-order"
    if model == "tau-v" and not tau_v.usable:
        raise OutputError(f"--actuator-model tau-v: {tau_v.reason}")
    lines = [
        "# Written by amdrive-sysid fit at "
        + datetime.now(UTC).isoformat(timespec="seconds")
        + f" from {summary.get('n_steps', 0)} step(s)",
        *(f"#   {s}" for s in sources[:_HEADER_SOURCES]),
        *(
            [f"#   ... and {len(sources) - _HEADER_SOURCES} more (fit.json: steps)"]
            if len(sources) > _HEADER_SOURCES
            else []
        ),
        f"# The data supports the {summary.get('model')} model "
        f"(tau {summary.get('tau_s') or float('nan'):.4g} s, dead time "
        f"{summary.get('dead_time_s') or 0.0:.3g} s); the planner's first-order model has no "
        "dead time, so tau_s is the first-order fit, whose tau absorbs the delay.",
        *_interval_comment(planner),
        "[planner.actuator]",
        f'model = "{model}"',
        f"tau_s = {tau_s:.6g}",
    ]
    if model == "tau-v":
        lines += [
            "# tau(v) = tau_offset_s + sum(tau_weights_s[i] * exp(-((v - "
            "speed_centres_mps[i]) / rbf_width_mps)^2))",
            f"speed_centres_mps = {_toml_list(tau_v.speed_centres_mps.tolist())}",
            f"tau_weights_s = {_toml_list(tau_v.tau_weights_s.tolist())}",
            f"rbf_width_mps = {tau_v.rbf_width_mps:.6g}",
            f"tau_offset_s = {tau_v.tau_offset_s:.6g}",
        ]
    return ("\n".join(lines) + "\n").encode(), model


def _interval_comment(planner: Mapping[str, Any]) -> list[str]:
    """The header's line on how tau_s was pooled and how well it is known."""
    ci, coverage = planner.get("tau_ci_s"), planner.get("tau_ci_coverage")
    if not ci or coverage is None or not all(math.isfinite(v) for v in (*ci, coverage)):
        return []
    flagged = planner.get("outlier_steps", [])
    outliers = (
        f"; outlier steps (kept): {', '.join(str(o['step']) for o in flagged)}" if flagged else ""
    )
    return [
        f"# tau_s is the {planner.get('pooling', 'median')} of the steps' first-order tau, "
        f"{ci[0]:.4g} .. {ci[1]:.4g} s with {100 * coverage:.1f} % coverage{outliers}"
    ]


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return buf.getvalue()


#: each model's legend: what its tau is (``amdrive-sysid fit --help``)
_MEANING = {
    "first_order": "first-order (tau: 63 % rise, delay included)",
    "fopdt": "FOPDT (tau after the dead time)",
    "second_order": "second-order (tau = 2 zeta/wn)",
}


def step_png(fit: StepFit) -> bytes:
    """One step: samples, command and every model (top), residuals (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = fit.window
    # At most PLOT_POINTS samples are drawn (evenly picked); the fit used every sample.
    pick = np.unique(np.linspace(0, fit.t_rel.size - 1, PLOT_POINTS).astype(int))
    t = fit.t_rel[pick]
    y = fit.y[pick]
    fig, (ax, axr) = plt.subplots(
        2, 1, figsize=(7, 5), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    ax.plot(t, y, ".", ms=2, color="0.4", label="measured")
    ax.step(
        [t[0], 0.0, t[-1]],
        [w.command_from, w.command_to, w.command_to],
        "k--",
        where="post",
        lw=1,
        label="command",
    )
    dense = np.linspace(float(t[0]), float(t[-1]), 400)
    for name in MODELS:
        m = fit.models[name]
        if not m.success:
            continue
        mark = " (chosen)" if name == fit.chosen else ""
        ax.plot(
            dense,
            m.predict(dense, w.step),
            color=_COLOURS[name],
            lw=1.5,
            label=f"{_MEANING[name]}: tau {m.tau_s:.3f} s"
            + (f", dead {m.dead_time_s:.3f} s" if name != "first_order" else "")
            + f", K {m.gain:.3f}, fit {m.fit_pct:.1f} %{mark}",
        )
        axr.plot(t, y - m.predict(t, w.step), ".", ms=1.5, color=_COLOURS[name])
    axr.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("speed [m/s]")
    axr.set_ylabel("residual [m/s]")
    axr.set_xlabel("time since step [s]")
    ax.set_title(
        f"step {w.index} of {Path(w.source).name} at {w.t_step_s:.2f} s: "
        f"{w.command_from:.3g} -> {w.command_to:.3g} m/s ({w.direction})",
        fontsize=9,
    )
    ax.legend(fontsize=7, loc="lower right" if w.step > 0 else "upper right")
    # fixed margins: tight_layout's text measuring costs more than drawing the figure
    fig.subplots_adjust(left=0.13, right=0.98, top=0.94, bottom=0.1, hspace=0.08)
    return _png(fig)


def tau_v_png(tau_v: TauVFit, summary: Mapping[str, Any]) -> bytes:
    """tau against speed: per-step samples with 95 % bars and the cross-validated curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    if tau_v.speed_mps.size:
        ax.errorbar(
            tau_v.speed_mps,
            tau_v.tau_s,
            yerr=1.96 * tau_v.tau_se_s,
            fmt="o",
            ms=3,
            color="tab:blue",
            label="steps (first-order tau, 95 %)",
        )
    if tau_v.usable:
        grid = np.linspace(float(tau_v.speed_mps.min()), float(tau_v.speed_mps.max()), 200)
        ax.plot(
            grid,
            tau_v(grid),
            color="tab:red",
            label=f"RBF, CV rmse {tau_v.cv_rmse_s:.3g} s "
            f"(constant {tau_v.cv_rmse_constant_s:.3g} s)",
        )
    tau = summary.get("planner", {}).get("tau_s")
    if tau is not None:
        ax.axhline(tau, color="0.5", ls="--", lw=1, label=f"pooled tau {tau:.3g} s")
    ax.set_xlabel("speed [m/s]")
    ax.set_ylabel("tau [s]")
    ax.set_title(tau_v.reason or "tau against speed", fontsize=8)
    ax.legend(fontsize=7)
    fig.subplots_adjust(left=0.12, right=0.97, top=0.92, bottom=0.12)
    return _png(fig)


def write_outputs(out_dir: Path, files: Mapping[str, bytes]) -> None:
    """Write ``files`` (name -> content) into ``out_dir``, each atomically.

    Raises
    ------
    OutputError
        The folder cannot be created or a file cannot be written; no partial file is left.
    """
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{out_dir}: cannot create output folder: {e.strerror or e}") from e
    for name, content in files.items():
        write_atomic(out_dir / name, content)
