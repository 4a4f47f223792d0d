"""Fault injectors for the lock-step closed loop (:func:`drive.bench.scenarios.run_lockstep`).

Three places a fault enters, each a real implementation of the interface it sits on:

- the **car's transmit path**: :class:`TransmitFilter` is a python-can bus wrapped around the
  emulator's bus (``ecu.bus``); every frame the simulated car sends passes its
  :class:`FrameRule` s, which drop, corrupt, re-encode or hold frames back (sensor loss,
  garbage values, bad checksums and counters, wrong lengths, late bursts);
- a **foreign node** on the channel: :class:`FrameInjector` sends frames of its own (unknown
  IDs, random payloads at a high rate), as a faulty ECU on the same bus would;
- the **planner**: :class:`FaultyPlanner` wraps the daemon's inline planner (raises, returns
  an infeasible plan); an overrun is a longer latency of the lock-step planning driver
  (:class:`PlannerOverrun`), so a solve really is still running when the next one is due.

Every injector starts at a monotonic time ``from_ns`` (the bench's simulated clock) and counts
what it did in ``done`` (the evidence the campaign reports beside the daemon's counters).
"""

from __future__ import annotations

import dataclasses
import logging
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import can
import numpy as np

from can_dbc.codec import Codec
from can_dbc.errors import CanDbcError

log = logging.getLogger(__name__)

Clock = Callable[[], int]


