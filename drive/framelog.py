"""Log every received and sent CAN frame with python-can's writers.

The format follows the file's extension, as ``can.Logger`` chooses it: ``.log`` (candump -L
format: replays with can-utils ``canplayer``, converts with ``log2asc``, decodes with
``cantools decode``), ``.asc`` (Vector ASCII) or ``.blf`` (Vector binary). With ``max_bytes`` the
log rotates by size (``can.SizedRotatingLogger``: the full file is renamed with a timestamp and a
rollover count, and logging continues in ``path``).

Received frames come in through :meth:`FrameLog.on_message_received` (add the log to the bus
listeners); sent frames through :meth:`FrameLog.log_sent`, marked as transmitted (``TX`` in
``.asc``; ``.log`` has no direction field). Both may be called from different threads.
:meth:`FrameLog.stop` flushes and closes.

What a crash can lose
    Text formats are pushed to the OS (``file.flush()``) by the first write at least
    ``flush_interval_s`` after the previous flush, and by Python's own file buffer whenever it
    fills (8 KiB, about 160 ``.log`` lines of 8-byte frames). What reached the OS survives a
    SIGKILL of the process (not a power loss: there is no ``fsync``). So a SIGKILL loses at
    most the frames of the last ``flush_interval_s`` and at most one file buffer of them,
    whichever is fewer.
    ``.blf`` writes whole compressed containers (python-can's ``BLFWriter``: 128 KiB of
    frames, about 2000) and ``flush_interval_s`` does not apply: after a SIGKILL the file reads
    up to its last complete container and loses the open one (measured: 2086 of 226000 frames
    written at full speed). Use ``.log`` or ``.asc`` where a crash must cost less.

Rotation and restarts
    Rotated files are named as python-can names them, ``<stem>_<date>_#<seq><ext>``, with
    ``seq`` continuing over restarts (the highest on disk plus one), so sorting the rotated files
    by ``seq`` and appending ``path`` gives every frame in order (:func:`log_files`). A
    non-empty ``path`` left by an earlier run (say, one that was killed) is rotated away first,
    never truncated. With ``keep`` the oldest rotated files beyond ``keep`` are deleted after
    each rotation; ``path``, the file being written, never is.
"""

from __future__ import annotations

import copy
import os
import re
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import get_args

import can
from pydantic import BaseModel, ConfigDict, Field, field_validator

from drive.config import FrameLogFormat
from drive.errors import FrameLogError

SUPPORTED_SUFFIXES = tuple(f".{fmt}" for fmt in get_args(FrameLogFormat))


class FrameLogConfig(BaseModel):
    """Where and how to log frames."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: Path
    max_bytes: int = Field(64 * 1024 * 1024, ge=0, description="rotate at this size; 0 never")
    flush_interval_s: float = Field(1.0, gt=0, description="push text to the OS this often")
    keep: int | None = Field(None, ge=1, description="rotated files kept; None: all")

    @field_validator("path")
    @classmethod
    def _suffix(cls, path: Path) -> Path:
        if path.suffix.lower() not in SUPPORTED_SUFFIXES:
            raise ValueError(f"unsupported log format {path.suffix!r}; use {SUPPORTED_SUFFIXES}")
        return path


def _seq_pattern(path: Path) -> re.Pattern[str]:
    stem = re.escape(path.stem.split(".")[0])
    return re.compile(rf"^{stem}_\d{{4}}-\d{{2}}-\d{{2}}T\d{{6}}_#(\d+){re.escape(path.suffix)}$")


def _rotated(path: Path) -> list[tuple[int, Path]]:
    pattern = _seq_pattern(path)
    found: list[tuple[int, Path]] = []
    if path.parent.is_dir():
        for entry in path.parent.iterdir():
            match = pattern.match(entry.name)
            if match:
                found.append((int(match.group(1)), entry))
    return sorted(found)


def rotated_files(path: Path) -> list[Path]:
    """The rotated files of the log at ``path``, oldest first (by rollover sequence)."""
    return [p for _, p in _rotated(path)]


def log_files(path: Path) -> list[Path]:
    """Every file of the log at ``path`` in order: the rotated ones, then ``path`` itself."""
    return [*rotated_files(path), *([path] if path.exists() else [])]


def _rotated_name(path: Path, seq: int) -> Path:
    # python-can's SizedRotatingLogger._default_name, with our sequence number
    stamp = datetime.now().strftime("%Y-%m-%dT%H%M%S")
    return path.parent / f"{path.stem.split('.')[0]}_{stamp}_#{seq:03}{path.suffix}"


class FrameLog(can.Listener):
    """A size-rotating frame log of received and sent frames.

    Raises
    ------
    FrameLogError
        The file cannot be created.
    """

    def __init__(self, config: FrameLogConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._stopped = False
        self._last_flush = time.monotonic()
        self.deleted = 0  # rotated files deleted by ``keep``
        path = config.path
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            older = _rotated(path)
            seq = older[-1][0] + 1 if older else 0
            if path.exists() and path.stat().st_size > 0:
                # an earlier run's log (perhaps killed): keep it, never truncate it
                os.rename(path, _rotated_name(path, seq))
                seq += 1
            self._logger = can.SizedRotatingLogger(base_filename=path, max_bytes=config.max_bytes)
            self._logger.rollover_count = seq
            self._logger.rotator = self._rotate
            self._prune()
        except (OSError, ValueError) as e:
            raise FrameLogError(f"cannot open frame log {config.path}: {e}") from e
        self.frames = 0

    def _rotate(self, source: str | os.PathLike[str], dest: str | os.PathLike[str]) -> None:
        # called by the logger (under our lock) when the current file is full
        if os.path.exists(source):
            os.rename(source, dest)
        self._prune()

    def _prune(self) -> None:
        keep = self.config.keep
        if keep is None:
            return
        old = rotated_files(self.config.path)
        for stale in old[: max(len(old) - keep, 0)]:
            stale.unlink()
            self.deleted += 1

    def on_message_received(self, msg: can.Message) -> None:
        """Log one received frame."""
        self._write(msg)

    def log_sent(self, msg: can.Message) -> None:
        """Log one sent frame (a copy marked as transmitted; ``msg`` is not changed)."""
        sent = copy.copy(msg)
        sent.is_rx = False
        if not sent.timestamp:
            sent.timestamp = time.time()
        self._write(sent)

    def _write(self, msg: can.Message) -> None:
        with self._lock:
            if self._stopped:
                return
            self._logger.on_message_received(msg)
            self.frames += 1
            now = time.monotonic()
            if now - self._last_flush >= self.config.flush_interval_s:
                self._last_flush = now
                self._flush_locked()

    def _flush_locked(self) -> None:
        writer = self._logger.writer
        file = getattr(writer, "file", None)
        if file is not None and not isinstance(writer, can.BLFWriter):
            file.flush()

    def flush(self) -> None:
        """Push buffered text to the OS now."""
        with self._lock:
            if not self._stopped:
                self._flush_locked()

    def stop(self) -> None:
        """Flush and close the log; later frames are ignored. Safe to call twice."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._logger.stop()
