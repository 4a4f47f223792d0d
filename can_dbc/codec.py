"""Encode and decode frames of a DBC with their rolling counters and checksums.

The packer fills ``COUNTER`` and ``CHECKSUM`` itself (one rolling counter per message), and
rejects a missing, non-finite or out-of-range value instead of clipping it (cantools
``strict=True``). The decoder checks the frame's ID width, length and checksum before it hands
the payload to cantools; counter continuity and timing are the job of
:class:`can_dbc.monitor.ReceptionMonitor`, which keeps the per-message state.

Which signals hold the counter and the checksum is a :class:`IntegrityConfig`; a message without
them is encoded and decoded without these checks (a real car's DBC has many such messages). The
checksum must be one byte-aligned 8-bit signal, computed by the scheme
``IntegrityConfig.checksum_algorithm`` names (CRC-8 SAE J1850 over the 11-bit ID, two bytes
little-endian, and every other data byte by default; Toyota's byte sum; see
:mod:`can_dbc.checksum`).

**Signal not available.** A signal whose value table names a raw value with one of
:attr:`IntegrityConfig.not_available_labels` (``SNA`` by default, as in the amdrive DBC's wheel
speeds, raw 0xFFFF) carries that value when the sender has no reading. cantools would decode it
as a number (655.35 km/h) and, because it is in the value table, would even encode that number
without a range error. So the codec decodes it as NaN and lists the signal in
:attr:`Decoded.unavailable` (NaN cannot pass for a speed: it poisons every mean and sum), and
encodes it only when asked by name (``"SNA"``) or as NaN; a number that lands on the SNA code is
an :class:`~can_dbc.errors.EncodeError` like any other out-of-range value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import NamedTuple, Protocol

import cantools
import cantools.database
from cantools.database.can import Database, Message
from pydantic import BaseModel, ConfigDict, field_validator

from can_dbc.checksum import CHECKSUMS, ELEVEN_BIT_ONLY, ChecksumFunction
from can_dbc.errors import (
    ChecksumError,
    DatabaseError,
    DlcError,
    EncodeError,
    FrameDecodeError,
    UnknownFrameError,
)

#: Flag or-ed into the lookup key of 29-bit IDs (the SocketCAN ``CAN_EFF_FLAG``), so that an
#: 11-bit frame never matches a 29-bit message of the same number.
EXTENDED_FLAG = 0x8000_0000

SignalValue = float | int | bool | str


class FrameLike(Protocol):
    """What the decoder needs of a received frame; :class:`can.Message` has all of it."""

    arbitration_id: int
    data: bytearray
    dlc: int
    is_extended_id: bool
    is_remote_frame: bool
    is_error_frame: bool
    is_fd: bool


class Frame(NamedTuple):
    """An encoded frame: 11- or 29-bit ID and payload."""

    frame_id: int
    data: bytes
    is_extended_id: bool = False


class Decoded(NamedTuple):
    """A decoded frame: message name, physical signal values, and its counter if it has one.

    ``unavailable`` names the signals that carried their "signal not available" code; their
    value in ``signals`` is NaN.
    """

    message: str
    signals: dict[str, float]
    counter: int | None
    unavailable: tuple[str, ...] = ()


class NotAvailable(NamedTuple):
    """A signal's "signal not available" code: raw value, what cantools decodes it to, label."""

    raw: int
    value: float
    label: str


