"""``amdrive bench tick`` runs and writes its JSON (numbers are not asserted: shared machine)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drive import cli


def test_bench_tick_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = cli.main(["bench", "tick", "--ticks", "300", "--round-trips", "20",
                       "--out", str(tmp_path)])  # fmt: skip
    assert status == 0
    report = json.loads((tmp_path / "bench-tick.json").read_text())
    for name in ("command_path", "publish", "planner_ipc_round_trip"):
        r = report["results"][name]
        assert 0 < r["p50_us"] <= r["p99_us"] <= r["max_us"]
    assert (
        report["results"]["publish"]["published"] + report["results"]["publish"]["dropped"] == 300
    )
    assert "command_path" in capsys.readouterr().out


def test_bench_tick_rejects_tiny_runs() -> None:
    assert cli.main(["bench", "tick", "--ticks", "10"]) == 2
