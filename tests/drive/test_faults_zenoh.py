"""Zenoh trouble with real processes: the simulator's peer gone and back, the daemon's listen
port taken (``drive.bench.faults_zenoh``, about 45 s).

What is asserted is what must hold on any machine: the stale inputs lead to FALLBACK and then
the controlled stop, in that order and after the close; the car stops without a collision and
is not driven again while the peer is gone; the same daemon takes the new session's inputs
(it engages on a new press, never without one), and a 200 ms blip leaves the car in control;
without its listen port the daemon runs, counts it and refuses to engage. The times (close to
stale detection, to standstill) are printed, not asserted: the machine is shared.
"""

from __future__ import annotations

import json
import math

import pytest

from drive.bench.fault_types import FaultOutcome
from drive.bench.faults_zenoh import run_zenoh_faults


@pytest.fixture(scope="module")
def rows(tmp_path_factory: pytest.TempPathFactory) -> dict[str, FaultOutcome]:
    out = tmp_path_factory.mktemp("zenoh-faults")
    got = run_zenoh_faults(out, quick=True)
    for row in got:
        print(json.dumps(row.to_json(), default=str)[:800])
    assert (out / "zenoh_faults.json").exists()
    assert {r.group for r in got} == {"zenoh"}
    return {r.fault.split(" (")[0]: r for r in got}


@pytest.mark.slow
def test_peer_gone_the_stale_inputs_stop_the_car_without_a_collision(
    rows: dict[str, FaultOutcome],
) -> None:
    row = rows["Zenoh peer gone while engaged"]
    c = row.counters
    assert row.passed, row
    # stale obstacles: no planning request (FALLBACK), then the stop at
    # safety.perception_timeout_s
    fallback = c["gone_to_fallback_s"]
    assert math.isnan(fallback) or 0.0 <= fallback < c["gone_to_stopping_s"]
    assert 0.0 <= c["gone_to_stopping_s"] < c["gone_to_standstill_s"]
    assert row.min_gap_m > 0.0 and not c["re_engaged_while_gone"]
    assert c["obstacles_accepted_while_gone"] == 0  # the daemon got nothing meanwhile
    assert c["sim_zenoh"]["withheld"] > 0 and len(c["sim_zenoh"]["outages"]) == 2
    assert math.isclose(row.time_to_safe_s, c["gone_to_standstill_s"])


@pytest.mark.slow
def test_peer_back_the_same_daemon_engages_only_on_a_new_press(
    rows: dict[str, FaultOutcome],
) -> None:
    row = rows["Zenoh peer back"]
    c = row.counters
    assert c["heartbeats_back_unpressed"] > 0 and not c["engaged_unpressed"]
    assert row.passed, row
    assert c["presses_after_back"] >= 1 and c["drove_after"]
    assert c["back_to_inputs_accepted_s"] > 0.0  # the daemon counted the new session's inputs


@pytest.mark.slow
def test_a_blip_shorter_than_the_input_age_leaves_the_car_in_control(
    rows: dict[str, FaultOutcome],
) -> None:
    row = rows["Zenoh peer gone for 200 ms while engaged, then back"]
    assert row.passed, row
    assert row.counters["back_to_inputs_accepted_s"] > 0.0


@pytest.mark.slow
def test_listen_port_taken_the_daemon_runs_without_zenoh_and_counts_it(
    rows: dict[str, FaultOutcome],
) -> None:
    row = rows["the daemon's Zenoh listen port taken by another process"]
    c = row.counters
    assert c["zenoh_unavailable"] == 1 and c["exit_status"] == 0 and c["heartbeats"] > 0
    assert row.passed, row
