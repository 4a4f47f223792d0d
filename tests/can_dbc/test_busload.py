"""CAN frame lengths and bit stuffing."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from can_dbc.busload import count_stuff_bits, crc15, frame_bits, stuffed_bits


def _bits(data: bytes) -> list[int]:
    return [(byte >> (7 - i)) & 1 for byte in data for i in range(8)]


def test_frame_lengths() -> None:
    assert frame_bits(8) == 111
    assert frame_bits(8, worst_case_stuffing=True) == 135
    assert frame_bits(0) == 47 and frame_bits(0, worst_case_stuffing=True) == 55
    assert frame_bits(8, extended=True) == 131
    assert frame_bits(8, extended=True, worst_case_stuffing=True) == 160
    with pytest.raises(ValueError):
        frame_bits(9)


def test_crc15_check_value() -> None:
    assert crc15(_bits(b"123456789")) == 0x059E


@pytest.mark.parametrize(
    ("bits", "stuffed"),
    [
        ([0] * 4 + [1] * 4, 0),
        ([0] * 5, 1),
        ([0] * 10, 2),
        ([0] * 5 + [1] * 4, 2),  # the stuff bit starts the next run of ones
        ([0, 1] * 20, 0),
        ([], 0),
    ],
)
def test_count_stuff_bits(bits: list[int], stuffed: int) -> None:
    assert count_stuff_bits(bits) == stuffed


@settings(max_examples=300, derandomize=True)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_actual_stuffing_within_worst_case(frame_id: int, data: bytes) -> None:
    extra = stuffed_bits(frame_id, data)
    assert 0 <= extra <= frame_bits(len(data), worst_case_stuffing=True) - frame_bits(len(data))
