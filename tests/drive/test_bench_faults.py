"""``amdrive bench faults``: the fault campaign over the lock-step closed loop.

The ``--quick`` campaign runs one fault of every closed-loop group (sensor, corrupt, planner,
zenoh, override) end to end and checks that each row's expectation holds; the injectors are
checked on their own against the daemon's reception monitor; a wrong expectation, a missing
group module and a failing group make the command exit 1.
"""

from __future__ import annotations

import json
import math
import sys
import types
from pathlib import Path

import can
import pytest

from can_dbc.codec import Codec
from can_dbc.monitor import ReceptionMonitor
from drive.bench.fault_types import FaultOutcome
from drive.bench.faults import campaign
from drive.bench.faults.campaign import format_table, run_campaign
from drive.bench.faults.catalogue import FOLLOW, GROUPS, QUICK, catalogue
from drive.bench.faults.inject import (
    BadChecksum,
    CounterFault,
    DropFrames,
    FrameRule,
    LateBursts,
    TransmitFilter,
    WrongLength,
)
from drive.bench.faults.runner import DRIVE, STOP, LockstepFault
from drive.cli import main

CODEC = Codec.default()
WHEELS_FRONT = CODEC.spec("WHEEL_SPEEDS_FRONT").frame_id
IMU = CODEC.spec("IMU").frame_id


# ------------------------------------------------------------------ injectors
def _frames(n: int) -> list[can.Message]:
    """``n`` good frames of each of WHEEL_SPEEDS_FRONT and IMU, counters rolling."""
    out = []
    for _ in range(n):
        for name, values in (
            ("WHEEL_SPEEDS_FRONT", {"WHEEL_SPEED_FL": 36.0, "WHEEL_SPEED_FR": 36.0}),
            ("IMU", {"YAW_RATE": 0.0, "ACCEL_LON": 0.0, "ACCEL_LAT": 0.0}),
        ):
            f = CODEC.encode(name, values)
            out.append(can.Message(arbitration_id=f.frame_id, data=f.data, is_extended_id=False))
    return out


