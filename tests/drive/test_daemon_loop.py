"""drive.daemon end to end on a virtual bus: the daemon against the simulated car, lock-step.

The car (``drive.sim.vehicle.SimulatedVehicle`` behind ``drive.bench.loop_vehicle.BusVehicle``)
speaks the DBC on the same virtual channel: the daemon sees only CAN frames and the goal/pose
inputs, through the same validation as over Zenoh. The AM-MPC runs inline (simulated clock).
"""

from __future__ import annotations

import json
import math
import socket

import pytest
from drive_daemon_helpers import GOOD_PLANS, MS, WALL0_NS, Bench

from drive.sim.vehicle import DriverEvent, DriverScript
from drive.telemetry import NullPublisher

ACTIVE = ("ENGAGED", "FALLBACK", "STOPPING")


def test_engage_with_the_button_follow_the_lane_then_the_driver_brakes_to_a_stop() -> None:
    driver = DriverScript(
        [
            DriverEvent(t_s=1.0, engage_button=True),
            DriverEvent(t_s=1.2),
            DriverEvent(t_s=12.0, brake_pedal_pct=40.0),
        ]
    )
    with Bench(driver=driver) as b:
        tr = b.run(15.0)
        counters = b.daemon.counters
        last = b.daemon.last_tick
    # nothing engages before the button; the gate and the DBW kit engage on it
    assert all(s not in ACTIVE for s in tr.gate[: tr.at(0.98)])
    engaged = tr.first("ENGAGED")
    assert engaged is not None and 1.0 <= engaged <= 1.1
    assert tr.dbw[tr.at(1.5)] == "ENABLED"
    # follows the lane y = 0 from 0.5 m off: moving, converging, never drifting away
    i12 = tr.at(11.9)
    assert all(s == "ENGAGED" for s in tr.gate[tr.at(1.5) : i12])
    assert tr.speed_mps[i12] > 3.0
    assert abs(tr.y_m[i12]) < 0.35
    assert max(abs(y) for y in tr.y_m[:i12]) < 0.7
    # the driver brakes: disengaged at once, neutral commands, the car stops
    # (the DBW kit lets go on the same pedal: the gate may also see it report disabled: FAULT)
    assert tr.gate[tr.at(12.06)] in ("DISENGAGED", "FAULT")
    assert tr.speed_mps[-1] < 0.1
    assert last is not None and not (
        last.commands.throttle_enable or last.commands.brake_enable or last.commands.steer_enable
    )
    # every frame went through the monitor; plans every 100 ms, all solved
    assert counters.rx_rejected == 0 and counters.tx_failed == 0
    assert counters.plans_accepted >= 140 and counters.planner_failures == 0
    assert counters.late_ticks == 0


def test_sensor_dropout_leads_to_a_controlled_stop() -> None:
    def drop(b: Bench) -> None:
        if b.now_ns == 8_000_000_000:
            b.vehicle.drop.update(("WHEEL_SPEEDS_FRONT", "WHEEL_SPEEDS_REAR"))

    with Bench() as b:
        tr = b.run(14.0, each_ms=drop)
        faults = b.daemon.core.gate.faults
        timeouts = dict(b.daemon.counters.timeouts)
    assert tr.gate[tr.at(7.98)] == "ENGAGED" and tr.speed_mps[tr.at(7.98)] > 3.0
    stop = tr.first("STOPPING", after_s=8.0)
    # wheel_speeds times out after 50 ms: the stop starts within 50 ms + one command period
    # (+ 20 ms: the trace samples the gate every 20 ms, the ticks run 1 ms after the samples)
    assert stop is not None and stop <= 8.0 + 0.05 + 0.02 + 0.02 + 0.001
    assert "input_stale:wheel_speeds" in faults
    assert timeouts.get("WHEEL_SPEEDS_FRONT") == 1 and timeouts.get("WHEEL_SPEEDS_REAR") == 1
    assert tr.speed_mps[-1] < 0.05
    # stopped under the gate's brake ramp (3 m/s^2 from ~5 m/s), then disengaged with the fault
    assert tr.gate[-1] == "FAULT"


