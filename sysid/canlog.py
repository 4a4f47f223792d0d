"""Read step-response data from CAN logs through a DBC, with their counters and checksums.

Logs are read with python-can's readers (``can.LogReader``: ``.log`` candump, ``.asc``,
``.blf``, ``.trc``, ``.csv``, ``.mf4``, ``.db``, each optionally ``.gz``) and decoded with
:class:`can_dbc.codec.Codec` over the messages named; the other frames are skipped. Unreadable
lines of ``.log`` and python-can ``.csv`` logs are found, counted and named by line; the other
formats follow their python-can reader (the ``.asc`` reader skips lines it does not recognise,
a corrupt ``.blf`` object ends the read with an error).

**Counters and checksums.** A message with the amdrive contract's ``COUNTER`` and ``CHECKSUM``
signals (CRC-8 SAE J1850 over the ID and bytes 0..6, see :mod:`can_dbc.checksum`) is checked
frame by frame: a frame with a bad checksum is dropped, and a counter that does not advance by
one between two good frames (frames lost before the logger, or a sender repeating itself) is
counted; both are reported as warnings with their counts. Messages without these signals are
read as they are. ``check_integrity=False`` (``--no-integrity-check``) turns the check off for
a DBC whose counters or checksums follow another scheme; a log in which most frames of a
message fail the check is an error that says so.

**Signals from several messages.** The response may average signals of different messages
(the four wheel speeds come in ``WHEEL_SPEEDS_FRONT`` and ``WHEEL_SPEEDS_REAR``). The latest
value of each signal is held; a response sample is taken when every response message has
delivered a new frame since the previous sample, stamped with the frame that completed the set,
so no frame's value is used twice and none is older than the others by more than
:data:`MAX_SKEW_CYCLES` of the messages' cycle time (else the sample is skipped and counted).
A signal that carries its "signal not available" code (``SNA``, see :mod:`can_dbc.codec`)
is never averaged in: samples are skipped, and counted, until it is available again.
"""

from __future__ import annotations

import io
import os
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sysid.errors import LogReadError, SignalError
from sysid.readers import (
    DEFAULT_COMMAND,
    DEFAULT_RESPONSE,
    PROGRESS_MIN_BYTES,
    BadLines,
    Signal,
    StepLog,
    check_increasing,
    check_speeds,
    default_dbc_path,
    unit_factor,
)

_PY_CAN_CSV_HEADER = "timestamp,arbitration_id"
#: A response sample whose frames lie further apart than this many cycle times is skipped.
MAX_SKEW_CYCLES = 2.0
#: Cycle time assumed for a response message without ``GenMsgCycleTime`` in the DBC.
DEFAULT_CYCLE_S = 0.1


@dataclass(frozen=True)
class SignalRef:
    """``MESSAGE.SIGNAL`` as named on the command line."""

    message: str
    signal: str

    @classmethod
    def parse(cls, text: str) -> SignalRef:
        message, dot, signal = text.strip().partition(".")
        if not dot or not message or not signal:
            raise SignalError(f"signal {text!r}: expected MESSAGE.SIGNAL, e.g. {DEFAULT_COMMAND}")
        return cls(message, signal)

    def __str__(self) -> str:
        return f"{self.message}.{self.signal}"


class _CountingLines:
    """A text file that counts the lines handed out, so a reader's error names its line."""

    def __init__(self, file: io.TextIOBase) -> None:
        self._file = file
        self.lineno = 0
        self.last_line = ""

    def __iter__(self) -> _CountingLines:
        return self

    def __next__(self) -> str:
        line = next(self._file)
        self.lineno += 1
        self.last_line = line
        return str(line)

    def readline(self, size: int = -1) -> str:
        line = self._file.readline(size)
        if line:
            self.lineno += 1
            self.last_line = str(line)
        return str(line)

    def close(self) -> None:
        self._file.close()


