"""``amdrive bench scenarios``: the closed loop through daemon, virtual bus and simulated car.

Runs are short (a few simulated seconds) and use a fixed planner latency of one plan period,
so that they are deterministic on a shared machine (the bench's default, the measured solve
time, is what ``amdrive bench scenarios`` reports).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from can_dbc.codec import Codec
from drive.bench.actuator_id import fixed_identification
from drive.bench.scenario_inputs import RouteInputs
from drive.bench.scenarios import (
    ACTUATOR_NAMES,
    LOG_EPOCH_S,
    START_NS,
    actuator_section,
    bench_config,
    log_time_s,
    run_lockstep,
    run_name,
    run_scenario,
)
from drive.cli import main
from drive.messages import GoalMsg
from drive.sim.scenarios import SCENARIO_NAMES, build_scenario
from drive.sim.world import WorldParams
from drive.zenoh_inputs import parse_input
from planner import PlannerConfig

IDENT = fixed_identification()
PLAN_PERIOD_S = 0.1
# long enough for each scenario's event to have happened and been answered
SHORT_S = {"occluded-overtake": 6.0, "lane-change": 5.0, "sudden-braking": 6.5, "curve": 5.0}


# Known failures of the stack these runs found (measured, not tuned away; see docs/results.md).
# strict: a fix makes these XPASS and fail, so the marks go with the defects. These runs have
# the product's acceleration bound, on the body speed (planner.limits.accel_bound = "body",
# drive.config.PRODUCT_ACCEL_BOUND), and its following distance (planner.safety.following).
_KNOWN_PLANNER_ALONE: dict[str, str] = {}
# The product (AEB on): what still collides although the gate brakes for it.
_KNOWN_WITH_AEB: dict[str, str] = {}
#: what every run keeps, planner alone or not (measured on these nominal runs: at least 3.9 m
#: from every vehicle ahead and 0.2 m inside the road)
MIN_GAP_M = 1.0
#: in the lane change the rear car passes the yielding ego in the next lane: the circles'
#: clearance across a lane is 3.5 - 2 x 1.21 = 1.08 m when both keep their lane centres
#: (measured 0.94 m)
MIN_GAP_M_BESIDE = 0.5


def _marked(names: tuple[str, ...], known: dict[str, str]) -> list[object]:
    return [
        pytest.param(n, marks=pytest.mark.xfail(strict=True, reason=known[n])) if n in known else n
        for n in names
    ]


def _first_order_run(name: str, tmp_path: Path, *, aeb: bool) -> dict[str, object]:
    sc = build_scenario(name, overrides={"duration_s": SHORT_S[name]})
    res = run_scenario(sc, "first-order", IDENT, out_dir=tmp_path, latency_s=PLAN_PERIOD_S, aeb=aeb)
    row = res.row
    assert res.trace.t_s[-1] == pytest.approx(SHORT_S[name], abs=0.02)  # ran to the end
    assert row["engaged_fraction"] > 0.5  # amdrive drove, not the idle car
    assert row["solves"] > 0.5 * SHORT_S[name] / PLAN_PERIOD_S
    assert row["aeb"] is aeb
    suffix = "" if aeb else "-aeb-off"
    assert (tmp_path / f"{name}-first-order-0{suffix}.log").stat().st_size > 0
    return row


@pytest.mark.parametrize("name", _marked(SCENARIO_NAMES, _KNOWN_PLANNER_ALONE))
def test_each_scenario_runs_to_completion_without_collision_first_order(
    name: str, tmp_path: Path
) -> None:
    row = _first_order_run(name, tmp_path, aeb=False)
    assert row["aeb_interventions"] == 0
    assert not row["collision"], f"{name}: min gap {row['min_gap_m']:.2f} m"
    # the following distance, not a graze
    assert row["min_gap_m"] > (MIN_GAP_M_BESIDE if name == "lane-change" else MIN_GAP_M)
    assert row["min_edge_gap_m"] > 0.0  # stayed on the road


@pytest.mark.parametrize("name", _marked(("occluded-overtake", "sudden-braking"), _KNOWN_WITH_AEB))
def test_emergency_scenarios_in_the_product_keep_their_distance(name: str, tmp_path: Path) -> None:
    row = _first_order_run(name, tmp_path, aeb=True)
    assert not row["collision"], f"{name}: min gap {row['min_gap_m']:.2f} m"
    assert row["min_gap_m"] > MIN_GAP_M


#: the overtake's start 17 m (bumpers) behind the van, 7 m/s slower: the AEB's reach at 15 m/s
#: (0.4 s, then 6 m/s^2, the van braking as hard) is about 21 m
INSIDE_AEB_REACH = {"van_gap_m": 22.0}


def test_the_safety_driver_brakes_for_the_van_before_handing_over(tmp_path: Path) -> None:
    sc = build_scenario("occluded-overtake", overrides={"duration_s": 3.0, **INSIDE_AEB_REACH})
    res = run_scenario(sc, "first-order", IDENT, out_dir=tmp_path, latency_s=PLAN_PERIOD_S)
    row = res.row
    engaged_s = float(row["engaged_s"])
    assert 0.0 < engaged_s < 3.0
    k = int(np.searchsorted(res.trace.t_s, engaged_s))
    assert res.trace.ego[k, 3] < sc.ego_start.speed_mps - 3.0  # the driver braked first
    assert row["gate_counters"]["engage_refused"] == 0
    assert row["aeb_interventions"] == 0  # handed over outside the AEB's envelope
    assert not row["collision"]


def test_without_a_driver_the_gate_refuses_to_engage_into_the_van(tmp_path: Path) -> None:
    # nobody brakes: the car coasts at 15 m/s toward the van and every press is refused
    sc = build_scenario("occluded-overtake", overrides={"duration_s": 1.5, **INSIDE_AEB_REACH})
    run = run_lockstep(
        sc,
        actuator_section("first-order", IDENT),
        out_dir=tmp_path,
        stem="no-driver",
        latency_s=PLAN_PERIOD_S,
        world_params=WorldParams(engage_at_s=None),
    )
    counters = run.daemon.core.gate.counters
    assert run.engage_presses >= 1 and counters.engage_refused == run.engage_presses
    assert counters.engagements == 0 and counters.aeb_activations == 0


def test_planner_latency_holds_plans_back_in_simulated_time(tmp_path: Path) -> None:
    sc = build_scenario("curve", overrides={"duration_s": 1.5})
    run = run_lockstep(
        sc,
        actuator_section("first-order", IDENT),
        out_dir=tmp_path,
        stem="latency",
        latency_s=0.25,
    )
    d = run.daemon
    # one solve in flight at a time: of every three plan ticks, two find it still running
    assert d.counters.planner_overruns >= d.counters.plan_requests
    first_stamp = d.solve_log[0][0]
    current = d.core.plans.current
    assert current is not None
    # the plan being followed was requested at least 0.25 s before the end of the run
    end_ns = START_NS + round(1.5e9)
    assert current.stamp_ns <= end_ns - 250_000_000
    assert first_stamp >= START_NS


def test_frame_log_holds_every_frame_and_decodes_with_the_dbc(tmp_path: Path) -> None:
    sc = build_scenario("sudden-braking", overrides={"duration_s": 2.0})
    run = run_lockstep(
        sc, actuator_section("linear", IDENT), out_dir=tmp_path, stem="frames", latency_s=0.1
    )
    codec = Codec.default()
    counts: dict[str, int] = {}
    stamps: list[float] = []
    sent = {s.frame_id for s in codec.specs if "AMDRIVE" in s.message.senders}
    with can.LogReader(run.log_path) as reader:
        for msg in reader:
            # raises on a bad checksum, length or unknown ID
            decoded = codec.decode(msg.arbitration_id, msg.data, msg.is_extended_id)
            counts[decoded.message] = counts.get(decoded.message, 0) + 1
            stamps.append(msg.timestamp)
            # the daemon's side of the bus: what it sent is marked sent, the car's received
            assert msg.is_rx == (msg.arbitration_id not in sent), decoded.message
    assert sum(counts.values()) == run.frames_logged
    assert stamps == sorted(stamps)
    # the simulated wall clock, seconds since 1970 (the same in every run)
    assert stamps[0] == pytest.approx(LOG_EPOCH_S, abs=0.01)
    assert log_time_s(stamps[-1]) == pytest.approx(2.0, abs=0.01)
    # both sides: every vehicle frame and every command frame, at its DBC cycle time
    for spec in codec.specs:
        cycle_s = spec.message.cycle_time / 1000.0
        start_s = 0.0 if spec.message.senders == ["VEHICLE"] else 0.045  # amdrive starts later
        expected = (2.0 - start_s) / cycle_s
        assert counts.get(spec.name, 0) == pytest.approx(expected, rel=0.06), spec.name


def test_actuator_sections_validate_as_planner_config() -> None:
    for name in ACTUATOR_NAMES:
        cfg = PlannerConfig.model_validate({"actuator": actuator_section(name, IDENT)})
        assert cfg.actuator.model == name
        cfg.actuator.build()
    # the fixed tau-v curve is flat at the fixed tau
    tau_v = PlannerConfig.model_validate(
        {"actuator": actuator_section("tau-v", IDENT)}
    ).actuator.build()
    assert tau_v.tau([5.0, 15.0, 25.0]) == pytest.approx([IDENT.tau_s] * 3)  # type: ignore[attr-defined]
    with pytest.raises(ValueError, match="unknown model"):
        actuator_section("second-order", IDENT)


def test_bench_config_has_the_cars_geometry_and_the_run_channel() -> None:
    sc = build_scenario("lane-change")
    world = WorldParams()
    cfg = bench_config("chan-x", actuator_section("first-order", IDENT), sc, world)
    assert cfg.bus.interface == "virtual"
    assert cfg.bus.channel == "chan-x"
    assert cfg.vehicle.wheelbase_m == world.vehicle.plant.lateral.wheelbase_m
    assert cfg.planner["ego"]["circle_radius_m"] == pytest.approx(sc.ego_footprint.radius_m)
    assert cfg.planner["actuator"] == {"model": "first-order", "tau_s": IDENT.tau_s}


@pytest.mark.parametrize("bound", ["command", "body"])
def test_bench_config_carries_the_planners_acceleration_bound(bound: str) -> None:
    sc = build_scenario("sudden-braking")
    section = actuator_section("first-order", IDENT)
    cfg = bench_config("chan-x", section, sc, WorldParams(), accel_bound=bound)
    assert PlannerConfig.model_validate(cfg.planner).limits.accel_bound == bound
    stem = run_name(sc, "first-order", aeb=False, accel_bound=bound)
    suffix = "-command-accel" if bound == "command" else ""  # the product's bound: no suffix
    assert stem == f"sudden-braking-first-order-0-aeb-off{suffix}"


def test_route_goal_asks_for_the_desired_speed_and_passes_input_validation() -> None:
    sc = build_scenario("curve")
    route = RouteInputs(sc, horizon_s=5.0)
    payload = route.goal_payload(0.0, 0.0, stamp_ns=10**18)
    goal = parse_input("input/goal", payload, now_wall_ns=10**18, max_age_s=0.5)
    assert isinstance(goal, GoalMsg)
    # on the straight before the curve the desired speed is the straight speed
    assert math.hypot(goal.x_m, goal.y_m) == pytest.approx(
        sc.desired_speed_mps(0.0) * 5.0, rel=0.02
    )
    with pytest.raises(ValueError, match="horizon_s"):
        RouteInputs(sc, horizon_s=0.0)


def test_cli_writes_summary_json_logs_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status = main(
        [
            "bench", "scenarios", "--scenario", "sudden-braking", "--actuator", "all",
            "--tau-from", "fixed", "--duration", "3.5", "--out", str(out), "--jobs", "2",
            "--aeb", "off", "--latency", "0.1",
        ]
    )  # fmt: skip
    assert status == 0
    doc = json.loads((out / "summary.json").read_text())
    assert [r["actuator"] for r in doc["runs"]] == list(ACTUATOR_NAMES)  # serial order
    assert doc["settings"]["aeb"] is False and doc["settings"]["jobs"] == 2
    for r in doc["runs"]:
        for key in ("scenario", "actuator", "seed", "min_gap_m", "collision", "overshoot_pct",
                    "solve_ms_p50", "solve_ms_p99", "settling_time_s", "rms_jerk_mps3",
                    "rms_theta_ddot_radps2", "gate_interventions", "aeb",
                    "aeb_interventions"):  # fmt: skip
            assert key in r, key
        assert r["scenario"] == "sudden-braking"
        assert r["seed"] == 0
        assert isinstance(r["collision"], bool)
        assert r["aeb"] is False and r["aeb_interventions"] == 0
        assert r["solve_ms_p50"] > 0
        assert Path(r["frame_log"]).exists()
        assert Path(r["frame_log"]).name.endswith("-aeb-off.log")
    # a pooled run is the same run as a serial one (fixed latency: deterministic)
    sc = build_scenario("sudden-braking", overrides={"duration_s": 3.5})
    serial = run_scenario(sc, "linear", IDENT, out_dir=tmp_path / "serial", latency_s=0.1,
                          aeb=False).row  # fmt: skip
    pooled = doc["runs"][0]
    for key in ("min_gap_m", "overshoot_pct", "rms_jerk_mps3", "solves", "gate_interventions"):
        assert pooled[key] == pytest.approx(serial[key]), key
    text = capsys.readouterr().out
    assert "min gap m" in text
    assert "plots:" in text
    for png in ("sudden-braking-topview.png", "sudden-braking-gap.png",
                "sudden-braking-velocity.png", "min-gaps.png"):  # fmt: skip
        assert (out / "plots" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_rejects_unknown_names_with_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "scenarios", "--scenario", "highway"]) == 2
    assert "unknown 'highway'" in capsys.readouterr().err
    assert main(["bench", "scenarios", "--actuator", "quadratic"]) == 2
    assert main(["bench", "scenarios", "--seeds", "0"]) == 2
    assert main(["bench", "scenarios", "--jobs", "0"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["bench", "scenarios", "--aeb", "maybe"])  # argparse's own error
    assert exc.value.code == 2


@pytest.mark.parametrize(
    ("row", "flags", "status"),
    [
        ({"collision": True}, ["--check"], 1),
        ({"collision": True}, [], 0),  # without --check the bench reports and exits 0
        ({"collision": False, "min_edge_gap_m": -0.05}, ["--check"], 1),
        ({"collision": None, "error": "task failed: KilledWorker"}, ["--check"], 1),
        ({"collision": False, "min_edge_gap_m": 0.4}, ["--check"], 0),
    ],
)
def test_check_exits_1_on_a_collision_a_run_off_the_road_or_a_failed_run(
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
    row: dict[str, object],
    flags: list[str],
    status: int,
) -> None:
    from drive.bench import scenarios

    base = {"scenario": "curve", "actuator": "linear", "seed": 0}
    doc = {"runs": [{**base, **row}], "distribution": [], "settings": {}}
    monkeypatch.setattr(scenarios, "bench_scenarios", lambda *a, **k: ([], doc))
    argv = ["bench", "scenarios", "--actuator", "linear", "--no-plots", "--out", str(tmp_path)]
    assert main([*argv, *flags]) == status


def test_the_process_pool_and_a_cluster_exclude_each_other(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["bench", "scenarios", "--jobs", "2", "--cluster", "local:2"]) == 2
    assert "exclude each other" in capsys.readouterr().err
    assert main(["bench", "scenarios", "--cluster", "remote"]) == 2
    assert "expected local:N" in capsys.readouterr().err


def test_a_terminal_gets_a_progress_bar_over_the_runs_with_the_collisions_so_far(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    import io
    import sys

    from drive.bench import scenarios

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    rows = [
        {"scenario": "curve", "actuator": "linear", "seed": s, "collision": s == 1}
        for s in range(3)
    ]

    def three_runs(*args: object, on_run: Any, **kwargs: object) -> Any:
        for row in rows:
            on_run(row)
        return [], {"runs": rows, "distribution": [], "settings": {}}

    terminal = Terminal()
    monkeypatch.setattr(scenarios, "bench_scenarios", three_runs)
    monkeypatch.setattr(sys, "stderr", terminal)
    argv = ["bench", "scenarios", "--scenario", "curve", "--actuator", "linear", "--seeds", "3"]
    assert main([*argv, "--no-plots", "--out", str(tmp_path)]) == 0
    shown = terminal.getvalue()
    assert "3/3" in shown and "collisions=1" in shown
    assert "tau" not in shown  # the linear model has none

    # a model with tau: the step test's bar over its simulated seconds comes first
    from drive.bench import actuator_id

    def step_test(out_dir: Path, *, log: Any, progress: Any, **kwargs: object) -> Any:
        for done in range(1, 85):
            progress(float(done), 84.0)
        return actuator_id.fixed_identification()

    monkeypatch.setattr(actuator_id, "identify_on_sim", step_test)
    terminal.seek(0)
    terminal.truncate()
    argv[5] = "first-order"
    assert main([*argv, "--no-plots", "--out", str(tmp_path)]) == 0
    shown = terminal.getvalue()
    assert "step test" in shown and "84/84" in shown
    assert shown.index("84/84") < shown.index("3/3")


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils' log2asc not installed")
def test_can_utils_take_a_bench_frame_log_with_one_header(tmp_path: Path) -> None:
    sc = build_scenario("sudden-braking", overrides={"duration_s": 0.5})
    run = run_lockstep(
        sc, actuator_section("linear", IDENT), out_dir=tmp_path, stem="frames", latency_s=0.1
    )
    asc = tmp_path / "frames.asc"
    subprocess.run(
        ["log2asc", "-I", str(run.log_path), "-O", str(asc), "can0"], check=True, timeout=30
    )
    text = asc.read_text()
    assert text.count("\ndate ") + text.startswith("date ") == 1  # one header, not one a frame
    assert "2027" in text.splitlines()[0]  # dated by the simulated wall clock, not 1970
    lines = [line for line in text.splitlines() if " d 8 " in line]
    assert len(lines) == run.frames_logged
    assert any(" Tx " in line for line in lines) and any(" Rx " in line for line in lines)
