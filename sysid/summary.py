"""Summary of the step fits: the model the data supports and the pooled tau per direction."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from sysid.fit import StepFit
from sysid.models import MODELS
from sysid.readers import FloatArray

IntArray = NDArray[np.intp]


#: a step whose value lies further than this from the median, in its own standard error and
#: the steps' robust spread combined, is flagged an outlier (3 sigma of a normal spread)
OUTLIER_Z = 3.0
#: the scaled median absolute deviation's factor: a normal spread's sigma
_MAD_SIGMA = 1.4826


def median_interval(values: FloatArray, level: float = 0.95) -> tuple[float, float, float]:
    """A distribution-free interval of the median: ``(low, high, coverage)``.

    The order statistics ``x_(k) .. x_(n-k+1)`` cover the median with probability
    ``1 - 2 P(B <= k - 1)``, ``B ~ Binomial(n, 1/2)``, whatever the steps' distribution; the
    narrowest with coverage >= ``level``, or with fewer than 6 steps (where none reaches 95 %)
    the range ``min .. max`` with the coverage it has.
    """
    x = np.sort(np.asarray(values, float))
    n = int(x.size)
    if n == 0:
        return math.nan, math.nan, math.nan
    k = 1
    while k + 1 <= (n + 1) // 2 and 1.0 - 2.0 * stats.binom.cdf(k, n, 0.5) >= level:
        k += 1
    coverage = 1.0 - 2.0 * float(stats.binom.cdf(k - 1, n, 0.5))
    return float(x[k - 1]), float(x[n - k]), coverage


def outliers(values: FloatArray, se: FloatArray) -> tuple[IntArray, FloatArray]:
    """Indices of the values more than :data:`OUTLIER_Z` from the median, and every value's
    distance ``|x - median| / sqrt(se^2 + (1.4826 MAD)^2)`` (its own standard error and the
    steps' robust spread; a non-finite se counts as 0)."""
    x = np.asarray(values, float)
    if x.size < 3:
        return np.zeros(0, dtype=np.intp), np.zeros(x.size)
    med = float(np.median(x))
    spread = _MAD_SIGMA * float(np.median(np.abs(x - med)))
    own = np.where(np.isfinite(se), np.asarray(se, float), 0.0)
    scale = np.sqrt(own**2 + spread**2)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(scale > 0, np.abs(x - med) / scale, 0.0)
    return np.flatnonzero(z > OUTLIER_Z), z


def pooled(values: FloatArray, se: FloatArray) -> dict[str, Any]:
    """Pooled estimate of per-step values, each named for how it was pooled.

    ``median`` with its distribution-free 95 % interval (:func:`median_interval`: the
    headline, robust to a step that does not belong with the others); ``outliers``: the
    positions of the steps :func:`outliers` flags; ``weighted_mean``: the inverse-variance
    mean of the other steps, its standard error inflated by the Birge ratio when they scatter
    more than their own standard errors say (tau changing with speed, say).
    """
    values = np.asarray(values, float)
    se = np.asarray(se, float)
    n = int(values.size)
    if n == 0:
        return {"n": 0}
    flagged, _ = outliers(values, se)
    keep = np.ones(n, dtype=bool)
    keep[flagged] = False
    v, e = values[keep], se[keep]
    good = np.isfinite(e) & (e > 0)
    if good.any():
        # A step with an implausibly small se would take all the weight: floor it at a
        # tenth of the median se.
        se_f = np.maximum(e[good], 0.1 * float(np.median(e[good])))
        w = 1.0 / se_f**2
        mean = float(np.sum(w * v[good]) / np.sum(w))
        se_mean = float(1.0 / np.sqrt(np.sum(w)))
        if good.sum() > 1:
            chi2 = float(np.sum(w * (v[good] - mean) ** 2)) / (good.sum() - 1)
            se_mean *= max(1.0, math.sqrt(chi2))
    else:
        mean, se_mean = float(np.mean(v)), float("nan")
    low, high, coverage = median_interval(values)
    return {
        "n": n,
        "median": float(np.median(values)),
        "median_ci": [low, high],
        "median_ci_coverage": coverage,
        "outliers": [int(k) for k in flagged],
        "weighted_mean": mean,
        "weighted_mean_se": se_mean,
        "std": float(np.std(values, ddof=1)) if n > 1 else 0.0,
        "min": float(np.min(values)),
        "max": float(np.max(values)),
    }


def summarise(fits: Sequence[StepFit]) -> dict[str, Any]:
    """Summary of all step fits: the model the data supports, pooled tau per direction.

    ``model`` is the model with the lowest AICc summed over the steps (the AICc of fitting
    every step with that model); ``tau_s``/``tau_accel_s``/``tau_decel_s``/``dead_time_s``
    are its pooled values: the median over the steps (``pooling``), with its distribution-free
    95 % interval (``tau_ci_s``, ``tau_ci_coverage``: :func:`median_interval`). The
    inverse-variance mean (``weighted_mean``) is in ``by_model`` too, over the steps not
    flagged as outliers: on real data one step with small, non-white residuals would take most
    of its weight (f1tenth run 1). ``planner`` holds the first-order tau the planner uses (its
    model has no dead time, so that fit's tau absorbs any delay), its interval and the steps
    whose tau is an outlier (``outlier_steps``: listed, never silently dropped or dominant).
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

    def interval(name: str | None) -> dict[str, Any]:
        if name is None:
            return {}
        tau = by_model[name]["tau_all"]
        return {
            "pooling": "median",
            "tau_ci_s": tau.get("median_ci"),
            "tau_ci_coverage": tau.get("median_ci_coverage"),
        }

    return {
        "model": model,
        **interval(model),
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
            **interval("first_order"),
            "outlier_steps": _outlier_steps(fits),
            "tau_s": val("first_order", "tau_all"),
            "tau_accel_s": val("first_order", "tau_accel"),
            "tau_decel_s": val("first_order", "tau_decel"),
        },
        "by_model": by_model,
    }


def _outlier_steps(fits: Sequence[StepFit]) -> list[dict[str, Any]]:
    """The steps whose first-order tau :func:`outliers` flags against the others: their index
    in ``fits`` (the table's step), where they are and how far off."""
    ok = [k for k, f in enumerate(fits) if f.models["first_order"].success]
    tau = np.array([fits[k].models["first_order"].tau_s for k in ok])
    se = np.array([fits[k].models["first_order"].se["tau_s"] for k in ok])
    flagged, z = outliers(tau, se)
    return [
        {
            "step": ok[i],
            "source": fits[ok[i]].window.source,
            "t_step_s": fits[ok[i]].window.t_step_s,
            "tau_s": float(tau[i]),
            "tau_se_s": float(se[i]),
            "sigmas_from_median": float(z[i]),
        }
        for i in flagged
    ]