def _iter_can_frames(path: Path, bad: BadLines) -> Iterator[Any]:
    """Frames of a CAN log; for line formats an unreadable line is counted and skipped."""
    import can

    suffix = path.suffix.lower()
    if suffix in (".log", ".csv"):
        # Each line of these formats is independent: after an unreadable line a fresh reader
        # continues on the same open file, so every bad line is found and counted.
        reader_cls = can.CanutilsLogReader if suffix == ".log" else can.CSVReader
        try:
            raw = path.open("r", encoding="utf-8", errors="replace")
        except OSError as e:
            raise LogReadError(f"{path}: cannot open: {e.strerror or e}") from e
        lines = _CountingLines(raw)
        try:
            if suffix == ".csv":
                header = lines.readline()
                if not header.startswith(_PY_CAN_CSV_HEADER):
                    raise LogReadError(
                        f"{path}: not a python-can CSV log (header {header.strip()[:60]!r}); "
                        "for a table of time/command/response columns use --format table"
                    )
            while True:
                # CSVReader skips one header line itself: give it back the one consumed.
                source = _Prepend(header, lines) if suffix == ".csv" else lines
                try:
                    yield from reader_cls(source)  # type: ignore[arg-type]
                    return
                except (ValueError, IndexError, TypeError) as e:
                    bad.add(f"line {lines.lineno}: {lines.last_line.strip()[:60]!r} ({e})")
        finally:
            raw.close()
    else:
        try:
            reader = can.LogReader(path)
        except Exception as e:  # the readers raise their own parse errors (BLFParseError, ...)
            raise LogReadError(f"{path}: cannot open as a CAN log: {e}") from e
        try:
            yield from reader
        except Exception as e:  # a binary reader gives up on a corrupt object: keep position
            raise LogReadError(f"{path}: unreadable CAN log: {type(e).__name__}: {e}") from e
        finally:
            reader.stop()


class _Prepend:
    """Iterate ``first`` and then the lines of ``rest``."""

    def __init__(self, first: str, rest: _CountingLines) -> None:
        self._first: str | None = first
        self._rest = rest

    def __iter__(self) -> _Prepend:
        return self

    def __next__(self) -> str:
        if self._first is not None:
            line, self._first = self._first, None
            return line
        return next(self._rest)

    def close(self) -> None:
        self._rest.close()


@dataclass
class _MessageStats:
    """What the integrity check found in the frames of one message."""

    good: int = 0
    bad_checksum: int = 0
    counter_jumps: int = 0
    last_counter: int | None = None


@dataclass
class _Response:
    """Latest value of each response signal, and which messages delivered since the last sample.

    ``names`` maps each response message to its signals; a sample is complete when every
    message is in ``fresh``.
    """

    names: dict[str, list[str]]
    max_skew_s: float
    latest: dict[str, float] = field(default_factory=dict)
    stamp: dict[str, float] = field(default_factory=dict)
    fresh: set[str] = field(default_factory=set)
    t: list[float] = field(default_factory=list)
    v: list[float] = field(default_factory=list)
    skipped_unavailable: int = 0
    skipped_skew: int = 0

    def take(self, message: str, t_s: float, signals: dict[str, float]) -> None:
        for name in self.names[message]:
            self.latest[f"{message}.{name}"] = signals[name]
        self.stamp[message] = t_s
        self.fresh.add(message)
        if len(self.fresh) < len(self.names):
            return
        if t_s - min(self.stamp.values()) > self.max_skew_s:
            # A message stalled: its frame is too old to pair with the others. The recent
            # ones stay fresh for the stalled message's next frame.
            self.skipped_skew += 1
            self.fresh = {m for m, s in self.stamp.items() if t_s - s <= self.max_skew_s}
            return
        self.fresh.clear()
        values = list(self.latest.values())
        if any(np.isnan(values)):  # a signal is not available (SNA): never averaged in
            self.skipped_unavailable += 1
            return
        self.t.append(t_s)
        self.v.append(sum(values) / len(values))


