"""``amdrive bench loop`` runs the daemon against the simulated car and writes its numbers.

Timings are not asserted (shared machine): only that the run happened as described.
"""

from __future__ import annotations

import json
from pathlib import Path

from drive.cli import main


def test_bench_loop_writes_its_numbers(tmp_path: Path) -> None:
    status = main(
        ["bench", "loop", "--duration", "4", "--zenoh-port", "-1", "--out", str(tmp_path)]
    )
    assert status == 0
    result = json.loads((tmp_path / "loop.json").read_text())
    # 4 s at 50 Hz (a round late by more than a period is skipped, and counted)
    assert 198 <= result["command_rounds"] + result["late"]["skipped_rounds"] <= 201
    assert result["gate_states"].get("ENGAGED", 0) > 0  # engaged from 2 s by the driver's button
    assert result["planner"]["accepted"] > 10
    assert result["jitter"]["n"] == result["command_rounds"] - 1
    for key in ("jitter", "lag", "sensor_to_command_latency"):
        assert result[key]["p50_ms"] <= result[key]["p99_ms"] <= result[key]["max_ms"]
    assert 0.0 < result["cpu"]["daemon_percent_of_one_core"]
    assert result["counters"]["rx_rejected"] == 0 and result["counters"]["tx_failed"] == 0
