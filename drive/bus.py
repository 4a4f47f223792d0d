"""The daemon's CAN bus: opened straight from config, kept alive by reconnecting with back-off.

The bus is python-can's own (``can.Bus(interface=..., channel=..., bitrate=..., can_filters=...)``),
not a wrapper. Filters are built from the IDs the daemon consumes, so on ``socketcan`` the kernel
drops everything else before it reaches Python; ``virtual`` and ``udp_multicast`` apply the same
filters in python-can.

:class:`CanLink` runs a :class:`can.Notifier` on the bus and hands every received frame to the
given listeners. The Notifier's thread calls ``bus.recv`` and the listeners inside one ``try``;
an exception ends the thread unless a listener's ``on_error`` handles it (python-can 4.6
``Notifier._rx_thread``). So the link's own listener catches and counts every exception of the
listeners it dispatches to, and its ``on_error`` -- reached only by errors of the bus itself --
marks the bus failed; a supervisor thread then shuts it down and reopens it, waiting
``reconnect_initial_s`` doubling up to ``reconnect_max_s`` between attempts.

A node never gets its own frames back from the link: ``virtual`` does not return them
(``receive_own_messages`` off), and where the bus does -- ``udp_multicast``'s multicast
loopback, a ``socketcan`` frame still queued when the bus was reopened -- :class:`CanLink`
drops the echo of each frame it sent (:class:`_OwnEchoes`). So a received frame with one of
the daemon's transmit IDs was sent by another node.
"""

from __future__ import annotations

import collections
import errno
import logging
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import can
from pydantic import BaseModel, ConfigDict, Field, model_validator

from can_dbc.codec import Frame
from drive.config import BusInterface
from drive.errors import BusError

_LOG = logging.getLogger(__name__)

#: Errno values of a send that mean the interface went away, not a full queue.
_GONE_ERRNOS = frozenset({errno.ENETDOWN, errno.ENODEV, errno.ENXIO, errno.EBADF})

Recipient = can.Listener | Callable[[can.Message], object]


class BusConfig(BaseModel):
    """Which CAN bus to open and how to keep it open."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    interface: BusInterface = "socketcan"
    channel: str = Field("vcan0", min_length=1)
    bitrate: int = Field(500_000, gt=0, description="set on the interface by deploy/, not here")
    receive_own_messages: bool = False
    udp_port: int = Field(43113, gt=0, lt=65536, description="udp_multicast only")
    reconnect_initial_s: float = Field(0.1, gt=0)
    reconnect_max_s: float = Field(5.0, gt=0)
    recv_timeout_s: float = Field(0.1, gt=0, description="Notifier poll; bounds stop latency")

    @model_validator(mode="after")
    def _check(self) -> BusConfig:
        if self.reconnect_max_s < self.reconnect_initial_s:
            raise ValueError("reconnect_max_s must be >= reconnect_initial_s")
        if self.interface == "udp_multicast" and self.receive_own_messages:
            raise ValueError("udp_multicast cannot receive its own messages")
        return self


def can_filters(frame_ids: Iterable[tuple[int, bool]]) -> list[can.typechecking.CanFilter]:
    """Exact-match filters for ``(frame_id, is_extended_id)`` pairs (ID width included)."""
    return [
        {"can_id": frame_id, "can_mask": 0x1FFF_FFFF if extended else 0x7FF, "extended": extended}
        for frame_id, extended in sorted(set(frame_ids))
    ]


def frame_message(frame: Frame) -> can.Message:
    """The :class:`can.Message` to send for an encoded :class:`can_dbc.codec.Frame`."""
    return can.Message(
        arbitration_id=frame.frame_id, data=frame.data, is_extended_id=frame.is_extended_id
    )


def open_bus(
    config: BusConfig, filters: Sequence[can.typechecking.CanFilter] | None = None
) -> can.BusABC:
    """Open the bus ``config`` names, with ``filters`` (None: receive everything).

    Raises
    ------
    BusError
        python-can or the OS refused (no such interface, no SocketCAN in the kernel...).
    """
    extra: dict[str, Any] = {"port": config.udp_port} if config.interface == "udp_multicast" else {}
    try:
        return can.Bus(
            interface=config.interface,
            channel=config.channel,
            bitrate=config.bitrate,
            can_filters=list(filters) if filters is not None else None,
            receive_own_messages=config.receive_own_messages,
            **extra,
        )
    except (can.CanError, OSError, ImportError) as e:
        raise BusError(f"cannot open {config.interface} bus {config.channel!r}: {e}") from e


@dataclass(slots=True)
class LinkStats:
    """What happened on the link; read from any thread."""

    connects: int = 0
    open_failures: int = 0
    bus_errors: int = 0
    rx_frames: int = 0
    error_frames: int = 0
    listener_errors: int = 0
    tx_frames: int = 0
    tx_errors: int = 0
    tx_dropped: int = 0
    own_echoes: int = 0  # our own frames given back by the bus (see _OwnEchoes), dropped


#: the sent frames kept for their echo: about four seconds of the daemon's own traffic
ECHO_MEMORY = 1024


class _OwnEchoes:
    """The frames this link sent, until their echo comes back.

    Every socket in a ``udp_multicast`` group, the sender's own included, receives each
    datagram (``IP_MULTICAST_LOOP``; python-can cannot turn it off), so there a node gets its
    own frames back. ``socketcan`` (without ``CAN_RAW_RECV_OWN_MSGS``) hides a frame only from
    the socket that sent it: a frame still queued in the driver when the link reopened its bus
    comes back to the new socket. ``virtual`` never gives them back. A received frame equal to
    one of the last :data:`ECHO_MEMORY` frames sent (ID, width and data) is its echo, once;
    echoes come back in the order the frames went out, so the older frames still waiting are
    dropped when a later one matches (their echoes were lost). Another sender's frame mistaken
    for an echo takes that entry: the real echo then finds none and is taken for foreign, so a
    second sender is caught a frame later, never missed.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._sent: collections.deque[tuple[int, bool, bytes]] = collections.deque()
        self._waiting: collections.Counter[tuple[int, bool, bytes]] = collections.Counter()

    def sent(self, msg: can.Message) -> None:
        key = _frame_key(msg)
        with self._lock:
            if len(self._sent) >= ECHO_MEMORY:
                self._forget(self._sent.popleft())
            self._sent.append(key)
            self._waiting[key] += 1

    def unsent(self, msg: can.Message) -> None:
        """The frame of the last :meth:`sent` did not go out: no echo will come."""
        key = _frame_key(msg)
        with self._lock:
            for i in range(len(self._sent) - 1, -1, -1):
                if self._sent[i] == key:
                    del self._sent[i]
                    self._forget(key)
                    return

    def is_echo(self, msg: can.Message) -> bool:
        key = _frame_key(msg)
        with self._lock:
            if not self._waiting[key]:
                return False
            while self._sent:
                oldest = self._sent.popleft()
                self._forget(oldest)
                if oldest == key:
                    return True
        return False

    def _forget(self, key: tuple[int, bool, bytes]) -> None:
        self._waiting[key] -= 1
        if self._waiting[key] <= 0:
            del self._waiting[key]


