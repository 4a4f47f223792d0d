"""How the steps' tau is pooled: the median with a distribution-free interval, and outliers
flagged and listed rather than dominating."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from sysid import cli
from sysid.summary import median_interval, outliers, pooled


@pytest.mark.parametrize(
    ("n", "ranks", "coverage"),
    [
        # the order statistics of the classic tables (1-based ranks)
        (20, (6, 15), 1 - 2 * stats.binom.cdf(5, 20, 0.5)),
        (10, (2, 9), 1 - 2 * stats.binom.cdf(1, 10, 0.5)),
        (6, (1, 6), 1 - 2 * 0.5**6),
        # too few steps for 95 %: the range, with the coverage it has
        (4, (1, 4), 0.875),
    ],
)
def test_the_median_interval_is_the_order_statistics_of_the_tables(
    n: int, ranks: tuple[int, int], coverage: float
) -> None:
    x = np.random.default_rng(1).permutation(np.arange(1.0, n + 1))
    low, high, cov = median_interval(x)
    assert (low, high) == ranks
    assert cov == pytest.approx(coverage)
    assert n < 6 or cov >= 0.95


def test_the_median_interval_covers_the_median_as_often_as_it_says() -> None:
    rng = np.random.default_rng(7)
    hits = 0
    trials = 2000
    for _ in range(trials):
        low, high, cov = median_interval(rng.exponential(0.2, 12))  # skewed: not normal
        hits += low <= 0.2 * np.log(2) <= high
    assert cov == pytest.approx(1 - 2 * stats.binom.cdf(2, 12, 0.5))
    # within 4 binomial sigma of the coverage it states
    assert abs(hits / trials - cov) < 4 * np.sqrt(cov * (1 - cov) / trials)


def test_a_step_far_from_the_others_is_flagged_and_kept_out_of_the_weighted_mean() -> None:
    # three steps near 0.2 s and one at 0.1 s with a tiny standard error (real data: a run
    # with small, non-white residuals)
    tau = np.array([0.098, 0.205, 0.209, 0.207])
    se = np.array([0.002, 0.009, 0.009, 0.010])
    flagged, z = outliers(tau, se)
    assert flagged.tolist() == [0]
    assert z[0] > 10 and np.all(z[1:] < 1)
    p = pooled(tau, se)
    assert p["outliers"] == [0]
    assert p["median"] == pytest.approx(0.206)
    assert 0.205 < p["weighted_mean"] < 0.209  # was 0.108 with the step in it


def test_a_normal_scatter_has_no_outlier() -> None:
    rng = np.random.default_rng(3)
    tau = 0.2 + 0.01 * rng.standard_normal(40)
    flagged, _ = outliers(tau, np.full(40, 0.01))
    assert flagged.size == 0


def test_the_report_gives_each_parameter_with_its_error_and_the_pooled_tau_with_its_interval(
    f1tenth_runs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # runs 1-4 of the real car: run 1's tau is half the others'
    runs = [r for r in f1tenth_runs if r.name in {f"measurement_{k}" for k in range(1, 5)}]
    assert len(runs) == 4
    out = tmp_path / "out"
    assert cli.main(["fit", *map(str, runs), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    rows = [line for line in stdout.splitlines() if line.lstrip()[:1].isdigit()]
    assert len(rows) == 4 and all(row.count("+-") >= 3 for row in rows)
    assert rows[0].endswith("outlier") and not any(r.endswith("outlier") for r in rows[1:])
    assert "outlier: step 0 (measurement_1" in stdout
    planner = json.loads((out / "fit.json").read_text())["summary"]["planner"]
    assert planner["pooling"] == "median"
    low, high = planner["tau_ci_s"]
    assert low <= planner["tau_s"] <= high
    assert planner["tau_ci_coverage"] == pytest.approx(0.875)
    assert [o["step"] for o in planner["outlier_steps"]] == [0]
    header = (out / "actuator.toml").read_text()
    assert "median of the steps' first-order tau" in header
    assert tomllib.loads(header)["planner"]["actuator"]["tau_s"] == pytest.approx(
        planner["tau_s"], rel=1e-5
    )


def test_the_header_names_the_inputs_whose_steps_were_fitted(
    f1tenth_runs: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from sysid.tables import read_shared_layout

    flat = next(r for r in f1tenth_runs if np.ptp(read_shared_layout(r).command.value) == 0)
    stepped = next(r for r in f1tenth_runs if r.name == "measurement_2")
    out = tmp_path / "out"
    assert cli.main(["fit", str(flat), str(stepped), "--out", str(out), "-q"]) == 0
    capsys.readouterr()
    named = [
        line[4:] for line in (out / "actuator.toml").read_text().splitlines()
        if line.startswith("#   ")
    ]  # fmt: skip
    assert named == [str(stepped)]
