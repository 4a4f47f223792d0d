"""Read step-response data: CAN logs through a DBC, plain CSV/TSV tables, the shared-data layout.

Every reader returns a :class:`StepLog`: the command and the response as two sampled signals
in SI units (m/s for speeds), each with strictly increasing timestamps, plus the warnings about
partial problems met on the way (frames that did not decode, ...). Problems that make the input
unusable raise a :class:`~sysid.errors.SysidInputError` subclass naming the file and line.

CAN logs are read with python-can's readers (``can.LogReader``: ``.log`` candump, ``.asc``,
``.blf``, ``.trc``, ``.csv``, ``.mf4``, ``.db``, each optionally ``.gz``) and decoded with
cantools; only the frames of the messages named are decoded. Unreadable lines of ``.log`` and
python-can ``.csv`` logs are found, counted and named by line; the other formats follow their
python-can reader (the ``.asc`` reader skips lines it does not recognise, a corrupt ``.blf``
object ends the read with an error).
"""

from __future__ import annotations

import importlib.resources
import io
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from sysid.errors import LogReadError, SignalError, TimestampError

FloatArray = NDArray[np.float64]

#: Factor from a unit (as written in DBCs and on the command line) to SI.
SPEED_UNITS_TO_SI: dict[str, float] = {
    "m/s": 1.0,
    "mps": 1.0,
    "km/h": 1.0 / 3.6,
    "kph": 1.0 / 3.6,
    "kmh": 1.0 / 3.6,
    "mph": 0.44704,
    "ft/s": 0.3048,
}
TIME_UNITS_TO_S: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}

#: Default signals: the amdrive CAN contract (CONTRACT.md).
DEFAULT_COMMAND = "AMD_CONTROL_STATUS.SPEED_SETPOINT"
DEFAULT_RESPONSE = (
    "WHEEL_SPEEDS.WHEEL_SPEED_FL",
    "WHEEL_SPEEDS.WHEEL_SPEED_FR",
    "WHEEL_SPEEDS.WHEEL_SPEED_RL",
    "WHEEL_SPEEDS.WHEEL_SPEED_RR",
)
CAN_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".mf4", ".db")
#: Logs larger than this show a progress bar (when stderr is a terminal).
PROGRESS_MIN_BYTES = 2_000_000
_PY_CAN_CSV_HEADER = "timestamp,arbitration_id"


@dataclass(frozen=True)
class Signal:
    """A sampled signal: strictly increasing ``t_s`` and its ``value`` (SI units)."""

    name: str
    t_s: FloatArray
    value: FloatArray
    unit: str = ""


@dataclass(frozen=True)
class StepLog:
    """Command and response of one input, in SI units, with the warnings met reading it."""

    source: str
    command: Signal
    response: Signal
    warnings: tuple[str, ...] = field(default_factory=tuple)


def default_dbc_path() -> Path:
    """Path of the vehicle DBC shipped in :mod:`can_dbc` (it may not exist yet)."""
    return Path(str(importlib.resources.files("can_dbc") / "amdrive_vehicle.dbc"))


def unit_factor(unit: str, what: str) -> tuple[float, str | None]:
    """SI factor of ``unit`` and a warning when the unit is not a known speed unit."""
    key = unit.strip().lower().replace(" ", "")
    if key in SPEED_UNITS_TO_SI:
        return SPEED_UNITS_TO_SI[key], None
    return 1.0, (
        f"{what}: unit {unit!r} is not a known speed unit "
        f"({', '.join(sorted(SPEED_UNITS_TO_SI))}); values used as they are"
    )


def check_increasing(t_s: FloatArray, what: str, source: str) -> None:
    """Raise :class:`TimestampError` unless ``t_s`` is finite and strictly increasing."""
    if t_s.size and not np.all(np.isfinite(t_s)):
        raise TimestampError(f"{source}: {what}: non-finite timestamps")
    dt = np.diff(t_s)
    back = np.flatnonzero(dt < 0)
    dup = np.flatnonzero(dt == 0)
    if back.size:
        i = int(back[0])
        raise TimestampError(
            f"{source}: {what}: timestamps are not sorted: {back.size} step(s) back in time, "
            f"first at sample {i + 1} ({t_s[i + 1]:.6f} s after {t_s[i]:.6f} s); "
            "sort the log by time first"
        )
    if dup.size:
        i = int(dup[0])
        raise TimestampError(
            f"{source}: {what}: {dup.size} duplicated timestamp(s), first {t_s[i]:.6f} s at "
            f"sample {i + 1}; a log with two frames of one message at one instant is corrupt "
            "or merged twice"
        )


# --------------------------------------------------------------------------------------------
# CAN logs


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


@dataclass
class BadLines:
    count: int = 0
    first: list[str] = field(default_factory=list)

    def add(self, where: str) -> None:
        self.count += 1
        if len(self.first) < 3:
            self.first.append(where)

    def describe(self) -> str:
        return f"{self.count} unreadable line(s) (first: {'; '.join(self.first)})"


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


