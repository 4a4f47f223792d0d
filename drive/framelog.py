"""Log every received and sent CAN frame with python-can's writers.

The format follows the file's extension, as ``can.Logger`` chooses it: ``.log`` (candump -L
format: replays with can-utils ``canplayer``, converts with ``log2asc``, decodes with
``cantools decode``), ``.asc`` (Vector ASCII) or ``.blf`` (Vector binary). With ``max_bytes`` the
log rotates by size (``can.SizedRotatingLogger``: the full file is renamed with a timestamp and a
rollover count, and logging continues in ``path``).

Received frames come in through :meth:`FrameLog.on_message_received` (add the log to the bus
listeners); sent frames through :meth:`FrameLog.log_sent`, marked as transmitted (``TX`` in
``.asc``; ``.log`` has no direction field). Both may be called from different threads. Text
formats are flushed every ``flush_interval_s``; ``.blf`` writes whole compressed containers.
:meth:`FrameLog.stop` flushes and closes.
"""

from __future__ import annotations

import copy
import threading
import time
from pathlib import Path

import can
from pydantic import BaseModel, ConfigDict, Field, field_validator

from drive.errors import FrameLogError

SUPPORTED_SUFFIXES = (".log", ".asc", ".blf")


class FrameLogConfig(BaseModel):
    """Where and how to log frames."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    path: Path
    max_bytes: int = Field(64 * 1024 * 1024, ge=0, description="rotate at this size; 0 never")
    flush_interval_s: float = Field(1.0, gt=0)

    @field_validator("path")
    @classmethod
    def _suffix(cls, path: Path) -> Path:
        if path.suffix.lower() not in SUPPORTED_SUFFIXES:
            raise ValueError(f"unsupported log format {path.suffix!r}; use {SUPPORTED_SUFFIXES}")
        return path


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
        try:
            config.path.parent.mkdir(parents=True, exist_ok=True)
            self._logger = can.SizedRotatingLogger(
                base_filename=config.path, max_bytes=config.max_bytes
            )
        except (OSError, ValueError) as e:
            raise FrameLogError(f"cannot open frame log {config.path}: {e}") from e
        self.frames = 0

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
