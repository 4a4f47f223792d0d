"""CRC-8 SAE J1850 against its check value and an independent implementation."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from can_dbc.checksum import crc8_j1850, frame_checksum


def _bitwise_crc8(data: bytes) -> int:
    # Straight from the definition: MSB first, poly 0x1D, init 0xFF, xor-out 0xFF.
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc ^ 0xFF


def test_check_value() -> None:
    assert crc8_j1850(b"123456789") == 0x4B
    # AUTOSAR SWS_Crc example values for CRC8 SAE J1850.
    assert crc8_j1850(bytes(4)) == 0x59
    assert crc8_j1850(bytes([0xF2, 0x01, 0x83])) == 0x37
    assert crc8_j1850(bytes([0xFF] * 4)) == 0x74


@settings(max_examples=300, derandomize=True)
@given(st.binary(max_size=16))
def test_table_matches_bitwise_definition(data: bytes) -> None:
    assert crc8_j1850(data) == _bitwise_crc8(data)


@settings(max_examples=200, derandomize=True)
@given(
    st.integers(0, 0x7FF),
    st.binary(min_size=8, max_size=8),
    st.integers(0, 7),
)
def test_frame_checksum_covers_id_and_other_bytes(frame_id: int, data: bytes, index: int) -> None:
    covered = bytes([frame_id & 0xFF, frame_id >> 8]) + data[:index] + data[index + 1 :]
    assert frame_checksum(frame_id, data, index) == _bitwise_crc8(covered)


def test_matches_crccheck_if_installed() -> None:
    import pytest

    crc = pytest.importorskip("crccheck.crc", reason="crccheck not installed")
    for data in (b"", b"\x00", b"123456789", bytes(range(256))):
        assert crc8_j1850(data) == crc.Crc8SaeJ1850.calc(data)