def read_can_log(
    path: str | os.PathLike[str],
    *,
    dbc: str | os.PathLike[str] | None = None,
    command: str = DEFAULT_COMMAND,
    response: Sequence[str] = DEFAULT_RESPONSE,
    skip_bad_lines: bool = False,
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
        One or more ``MESSAGE.SIGNAL`` of one message; several are averaged per frame
        (e.g. the four wheel speeds).
    skip_bad_lines
        Count unreadable lines as a warning instead of failing.
    progress
        Show a progress bar for long logs (only when stderr is a terminal).

    Raises
    ------
    LogReadError, SignalError, TimestampError
    """
    import cantools

    path = Path(path)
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

    cmd_ref = SignalRef.parse(command)
    resp_refs = [SignalRef.parse(r) for r in response]
    if not resp_refs:
        raise SignalError("no response signal given")
    if len({r.message for r in resp_refs}) != 1:
        raise SignalError(
            "response signals must belong to one message (they are averaged per frame): "
            + ", ".join(map(str, resp_refs))
        )
    cmd_msg = _message(db, cmd_ref, dbc_path)
    resp_msg = _message(db, resp_refs[0], dbc_path)
    cmd_unit = cmd_msg.get_signal_by_name(cmd_ref.signal).unit or ""
    cmd_factor, cmd_warn = unit_factor(cmd_unit, str(cmd_ref))
    resp_units = {resp_msg.get_signal_by_name(r.signal).unit or "" for r in resp_refs}
    if len(resp_units) != 1:
        raise SignalError(f"response signals have different units {sorted(resp_units)}")
    resp_unit = resp_units.pop()
    resp_factor, resp_warn = unit_factor(resp_unit, str(resp_refs[0]))
    warnings = [w for w in (cmd_warn, resp_warn) if w]

    wanted = {cmd_msg.frame_id: cmd_msg, resp_msg.frame_id: resp_msg}
    resp_names = [r.signal for r in resp_refs]
    n_resp = len(resp_names)
    cmd_t: list[float] = []
    cmd_v: list[float] = []
    resp_t: list[float] = []
    resp_v: list[float] = []
    bad = BadLines()
    undecodable = 0
    error_frames = 0
    frames = 0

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
            message = wanted.get(frame.arbitration_id)
            if message is None or frame.is_extended_id != message.is_extended_frame:
                continue
            try:
                decoded = message.decode(frame.data, decode_choices=False)
            except Exception:  # cantools: short frame, bad multiplexer, ...
                undecodable += 1
                continue
            if message is cmd_msg:
                cmd_t.append(frame.timestamp)
                cmd_v.append(float(decoded[cmd_ref.signal]))
            if message is resp_msg:
                resp_t.append(frame.timestamp)
                resp_v.append(sum(float(decoded[n]) for n in resp_names) / n_resp)
    finally:
        if bar is not None:
            bar.close()

    if bad.count:
        if not skip_bad_lines:
            raise LogReadError(f"{path}: {bad.describe()}; --skip-bad-lines skips them")
        warnings.append(f"{path}: skipped {bad.describe()}")
    if frames == 0:
        raise LogReadError(f"{path}: no CAN frames in the log")
    if undecodable:
        warnings.append(
            f"{path}: {undecodable} frame(s) of {cmd_msg.name}/{resp_msg.name} did not decode "
            "with the DBC (wrong length?) and were skipped"
        )
    if error_frames:
        warnings.append(f"{path}: {error_frames} CAN error frame(s) ignored")
    for name, ts in ((str(cmd_ref), cmd_t), (resp_msg.name, resp_t)):
        if not ts:
            raise SignalError(
                f"{path}: no frame of {name.split('.')[0]} "
                f"(0x{wanted_id(wanted, name.split('.')[0]):03X}) in {frames} frames; "
                "is this the right DBC and log?"
            )
    command_sig = Signal(
        str(cmd_ref), np.asarray(cmd_t, float), np.asarray(cmd_v, float) * cmd_factor, "m/s"
    )
    response_name = (
        str(resp_refs[0]) if len(resp_refs) == 1 else f"mean({', '.join(map(str, resp_refs))})"
    )
    response_sig = Signal(
        response_name, np.asarray(resp_t, float), np.asarray(resp_v, float) * resp_factor, "m/s"
    )
    check_increasing(command_sig.t_s, command_sig.name, str(path))
    check_increasing(response_sig.t_s, resp_msg.name, str(path))
    return StepLog(str(path), command_sig, response_sig, tuple(warnings))


def wanted_id(wanted: dict[int, Any], name: str) -> int:
    """Frame id of the message called ``name`` among ``wanted``."""
    return next(i for i, m in wanted.items() if m.name == name)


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


def is_shared_layout(path: Path) -> bool:
    """Whether ``path`` is a folder in the shared-data layout."""
    files = ("time.csv", "input.csv", "trajectory.csv")
    return path.is_dir() and all((path / f).is_file() for f in files)


Format = Literal["auto", "can", "table", "shared"]


def detect_format(path: Path) -> Literal["can", "table", "shared"]:
    """The reader for ``path``: a shared-layout folder, a CAN log, or a plain table."""
    if path.is_dir():
        if is_shared_layout(path):
            return "shared"
        raise LogReadError(f"{path}: a folder but not time.csv/input.csv/trajectory.csv")
    name = path.name.lower()
    stem_suffix = Path(name[:-3]).suffix if name.endswith(".gz") else path.suffix.lower()
    if stem_suffix in CAN_SUFFIXES:
        return "can"
    if stem_suffix == ".csv":
        try:
            with path.open("r", encoding="utf-8", errors="replace") as f:
                first = f.readline()
        except OSError as e:
            raise LogReadError(f"{path}: cannot read: {e.strerror or e}") from e
        return "can" if first.startswith(_PY_CAN_CSV_HEADER) else "table"
    if stem_suffix in (".tsv", ".txt", ".dat"):
        return "table"
    raise LogReadError(
        f"{path}: unknown format {path.suffix!r}: CAN logs {', '.join(CAN_SUFFIXES)}, .csv; "
        "tables .csv/.tsv/.txt; or a time.csv/input.csv/trajectory.csv folder (--format)"
    )
