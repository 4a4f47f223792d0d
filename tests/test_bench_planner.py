"""``amdrive bench planner --quick``: runs and writes planner.json in the documented shape."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from drive import cli

pytest.importorskip("casadi")


def test_quick_benchmark_writes_the_json_shape(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = cli.main(["bench", "planner", "--quick", "--ticks", "3", "--out", str(tmp_path)])
    assert status == 0
    doc = json.loads((tmp_path / "planner.json").read_text())
    assert set(doc["solvers"]) == {"am", "joint", "ipopt"}
    for entry in doc["solvers"].values():
        for mode in ("cold", "warm"):
            assert entry[mode]["p50_ms"] > 0 and entry[mode]["p99_ms"] >= entry[mode]["p50_ms"]
        for key in ("iterations_mean", "cost_gap_pct", "max_violation_m"):
            assert isinstance(entry[key], float)
            assert not math.isnan(entry["iterations_mean"])
    assert doc["solvers"]["ipopt"]["cost_gap_pct"] == 0.0
    assert [p["name"] for p in doc["problems"]] == ["straight_1", "lane_change_slow"]
    assert doc["problems"][0]["ticks"] == 3
    out = capsys.readouterr().out
    assert "warm p50" in out and "planner.json" in out
    # docs/results.md is rendered from that JSON, with the command above its table
    from drive.bench import results

    md = tmp_path / "results.md"
    spec = f"{tmp_path / 'planner.json'}=amdrive bench planner --quick"
    assert results.main(["--planner", spec, "--out", str(md)]) == 0
    text = md.read_text()
    assert "`amdrive bench planner --quick`" in text
    for solver in ("| am |", "| joint |", "| ipopt |", "| straight_1 |", "| lane_change_slow |"):
        assert solver in text
    # a missing file is an error line and exit 2, not a traceback
    assert results.main(["--planner", str(tmp_path / "nope.json"), "--out", str(md)]) == 2
    assert "error:" in capsys.readouterr().err


def test_bad_tick_count_is_a_usage_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["bench", "planner", "--ticks", "1", "--out", str(tmp_path)]) == 2
    assert "--ticks" in capsys.readouterr().err


def test_every_solver_gets_one_cold_guess() -> None:
    # the MPC's second cold start from the braking guess would give AM and the joint SCP two
    # attempts where IPOPT has one
    from drive.bench.planner_suite import scenarios
    from planner import PlannerConfig

    base = PlannerConfig()
    assert base.solver.cold_retry_braking  # the product's MPC retries
    for scene in scenarios():
        config = scene.config(base)
        assert not config.solver.cold_retry_braking
        # and warm mode is warm on every tick, as for IPOPT
        assert config.solver.warm_start_max_speed_error_mps == math.inf
        assert config.solver.warm_start_max_position_error_m == math.inf
        assert config.solver.cold_guess == scene.cold_guess


def test_growth_fit_recovers_a_known_line_and_power() -> None:
    from drive.bench.planner_suite import _fit

    fit = _fit([1, 3, 10], [2.0 + 0.5 * k for k in (1, 3, 10)])
    assert fit["slope_ms"] == pytest.approx(0.5)
    assert fit["intercept_ms"] == pytest.approx(2.0)
    square = _fit([25, 50, 100], [1e-3 * n**2 for n in (25, 50, 100)])
    assert square["loglog_exponent"] == pytest.approx(2.0)


def test_scaling_sweep_reports_every_cell_and_the_growth() -> None:
    from drive.bench.planner_suite import format_scaling, run_scaling

    doc = run_scaling(ticks=3, vehicles=(0, 1, 3), horizons=(10, 20), log=lambda _: None)
    cells = {(r["horizon_steps"], r["vehicles"]) for r in doc["rows"]}
    assert cells == {(n, k) for n in (10, 20) for k in (0, 1, 3)}
    for row in doc["rows"]:
        for solver in ("am", "joint"):
            assert row[solver]["solves"] == 2  # the first, cold tick is left out
            assert row[solver]["p50_ms"] > 0
    assert set(doc["growth"]) == {"am", "joint"}
    assert "per vehicle" in format_scaling(doc)


def test_qp_solver_comparison_solves_the_same_qps_with_both() -> None:
    from drive.bench.planner_suite import compare_qp_solvers

    out = compare_qp_solvers(ticks=2, names=("straight_1",), log=lambda _: None)
    assert set(out) == {"angular", "velocity"}
    for layer in out.values():
        assert layer["qps"] > 0
        assert layer["daqp_solved"] == layer["qps"]  # the exact solver solves every one
        assert layer["daqp_ms_p50"] > 0 and layer["osqp_ms_p50"] > 0


def test_results_list_the_fault_rows_that_were_not_as_expected(tmp_path: Path) -> None:
    from drive.bench import results

    row = {"group": "bus-load", "fault": "jitter", "expected": "<= 2 ms", "seen": "4.7 ms"}
    doc = {
        "faults": [{**row, "passed": False}, {**row, "fault": "flood", "passed": True}],
        "passed": 1,
        "failed": 1,
        "not_run": 0,
        "wall_s": 12.0,
    }
    path = tmp_path / "faults.json"
    path.write_text(json.dumps(doc))
    md = tmp_path / "results.md"
    assert results.main(["--faults", f"{path}=amdrive bench faults", "--out", str(md)]) == 0
    text = md.read_text()
    assert "1 of 2 rows as expected, 1 not" in text
    assert "| bus-load | jitter | <= 2 ms | 4.7 ms |" in text
    assert "| bus-load | flood |" not in text


def test_results_give_a_campaigns_seed_statistics_not_its_rows(tmp_path: Path) -> None:
    from drive.bench import results

    def run(seed: int) -> dict:
        return {
            "scenario": "lane-change", "actuator": "first-order", "seed": seed, "aeb": False,
            "randomized": True, "collision": seed == 3, "min_gap_m": 1.0 + seed,
            "min_edge_gap_m": -0.1 if seed == 5 else 0.4, "aeb_interventions": 0,
            "maneuver": "done" if seed else "not done", "progress_pct": 90.0 + seed % 7,
            "standstill_free_s": 0.0, "solve_ms_p99": 50.0,
        }  # fmt: skip

    path = tmp_path / "summary.json"
    path.write_text(json.dumps({"runs": [run(k) for k in range(50)]}))
    md = tmp_path / "results.md"
    assert results.main(["--scenarios", f"{path}=amdrive bench scenarios", "--out", str(md)]) == 0
    text = md.read_text()
    assert "| lane-change | first-order | no | 50 | 1 | 1 | 0 | done 49, not done 1 |" in text
    assert "| lane-change | first-order | 3 |" not in text  # 50 runs: no row of each


def test_results_compare_the_actuator_models_on_the_same_seeds(tmp_path: Path) -> None:
    from drive.bench import results

    def run(actuator: str, seed: int, gap: float) -> dict:
        return {
            "scenario": "sudden-braking", "actuator": actuator, "seed": seed, "aeb": False,
            "randomized": True, "collision": gap < 0.0, "min_gap_m": gap, "overshoot_pct": 1.0,
        }  # fmt: skip

    first = [run("first-order", k, 2.0 + k) for k in range(5)]
    # the linear model: 1 m less on every seed, one collision; a seed first-order lacks
    linear = [run("linear", k, 1.0 + k - (3.0 if k == 0 else 0.0)) for k in range(6)]
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps({"runs": first}))
    b.write_text(json.dumps({"runs": linear}))
    md = tmp_path / "results.md"
    assert results.main(["--compare", str(a), "--compare", str(b), "--out", str(md)]) == 0
    row = "| sudden-braking | linear | no | 5 | 1 / 0 | 3.00 / 4.00 | 5 of 5 | 1.00 / 1.00 |"
    assert row in md.read_text()