def test_one_message_of_a_watchdog_group_that_stops_is_stale_input() -> None:
    # the rear wheel speeds stop while the front ones go on: the group is as fresh as its
    # stalest message, so the stop starts as if both had stopped
    def drop(b: Bench) -> None:
        if b.now_ns == 8_000_000_000:
            b.vehicle.drop.add("WHEEL_SPEEDS_REAR")

    with Bench() as b:
        tr = b.run(9.0, each_ms=drop)
        faults = b.daemon.core.gate.faults
    assert tr.gate[tr.at(7.98)] == "ENGAGED"
    stop = tr.first("STOPPING", after_s=8.0)
    assert stop is not None and stop <= 8.0 + 0.05 + 0.02 + 0.02 + 0.001
    assert "input_stale:wheel_speeds" in faults


def test_the_daemon_names_the_kits_faults_by_its_dbc() -> None:
    with Bench() as b:
        names = b.daemon.core.fault_names
    assert names[5] == "COMMAND_INTEGRITY" and names[1] == "BRAKE"


def test_bad_checksums_are_rejected_counted_and_never_reach_the_core() -> None:
    seen: dict[str, int] = {}

    def corrupt(b: Bench) -> None:
        if b.now_ns == 8_000_000_000:
            seen["before"] = b.daemon.core.counters.frames.get("imu", 0)
            b.vehicle.corrupt.add("IMU")
        if b.now_ns == 8_500_000_000:
            seen["during"] = b.daemon.core.counters.frames.get("imu", 0)
            b.vehicle.corrupt.discard("IMU")

    with Bench() as b:
        tr = b.run(10.0, each_ms=corrupt)
        imu_errors = b.daemon.monitor.message_errors("IMU")
        stats = b.daemon.can_stats()
        counters = b.daemon.counters
    # IMU frames go out every 10 ms: 50 corrupted frames, each counted once, none taken
    assert imu_errors.bad_checksum == 50
    assert stats.rx["IMU"].bad_checksum == 50
    assert counters.rx_rejected == 50
    assert seen["during"] == seen["before"]
    # the IMU input went stale: controlled stop
    assert tr.first("STOPPING", after_s=8.0) is not None
    assert "input_stale:imu" in b.daemon.core.gate.faults


def test_driver_steering_override_disengages_at_once() -> None:
    driver = DriverScript(
        [
            DriverEvent(t_s=1.0, engage_button=True),
            DriverEvent(t_s=1.2),
            DriverEvent(t_s=6.0, steer_torque_nm=5.0),
        ]
    )
    with Bench(driver=driver) as b:
        tr = b.run(7.0)
        counters = b.daemon.core.gate.counters
    assert tr.gate[tr.at(5.98)] == "ENGAGED"
    off = next(t for t, s in zip(tr.t_s, tr.gate, strict=True) if t >= 6.0 and s not in ACTIVE)
    # the first DRIVER_INPUT frame with the torque (<= 20 ms) and the next command tick (20 ms)
    assert off <= 6.0 + 0.04 + 0.001
    assert tr.gate[tr.at(off)] == "DISENGAGED" and counters.overrides == 1
    # no re-engagement without a new press
    assert all(s not in ACTIVE for s in tr.gate[tr.at(off) :])


@pytest.mark.parametrize(
    ("factory", "reason"),
    [
        ("drive_daemon_helpers:raising_planner", "raised"),
        ("drive_daemon_helpers:infeasible_planner", "status infeasible"),
    ],
)
def test_planner_failure_falls_back_on_the_previous_plan_then_stops(
    factory: str, reason: str
) -> None:
    with Bench(planner_factory=factory) as b:
        tr = b.run(11.0)
        d = b.daemon
        problem = d.core.plans.last_problem
        offered = d.core.plans.counters.offered
        counters = d.counters
    # GOOD_PLANS plans at 10 Hz from t = 0.001 s, then every solve fails
    fail_s = GOOD_PLANS / 10.0
    fallback = tr.first("FALLBACK")
    assert fallback is not None and fail_s <= fallback <= fail_s + 0.15
    assert all(s == "ENGAGED" for s in tr.gate[tr.at(1.5) : tr.at(fail_s - 0.05)])
    # the previous plan is followed for the fallback horizon (1 s), then a controlled stop
    stop = tr.first("STOPPING")
    assert stop is not None and 0.95 <= stop - fallback <= 1.05
    assert tr.speed_mps[-1] < 0.05 and "planner_timeout" in d.core.gate.faults
    assert reason in problem
    # failures never reach the plan holder as plans
    assert offered == counters.plans_accepted == GOOD_PLANS
    assert counters.planner_failures >= 60


