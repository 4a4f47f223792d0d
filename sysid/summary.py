"""Summary of the step fits: the model the data supports and the pooled tau per direction."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from sysid.fit import StepFit
from sysid.models import MODELS
from sysid.readers import FloatArray


def pooled(values: FloatArray, se: FloatArray) -> dict[str, Any]:
    """Pooled estimate of per-step values: inverse-variance mean, median and spread.

    The standard error of the weighted mean is inflated by the Birge ratio when the steps
    scatter more than their own standard errors say (e.g. tau changing with speed).
    """
    values = np.asarray(values, float)
    se = np.asarray(se, float)
    n = int(values.size)
    if n == 0:
        return {"n": 0}
    good = np.isfinite(se) & (se > 0)
    if good.any():
        # A step with an implausibly small se would take all the weight: floor it at a
        # tenth of the median se.
        se_f = np.maximum(se[good], 0.1 * float(np.median(se[good])))
        w = 1.0 / se_f**2
        mean = float(np.sum(w * values[good]) / np.sum(w))
        se_mean = float(1.0 / np.sqrt(np.sum(w)))
        if good.sum() > 1:
            chi2 = float(np.sum(w * (values[good] - mean) ** 2)) / (good.sum() - 1)
            se_mean *= max(1.0, math.sqrt(chi2))
    else:
        mean, se_mean = float(np.mean(values)), float("nan")
    return {
        "n": n,
        "mean": mean,
        "se": se_mean,
        "median": float(np.median(values)),
        "std": float(np.std(values, ddof=1)) if n > 1 else 0.0,
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


def summarise(fits: Sequence[StepFit]) -> dict[str, Any]:
    """Summary of all step fits: the model the data supports, pooled tau per direction.

    ``model`` is the model with the lowest AICc summed over the steps (the AICc of fitting
    every step with that model); ``tau_s``/``tau_accel_s``/``tau_decel_s``/``dead_time_s``
    are its pooled values: the median over the steps. The inverse-variance mean is in
    ``by_model`` too, but on real data one step with small, non-white residuals takes most
    of its weight (f1tenth run 1), so the headline is the median. ``planner`` holds the
    first-order tau the planner uses (its model has no dead time, so that fit's tau absorbs
    any delay).
    """
    by_model: dict[str, Any] = {}
    for name in MODELS:
        ok = [f for f in fits if f.models[name].success]
        entry: dict[str, Any] = {"n_steps": len(ok)}
        for label, subset in (
            ("all", ok),
            ("accel", [f for f in ok if f.window.direction == "accel"]),
            ("decel", [f for f in ok if f.window.direction == "decel"]),
        ):
            tau = np.array([f.models[name].tau_s for f in subset])
            tau_se = np.array([f.models[name].se["tau_s"] for f in subset])
            entry[f"tau_{label}"] = pooled(tau, tau_se)
        dead = np.array([f.models[name].dead_time_s for f in ok])
        dead_se = np.array([f.models[name].se.get("dead_time_s", 0.0) for f in ok])
        entry["dead_time"] = pooled(dead, dead_se)
        entry["fit_pct"] = pooled(np.array([f.models[name].fit_pct for f in ok]), np.zeros(len(ok)))
        entry["aicc_sum"] = float(sum(f.models[name].aicc for f in ok)) if ok else None
        by_model[name] = entry
    comparable = [f for f in fits if all(f.models[m].success for m in MODELS)]
    model = (
        min(MODELS, key=lambda m: sum(f.models[m].aicc for f in comparable)) if comparable else None
    )
    votes = {m: sum(1 for f in fits if f.chosen == m) for m in MODELS}

    def val(name: str | None, key: str) -> float | None:
        if name is None:
            return None
        got = by_model[name][key].get("median")
        return None if got is None else float(got)

    return {
        "model": model,
        "tau_s": val(model, "tau_all"),
        "tau_accel_s": val(model, "tau_accel"),
        "tau_decel_s": val(model, "tau_decel"),
        "dead_time_s": by_model[model]["dead_time"].get("median") if model else None,
        "n_steps": len(fits),
        "n_accel": sum(1 for f in fits if f.window.direction == "accel"),
        "n_decel": sum(1 for f in fits if f.window.direction == "decel"),
        "model_votes": votes,
        "planner": {
            "model": "first-order",
            "tau_s": val("first_order", "tau_all"),
            "tau_accel_s": val("first_order", "tau_accel"),
            "tau_decel_s": val("first_order", "tau_decel"),
        },
        "by_model": by_model,
    }
