"""Per-step model fits with scipy's least squares, their uncertainty and quality gate.

Each usable step window is fitted on its raw samples, with ``t`` the time since the command
step, ``du`` the command change and ``y0`` the response level before it:

``first_order``   y = y0 + K du (1 - exp(-t / tau))                       (y0, K, tau)
``fopdt``         the same delayed by the dead time theta                  (y0, K, tau, theta)
``second_order``  y = y0 + K du s2(t - theta; wn, zeta), s2 the unit step
                  of wn^2 / (s^2 + 2 zeta wn s + wn^2), any damping        (y0, K, wn, zeta, theta)

For the second-order model ``tau_s`` is its mean time constant 2 zeta / wn (the sum of the two
time constants when overdamped), the tau of the first-order model with the same first moment.

Uncertainty: the covariance s^2 (J^T J)^-1 from the Jacobian at the optimum, s^2 = RSS/(n - p),
and 95 % intervals from the t-distribution with n - p degrees of freedom. Fit quality: the NRMSE
fit of MATLAB's ``procest``/``compare``, 100 (1 - ||y - yhat|| / ||y - mean(y)||). The model the
data supports is the one with the lowest AICc (AIC = n ln(RSS/n) + 2k).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize, stats

from sysid.models import PARAMS, model_jacobian, model_response
from sysid.readers import FloatArray
from sysid.steps import StepWindow


@dataclass(frozen=True)
class FitConfig:
    """Bounds of the fits and the quality a step's fit needs to count.

    Attributes
    ----------
    max_dead_time_s
        Longest dead time considered.
    min_fit_pct
        A step whose best model fits worse than this (NRMSE fit %) is left out: the vehicle
        did not follow the command (an override, a brake, a limit) or the log is broken.
        Kept low because a small step in noisy wheel speeds fits at 20-50 % and still
        determines tau well; ``max_tau_rel_se`` judges that.
    gain_range
        A step whose first-order gain is outside this range did not respond to the command.
    max_tau_rel_se
        A step whose first-order tau has a larger relative standard error is left out.
    """

    max_dead_time_s: float = 1.0
    min_fit_pct: float = 10.0
    gain_range: tuple[float, float] = (0.2, 5.0)
    max_tau_rel_se: float = 0.25


def quality_problem(fit: StepFit, config: FitConfig) -> str | None:
    """Why a step fit should not count, or ``None`` when it is fine."""
    if fit.chosen is None:
        return "no model converged"
    gain = fit.models["first_order"].gain
    lo, hi = config.gain_range
    if not lo <= gain <= hi:
        return f"no proper response (gain {gain:.3g} outside {lo:g}..{hi:g})"
    best = fit.models[fit.chosen]
    if not best.fit_pct >= config.min_fit_pct:
        return f"poor fit ({best.fit_pct:.0f} % < {config.min_fit_pct:.0f} % NRMSE fit)"
    fo = fit.models["first_order"]
    if not fo.se["tau_s"] <= config.max_tau_rel_se * fo.tau_s:
        return (
            f"tau not determined (first-order tau {fo.tau_s:.3g} s +- {fo.se['tau_s']:.2g} s, "
            f"more than {100 * config.max_tau_rel_se:.0f} %)"
        )
    span = float(fit.window.t_end_s - fit.window.t_step_s)
    if fit.models["first_order"].tau_s > span:
        return (
            f"window shorter than tau ({span:.3g} s < {fit.models['first_order'].tau_s:.3g} s): "
            "hold the steps longer"
        )
    return None


@dataclass(frozen=True)
class ModelFit:
    """One model fitted to one step: parameters, their uncertainty and the fit quality."""

    model: str
    params: dict[str, float]
    se: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    tau_s: float
    dead_time_s: float
    gain: float
    fit_pct: float
    rss: float
    n: int
    aic: float
    aicc: float
    at_bound: tuple[str, ...]
    success: bool
    message: str
    nfev: int

    def predict(self, t: FloatArray, du: float) -> FloatArray:
        """Model response at ``t`` (seconds since the step) for a command change ``du``."""
        return model_response(self.model, [self.params[k] for k in PARAMS[self.model]], t, du)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form used in ``fit.json``."""
        return {
            "tau_s": self.tau_s,
            "dead_time_s": self.dead_time_s,
            "gain": self.gain,
            "ci95": {k: list(v) for k, v in self.ci95.items()},
            "se": self.se,
            "params": self.params,
            "fit_pct": self.fit_pct,
            "aic": self.aic,
            "aicc": self.aicc,
            "rss": self.rss,
            "n": self.n,
            "at_bound": list(self.at_bound),
            "success": self.success,
            "message": self.message,
        }


