"""``amdrive bench can`` runs, writes can.json, and its bus load matches the arithmetic."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drive import cli


def test_bench_can_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status = cli.main(["bench", "can", "--out", str(tmp_path), "--frames", "300", "--repeats", "1"])
    assert status == 0
    result = json.loads((tmp_path / "can.json").read_text())
    throughput = result["throughput"]
    for name in ("codec_decode", "monitor_update", "monitor_and_si"):
        assert throughput[name]["median_frames_per_s"] > 0
    amdrive = result["bus_load"]["amdrive"]
    # Five 8-byte commands at 50 Hz: 111 bits nominal, 135 with worst-case stuffing.
    assert amdrive["frames_per_s"] == 250
    assert amdrive["share"]["nominal"] == pytest.approx(250 * 111 / 500_000)
    assert amdrive["share"]["worst_case"] == pytest.approx(250 * 135 / 500_000)
    assert (
        amdrive["share"]["nominal"] < amdrive["share"]["typical"] <= amdrive["share"]["worst_case"]
    )
    vehicle = result["bus_load"]["vehicle"]
    # Four 10 ms frames (two of them the wheel speeds) and two 20 ms frames.
    assert vehicle["frames_per_s"] == 4 * 100 + 2 * 50
    assert "frames/s" in capsys.readouterr().out


def test_bench_can_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["bench", "can", "--frames", "0"]) == 2
    assert "must be > 0" in capsys.readouterr().err