def _through(rules: list[FrameRule], n: int = 30) -> tuple[list[can.Message], ReceptionMonitor]:
    """Send ``n`` rounds through a TransmitFilter on a virtual channel; the receiver's view."""
    channel = f"faults-test-{id(rules)}"
    tx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    clock = {"now": 0}
    flt = TransmitFilter(tx, rules, lambda: clock["now"])
    monitor = ReceptionMonitor(CODEC, ["WHEEL_SPEEDS_FRONT", "IMU"])
    got = []
    try:
        for k, msg in enumerate(_frames(n)):
            clock["now"] = (k // 2) * 10_000_000
            flt.send(msg)
        flt.release(10**12)
        while (msg := rx.recv(0.0)) is not None:
            got.append(msg)
            monitor.update(msg, clock["now"])
    finally:
        flt.shutdown()
        tx.shutdown()
        rx.shutdown()
    return got, monitor


def test_every_nth_hits_each_id_and_the_monitor_counts_each_kind() -> None:
    got, mon = _through([BadChecksum([WHEELS_FRONT, IMU], 0, every=3)])
    assert len(got) == 60
    # every 3rd frame of *each* ID, not every 3rd frame of the two together
    assert mon.message_errors("WHEEL_SPEEDS_FRONT").bad_checksum == 10
    assert mon.message_errors("IMU").bad_checksum == 10
    _, mon = _through([WrongLength([IMU], 0, every=5)])
    assert mon.errors.wrong_dlc == 6 and mon.message_errors("WHEEL_SPEEDS_FRONT").good == 30
    for mode in ("repeat", "skip"):
        _, mon = _through([CounterFault([IMU], 0, every=5, mode=mode, codec=CODEC)])
        imu = mon.message_errors("IMU")
        assert imu.bad_checksum == 0 and imu.bad_counter >= 6, mode


def test_drop_and_bursts_keep_order_and_lose_only_what_they_drop() -> None:
    got, _ = _through([DropFrames([IMU], 100_000_000)])
    assert sum(m.arbitration_id == IMU for m in got) == 10  # 0..90 ms sent, then gone
    rule = LateBursts([WHEELS_FRONT, IMU], 0, period_ns=100_000_000)
    got, mon = _through([rule])
    assert len(got) == 60 and rule.bursts >= 2  # held back and released, none lost
    assert mon.errors.bad_counter == 0  # in order


# ------------------------------------------------------------------ the campaign
def test_quick_campaign_end_to_end_every_closed_loop_group(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # only the lock-step rows: the zenoh group's real processes are tests/drive/test_faults_zenoh
    monkeypatch.delitem(campaign.EXTERNAL, "zenoh")
    status = main(["bench", "faults", "--quick", "--out", str(tmp_path), *_groups(GROUPS)])
    doc = json.loads((tmp_path / "faults.json").read_text())
    rows = {r["fault"]: r for r in doc["faults"]}
    assert set(rows) == set(QUICK)
    assert {r["group"] for r in doc["faults"]} == set(GROUPS)
    assert status == 0, [(r["fault"], r["seen"], r["detail"]) for r in doc["faults"]]
    assert doc["passed"] == len(QUICK) and doc["failed"] == 0 and doc["not_run"] == 0
    for row in doc["faults"]:
        assert row["frames_lost"] == 0 and row["counters"]["command_limit_violations"] == 0
    stop = rows["wheel-speed frames stop"]
    assert stop["seen"] == STOP
    assert stop["counters"]["gate_faults"]["input_stale:wheel_speeds"] == 1
    assert 0.0 < stop["time_to_safe_s"] < 8.0  # standstill reached after the injection
    assert stop["min_gap_m"] > 0.0
    corrupt = rows["bad checksums (every 3rd wheel/IMU frame)"]
    assert corrupt["seen"] == DRIVE and corrupt["counters"]["bad_checksum"] > 0
    zenoh = rows["malformed and hostile JSON"]["counters"]["inputs_rejected_by_reason"]
    assert zenoh["input/obstacles"]["malformed"] > 0
    brake = rows["brake during cruise"]
    assert brake["seen"] == "disengaged same tick" and brake["time_to_safe_s"] < 0.05


def _groups(groups: tuple[str, ...]) -> list[str]:
    return [a for g in groups for a in ("--group", g)]


def test_a_wrong_expectation_makes_the_command_exit_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # nothing injected, a stop expected: the car keeps driving, so the row fails
    wrong = LockstepFault(
        group="sensor",
        fault="nothing wrong, a stop expected",
        expected=STOP,
        scenario="sudden-braking",
        overrides=FOLLOW,
        inject_s=1.6,
        observe_s=0.3,
    )
    monkeypatch.setattr("drive.bench.faults.catalogue.catalogue", lambda: [wrong])
    status = main(["bench", "faults", "--out", str(tmp_path), "--group", "sensor"])
    doc = json.loads((tmp_path / "faults.json").read_text())
    assert status == 1
    assert doc["failed"] == 1 and doc["faults"][0]["seen"] == DRIVE
    assert "NO" in capsys.readouterr().out


def test_missing_group_module_is_not_run_never_passed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "drive.bench.faults_input", None)  # import fails
    rows, doc = run_campaign(tmp_path, groups=["input"])
    assert [(r.group, r.seen, r.passed) for r in rows] == [("input", "not run", False)]
    assert doc["not_run"] == 1 and doc["failed"] == 1 and doc["passed"] == 0
    assert main(["bench", "faults", "--out", str(tmp_path), "--group", "input"]) == 1


def test_external_groups_are_called_with_quick_and_their_rows_kept(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[tuple[Path, bool]] = []

    def run_process_faults(out_dir: Path, *, quick: bool) -> list[FaultOutcome]:
        calls.append((out_dir, quick))
        return [
            FaultOutcome("process", "SIGTERM", "orderly stop", "orderly stop", True),
            FaultOutcome("logs", "SIGKILL", "log up to last flush", "3 frames lost", False),
        ]

    module = types.ModuleType("drive.bench.faults_process")
    module.run_process_faults = run_process_faults  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "drive.bench.faults_process", module)
    rows, doc = run_campaign(tmp_path, groups=["process", "bus-load", "logs"], quick=True)
    assert len(calls) == 1 and calls[0][1] is True  # one call for its three groups
    assert [(r.group, r.seen) for r in rows] == [
        ("process", "orderly stop"),
        ("logs", "3 frames lost"),
        ("bus-load", "not run"),  # the module returned no row of that group
    ]
    assert doc["passed"] == 1 and doc["failed"] == 2
    table = format_table(rows)
    assert "SIGTERM" in table and "not run" in table


def test_the_zenoh_group_has_its_lockstep_rows_and_its_process_rows(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls: list[bool] = []

    def run_zenoh_faults(out_dir: Path, *, quick: bool) -> list[FaultOutcome]:
        calls.append(quick)
        return [FaultOutcome("zenoh", "Zenoh peer gone", "controlled stop", "stopped", True)]

    module = types.ModuleType("drive.bench.faults_zenoh")
    module.run_zenoh_faults = run_zenoh_faults  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "drive.bench.faults_zenoh", module)
    rows, doc = run_campaign(tmp_path, groups=["zenoh"], quick=True)
    assert calls == [True]
    assert [r.fault for r in rows] == ["malformed and hostile JSON", "Zenoh peer gone"]
    assert doc["groups"] == ["zenoh"] and doc["failed"] == 0, rows


def test_a_failing_group_module_is_a_row_not_a_traceback(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def run_input_faults(out_dir: Path, *, quick: bool) -> list[FaultOutcome]:
        raise RuntimeError("fuzzer crashed")

    module = types.ModuleType("drive.bench.faults_input")
    module.run_input_faults = run_input_faults  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "drive.bench.faults_input", module)
    rows, _ = run_campaign(tmp_path, groups=["input"])
    assert rows[0].seen == "not run" and "fuzzer crashed" in rows[0].detail


def test_unknown_group_is_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "faults", "--group", "nonsense"]) == 2
    assert "unknown nonsense" in capsys.readouterr().err