@dataclass(frozen=True)
class StepFit:
    """The fits of one step window and the model its data supports (lowest AICc).

    ``t_rel`` (seconds since the step) and ``y`` are the samples fitted: the settle window
    before the step and the step's window.
    """

    window: StepWindow
    models: dict[str, ModelFit]
    chosen: str | None
    t_rel: FloatArray = field(repr=False)
    y: FloatArray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """The JSON form of one entry of ``fit.json``'s ``steps``."""
        w = self.window
        return {
            "index": w.index,
            "source": w.source,
            "t_start_s": w.t_step_s,
            "t_end_s": w.t_end_s,
            "command_from": w.command_from,
            "command_to": w.command_to,
            "direction": w.direction,
            "speed_mps": w.speed_mps,
            "n_samples": int(self.y.size),
            "models": {k: m.to_dict() for k, m in self.models.items()},
            "chosen": self.chosen,
        }


def _initial_guess(t: FloatArray, y: FloatArray, y0: float, du: float) -> tuple[float, ...]:
    """Gain, tau and dead time from the 10 % and 63 % crossings of the smoothed response."""
    n_end = max(3, y.size // 10)
    y_end = float(np.mean(y[-n_end:]))
    gain = (y_end - y0) / du
    if not np.isfinite(gain) or abs(gain) < 0.05:
        gain = 1.0
    k = min(5, y.size)
    smooth = np.convolve(y, np.ones(k) / k, mode="same")
    z = (smooth - y0) / (gain * du)
    span = float(t[-1] - t[0]) if t.size > 1 else 1.0
    dt = span / max(t.size - 1, 1)

    def crossing(level: float) -> float:
        idx = np.flatnonzero(z >= level)
        return float(t[idx[0]]) if idx.size else span / 2

    t10, t63 = crossing(0.1), crossing(0.632)
    tau = max((t63 - t10) / 0.895, dt)
    theta = max(t63 - tau, 0.0)
    return gain, max(t63, dt), tau, theta


def _fit_one(
    name: str,
    t: FloatArray,
    y: FloatArray,
    du: float,
    *,
    starts: list[list[float]],
    lower: list[float],
    upper: list[float],
) -> tuple[Any, list[float]]:
    """Best least-squares solution over the start points (clipped into the bounds)."""

    def residuals(p: FloatArray) -> FloatArray:
        return model_response(name, p, t, du) - y

    def jacobian(p: FloatArray) -> FloatArray:
        return model_jacobian(name, p, t, du)

    best = None
    lo, hi = np.asarray(lower), np.asarray(upper)
    for x0 in starts:
        margin = np.where(np.isfinite(hi - lo), 1e-9 * (hi - lo), 0.0)
        x0c = np.clip(np.asarray(x0, float), lo + margin, hi - margin)
        res = optimize.least_squares(
            residuals,
            x0c,
            jac=jacobian,
            bounds=(lo, hi),
            x_scale="jac",
            method="trf",
            # stop at 1e-7 relative change of the cost and the step: the parameters are then
            # well inside a tenth of their standard error, and the AICc is exact to < 0.01
            ftol=1e-7,
            xtol=1e-7,
            gtol=1e-7,
            max_nfev=400,
        )
        if best is None or res.cost < best.cost:
            best = res
    if best is None:
        raise ValueError("no start point")
    return best, [float(v) for v in best.x]


def _summarise_fit(
    name: str, res: Any, y: FloatArray, *, lower: list[float], upper: list[float]
) -> ModelFit:
    names = PARAMS[name]
    n, k = y.size, len(names)
    dof = max(n - k, 1)
    r = res.fun
    rss = float(r @ r)
    jac = np.asarray(res.jac, float)
    s2 = rss / dof
    cov = s2 * np.linalg.pinv(jac.T @ jac)
    se_arr = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    tq = float(stats.t.ppf(0.975, dof))
    p = {nm: float(v) for nm, v in zip(names, res.x, strict=True)}
    se = {nm: float(v) for nm, v in zip(names, se_arr, strict=True)}
    if name == "second_order":
        # tau = 2 zeta / wn by the delta method on the (wn, zeta) block of the covariance.
        wn, zeta = p["wn_radps"], p["zeta"]
        grad = np.zeros(k)
        grad[2], grad[3] = -2 * zeta / wn**2, 2 / wn
        p["tau_s"] = 2 * zeta / wn
        se["tau_s"] = math.sqrt(max(float(grad @ cov @ grad), 0.0))
    ci = {nm: (p[nm] - tq * se[nm], p[nm] + tq * se[nm]) for nm in p}
    denom = float(np.linalg.norm(y - np.mean(y)))
    fit_pct = 100.0 * (1.0 - math.sqrt(rss) / denom) if denom > 0 else float("nan")
    aic = n * math.log(max(rss, 1e-300) / n) + 2 * k
    aicc = aic + (2 * k * (k + 1) / (n - k - 1) if n - k - 1 > 0 else math.inf)
    at_bound = tuple(
        nm
        for nm, v, lo, hi in zip(names, res.x, lower, upper, strict=True)
        if (math.isfinite(lo) and abs(v - lo) <= 1e-6 * max(1.0, abs(lo)))
        or (math.isfinite(hi) and abs(v - hi) <= 1e-6 * max(1.0, abs(hi)))
    )
    return ModelFit(
        model=name,
        params=p,
        se=se,
        ci95=ci,
        tau_s=p["tau_s"],
        dead_time_s=p.get("dead_time_s", 0.0),
        gain=p["gain"],
        fit_pct=fit_pct,
        rss=rss,
        n=n,
        aic=aic,
        aicc=aicc,
        at_bound=at_bound,
        success=bool(res.success) and bool(np.all(np.isfinite(res.x))),
        message=str(res.message),
        nfev=int(res.nfev),
    )


def fit_step(window: StepWindow, config: FitConfig = FitConfig()) -> StepFit:
    """Fit the three models to one usable step window.

    Parameters
    ----------
    window
        A usable window from :func:`sysid.steps.find_steps`.
    config
        Bounds of the fits.

    Returns
    -------
    StepFit
        Every model's fit and the model with the lowest AICc among the successful ones.
    """
    # The samples of the settle window before the step are fitted too: they pin the level
    # y0, so no model can buy a better fit with a start level the vehicle never had.
    t_after = window.t_s - window.t_step_s
    t_before = window.t_before_s - window.t_step_s
    t = np.concatenate((t_before, t_after))
    y = np.concatenate((window.y_before, window.y))
    du = window.step
    y0 = float(np.mean(window.y_before[-5:])) if window.y_before.size else float(window.y[0])
    gain0, tau_fo0, tau0, theta0 = _initial_guess(t_after, window.y, y0, du)
    span = float(t_after[-1]) if t_after.size else 1.0
    max_theta = max(min(config.max_dead_time_s, 0.5 * span), 1e-6)
    theta0 = min(theta0, 0.9 * max_theta)
    tau_hi = 100.0 * max(span, 1e-3)
    inf = np.inf
    fits: dict[str, ModelFit] = {}

    lower = [-inf, -inf, 1e-4]
    upper = [inf, inf, tau_hi]
    res, _ = _fit_one(
        "first_order", t, y, du, starts=[[y0, gain0, tau_fo0]], lower=lower, upper=upper
    )
    fits["first_order"] = _summarise_fit("first_order", res, y, lower=lower, upper=upper)

    lower = [-inf, -inf, 1e-4, 0.0]
    upper = [inf, inf, tau_hi, max_theta]
    starts = [[y0, gain0, tau0, theta0], [y0, gain0, tau_fo0, 0.0]]
    res, xf = _fit_one("fopdt", t, y, du, starts=starts, lower=lower, upper=upper)
    fits["fopdt"] = _summarise_fit("fopdt", res, y, lower=lower, upper=upper)

    tau_f, theta_f = max(xf[2], 1e-3), xf[3]
    lower = [-inf, -inf, 1e-3, 0.05, 0.0]
    upper = [inf, inf, 1e4, 20.0, max_theta]
    starts = [
        [xf[0], xf[1], 2 * zeta / tau_f, zeta, th]
        # one start in the underdamped basin, one overdamped near the FOPDT solution
        for zeta, th in ((0.7, theta_f), (2.0, 0.5 * theta_f))
    ]
    res, _ = _fit_one("second_order", t, y, du, starts=starts, lower=lower, upper=upper)
    fits["second_order"] = _summarise_fit("second_order", res, y, lower=lower, upper=upper)

    ok = {k: m for k, m in fits.items() if m.success and np.isfinite(m.aicc)}
    chosen = min(ok, key=lambda k: ok[k].aicc) if ok else None
    return StepFit(window, fits, chosen, t, y)


def fit_steps(
    windows: Sequence[StepWindow],
    config: FitConfig = FitConfig(),
    progress: Callable[[int], None] | None = None,
) -> list[StepFit]:
    """Fit every usable window; ``progress`` is called with the count done."""
    out = []
    for i, w in enumerate(x for x in windows if x.usable):
        out.append(fit_step(w, config))
        if progress is not None:
            progress(i + 1)
    return out