class FrameRule:
    """One transformation of the car's transmitted frames (the base passes every frame).

    :meth:`apply` returns the frames to send now in place of ``msg`` (none: dropped or held);
    :meth:`due` the held frames to release at ``now_ns``.
    """

    def __init__(self, ids: Sequence[int], from_ns: int, until_ns: int | None = None) -> None:
        self.ids = frozenset(ids)
        self.from_ns = from_ns
        self.until_ns = until_ns
        self.done = 0  # frames this rule changed, dropped or held

    def active(self, msg: can.Message, now_ns: int) -> bool:
        """Whether the rule applies to ``msg`` sent at ``now_ns``."""
        return (
            msg.arbitration_id in self.ids
            and now_ns >= self.from_ns
            and (self.until_ns is None or now_ns < self.until_ns)
        )

    def apply(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        return [msg]

    def due(self, now_ns: int) -> list[can.Message]:
        return []


class DropFrames(FrameRule):
    """The frames stop (a sensor or its ECU is gone)."""

    def apply(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if not self.active(msg, now_ns):
            return [msg]
        self.done += 1
        return []


class EveryNth(FrameRule):
    """A rule hitting every ``n``-th frame of each of its IDs (``n == 1``: every frame)."""

    def __init__(
        self, ids: Sequence[int], from_ns: int, until_ns: int | None = None, *, every: int = 1
    ) -> None:
        super().__init__(ids, from_ns, until_ns)
        if every < 1:
            raise ValueError("every must be >= 1")
        self.every = every
        self._seen: dict[int, int] = {}

    def apply(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if not self.active(msg, now_ns):
            return [msg]
        seen = self._seen.get(msg.arbitration_id, 0) + 1
        self._seen[msg.arbitration_id] = seen
        if seen % self.every:
            return [msg]
        self.done += 1
        return [self.change(msg)]

    def change(self, msg: can.Message) -> can.Message:
        raise NotImplementedError


class BadChecksum(EveryNth):
    """The checksum byte (byte 7) is inverted: a transmission error the CRC must catch."""

    def change(self, msg: can.Message) -> can.Message:
        data = bytearray(msg.data)
        data[7] ^= 0xFF
        return _copy(msg, bytes(data))


class WrongLength(EveryNth):
    """The frame is sent with 7 bytes instead of 8 (a wrongly configured sender)."""

    def change(self, msg: can.Message) -> can.Message:
        return _copy(msg, bytes(msg.data[:7]))


class CounterFault(EveryNth):
    """The frame is re-encoded (good checksum) with a repeated or a skipped rolling counter:
    a sender that hangs on a frame or loses one. ``mode``: ``"repeat"`` or ``"skip"``."""

    def __init__(
        self,
        ids: Sequence[int],
        from_ns: int,
        until_ns: int | None = None,
        *,
        every: int,
        mode: str,
        codec: Codec,
    ) -> None:
        super().__init__(ids, from_ns, until_ns, every=every)
        if mode not in ("repeat", "skip"):
            raise ValueError(f"mode must be 'repeat' or 'skip', got {mode!r}")
        self.mode = mode
        self.codec = codec

    def change(self, msg: can.Message) -> can.Message:
        spec = self.codec.spec_for(msg.arbitration_id, msg.is_extended_id)
        if spec is None:
            return msg
        decoded = self.codec.decode_spec(spec, msg.data)
        counter = decoded.counter if decoded.counter is not None else 0
        shift = -1 if self.mode == "repeat" else 1
        values = {k: decoded.signals[k] for k in spec.payload_signals}
        frame = self.codec.encode_with_counter(
            spec.name, values, (counter + shift) % spec.counter_modulo
        )
        return _copy(msg, frame.data)


class GarbageSignal(FrameRule):
    """One signal of a message reads garbage (a broken sensor behind a working ECU): each
    frame is re-encoded, counter and checksum good, with the signal drawn uniformly over its
    DBC range."""

    def __init__(
        self,
        message: str,
        signal: str,
        from_ns: int,
        *,
        codec: Codec,
        seed: int,
    ) -> None:
        spec = codec.spec(message)
        super().__init__([spec.frame_id], from_ns)
        self.codec = codec
        self.spec = spec
        self.signal = signal
        sig = spec.message.get_signal_by_name(signal)
        self.low = float(sig.minimum if sig.minimum is not None else 0.0)
        self.high = float(sig.maximum if sig.maximum is not None else 100.0)
        self.rng = np.random.default_rng(seed)

    def apply(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if not self.active(msg, now_ns):
            return [msg]
        decoded = self.codec.decode_spec(self.spec, msg.data)
        values = {k: decoded.signals[k] for k in self.spec.payload_signals}
        values[self.signal] = round(float(self.rng.uniform(self.low, self.high)), 2)
        try:
            frame = self.codec.encode_with_counter(
                self.spec.name, values, decoded.counter if decoded.counter is not None else 0
            )
        except CanDbcError:  # a draw on the SNA code: send the frame unchanged
            return [msg]
        self.done += 1
        return [_copy(msg, frame.data)]


class LateBursts(FrameRule):
    """The frames are held back and released together every ``period_ns`` (a gateway or a
    driver buffering them): they all arrive, in order, but late and in bursts."""

    def __init__(
        self, ids: Sequence[int], from_ns: int, until_ns: int | None = None, *, period_ns: int
    ) -> None:
        super().__init__(ids, from_ns, until_ns)
        self.period_ns = period_ns
        self._held: deque[can.Message] = deque()
        self._release_ns = from_ns + period_ns
        self.bursts = 0

    def apply(self, msg: can.Message, now_ns: int) -> list[can.Message]:
        if not self.active(msg, now_ns):
            return [msg]
        self.done += 1
        self._held.append(msg)
        return []

    def due(self, now_ns: int) -> list[can.Message]:
        if now_ns < self._release_ns or not self._held:
            return []
        while self._release_ns <= now_ns:
            self._release_ns += self.period_ns
        self.bursts += 1
        out = list(self._held)
        self._held.clear()
        return out


class TransmitFilter(can.BusABC):
    """The car's bus with fault rules on its transmit path (reception unchanged).

    Parameters
    ----------
    inner
        The emulator's bus (owned by the caller, which shuts it down).
    rules
        Applied in order to every frame the car sends.
    clock_ns
        The time a frame is sent at (the world's clock: the frame's slot time).
    """

    def __init__(self, inner: can.BusABC, rules: Sequence[FrameRule], clock_ns: Clock) -> None:
        self.inner = inner
        self.rules = list(rules)
        self._clock = clock_ns
        self.channel_info = f"fault filter on {inner.channel_info}"
        super().__init__(channel=self.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        now = self._clock()
        self.release(now)
        frames = [msg]
        for rule in self.rules:
            frames = [out for f in frames for out in rule.apply(f, now)]
        for frame in frames:
            self.inner.send(frame, timeout)

    def release(self, now_ns: int) -> None:
        """Send the held frames that fell due (called on every send and every bench step)."""
        for rule in self.rules:
            for frame in rule.due(now_ns):
                self.inner.send(frame)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        # the inner bus belongs to the bench, which shuts it down itself
        super().shutdown()


class Injector(Protocol):
    """A foreign node on the bench's channel, stepped with the bench's clock."""

    def step(self, now_ns: int) -> None: ...

    def close(self) -> None: ...


class FrameInjector:
    """A foreign node on the channel sending ``make(now_ns)`` frames every bench step in
    ``[from_ns, until_ns)`` (unknown IDs, random payloads)."""

    def __init__(
        self,
        channel: str,
        make: Callable[[int], list[can.Message]],
        from_ns: int,
        until_ns: int,
    ) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.make = make
        self.from_ns = from_ns
        self.until_ns = until_ns
        self.done = 0

    def step(self, now_ns: int) -> None:
        if not self.from_ns <= now_ns < self.until_ns:
            return
        for msg in self.make(now_ns):
            self.bus.send(msg)
            self.done += 1

    def close(self) -> None:
        self.bus.shutdown()


def command_frames(
    codec: Codec, *, period_ns: int, checksums: bool = True
) -> Callable[[int], list[can.Message]]:
    """A second sender of amdrive's throttle, brake and steering frames every ``period_ns``:
    the stock ECU's or a laptop's, with its own rolling counters (``codec``'s) and good
    checksums, or (``checksums=False``) random bytes in place of the checksum."""
    values = {
        "THROTTLE_CMD": {"THROTTLE_PEDAL_CMD": 20.0, "THROTTLE_ENABLE": 1},
        "BRAKE_CMD": {"BRAKE_PEDAL_CMD": 0.0, "BRAKE_ENABLE": 0},
        "STEERING_CMD": {"STEER_ANGLE_CMD": 30.0, "STEER_RATE_LIMIT": 100.0, "STEER_ENABLE": 1},
    }
    rng = np.random.default_rng(11)
    due = [0]

    def make(now_ns: int) -> list[can.Message]:
        if now_ns < due[0]:
            return []
        due[0] = now_ns + period_ns
        out = []
        for name, signals in values.items():
            frame = codec.encode(name, signals)
            data = bytearray(frame.data)
            checksum_byte = codec.spec(name).checksum_byte
            if not checksums and checksum_byte is not None:
                data[checksum_byte] ^= int(rng.integers(1, 256))
            out.append(
                can.Message(arbitration_id=frame.frame_id, data=bytes(data), is_extended_id=False)
            )
        return out

    return make


class Replay:
    """A log of the daemon's own command frames replayed onto the bus, as ``canplayer`` plays a
    candump: the frames of ``ids`` seen on the channel before ``from_ns`` are recorded with
    their times and sent again from ``from_ns`` on with the same spacing (old counters, old
    checksums)."""

    def __init__(self, channel: str, ids: Sequence[int], from_ns: int) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.ids = frozenset(ids)
        self.from_ns = from_ns
        self.recorded: list[tuple[int, can.Message]] = []
        self._next = 0
        self.done = 0

    def step(self, now_ns: int) -> None:
        while (msg := self.bus.recv(0.0)) is not None:  # drained always: no queue builds up
            if now_ns < self.from_ns and msg.arbitration_id in self.ids:
                self.recorded.append((now_ns, msg))
        if now_ns < self.from_ns:
            return
        if not self.recorded:
            return
        start = self.recorded[0][0]
        while self._next < len(self.recorded):
            at, msg = self.recorded[self._next]
            if self.from_ns + (at - start) > now_ns:
                break
            self.bus.send(
                can.Message(
                    arbitration_id=msg.arbitration_id,
                    data=msg.data,
                    is_extended_id=msg.is_extended_id,
                )
            )
            self._next += 1
            self.done += 1

    def close(self) -> None:
        self.bus.shutdown()


def random_frames(
    ids: Sequence[int], *, seed: int, length: int = 8
) -> Callable[[int], list[can.Message]]:
    """One frame per ID per call with uniformly random payload bytes."""
    rng = np.random.default_rng(seed)

    def make(_now_ns: int) -> list[can.Message]:
        return [
            can.Message(
                arbitration_id=i,
                data=bytes(rng.integers(0, 256, size=length, dtype=np.uint8)),
                is_extended_id=False,
            )
            for i in ids
        ]

    return make


class FaultyPlanner:
    """The daemon's planner with ``count`` failing solves from ``from_ns`` on (request stamp).

    ``mode``: ``"raise"`` (the solver raises) or ``"infeasible"`` (the solve runs, and its plan
    comes back with status ``infeasible``, as OSQP reports a primal infeasible QP).
    ``count=None``: every solve from then on.
    """

    def __init__(self, inner: Any, *, mode: str, from_ns: int, count: int | None) -> None:
        if mode not in ("raise", "infeasible"):
            raise ValueError(f"mode must be 'raise' or 'infeasible', got {mode!r}")
        self.inner = inner
        self.mode = mode
        self.from_ns = from_ns
        self.count = count
        self.done = 0

    def plan(self, request: Any) -> Any:
        faulty = request.stamp_ns >= self.from_ns and (self.count is None or self.done < self.count)
        if faulty and self.mode == "raise":
            self.done += 1
            raise RuntimeError("injected solver fault")
        plan = self.inner.plan(request)
        if faulty:
            self.done += 1
            return dataclasses.replace(plan, status="infeasible", message="injected infeasible")
        return plan


class PlannerOverrun:
    """``count`` solves from ``from_ns`` on take ``solve_s`` (simulated time) instead of the
    bench's latency: the lock-step planning driver holds each such result that long, so the
    plan ticks in between find the solver busy (overruns) and the plan arrives old."""

    def __init__(self, *, from_ns: int, count: int | None, solve_s: float) -> None:
        self.from_ns = from_ns
        self.count = count
        self.solve_s = solve_s
        self.done = 0
        self._normal_s: float | None = None
        self._solves_at_start: int | None = None

    def step(self, daemon: Any, now_ns: int) -> None:
        planning = daemon.planning
        if now_ns < self.from_ns:
            return
        solves = len(daemon.solve_log)
        if self._solves_at_start is None:
            self._normal_s = planning.latency_s
            self._solves_at_start = solves
            planning.latency_s = self.solve_s
        if self.count is None or self.done < self.count:
            self.done = solves - self._solves_at_start
            if self.count is not None and self.done >= self.count:
                planning.latency_s = self._normal_s


def _copy(msg: can.Message, data: bytes) -> can.Message:
    return can.Message(
        timestamp=msg.timestamp,
        arbitration_id=msg.arbitration_id,
        is_extended_id=msg.is_extended_id,
        data=data,
        dlc=len(data),
    )