def read_can_log(
    path: str | os.PathLike[str],
    *,
    dbc: str | os.PathLike[str] | None = None,
    command: str = DEFAULT_COMMAND,
    response: Sequence[str] = DEFAULT_RESPONSE,
    skip_bad_lines: bool = False,
    check_integrity: bool = True,
    checksum: str = "crc8_j1850",
    progress: bool = True,
) -> StepLog:
    """Read a CAN log and decode the command and response signals with a DBC.

    Parameters
    ----------
    path
        Log in any format python-can reads.
    dbc
        DBC file; default the vehicle DBC shipped in :mod:`can_dbc`.
    command
        ``MESSAGE.SIGNAL`` of the commanded speed.
    response
        One or more ``MESSAGE.SIGNAL`` (of one or several messages) of the measured speed,
        averaged (e.g. the four wheel speeds); see the module for how messages are combined.
    skip_bad_lines
        Count unreadable lines as a warning instead of failing.
    check_integrity
        Check the counters and checksums of messages that have them (see the module).
    checksum
        The checksum scheme (:data:`can_dbc.checksum.CHECKSUMS`: ``crc8_j1850``, ``toyota``).
    progress
        Show a progress bar for long logs (only when stderr is a terminal).

    Raises
    ------
    LogReadError, SignalError, TimestampError
    """
    path = Path(path)
    dbc_path, db = _load_dbc(path, dbc)

    cmd_ref = SignalRef.parse(command)
    resp_refs = [SignalRef.parse(r) for r in response]
    if not resp_refs:
        raise SignalError("no response signal given")
    if len(set(resp_refs)) != len(resp_refs):
        raise SignalError("a response signal is named twice: " + ", ".join(map(str, resp_refs)))
    cmd_msg = _message(db, cmd_ref, dbc_path)
    resp_msgs = {r.message: _message(db, r, dbc_path) for r in resp_refs}
    cmd_unit = cmd_msg.get_signal_by_name(cmd_ref.signal).unit or ""
    cmd_factor, cmd_warn = unit_factor(cmd_unit, str(cmd_ref))
    resp_units = {resp_msgs[r.message].get_signal_by_name(r.signal).unit or "" for r in resp_refs}
    if len(resp_units) != 1:
        raise SignalError(f"response signals have different units {sorted(resp_units)}")
    resp_unit = resp_units.pop()
    resp_factor, resp_warn = unit_factor(resp_unit, str(resp_refs[0]))
    warnings = [w for w in (cmd_warn, resp_warn) if w]

    messages = list({m.name: m for m in (cmd_msg, *resp_msgs.values())}.values())
    cycles = [
        m.cycle_time / 1000.0 if m.cycle_time else DEFAULT_CYCLE_S for m in resp_msgs.values()
    ]
    resp = _Response(
        {name: [r.signal for r in resp_refs if r.message == name] for name in resp_msgs},
        max_skew_s=MAX_SKEW_CYCLES * max(cycles),
    )
    cmd_t: list[float] = []
    cmd_v: list[float] = []
    cmd_unavailable = 0

    def take(name: str, t_s: float, decoded: Any) -> None:
        nonlocal cmd_unavailable
        if name == cmd_msg.name:
            if cmd_ref.signal in decoded.unavailable:
                cmd_unavailable += 1
            else:
                cmd_t.append(t_s)
                cmd_v.append(float(decoded.signals[cmd_ref.signal]))
        if name in resp_msgs:
            resp.take(name, t_s, decoded.signals)

    warnings += _scan(
        path,
        dbc_path,
        messages,
        take,
        skip_bad_lines=skip_bad_lines,
        check_integrity=check_integrity,
        checksum=checksum,
        progress=progress,
    )
    if cmd_unavailable:
        warnings.append(
            f"{path}: {cmd_unavailable} {cmd_ref} value(s) 'not available' (SNA) skipped"
        )
    if resp.skipped_unavailable:
        warnings.append(
            f"{path}: {resp.skipped_unavailable} response sample(s) skipped while a response "
            "signal was 'not available' (SNA)"
        )
    if resp.skipped_skew:
        warnings.append(
            f"{path}: {resp.skipped_skew} response sample(s) skipped: the latest frames of "
            f"{', '.join(resp_msgs)} were more than {resp.max_skew_s:.3f} s apart"
        )
    command_sig = Signal(
        str(cmd_ref), np.asarray(cmd_t, float), np.asarray(cmd_v, float) * cmd_factor, "m/s"
    )
    response_name = (
        str(resp_refs[0]) if len(resp_refs) == 1 else f"mean({', '.join(map(str, resp_refs))})"
    )
    response_sig = Signal(
        response_name, np.asarray(resp.t, float), np.asarray(resp.v, float) * resp_factor, "m/s"
    )
    for sig in (command_sig, response_sig):
        if not sig.t_s.size:
            raise SignalError(f"{path}: no usable sample of {sig.name} (see the warnings)")
        check_increasing(sig.t_s, sig.name, str(path))
        check_speeds(sig, str(path))
    return StepLog(str(path), command_sig, response_sig, tuple(warnings))


