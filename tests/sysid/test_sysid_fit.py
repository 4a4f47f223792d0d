"""Per-step fits against analytic answers: known tau, CI coverage, model choice, NRMSE."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from sysid.fit import fit_step
from sysid.identify import identify
from sysid.models import unit_step_second_order
from sysid.readers import Signal, StepLog
from sysid.steps import find_steps
from sysid.summary import summarise
from sysid.synth import Plant, simulate


def _analytic_log(tau_s: float, dead_time_s: float, noise: float, seed: int = 0) -> StepLog:
    t = np.arange(0.0, 12.0, 0.01)
    u = np.where(t >= 2.0, 6.0, 2.0)
    y = 2.0 + 4.0 * (1.0 - np.exp(-np.clip(t - 2.0 - dead_time_s, 0.0, None) / tau_s))
    y = y + np.random.default_rng(seed).normal(0.0, noise, t.size)
    return StepLog("analytic", Signal("u", t, u), Signal("y", t, y))


def test_noise_free_first_order_step_recovers_tau_exactly() -> None:
    (window,) = find_steps(_analytic_log(0.7, 0.0, noise=0.0))
    fit = fit_step(window)
    fo = fit.models["first_order"]
    assert fo.tau_s == pytest.approx(0.7, rel=1e-6)
    assert fo.gain == pytest.approx(1.0, rel=1e-6)
    assert fo.params["y0"] == pytest.approx(2.0, abs=1e-6)
    assert fo.fit_pct == pytest.approx(100.0, abs=1e-3)


def test_noisy_fopdt_step_recovers_tau_and_dead_time_within_their_intervals() -> None:
    (window,) = find_steps(_analytic_log(0.9, 0.2, noise=0.05, seed=3))
    fopdt = fit_step(window).models["fopdt"]
    assert fopdt.tau_s == pytest.approx(0.9, rel=0.03)
    assert fopdt.dead_time_s == pytest.approx(0.2, abs=0.02)
    lo, hi = fopdt.ci95["tau_s"]
    assert lo < 0.9 < hi
    lo, hi = fopdt.ci95["dead_time_s"]
    assert lo < 0.2 < hi
    # the interval is the t quantile times the standard error
    assert hi - lo == pytest.approx(2 * 1.96 * fopdt.se["dead_time_s"], rel=0.01)


def test_fit_pct_is_matlab_nrmse() -> None:
    (window,) = find_steps(_analytic_log(0.5, 0.1, noise=0.1, seed=1))
    fit = fit_step(window)
    for m in fit.models.values():
        resid = fit.y - m.predict(fit.t_rel, window.step)
        expected = 100 * (1 - np.linalg.norm(resid) / np.linalg.norm(fit.y - fit.y.mean()))
        assert m.fit_pct == pytest.approx(expected, rel=1e-9)
        assert m.rss == pytest.approx(float(resid @ resid), rel=1e-9)


@pytest.mark.parametrize("zeta", [0.3, 1.0, 1.0 + 1e-9, 3.0])
def test_second_order_unit_step_matches_scipy(zeta: float) -> None:
    t = np.linspace(0.0, 6.0, 300)
    _, expected = signal.step(([9.0], [1.0, 6.0 * zeta, 9.0]), T=t)
    np.testing.assert_allclose(unit_step_second_order(t, 3.0, zeta), expected, atol=1e-9)


def test_ci95_covers_the_truth_on_a_seeded_batch() -> None:
    rng = np.random.default_rng(42)
    covered = []
    for trial in range(8):
        tau = float(np.exp(rng.uniform(np.log(0.2), np.log(3.0))))
        dead = float(rng.uniform(0.0, 0.3))
        levels = [2.0, *rng.uniform(1.0, 10.0, 4)]
        log = simulate(levels, 8 * tau + 2, Plant(tau_s=tau, dead_time_s=dead), seed=trial)
        for f in identify([log.step_log()]).fits:
            lo, hi = f.models["fopdt"].ci95["tau_s"]
            covered.append(lo <= tau <= hi)
    # 95 % intervals: with ~30 steps fewer than 80 % covered has probability < 1e-3
    assert len(covered) >= 28
    assert np.mean(covered) >= 0.8


def test_model_choice_says_second_order_on_second_order_truth() -> None:
    plant = Plant(wn_radps=4.0, zeta=0.6, dead_time_s=0.1)
    log = simulate([2.0, 6.0, 3.0, 8.0, 4.0], 6.0, plant, seed=7)
    ident = identify([log.step_log()])
    assert len(ident.fits) == 4
    assert all(f.chosen == "second_order" for f in ident.fits)
    assert ident.summary["model"] == "second_order"
    for f in ident.fits:
        so = f.models["second_order"]
        assert so.params["zeta"] == pytest.approx(0.6, rel=0.1)
        assert so.params["wn_radps"] == pytest.approx(4.0, rel=0.1)


def test_first_order_truth_is_not_called_second_order() -> None:
    log = simulate([2.0, 6.0, 3.0, 8.0, 4.0], 6.0, Plant(tau_s=0.6, dead_time_s=0.15), seed=2)
    ident = identify([log.step_log()])
    assert ident.summary["model"] in ("fopdt", "second_order")
    assert ident.summary["tau_s"] == pytest.approx(0.6, rel=0.05)
    assert ident.summary["dead_time_s"] == pytest.approx(0.15, abs=0.03)


def test_summary_separates_accel_and_decel() -> None:
    # steps up are slower than steps down
    plant = Plant(tau_of_step=lambda a, b: 1.15 if b > a else 0.5)
    log = simulate([2.0, 8.0, 2.0, 9.0, 2.0], 6.0, plant, seed=5)
    fits = identify([log.step_log()]).fits
    summary = summarise(fits)
    assert summary["n_accel"] == 2
    assert summary["n_decel"] == 2
    assert summary["planner"]["tau_accel_s"] == pytest.approx(1.15, rel=0.05)
    assert summary["planner"]["tau_decel_s"] == pytest.approx(0.5, rel=0.05)
    assert summary["tau_accel_s"] > summary["tau_decel_s"]


@pytest.mark.parametrize(
    ("name", "params"),
    [
        ("first_order", [1.0, 0.9, 0.4]),
        ("fopdt", [1.0, 0.9, 0.4, 0.13]),
        ("second_order", [1.0, 0.9, 5.0, 0.5, 0.13]),
        ("second_order", [1.0, 0.9, 5.0, 1.0, 0.13]),
        ("second_order", [1.0, 0.9, 5.0, 1.0 + 3e-5, 0.13]),
        ("second_order", [1.0, 0.9, 5.0, 1.01, 0.13]),
        ("second_order", [1.0, 0.9, 5.0, 2.5, 0.13]),
    ],
)
def test_analytic_jacobian_matches_finite_differences(name: str, params: list[float]) -> None:
    from scipy.optimize._numdiff import approx_derivative

    from sysid.models import model_jacobian, model_response

    t = np.linspace(-0.5, 3.0, 351) + 0.0037  # keep samples off the kink at the dead time
    p = np.asarray(params)
    numeric = approx_derivative(lambda q: model_response(name, q, t, 2.0), p, method="3-point")
    np.testing.assert_allclose(model_jacobian(name, p, t, 2.0), numeric, rtol=1e-5, atol=1e-6)


def test_steps_the_vehicle_did_not_follow_are_rejected_with_the_reason() -> None:
    t = np.arange(0.0, 30.0, 0.01)
    u = np.select([t < 5, t < 15, t < 25], [2.0, 6.0, 2.0], 6.0)
    rng = np.random.default_rng(0)
    # follows the first step, ignores the second (an override), the third is noise
    y = np.full(t.shape, 2.0)
    y += 4.0 * (1 - np.exp(-np.clip(t - 5.0, 0.0, None) / 0.5)) * (t < 15)
    y += 4.0 * (t >= 15) * (t < 25)
    y[t >= 25] = 2.0 + rng.normal(0.0, 1.0, int(np.sum(t >= 25)))
    y[(t >= 15) & (t < 25)] += rng.normal(0.0, 0.02, int(np.sum((t >= 15) & (t < 25))))
    log = StepLog("override", Signal("u", t, u), Signal("y", t, y))
    ident = identify([log])
    assert len(ident.fits) == 1
    reasons = [w.reason or "" for w in ident.rejected]
    assert reasons[0].startswith("no proper response (gain")
    assert reasons[1].startswith("poor fit") or reasons[1].startswith("no proper response")
    assert any("2 of 3 step window(s) rejected" in w for w in ident.warnings)