class IntegrityConfig(BaseModel):
    """Names of the counter and checksum signals in the DBC, and the checksum algorithm.

    ``None`` turns a check off: for a DBC whose counter or checksum signals follow another
    scheme (they are then plain payload signals, decoded and encoded like any other).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    counter_signal: str | None = "COUNTER"
    checksum_signal: str | None = "CHECKSUM"
    #: a scheme of :data:`can_dbc.checksum.CHECKSUMS`
    checksum_algorithm: str = "crc8_j1850"
    #: Value-table labels that mean "signal not available" (decoded as NaN, see the module).
    not_available_labels: tuple[str, ...] = ("SNA",)

    @field_validator("checksum_algorithm")
    @classmethod
    def _known_algorithm(cls, name: str) -> str:
        if name not in CHECKSUMS:
            raise ValueError(f"unknown checksum scheme {name!r} (known: {', '.join(CHECKSUMS)})")
        return name


@dataclass(frozen=True, slots=True)
class MessageSpec:
    """One message of the database and where its counter and checksum live."""

    message: Message
    name: str
    frame_id: int
    key: int
    length: int
    cycle_time_ms: int | None
    counter_signal: str | None
    counter_modulo: int
    checksum_signal: str | None
    checksum_byte: int | None
    #: the checksum scheme's function (``None`` with no checksum signal)
    checksum: ChecksumFunction | None
    payload_signals: tuple[str, ...]
    #: Signal -> its "signal not available" code.
    not_available: dict[str, NotAvailable]


def _checksum_byte(message: Message, signal_name: str, algorithm: str) -> int:
    signal = message.get_signal_by_name(signal_name)
    if signal.length != 8 or signal.is_signed or signal.scale != 1 or signal.offset != 0:
        raise DatabaseError(
            f"{message.name}.{signal_name}: a checksum must be an unsigned 8-bit raw signal"
        )
    # Intel signals start at their lowest bit, Motorola ones at their highest (DBC numbering).
    aligned = signal.start % 8 == (0 if signal.byte_order == "little_endian" else 7)
    if not aligned:
        raise DatabaseError(f"{message.name}.{signal_name}: a checksum must fill one whole byte")
    if message.is_extended_frame and algorithm in ELEVEN_BIT_ONLY:
        raise DatabaseError(
            f"{message.name}: the {algorithm} checksum covers an 11-bit ID; 29-bit messages are "
            "not supported"
        )
    return int(signal.start // 8)


def _spec(message: Message, integrity: IntegrityConfig) -> MessageSpec:
    names = {signal.name for signal in message.signals}
    counter = integrity.counter_signal if integrity.counter_signal in names else None
    checksum = integrity.checksum_signal if integrity.checksum_signal in names else None
    modulo = 0
    if counter is not None:
        counter_sig = message.get_signal_by_name(counter)
        if counter_sig.is_signed or counter_sig.scale != 1 or counter_sig.offset != 0:
            raise DatabaseError(f"{message.name}.{counter}: a counter must be unsigned and raw")
        modulo = 1 << counter_sig.length
    payload = tuple(s.name for s in message.signals if s.name not in (counter, checksum))
    labels = set(integrity.not_available_labels)
    not_available: dict[str, NotAvailable] = {}
    for signal in message.signals:
        if signal.name not in payload or not signal.choices:
            continue
        codes = [(raw, str(lab)) for raw, lab in signal.choices.items() if str(lab) in labels]
        if len(codes) > 1:
            raise DatabaseError(
                f"{message.name}.{signal.name}: {len(codes)} 'signal not available' codes"
            )
        if codes:
            raw, label = int(codes[0][0]), codes[0][1]
            # The very conversion cantools decodes with, so the comparison is exact.
            physical = signal.conversion.raw_to_scaled(raw, decode_choices=False)
            if not isinstance(physical, int | float):
                raise DatabaseError(f"{message.name}.{signal.name}: {label} code is not numeric")
            not_available[signal.name] = NotAvailable(raw, float(physical), label)
    return MessageSpec(
        message=message,
        name=message.name,
        frame_id=message.frame_id,
        key=message.frame_id | (EXTENDED_FLAG if message.is_extended_frame else 0),
        length=message.length,
        cycle_time_ms=message.cycle_time,
        counter_signal=counter,
        counter_modulo=modulo,
        checksum_signal=checksum,
        checksum_byte=(
            None
            if checksum is None
            else _checksum_byte(message, checksum, integrity.checksum_algorithm)
        ),
        checksum=None if checksum is None else CHECKSUMS[integrity.checksum_algorithm],
        payload_signals=payload,
        not_available=not_available,
    )


def load_database(path: str | Path) -> Database:
    """Load a DBC strictly (overlapping signals, bad ranges and the like are errors).

    Raises
    ------
    DatabaseError
        The file is missing or is not a valid DBC.
    """
    try:
        db = cantools.database.load_file(str(path), database_format="dbc", strict=True)
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as e:
        raise DatabaseError(f"{path}: {e}") from e
    if not isinstance(db, Database):
        raise DatabaseError(f"{path}: not a CAN database")
    return db


def default_dbc_path() -> Path:
    """Path of the packaged ``amdrive_vehicle.dbc``."""
    return Path(str(resources.files("can_dbc").joinpath("amdrive_vehicle.dbc")))


class Codec:
    """Packer and checked decoder for the messages of one DBC.

    Parameters
    ----------
    db
        A cantools CAN database (see :func:`load_database`).
    integrity
        Names of the counter and checksum signals.

    Notes
    -----
    The rolling counters make :meth:`encode` stateful: use one codec per sending thread.
    :meth:`decode` keeps no state and may be shared.
    """

    def __init__(self, db: Database, integrity: IntegrityConfig | None = None) -> None:
        self.db = db
        self.integrity = integrity or IntegrityConfig()
        self._by_name: dict[str, MessageSpec] = {}
        self._by_key: dict[int, MessageSpec] = {}
        for message in db.messages:
            spec = _spec(message, self.integrity)
            self._by_name[spec.name] = spec
            self._by_key[spec.key] = spec
        self._next_counter: dict[str, int] = dict.fromkeys(self._by_name, 0)

    @classmethod
    def from_file(cls, path: str | Path, integrity: IntegrityConfig | None = None) -> Codec:
        """Load ``path`` strictly and build a codec over it."""
        return cls(load_database(path), integrity)

    @classmethod
    def default(cls) -> Codec:
        """A codec over the packaged ``amdrive_vehicle.dbc``."""
        return cls.from_file(default_dbc_path())

    @property
    def specs(self) -> tuple[MessageSpec, ...]:
        """Every message of the database."""
        return tuple(self._by_name.values())

    def spec(self, name: str) -> MessageSpec:
        """The message called ``name``.

        Raises
        ------
        DatabaseError
            No such message.
        """
        try:
            return self._by_name[name]
        except KeyError:
            raise DatabaseError(f"no message {name!r} in the database") from None

    def spec_for(self, frame_id: int, is_extended_id: bool = False) -> MessageSpec | None:
        """The message with this ID, or None."""
        return self._by_key.get(frame_id | (EXTENDED_FLAG if is_extended_id else 0))

    def encode(self, name: str, values: Mapping[str, SignalValue]) -> Frame:
        """Encode ``values`` into a frame of message ``name`` with the next counter value.

        Parameters
        ----------
        name
            Message name.
        values
            Physical value of every signal except the counter and the checksum. A signal with a
            value table also takes the value's name; a signal with a "not available" code takes
            that name (``"SNA"``) or NaN.

        Returns
        -------
        Frame
            The frame, counter and checksum filled in. The message's counter advances only when
            encoding succeeds.

        Raises
        ------
        EncodeError
            A value is missing, unknown, not finite or outside the signal's DBC range (a number
            on the "not available" code included).
        """
        spec = self.spec(name)
        counter = self._next_counter[name]
        frame = self.encode_with_counter(name, values, counter)
        if spec.counter_signal is not None:
            self._next_counter[name] = (counter + 1) % spec.counter_modulo
        return frame

    def encode_with_counter(
        self, name: str, values: Mapping[str, SignalValue], counter: int
    ) -> Frame:
        """Encode like :meth:`encode` but with an explicit counter value (no rolling state)."""
        spec = self.spec(name)
        unknown = set(values) - set(spec.payload_signals)
        if unknown:
            raise EncodeError(f"{name}: no signal(s) {sorted(unknown)} to set")
        signals: dict[str, SignalValue] = {}
        # A multiplexed message needs only the signals of the selected multiplexer value;
        # cantools checks those.
        multiplexed = spec.message.is_multiplexed()
        for signal_name in spec.payload_signals:
            if signal_name not in values:
                if multiplexed:
                    continue
                raise EncodeError(f"{name}.{signal_name}: missing value")
            value = values[signal_name]
            sna = spec.not_available.get(signal_name)
            if isinstance(value, bool):
                value = int(value)
            elif isinstance(value, float) and math.isnan(value) and sna is not None:
                signals[signal_name] = sna.label  # NaN is how decode reports it: send the code
                continue
            elif isinstance(value, float) and not math.isfinite(value):
                raise EncodeError(f"{name}.{signal_name}: value {value} is not finite")
            if sna is not None and isinstance(value, int | float):
                signal = spec.message.get_signal_by_name(signal_name)
                if signal.conversion.numeric_scaled_to_raw(value) == sna.raw:
                    # cantools skips the range check for value-table codes: we do not.
                    raise EncodeError(
                        f"{name}.{signal_name}: {value} is the 'signal not available' code, "
                        f"outside [{signal.minimum}, {signal.maximum}]; pass "
                        f"{sna.label!r} to send it"
                    )
            signals[signal_name] = value
        if spec.counter_signal is not None:
            if not 0 <= counter < spec.counter_modulo:
                raise EncodeError(f"{name}: counter {counter} outside 0..{spec.counter_modulo - 1}")
            signals[spec.counter_signal] = counter
        if spec.checksum_signal is not None:
            signals[spec.checksum_signal] = 0
        try:
            data = bytearray(spec.message.encode(signals, scaling=True, strict=True))
        except (cantools.database.EncodeError, KeyError, ValueError, TypeError) as e:
            raise EncodeError(f"{name}: {e}") from e
        if spec.checksum_byte is not None and spec.checksum is not None:
            data[spec.checksum_byte] = spec.checksum(spec.frame_id, data, spec.checksum_byte)
        return Frame(spec.frame_id, bytes(data), spec.message.is_extended_frame)

    def decode(
        self, frame_id: int, data: bytes | bytearray, is_extended_id: bool = False
    ) -> Decoded:
        """Decode and verify one frame's payload.

        Parameters
        ----------
        frame_id, data, is_extended_id
            The received frame.

        Returns
        -------
        Decoded
            Message name, physical values (value tables not applied: enums are numbers; a
            "not available" code is NaN and its signal is listed in ``unavailable``), counter.

        Raises
        ------
        UnknownFrameError
            The ID (with its width) is not in the database.
        DlcError
            The payload length is not the message's length.
        ChecksumError
            The checksum byte does not match.
        FrameDecodeError
            cantools could not decode the payload.
        """
        spec = self._by_key.get(frame_id | (EXTENDED_FLAG if is_extended_id else 0))
        if spec is None:
            raise UnknownFrameError(f"unknown frame ID 0x{frame_id:X}")
        return self.decode_spec(spec, data)

    def decode_spec(self, spec: MessageSpec, data: bytes | bytearray) -> Decoded:
        """Decode and verify a payload already matched to ``spec`` (see :meth:`decode`)."""
        if len(data) != spec.length:
            raise DlcError(f"{spec.name}: length {len(data)}, expected {spec.length}")
        index = spec.checksum_byte
        if index is not None and spec.checksum is not None:
            expected = spec.checksum(spec.frame_id, data, index)
            if data[index] != expected:
                raise ChecksumError(
                    f"{spec.name}: checksum 0x{data[index]:02X}, expected 0x{expected:02X}"
                )
        try:
            signals = spec.message.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception as e:  # cantools raises several types on malformed payloads
            raise FrameDecodeError(f"{spec.name}: {e}") from e
        values: dict[str, float] = signals  # type: ignore[assignment]
        counter = None
        if spec.counter_signal is not None:
            counter = int(values.pop(spec.counter_signal))
        if spec.checksum_signal is not None:
            values.pop(spec.checksum_signal, None)
        unavailable: tuple[str, ...] = ()
        if spec.not_available:
            missing = [n for n, sna in spec.not_available.items() if values.get(n) == sna.value]
            if missing:
                for signal_name in missing:
                    values[signal_name] = math.nan
                unavailable = tuple(missing)
        return Decoded(spec.name, values, counter, unavailable)