def _frame_key(msg: can.Message) -> tuple[int, bool, bytes]:
    return (msg.arbitration_id, msg.is_extended_id, bytes(msg.data))


class _RateLimitedLog:
    """Log a recurring failure at most once per ``interval_s``, saying how many were folded."""

    def __init__(self, interval_s: float = 1.0) -> None:
        self._interval_s = interval_s
        self._last = -float("inf")
        self._suppressed = 0

    def warning(self, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last < self._interval_s:
            self._suppressed += 1
            return
        suffix = f" ({self._suppressed} similar suppressed)" if self._suppressed else ""
        self._last, self._suppressed = now, 0
        _LOG.warning(message + suffix, *args)


class _Dispatch(can.Listener):
    """The one listener on the Notifier: fans out, and never lets an exception through."""

    def __init__(self, link: CanLink, recipients: Sequence[Recipient]) -> None:
        self._link = link
        self._recipients = list(recipients)
        self._log = _RateLimitedLog()

    def on_message_received(self, msg: can.Message) -> None:
        stats = self._link.stats
        if self._link._echoes.is_echo(msg):
            stats.own_echoes += 1  # our own frame back, not a frame of the bus
            return
        stats.rx_frames += 1
        if msg.is_error_frame:
            stats.error_frames += 1
        for recipient in self._recipients:
            try:
                recipient(msg)
            except Exception as e:  # a faulty listener must not take the bus down; counted
                stats.listener_errors += 1
                self._log.warning("listener %r failed: %s", recipient, e)

    def on_error(self, exc: Exception) -> None:
        # Only bus.recv errors get here (listener errors are caught above).
        self._link._bus_failed(exc)
        # The Notifier's loop retries recv at once: pause this thread briefly, until the
        # supervisor has stopped that Notifier, instead of spinning on a dead bus.
        self._link._stopping.wait(min(0.05, self._link.config.recv_timeout_s))

    def stop(self) -> None:
        # The Notifier stops its listeners on every reconnect; ours live until CanLink.stop().
        pass


class CanLink:
    """A CAN bus that stays open: Notifier-driven receive, send, reconnect with back-off.

    Parameters
    ----------
    config
        The bus to open.
    listeners
        Receive every frame (python-can listeners or callables), on the Notifier's thread.
    filters
        Receive filters (see :func:`can_filters`); None receives everything.
    sent_listeners
        Called with every frame that went out (e.g. :meth:`drive.framelog.FrameLog.log_sent`).
    bus_factory
        Opens a bus; :func:`open_bus` by default (tests pass a faulty bus of their own).
    """

    def __init__(
        self,
        config: BusConfig,
        listeners: Sequence[Recipient],
        *,
        filters: Sequence[can.typechecking.CanFilter] | None = None,
        sent_listeners: Sequence[Callable[[can.Message], object]] = (),
        bus_factory: Callable[
            [BusConfig, Sequence[can.typechecking.CanFilter] | None], can.BusABC
        ] = open_bus,
    ) -> None:
        self.config = config
        self.stats = LinkStats()
        self._listeners = list(listeners)
        self._sent_listeners = list(sent_listeners)
        self._filters = filters
        self._bus_factory = bus_factory
        self._dispatch = _Dispatch(self, self._listeners)
        self._echoes = _OwnEchoes()  # kept across reopens: a queued frame may echo after one
        self._bus: can.BusABC | None = None
        self._failed = threading.Event()
        self._stopping = threading.Event()
        self._connected = threading.Event()
        self._thread: threading.Thread | None = None
        self._log = _RateLimitedLog()
        self.last_error: Exception | None = None
        # the waits before the latest attempts to open the bus (the back-off, for diagnosis)
        self.retry_delays_s: collections.deque[float] = collections.deque(maxlen=16)

    @property
    def connected(self) -> bool:
        """Whether a bus is open and has not failed since."""
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        """Block until the bus is open (True) or ``timeout_s`` passed (False)."""
        return self._connected.wait(timeout_s)

    def start(self) -> None:
        """Start the supervisor; it opens the bus and keeps reopening it."""
        if self._thread is not None:
            raise BusError("the link is already started")
        self._thread = threading.Thread(target=self._supervise, name="can-link", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Close the bus, join the threads, and stop the listeners (flushing frame logs)."""
        self._stopping.set()
        self._failed.set()
        if self._thread is not None:
            self._thread.join(timeout=self.config.recv_timeout_s * 10 + 5.0)
            self._thread = None
        for listener in self._listeners:
            stop = getattr(listener, "stop", None)
            if callable(stop):
                stop()

    def __enter__(self) -> CanLink:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send(self, msg: can.Message) -> bool:
        """Send one frame; False (counted, logged at a limited rate) if it could not go out.

        A send that finds the interface gone marks the bus failed, so it gets reopened.
        """
        bus = self._bus
        if bus is None or not self._connected.is_set():
            self.stats.tx_dropped += 1
            return False
        self._echoes.sent(msg)  # before: the echo can arrive before send() returns
        try:
            bus.send(msg)
        except can.CanError as e:
            self._echoes.unsent(msg)
            self.stats.tx_errors += 1
            self._log.warning("send 0x%X failed: %s", msg.arbitration_id, e)
            # Only if this bus is still the current one (not one the supervisor just closed).
            if getattr(e, "error_code", None) in _GONE_ERRNOS and self._bus is bus:
                self._bus_failed(e)
            return False
        self.stats.tx_frames += 1
        for listener in self._sent_listeners:
            try:
                listener(msg)
            except Exception as e:  # logging a sent frame must not fail the send; counted
                self.stats.listener_errors += 1
                self._log.warning("sent-frame listener %r failed: %s", listener, e)
        return True

    def _bus_failed(self, exc: Exception) -> None:
        self.stats.bus_errors += 1
        self.last_error = exc
        self._connected.clear()
        self._failed.set()
        self._log.warning("CAN bus %s failed: %s", self.config.channel, exc)

    def _supervise(self) -> None:
        delay = self.config.reconnect_initial_s
        while not self._stopping.is_set():
            try:
                bus = self._bus_factory(self.config, self._filters)
            except Exception as e:  # BusError, or anything a custom factory raises
                self.stats.open_failures += 1
                self.last_error = e
                self._log.warning("cannot open CAN bus, retrying in %.2f s: %s", delay, e)
                self.retry_delays_s.append(delay)
                self._stopping.wait(delay)
                delay = min(delay * 2, self.config.reconnect_max_s)
                continue
            self._failed.clear()
            if self._stopping.is_set():  # stop() came while opening
                bus.shutdown()
                break
            try:
                notifier = can.Notifier(bus, [self._dispatch], timeout=self.config.recv_timeout_s)
            except Exception as e:
                bus.shutdown()
                self.stats.open_failures += 1
                self._log.warning("cannot start the receive thread: %s", e)
                self._stopping.wait(delay)
                delay = min(delay * 2, self.config.reconnect_max_s)
                continue
            opened_s = time.monotonic()
            self._bus = bus
            self.stats.connects += 1
            self._connected.set()
            _LOG.info("CAN bus %s open (%s)", self.config.channel, self.config.interface)
            self._failed.wait()
            self._connected.clear()
            self._bus = None
            notifier.stop(timeout=self.config.recv_timeout_s * 10 + 1.0)
            try:
                bus.shutdown()
            except Exception as e:  # a dead bus may fail to close; it is dropped either way
                _LOG.debug("shutdown of a failed bus: %s", e)
            if time.monotonic() - opened_s >= self.config.reconnect_max_s:
                delay = self.config.reconnect_initial_s  # it had been stable: retry fast
            if not self._stopping.is_set():
                self._stopping.wait(delay)
                delay = min(delay * 2, self.config.reconnect_max_s)
