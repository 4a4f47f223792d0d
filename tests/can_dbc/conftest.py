"""Shared fixtures of the can_dbc tests."""

from __future__ import annotations

import pytest

from can_dbc.codec import Codec


@pytest.fixture
def codec() -> Codec:
    return Codec.default()
