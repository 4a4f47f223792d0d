"""Frame checksums by name: CRC-8 SAE J1850 (the amdrive DBC's) and Toyota's byte sum.

:data:`CHECKSUMS` maps a scheme's name to its function ``(frame_id, data, checksum_byte) ->
checksum`` (the way python-can names its interfaces): ``IntegrityConfig.checksum_algorithm``
picks one for a codec. A message without a checksum signal is checked by none.

``crc8_j1850``

Polynomial 0x1D, initial value 0xFF, final XOR 0xFF, no reflection (the AUTOSAR
``Crc_CalculateCRC8`` variant); the check value over ``b"123456789"`` is 0x4B. The frame checksum
runs over the 11-bit arbitration ID as two bytes little-endian (``id & 0xFF``, ``id >> 8``)
followed by every data byte except the checksum byte itself, in order.

A 256-entry table makes it one lookup per byte.

``toyota``
    Toyota's checksum (opendbc's ``toyota_checksum``, as the cars' ECUs and panda's Toyota safety
    check it): the 8-bit sum of the frame's length, every byte of its arbitration ID and every
    data byte but the checksum's (the last one in Toyota's DBC).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

POLY = 0x1D
INIT = 0xFF
XOR_OUT = 0xFF


def _build_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ POLY) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


TABLE = _build_table()


def crc8_j1850(data: Iterable[int], crc: int = INIT) -> int:
    """CRC-8 SAE J1850 of ``data``.

    Parameters
    ----------
    data
        Bytes (or any iterable of ints 0..255).
    crc
        Start value; the default is the standard initial value 0xFF.

    Returns
    -------
    int
        The CRC after the final XOR with 0xFF.
    """
    table = TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ XOR_OUT


def frame_checksum(frame_id: int, data: bytes | bytearray, checksum_byte: int) -> int:
    """The checksum of a frame: CRC-8 J1850 over the ID (2 bytes LE) and the other data bytes.

    Parameters
    ----------
    frame_id
        The 11-bit arbitration ID.
    data
        The frame's payload.
    checksum_byte
        Index of the byte that holds the checksum; it is left out of the computation.

    Returns
    -------
    int
        The checksum, 0..255.
    """
    table = TABLE
    crc = table[INIT ^ (frame_id & 0xFF)]
    crc = table[crc ^ ((frame_id >> 8) & 0xFF)]
    for index, byte in enumerate(data):
        if index != checksum_byte:
            crc = table[crc ^ byte]
    return crc ^ XOR_OUT


def toyota_checksum(frame_id: int, data: bytes | bytearray, checksum_byte: int) -> int:
    """Toyota's checksum of a frame: length + ID bytes + the other data bytes, modulo 256."""
    total = len(data)
    address = frame_id
    while address:
        total += address & 0xFF
        address >>= 8
    total += sum(byte for index, byte in enumerate(data) if index != checksum_byte)
    return total & 0xFF


#: a checksum scheme: ``(frame_id, data, checksum_byte) -> checksum`` (0..255)
ChecksumFunction = Callable[[int, bytes | bytearray, int], int]

#: the checksum schemes by name
CHECKSUMS: dict[str, ChecksumFunction] = {
    "crc8_j1850": frame_checksum,
    "toyota": toyota_checksum,
}
#: the schemes whose computation covers an 11-bit ID only (two ID bytes)
ELEVEN_BIT_ONLY = frozenset({"crc8_j1850"})
