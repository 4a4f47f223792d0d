"""The three step-response models, their unit steps and analytic Jacobians.

``t`` is the time since the command step, ``du`` the command change; parameters are in the order
of :data:`PARAMS`. See :mod:`sysid.fit` for how they are fitted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sysid.readers import FloatArray

MODELS = ("first_order", "fopdt", "second_order")
PARAMS: dict[str, tuple[str, ...]] = {
    "first_order": ("y0", "gain", "tau_s"),
    "fopdt": ("y0", "gain", "tau_s", "dead_time_s"),
    "second_order": ("y0", "gain", "wn_radps", "zeta", "dead_time_s"),
}


def unit_step_first_order(t: FloatArray, tau_s: float) -> FloatArray:
    """Unit step response of 1 / (tau s + 1); zero for ``t < 0``."""
    tp = np.maximum(t, 0.0)
    return -np.expm1(-tp / tau_s)


def _second_order_terms(x: FloatArray, zeta: float) -> tuple[FloatArray, FloatArray]:
    """``exp(-zeta x) cosh(r x)`` and ``exp(-zeta x) sinh(r x) / r``, r = sqrt(zeta^2 - 1).

    For zeta < 1 these are the cos/sin of the damped oscillation, for zeta > 1 sums of two
    decaying exponentials (kept non-positive so nothing overflows), at zeta = 1 the limit.
    Real arithmetic in each branch: complex exponentials cost twice as much.
    """
    d = zeta * zeta - 1.0
    if abs(d) < 1e-10:
        decay = np.exp(-zeta * x)
        return decay, decay * x
    if d < 0:
        wd = math.sqrt(-d)
        decay = np.exp(-zeta * x)
        return decay * np.cos(wd * x), decay * np.sin(wd * x) / wd
    r = math.sqrt(d)
    e1 = np.exp(x * (-zeta + r))
    e2 = np.exp(x * (-zeta - r))
    return 0.5 * (e1 + e2), (e1 - e2) / (2.0 * r)


def unit_step_second_order(t: FloatArray, wn_radps: float, zeta: float) -> FloatArray:
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2), any zeta > 0; 0 for t < 0."""
    cosh_t, sinh_t = _second_order_terms(wn_radps * np.maximum(t, 0.0), zeta)
    return 1.0 - cosh_t - zeta * sinh_t


def model_response(
    name: str, p: Sequence[float] | FloatArray, t: FloatArray, du: float
) -> FloatArray:
    """Response of model ``name`` with parameters ``p`` (order of :data:`PARAMS`)."""
    if name == "first_order":
        y0, k, tau = p
        return y0 + k * du * unit_step_first_order(t, tau)
    if name == "fopdt":
        y0, k, tau, theta = p
        return y0 + k * du * unit_step_first_order(t - theta, tau)
    if name == "second_order":
        y0, k, wn, zeta, theta = p
        return y0 + k * du * unit_step_second_order(t - theta, wn, zeta)
    raise KeyError(name)


def model_jacobian(
    name: str, p: Sequence[float] | FloatArray, t: FloatArray, du: float
) -> FloatArray:
    """Jacobian of :func:`model_response` with respect to ``p`` (analytic)."""
    jac = np.empty((t.size, len(p)))
    jac[:, 0] = 1.0
    if name in ("first_order", "fopdt"):
        k, tau = p[1], p[2]
        tt = np.maximum(t - (p[3] if name == "fopdt" else 0.0), 0.0)
        decay = np.exp(-tt / tau)
        jac[:, 1] = du * (1.0 - decay)
        jac[:, 2] = -k * du * decay * tt / tau**2
        if name == "fopdt":
            jac[:, 3] = np.where(t > p[3], -k * du * decay / tau, 0.0)
        return jac
    if name == "second_order":
        k, wn, zeta, theta = p[1:]
        tt = np.maximum(t - theta, 0.0)
        x = wn * tt
        cosh_t, sinh_t = _second_order_terms(x, zeta)
        # s(t) = g(wn t): ds/dwn = t g'(wn t), ds/dtheta = -wn g'(wn t), g'(x) = sinh_t
        jac[:, 1] = du * (1.0 - cosh_t - zeta * sinh_t)
        jac[:, 2] = k * du * tt * sinh_t
        # dg/dzeta = (S - x C) / (zeta^2 - 1); at zeta -> 1 its series -x^3/3 - d x^5/30
        d = zeta * zeta - 1.0
        if abs(d) < 1e-4:
            dg_dzeta = np.exp(-zeta * x) * (-(x**3) / 3.0 - d * x**5 / 30.0)
        else:
            dg_dzeta = (sinh_t - x * cosh_t) / d
        jac[:, 3] = k * du * dg_dzeta
        jac[:, 4] = np.where(t > theta, -k * du * wn * sinh_t, 0.0)
        return jac
    raise KeyError(name)
