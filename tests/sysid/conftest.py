"""Fixtures of the sysid tests: the fixture DBC and the shared real data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

FIXTURE_DBC = Path(__file__).resolve().parents[1] / "data" / "sysid_vehicle.dbc"


def shared_data_dir() -> Path:
    """``shared/data`` beside the repository, or ``$AMDRIVE_SHARED_DATA``."""
    env = os.environ.get("AMDRIVE_SHARED_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "shared" / "data"


@pytest.fixture
def dbc_path() -> Path:
    return FIXTURE_DBC


@pytest.fixture
def f1tenth_runs() -> list[Path]:
    """The f1tenth measurement folders in run order; skips when the data is absent."""
    folder = shared_data_dir() / "f1tenth-steps"
    if not folder.is_dir():
        pytest.skip(f"real data not found at {folder} (set AMDRIVE_SHARED_DATA to shared/data)")
    return sorted(folder.glob("measurement_*"), key=lambda p: int(p.name.split("_")[-1]))
