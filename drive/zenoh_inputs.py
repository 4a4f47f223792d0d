"""Inputs over Zenoh: goal, obstacles and external pose, validated before use.

Keys ``amdrive/<vehicle_id>/input/goal``, ``.../input/obstacles``, ``.../input/pose`` (JSON,
models in :mod:`drive.messages`). A message is rejected and counted, by reason, when it is not
JSON of its model (``malformed``: not UTF-8 JSON, larger than :data:`MAX_PAYLOAD_BYTES`, nested
too deeply, a key given twice, a missing or unknown field), has a value of the wrong JSON type
(validated strictly: ``"1.5"`` or ``true`` is no number, ``1.0`` no ``stamp_ns``) or a non-finite
or out-of-range value (``invalid``), is older than ``zenoh.input_max_age_s`` (``stale``) or
stamped further than that in the future (``future``, a clock problem on the sender), or older
than the latest accepted one of its topic (``stale`` too: a stuck or replaying publisher). An
accepted message replaces the previous one of its topic; the planner reads the latest with its
monotonic reception stamp (the message's age at reception subtracted), so its age is known at
every use.

:func:`parse_input` is the pure validation; :class:`ZenohInputs` subscribes with
``handlers.RingChannel`` (a slow consumer never starves the link) drained by its own thread.
Nothing ends that thread but :meth:`ZenohInputs.close`: an unexpected exception while taking a
topic's samples (a defect, or the session failing under it) drops what was being handled,
counts it as rejected with reason ``error`` (published in ``inputs/stats``), is logged with its
traceback at most every :data:`ERROR_LOG_INTERVAL_S`, and the thread goes on.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ValidationError

from drive.errors import InputError, TelemetryError
from drive.messages import INPUT_TOPICS, InputStatsMsg, key

log = logging.getLogger(__name__)

REJECT_REASONS = ("malformed", "invalid", "stale", "future")  # of parse_input
#: What the store counts per topic: parse_input's reasons and ``error`` (the input thread's
#: handling of a sample raised unexpectedly).
COUNTED_REASONS = (*REJECT_REASONS, "error")
ERROR_LOG_INTERVAL_S = 5.0
#: The largest payload parsed: 128 obstacles of 200 points at full float precision and
#: indented fit in about 4 MB; anything larger is refused before parsing (parsing holds the
#: GIL ~10-20 ms per MB, measured on a shared machine).
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024


class InputRejected(InputError):
    """An input message was rejected; ``reason`` is one of :data:`REJECT_REASONS`."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


def parse_input(topic: str, payload: bytes, *, now_wall_ns: int, max_age_s: float) -> BaseModel:
    """Validate one input message.

    Raises
    ------
    InputRejected
        With ``reason`` ``malformed``, ``invalid``, ``stale`` or ``future``.
    """
    model = INPUT_TOPICS.get(topic)
    if model is None:
        raise InputRejected("malformed", f"unknown input topic {topic!r}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise InputRejected(
            "malformed", f"{topic}: payload of {len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}"
        )
    data = _load_json(topic, payload)
    if not isinstance(data, dict):
        raise InputRejected("malformed", f"{topic}: not a JSON object")
    try:
        # strict: JSON types as they are (no "1.5" or true taken for a number, no 1.0 for an int)
        msg = model.model_validate(data, strict=True)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        kind = "malformed" if first["type"] in ("missing", "extra_forbidden") else "invalid"
        raise InputRejected(kind, f"{topic}: {loc}: {first['msg']}") from e
    # in integer ns: a stamp far outside float range is still only "future"
    age_ns = now_wall_ns - msg.stamp_ns  # type: ignore[attr-defined]
    max_age_ns = round(max_age_s * 1e9)
    if age_ns > max_age_ns:
        raise InputRejected("stale", f"{topic}: {_seconds(age_ns)} old")
    if age_ns < -max_age_ns:
        raise InputRejected("future", f"{topic}: stamped {_seconds(-age_ns)} in the future")
    return msg


def _seconds(ns: int) -> str:
    # a stamp of 10**30 ns has no float seconds: say "more than" instead of overflowing
    return f"{ns / 1e9:.3f} s" if ns < 10**18 else "more than 1e9 s"


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, value in pairs:
        if name in out:
            # parsers disagree on which of two values wins: never guess
            raise _DuplicateKey(name)
        out[name] = value
    return out


class _DuplicateKey(Exception):
    pass


def _load_json(topic: str, payload: bytes) -> Any:
    try:
        text = payload.decode("utf-8")  # RFC 8259: JSON between systems is UTF-8
    except UnicodeDecodeError as e:
        raise InputRejected("malformed", f"{topic}: not UTF-8: {e}") from e
    try:
        return json.loads(text, object_pairs_hook=_no_duplicates)
    except _DuplicateKey as e:
        raise InputRejected("malformed", f"{topic}: key {e.args[0]!r} given twice") from e
    except json.JSONDecodeError as e:
        raise InputRejected("malformed", f"{topic}: not JSON: {e}") from e
    except RecursionError as e:
        # the C parser's own guard: [[[[... a few thousand deep
        raise InputRejected("malformed", f"{topic}: JSON nested too deeply") from e
    except ValueError as e:
        # an integer literal of more than 4300 digits (sys.int_max_str_digits)
        raise InputRejected("malformed", f"{topic}: not JSON: {str(e)[:80]}") from e


@dataclass(frozen=True, slots=True)
class Received:
    """An accepted input and when its data was measured, on the local monotonic clock."""

    message: BaseModel
    stamp_mono_ns: int

    def age_s(self, now_mono_ns: int) -> float:
        """Age of the data at ``now_mono_ns``."""
        return (now_mono_ns - self.stamp_mono_ns) / 1e9


