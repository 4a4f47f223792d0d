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