def test_every_fault_has_a_unique_name_and_a_known_group() -> None:
    faults = catalogue()
    names = [f.fault for f in faults]
    assert len(set(names)) == len(names)
    assert {f.group for f in faults} == set(GROUPS)
    assert set(QUICK) <= set(names)


def test_the_reacting_rear_driver_brakes_after_the_reaction_time_and_only_the_rear_car() -> None:
    from drive.bench.faults.catalogue import (
        REAR_DECEL_MPS2,
        REAR_REACTION_S,
        _rear_driver_reacts,
    )
    from drive.sim.scenarios import build_scenario

    scripted = build_scenario("lane-change")
    reacting = _rear_driver_reacts(scripted, brake_lights_s=5.0)
    assert [v.s0_m < 0 for v in scripted.traffic] == [True]  # the one rear car
    before, after = scripted.traffic_model(), reacting.traffic_model()
    t_react = 5.0 + REAR_REACTION_S
    # the same car until the reaction, then braking at REAR_DECEL_MPS2 to a stop
    for t in (0.0, 5.0, t_react):
        assert after.states(t)[0].speed_mps == pytest.approx(before.states(t)[0].speed_mps)
    v0 = before.states(t_react)[0].speed_mps
    assert after.states(t_react + 1.0)[0].speed_mps == pytest.approx(v0 - REAR_DECEL_MPS2)
    assert after.states(t_react + v0 / REAR_DECEL_MPS2 + 0.1)[0].speed_mps == 0.0
    assert build_scenario("lane-change").traffic == scripted.traffic  # the row's own is kept


def test_a_perception_outage_withholds_the_obstacle_lists_and_the_car_stops(
    tmp_path: Path,
) -> None:
    from drive.bench.faults.catalogue import OUTAGE_S, catalogue
    from drive.bench.faults.runner import run_fault

    spec = next(f for f in catalogue() if "perception outage" in f.fault)
    row = run_fault(spec, tmp_path)
    # every obstacle list of the outage withheld (the simulator's perception runs at 10 Hz),
    # the route goal and pose still in; nothing to plan from -> fallback -> the stale obstacles
    # stop the car at safety.perception_timeout_s (after the whole 1 s fallback horizon, 1.5 s
    # blind, the lead's unseen braking was hit: min gap -0.33 m)
    assert row.counters["obstacle_lists_withheld"] == round(OUTAGE_S * 10)
    assert row.counters["gate_stops"] == 1
    assert row.counters["gate_faults"] == {"input_stale:obstacles": 1}
    assert "FALLBACK -> STOPPING" in row.detail
    assert row.passed and row.min_gap_m > 0.0
    assert row.frames_lost == 0 and row.counters["command_limit_violations"] == 0


def test_a_figure_a_row_could_not_measure_is_written_as_null(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from drive.bench.fault_types import FaultOutcome

    row = FaultOutcome("sensor", "a row", "x", "x", True, counters={"p99_ms": math.nan})
    doc = {"faults": [row.to_json()], "passed": 1, "failed": 0, "not_run": 0, "wall_s": 1.0}
    monkeypatch.setattr("drive.bench.faults.campaign.run_campaign", lambda *a, **k: ([row], doc))
    assert main(["bench", "faults", "--out", str(tmp_path), "--group", "sensor"]) == 0
    written = json.loads((tmp_path / "faults.json").read_text())
    assert written["faults"][0]["counters"]["p99_ms"] is None
