"""Bus load of classic CAN frames: frame length in bits, with and without bit stuffing.

A classic data frame with an 11-bit ID and ``n`` data bytes has ``47 + 8n`` bits: SOF, ID (11),
RTR, IDE, r0, DLC (4), data, CRC (15), CRC delimiter, ACK slot and delimiter, EOF (7) and the
3-bit intermission. Bit stuffing (a complement bit after five equal bits) covers SOF through the
CRC, ``34 + 8n`` bits; at worst it adds ``floor((34 + 8n - 1) / 4)`` bits (Davis, Burns, Bril,
Lukkien, "Controller Area Network (CAN) schedulability analysis: refuted, revisited and revised",
2007). A 29-bit ID frame has ``67 + 8n`` bits, ``54 + 8n`` of them stuffable.
:func:`stuffed_bits` counts the stuff bits of one actual frame (its CRC-15 included).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

_CRC15_POLY = 0x4599


def frame_bits(dlc: int, *, extended: bool = False, worst_case_stuffing: bool = False) -> int:
    """Bits on the wire of a classic data frame (intermission included).

    Parameters
    ----------
    dlc
        Data bytes, 0..8.
    extended
        29-bit ID (``67 + 8n`` bits unstuffed, ``54 + 8n`` of them stuffable).
    worst_case_stuffing
        Add the largest possible number of stuff bits.
    """
    if not 0 <= dlc <= 8:
        raise ValueError(f"dlc must be 0..8, got {dlc}")
    fixed, stuffable = (67, 54) if extended else (47, 34)
    bits = fixed + 8 * dlc
    if worst_case_stuffing:
        bits += (stuffable + 8 * dlc - 1) // 4
    return bits


def crc15(bits: Iterable[int]) -> int:
    """The CAN CRC-15 (polynomial 0x4599) of a bit sequence."""
    crc = 0
    for bit in bits:
        feedback = bit ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if feedback:
            crc ^= _CRC15_POLY
    return crc


def stuffed_bits(frame_id: int, data: bytes) -> int:
    """Stuff bits the transmitter inserts into this 11-bit data frame (0 .. worst case)."""
    if not 0 <= frame_id <= 0x7FF or len(data) > 8:
        raise ValueError("an 11-bit ID and at most 8 data bytes")
    bits = [0]  # SOF (dominant)
    bits += [(frame_id >> (10 - i)) & 1 for i in range(11)]
    bits += [0, 0, 0]  # RTR, IDE, r0
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    crc = crc15(bits)
    bits += [(crc >> (14 - i)) & 1 for i in range(15)]
    return count_stuff_bits(bits)


def count_stuff_bits(bits: Sequence[int]) -> int:
    """Stuff bits a CAN transmitter inserts into ``bits`` (after every run of five)."""
    if not bits:
        return 0
    stuffed = 0
    run_bit, run = bits[0], 1
    for bit in bits[1:]:
        if bit == run_bit:
            run += 1
        else:
            run_bit, run = bit, 1
        if run == 5:
            # The inserted complement starts a new run of length one.
            stuffed += 1
            run_bit, run = 1 - run_bit, 1
    return stuffed
