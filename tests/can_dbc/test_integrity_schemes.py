"""Checksum schemes by name: Toyota's byte sum against a real frame and opendbc's definition,
through the codec with Toyota's own DBC (``shared/data/opendbc-toyota``)."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from can_dbc.checksum import CHECKSUMS, toyota_checksum
from can_dbc.codec import Codec, IntegrityConfig
from can_dbc.errors import ChecksumError

TOYOTA = Path(__file__).resolve().parents[3] / "shared" / "data" / "opendbc-toyota"
#: PCM_CRUISE_2 (0x1D3) captured on a Toyota with the cruise main switch on; its checksum byte
#: 0xD2 is the car's
REAL_PCM_CRUISE_2 = bytes.fromhex("00a81d39f80000d2")


def _toyota(name: str) -> Codec:
    if not (TOYOTA / name).is_file():
        pytest.skip(f"{TOYOTA / name} not present")
    db = cantools.database.load_file(str(TOYOTA / name), strict=False)
    return Codec(db, IntegrityConfig(checksum_algorithm="toyota"))


def _opendbc_toyota(address: int, data: bytes) -> int:
    # opendbc's toyota_checksum as written there: length, address bytes, all but the last byte
    s = len(data)
    addr = address
    while addr:
        s += addr & 0xFF
        addr >>= 8
    for i in range(len(data) - 1):
        s += data[i]
    return s & 0xFF


def test_a_real_toyota_frame_checks_and_decodes() -> None:
    codec = _toyota("_toyota_2017.dbc")
    assert toyota_checksum(0x1D3, REAL_PCM_CRUISE_2, 7) == 0xD2
    decoded = codec.decode(0x1D3, REAL_PCM_CRUISE_2)
    assert decoded.message == "PCM_CRUISE_2"
    assert decoded.signals["MAIN_ON"] == 1
    assert decoded.counter is None  # this message has no counter


def test_every_single_bit_flip_of_the_real_frame_is_caught() -> None:
    codec = _toyota("_toyota_2017.dbc")
    for bit in range(64):
        data = bytearray(REAL_PCM_CRUISE_2)
        data[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(ChecksumError):
            codec.decode(0x1D3, bytes(data))


@settings(max_examples=300, derandomize=True)
@given(st.integers(0, 0x7FF), st.binary(min_size=1, max_size=8))
def test_the_toyota_scheme_is_opendbcs(address: int, data: bytes) -> None:
    assert toyota_checksum(address, data, len(data) - 1) == _opendbc_toyota(address, data)


def test_a_toyota_command_round_trips_with_its_six_bit_counter() -> None:
    codec = _toyota("_toyota_adas_standard.dbc")
    values = {"LKA_STATE": 0, "STEER_REQUEST": 1, "SET_ME_1": 1, "STEER_TORQUE_CMD": 300}
    counters = []
    for _ in range(66):
        frame = codec.encode("STEERING_LKA", values)
        assert frame.data[4] == _opendbc_toyota(0x2E4, frame.data)  # what the car's EPS checks
        decoded = codec.decode(frame.frame_id, frame.data)
        assert decoded.signals["STEER_TORQUE_CMD"] == 300
        counters.append(decoded.counter)
    assert counters[:3] == [0, 1, 2] and counters[63:66] == [63, 0, 1]


def test_an_unknown_scheme_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match=r"unknown checksum scheme 'xor'.*crc8_j1850, toyota"):
        IntegrityConfig(checksum_algorithm="xor")
    assert set(CHECKSUMS) == {"crc8_j1850", "toyota"}


def test_a_toyota_log_is_read_with_its_scheme_and_a_corrupt_frame_counted(tmp_path: Path) -> None:
    from sysid.canlog import read_signals
    from sysid.cli import CHECKSUM_SCHEMES

    assert set(CHECKSUM_SCHEMES) == set(CHECKSUMS)  # the CLI offers every scheme
    if not (TOYOTA / "_toyota_2017.dbc").is_file():
        pytest.skip("the Toyota DBC is not present")
    corrupt = bytearray(REAL_PCM_CRUISE_2)
    corrupt[2] ^= 0x10
    lines = [f"({1.0 + 0.1 * k:.6f}) can0 1D3#{REAL_PCM_CRUISE_2.hex().upper()}" for k in range(9)]
    lines.insert(4, f"(1.350000) can0 1D3#{bytes(corrupt).hex().upper()}")
    log = tmp_path / "toyota.log"
    log.write_text("\n".join(lines) + "\n")
    signals, warnings = read_signals(
        log, ["PCM_CRUISE_2.MAIN_ON"], dbc=TOYOTA / "_toyota_2017.dbc", checksum="toyota",
        progress=False,
    )  # fmt: skip
    assert signals["PCM_CRUISE_2.MAIN_ON"].value.tolist() == [1.0] * 9
    assert any("1 frame(s) with a bad checksum dropped (PCM_CRUISE_2 1)" in w for w in warnings)
    # read as the amdrive contract's CRC, every genuine frame fails: the error says so
    from sysid.errors import SignalError

    with pytest.raises(SignalError, match="failed the crc8_j1850 checksum check"):
        read_signals(log, ["PCM_CRUISE_2.MAIN_ON"], dbc=TOYOTA / "_toyota_2017.dbc",
                     progress=False)  # fmt: skip