def test_zenoh_unavailable_the_daemon_runs_without_telemetry_and_counts_it() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        zenoh = {"enabled": True, "external_pose": True, "listen": [f"tcp/127.0.0.1:{port}"]}
        with Bench({"zenoh": zenoh}) as b:
            tr = b.run(3.0)
            d = b.daemon
    assert d.counters.zenoh_unavailable == 1
    assert isinstance(d.publisher, NullPublisher) and str(port) in d.publisher.reason
    assert d.publisher.dropped > 0  # what would have been published, counted
    assert tr.gate[-1] == "ENGAGED"


def test_obstacles_from_the_inputs_are_avoided_and_losing_them_stops_the_car() -> None:
    obstacle_x = 30.0
    ego = (-1.0, 1.0, 3.0)  # planner.Footprint defaults: circles of 1.1 m along the heading
    closest = [math.inf]

    def each_ms(b: Bench) -> None:
        if b.now_ns % (100 * MS) == 0 and b.now_ns <= 9_000_000_000:  # then perception stops
            parked = {"id": "parked", "radius_m": 1.0, "circle_offsets_m": [-1.0, 1.0, 3.0],
                      "trajectory": [{"t_s": 0.0, "x_m": obstacle_x, "y_m": 0.0}]}  # fmt: skip
            msg = {"stamp_ns": WALL0_NS + b.now_ns, "obstacles": [parked]}
            assert b.daemon.submit_input("input/obstacles", json.dumps(msg).encode(), b.now_ns)
        st = b.car.state
        c, s = math.cos(st.heading_rad), math.sin(st.heading_rad)
        for e in ego:
            for o in (-1.0, 1.0, 3.0):
                d = math.hypot(st.x_m + e * c - (obstacle_x + o), st.y_m + e * s)
                closest[0] = min(closest[0], d)

    with Bench() as b:
        tr = b.run(12.0, each_ms=each_ms)
        no_request = dict(b.daemon.core.counters.no_request)
        counters = b.daemon.counters
    # around the parked car, circles never overlapping (1.1 m + 1.0 m)
    assert max(tr.x_m) > obstacle_x + 4.0 and max(tr.y_m) > 1.5
    assert closest[0] > 2.1
    # driving while perception is alive: engaged, at most a brief fallback on the previous
    # plan when one solve fails (the planner can hit its iteration cap in this scene)
    driving = tr.gate[tr.at(1.5) : tr.at(9.4)]
    assert set(driving) <= {"ENGAGED", "FALLBACK"}
    assert driving.count("FALLBACK") <= 0.05 * len(driving)
    assert counters.plans_accepted >= 80
    # perception went silent at 9 s: stale after zenoh.input_max_age_s 0.5 s (simulated clock),
    # nothing planned blind, fallback on the last plan; at safety.perception_timeout_s 1 s the
    # controlled stop (not after the whole 1 s fallback horizon)
    assert no_request.get("obstacles stale", 0) > 0
    fallback = tr.first("FALLBACK", after_s=9.0)
    assert fallback is not None and 9.5 <= fallback <= 9.7
    stop = tr.first("STOPPING", after_s=9.0)
    assert stop is not None and 10.0 <= stop <= 10.2
    assert "input_stale:obstacles" in b.daemon.core.gate.faults


def test_the_exit_summary_counts_the_inputs_of_either_path() -> None:
    # Zenoh's subscription feeds the input store itself; submit_input is the other way in
    with Bench() as bench:
        bench.run(0.5)  # five goals through submit_input
        goal = json.dumps(bench.goal()).encode()
        assert bench.daemon.inputs.offer("input/goal", goal)  # as the Zenoh subscription does
        assert not bench.daemon.inputs.offer("input/goal", b"{")
        counters = bench.daemon.exit_summary()["counters"]
        stats = bench.daemon.inputs.stats()
    assert counters["inputs_accepted"] == sum(stats.accepted.values())
    assert stats.accepted["input/goal"] == 6
    assert counters["inputs_rejected"] == 1
