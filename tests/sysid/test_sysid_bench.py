"""The benchmark's parts run end to end on tiny sizes (numbers are checked in the bench)."""

from __future__ import annotations

from pathlib import Path

import pytest

from drive import cli as drive_cli
from sysid import bench


def test_bench_parts_on_tiny_sizes(tmp_path: Path) -> None:
    acc = bench.bench_accuracy(2)
    assert acc["steps"] >= 6
    assert 0.0 <= acc["ci95_tau_coverage_pct"] <= 100.0
    so = bench.bench_second_order(1)
    assert so["steps"] == 4
    speed = bench.bench_speed(0.02)
    assert speed["steps_fitted"] >= 2
    assert speed["frames"] > 10_000
    assert bench.bench_real(tmp_path)["skipped"].endswith("not found")


def test_amdrive_bench_sysid_is_registered(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        drive_cli.main(["bench", "sysid", "--help"])
    assert exc.value.code == 0
    assert "--quick" in capsys.readouterr().out