def _scan(
    path: Path,
    dbc_path: Path,
    messages: Sequence[Any],
    take: Callable[[str, float, Any], None],
    *,
    skip_bad_lines: bool,
    check_integrity: bool,
    checksum: str,
    progress: bool,
) -> list[str]:
    """One pass over a log: every good frame of ``messages`` decoded and handed to
    ``take(message name, t_s, decoded)``; returns the warnings (see the module: bad lines,
    undecodable and error frames, checksums, counter jumps).

    Raises
    ------
    LogReadError, SignalError
        The log cannot be read, has no frames, a message has none or fails most checksums.
    """
    from cantools.database.can import Database
    from pydantic import ValidationError

    from can_dbc.codec import Codec, IntegrityConfig
    from can_dbc.errors import ChecksumError, DatabaseError, FrameError

    # Only the messages read are checked: a foreign DBC's other messages do not matter.
    try:
        integrity = (
            IntegrityConfig(checksum_algorithm=checksum)
            if check_integrity
            else IntegrityConfig(counter_signal=None, checksum_signal=None)
        )
    except ValidationError as e:  # an unknown scheme: said in the validator's words
        message = str(e.errors()[0]["msg"]).removeprefix("Value error, ")
        raise SignalError(f"--checksum: {message}") from e
    try:
        codec = Codec(Database(messages=list(messages)), integrity)
    except DatabaseError as e:
        raise SignalError(
            f"{dbc_path}: cannot check counters/checksums: {e}; --no-integrity-check reads "
            "the log without the check"
        ) from e
    specs = {(m.frame_id, bool(m.is_extended_frame)): codec.spec(m.name) for m in messages}
    stats = {m.name: _MessageStats() for m in messages}
    msg_t: dict[str, list[float]] = {m.name: [] for m in messages}
    bad = BadLines()
    undecodable = 0
    error_frames = 0
    frames = 0
    warnings: list[str] = []

    bar = None
    if progress and path.stat().st_size >= PROGRESS_MIN_BYTES:
        from tqdm import tqdm

        bar = tqdm(desc=path.name, unit=" frames", unit_scale=True, disable=None, leave=False)
    try:
        for frame in _iter_can_frames(path, bad):
            frames += 1
            if bar is not None and frames % 20_000 == 0:
                bar.update(20_000)
            if frame.is_error_frame or frame.is_remote_frame:
                error_frames += frame.is_error_frame
                continue
            spec = specs.get((frame.arbitration_id, bool(frame.is_extended_id)))
            if spec is None:
                continue
            st = stats[spec.name]
            try:
                decoded = codec.decode_spec(spec, frame.data)
            except ChecksumError:
                st.bad_checksum += 1
                st.last_counter = None  # the next good frame re-synchronises the counter
                continue
            except FrameError:  # wrong length, cantools could not decode
                undecodable += 1
                continue
            st.good += 1
            if decoded.counter is not None:
                last = st.last_counter
                if last is not None and decoded.counter != (last + 1) % spec.counter_modulo:
                    st.counter_jumps += 1
                st.last_counter = decoded.counter
            t_s = float(frame.timestamp)
            msg_t[spec.name].append(t_s)
            take(spec.name, t_s, decoded)
    finally:
        if bar is not None:
            bar.close()

    if bad.count:
        if not skip_bad_lines:
            raise LogReadError(f"{path}: {bad.describe()}; --skip-bad-lines skips them")
        warnings.append(f"{path}: skipped {bad.describe()}")
    if frames == 0:
        raise LogReadError(f"{path}: no CAN frames in the log")
    names = "/".join(m.name for m in messages)
    if undecodable:
        warnings.append(
            f"{path}: {undecodable} frame(s) of {names} did not decode "
            "with the DBC (wrong length?) and were skipped"
        )
    if error_frames:
        warnings.append(f"{path}: {error_frames} CAN error frame(s) ignored")
    warnings += _integrity_warnings(path, stats)
    for m in messages:
        st = stats[m.name]
        if st.bad_checksum > st.good:
            # A few corrupt frames are a bad bus; most of them are another checksum scheme.
            raise SignalError(
                f"{path}: {st.bad_checksum} of {st.bad_checksum + st.good} frame(s) of {m.name} "
                f"(0x{m.frame_id:03X}) failed the {checksum} checksum check; if this DBC's "
                "checksums follow another scheme, --checksum names it (toyota) and "
                "--no-integrity-check reads the log without the check"
            )
        if st.good == 0:
            raise SignalError(
                f"{path}: no frame of {m.name} (0x{m.frame_id:03X}) in {frames} frames; "
                "is this the right DBC and log?"
            )
    for m in messages:
        check_increasing(np.asarray(msg_t[m.name], float), m.name, str(path))
    return warnings