class InputStore:
    """The latest accepted message per input topic, and the counters (thread-safe)."""

    def __init__(
        self,
        *,
        max_age_s: float,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        mono_clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self._max_age_s = max_age_s
        self._wall = wall_clock_ns
        self._mono = mono_clock_ns
        self._lock = threading.Lock()
        self._latest: dict[str, Received] = {}
        self.accepted = dict.fromkeys(INPUT_TOPICS, 0)
        self.rejected = {t: dict.fromkeys(COUNTED_REASONS, 0) for t in INPUT_TOPICS}
        self._last_log = 0.0

    def offer(self, topic: str, payload: bytes) -> bool:
        """Validate and store one message; return whether it was accepted."""
        now_wall, now_mono = self._wall(), self._mono()
        try:
            msg = parse_input(topic, payload, now_wall_ns=now_wall, max_age_s=self._max_age_s)
        except InputRejected as e:
            with self._lock:
                if topic in self.rejected:
                    self.rejected[topic][e.reason] += 1
            if time.monotonic() - self._last_log > 5.0:  # rate-limited
                self._last_log = time.monotonic()
                log.warning("input rejected: %s", e)
            return False
        stamp_ns: int = msg.stamp_ns  # type: ignore[attr-defined]
        age_ns = max(now_wall - stamp_ns, 0)
        with self._lock:
            prev = self._latest.get(topic)
            if prev is not None and stamp_ns < prev.message.stamp_ns:  # type: ignore[attr-defined]
                # older data than what we have (a stuck or replaying publisher): it must not
                # replace the newer message; the newer one goes stale by age on its own
                self.rejected[topic]["stale"] += 1
                return False
            self._latest[topic] = Received(msg, now_mono - age_ns)
            self.accepted[topic] += 1
        return True

    @property
    def accepted_total(self) -> int:
        """Messages accepted, every topic and path (Zenoh or ``Daemon.submit_input``)."""
        with self._lock:
            return sum(self.accepted.values())

    @property
    def rejected_total(self) -> int:
        """Messages rejected, every topic, reason and path."""
        with self._lock:
            return sum(sum(reasons.values()) for reasons in self.rejected.values())

    def count_error(self, topic: str) -> None:
        """Count a message of ``topic`` lost to an unexpected error (reason ``error``)."""
        with self._lock:
            if topic in self.rejected:
                self.rejected[topic]["error"] += 1

    def latest(self, topic: str) -> Received | None:
        """The latest accepted message of a topic (``None`` before the first)."""
        with self._lock:
            return self._latest.get(topic)

    def stats(self, stamp_ns: int | None = None) -> InputStatsMsg:
        """The counters as a message."""
        with self._lock:
            return InputStatsMsg(
                stamp_ns=self._wall() if stamp_ns is None else stamp_ns,
                accepted=dict(self.accepted),
                rejected={t: dict(r) for t, r in self.rejected.items()},
            )


class ZenohInputs:
    """Subscribes the input topics of a vehicle and feeds an :class:`InputStore`.

    Parameters
    ----------
    session
        An open ``zenoh.Session``.
    vehicle_id
        The vehicle id of the key space.
    store
        Where accepted messages go.
    ring_size
        Samples a subscriber holds before dropping the oldest.
    poll_s
        How often the worker drains the subscribers when they are empty.
    """

    def __init__(
        self,
        session: Any,
        vehicle_id: str,
        store: InputStore,
        *,
        ring_size: int = 16,
        poll_s: float = 0.002,
    ) -> None:
        import zenoh

        self.store = store
        self._poll_s = poll_s
        self._stop = threading.Event()
        self.errors = 0  # unexpected exceptions the input thread survived
        self._last_error_log = -math.inf
        try:
            self._subscribers = {
                topic: session.declare_subscriber(
                    key(vehicle_id, topic), zenoh.handlers.RingChannel(ring_size)
                )
                for topic in INPUT_TOPICS
            }
        except Exception as e:
            raise TelemetryError(f"cannot subscribe the inputs: {e}") from e
        self._thread = threading.Thread(target=self._run, name="amdrive-inputs", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the worker and undeclare the subscribers (before closing the session)."""
        self._stop.set()
        self._thread.join(2.0)
        for sub in self._subscribers.values():
            try:
                sub.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)

    def __enter__(self) -> ZenohInputs:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        # polling try_recv: a blocking recv cannot be woken up for a clean shutdown
        while not self._stop.is_set():
            got = False
            for topic, sub in self._subscribers.items():
                try:
                    got = self._drain(topic, sub) or got
                except Exception as e:  # the thread must outlive any defect: count, log, go on
                    self._failed(topic, e)
            if not got:
                self._stop.wait(self._poll_s)

    def _drain(self, topic: str, sub: Any) -> bool:
        got = False
        sample = sub.try_recv()
        while sample is not None:
            got = True
            self.store.offer(topic, sample.payload.to_bytes())
            sample = sub.try_recv()
        return got

    def _failed(self, topic: str, error: Exception) -> None:
        self.errors += 1
        self.store.count_error(topic)
        now = time.monotonic()
        if now - self._last_error_log >= ERROR_LOG_INTERVAL_S:
            self._last_error_log = now
            log.error(
                "zenoh input %s: unexpected %s (%d so far; the input thread goes on): %s",
                topic, type(error).__name__, self.errors, error, exc_info=error,
            )  # fmt: skip