def read_signals(
    path: str | os.PathLike[str],
    signals: Sequence[str],
    *,
    dbc: str | os.PathLike[str] | None = None,
    skip_bad_lines: bool = False,
    check_integrity: bool = True,
    checksum: str = "crc8_j1850",
    progress: bool = True,
) -> tuple[dict[str, Signal], list[str]]:
    """Every ``MESSAGE.SIGNAL`` of ``signals`` as its own series (each frame's value, in the
    DBC's unit, the frames of its message checked as :func:`read_can_log` checks them; a
    value that is "not available" is left out and counted), and the warnings.

    Raises
    ------
    LogReadError, SignalError
        As :func:`read_can_log`; a signal the DBC does not have names the DBC's signals.
    """
    path = Path(path)
    dbc_path, db = _load_dbc(path, dbc)
    refs = [SignalRef.parse(r) for r in signals]
    if len(set(refs)) != len(refs):
        raise SignalError("a signal is named twice: " + ", ".join(map(str, refs)))
    by_message: dict[str, Any] = {}
    for ref in refs:
        by_message.setdefault(ref.message, _message(db, ref, dbc_path))
    series: dict[SignalRef, tuple[list[float], list[float]]] = {r: ([], []) for r in refs}
    wanted: dict[str, list[SignalRef]] = {}
    for ref in refs:
        wanted.setdefault(ref.message, []).append(ref)
    unavailable: dict[SignalRef, int] = dict.fromkeys(refs, 0)

    def take(name: str, t_s: float, decoded: Any) -> None:
        for ref in wanted[name]:
            if ref.signal in decoded.unavailable:
                unavailable[ref] += 1
                continue
            t, v = series[ref]
            t.append(t_s)
            v.append(float(decoded.signals[ref.signal]))

    warnings = _scan(
        path,
        dbc_path,
        list(by_message.values()),
        take,
        skip_bad_lines=skip_bad_lines,
        check_integrity=check_integrity,
        checksum=checksum,
        progress=progress,
    )
    for ref, n in unavailable.items():
        if n:
            warnings.append(f"{path}: {n} {ref} value(s) 'not available' (SNA) skipped")
    out = {}
    for ref in refs:
        t, v = series[ref]
        unit = by_message[ref.message].get_signal_by_name(ref.signal).unit or ""
        out[str(ref)] = Signal(str(ref), np.asarray(t, float), np.asarray(v, float), unit)
    return out, warnings


def _load_dbc(path: Path, dbc: str | os.PathLike[str] | None) -> tuple[Path, Any]:
    """The DBC's path and database (default: the vehicle DBC of :mod:`can_dbc`)."""
    import cantools

    dbc_path = Path(dbc) if dbc is not None else default_dbc_path()
    if not dbc_path.is_file():
        raise LogReadError(
            f"DBC {dbc_path} not found" + ("" if dbc is not None else " (the default); use --dbc")
        )
    try:
        db = cantools.database.load_file(str(dbc_path), strict=False)
    except Exception as e:  # cantools raises parser-specific errors
        raise LogReadError(f"{dbc_path}: cannot load DBC: {e}") from e
    if not path.is_file():
        raise LogReadError(f"{path}: no such file")
    return dbc_path, db


def _integrity_warnings(path: Path, stats: dict[str, _MessageStats]) -> list[str]:
    out = []
    checks = {n: s.bad_checksum for n, s in stats.items() if s.bad_checksum}
    if checks:
        out.append(
            f"{path}: {sum(checks.values())} frame(s) with a bad checksum dropped ("
            + ", ".join(f"{n} {c}" for n, c in checks.items())
            + ")"
        )
    jumps = {n: s.counter_jumps for n, s in stats.items() if s.counter_jumps}
    if jumps:
        out.append(
            f"{path}: {sum(jumps.values())} counter jump(s) ("
            + ", ".join(f"{n} {c}" for n, c in jumps.items())
            + "): frames lost before the logger, or a sender repeating itself"
        )
    return out


def _message(db: Any, ref: SignalRef, dbc_path: Path) -> Any:
    try:
        message = db.get_message_by_name(ref.message)
    except KeyError as e:
        names = ", ".join(sorted(m.name for m in db.messages)[:20])
        raise SignalError(
            f"unknown message {ref.message!r} in {dbc_path} (messages: {names})"
        ) from e
    try:
        message.get_signal_by_name(ref.signal)
    except KeyError as e:
        names = ", ".join(s.name for s in message.signals)
        raise SignalError(
            f"unknown signal {ref.signal!r} in message {ref.message} of {dbc_path} "
            f"(signals: {names})"
        ) from e
    return message
