"""The simulator's Zenoh peer, which a bench can take away and bring back (``SIGUSR2``).

A car's perception and localization talk to the daemon through a Zenoh peer (or a router).
For the fault "Zenoh peer gone" the simulator's session must really go: :meth:`ZenohLink.toggle`
asks a worker thread of its own to undeclare the publishers and close the session (the TCP link
to the daemon's listen endpoint closes; nothing is published while it is down, each withheld
message counted), and the next toggle opens a new session with the same config, which connects
to the daemon again (a new Zenoh id: a restarted peer, as a router or perception process that
comes back). Opening and closing happen on the worker, never on the simulator's real-time loop,
whose frames must keep their period meanwhile.

Every change is recorded with its ``CLOCK_MONOTONIC`` stamp (``outages``: ``down_mono_ns``,
``up_mono_ns``), so a bench can measure from the moment publishing stopped.

With ``watch_safety_state`` the session also subscribes to the daemon's ``safety/state``
(the latest message kept): :meth:`ZenohLink.gate_ready` tells whether the daemon says an
ENGAGE press would engage once the driver lets go, which a safety driver waits for.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from drive.config import ZenohConfig
from drive.messages import SafetyStateMsg, key
from drive.sim.ecu_perception import InputMessage, ZenohInputPublisher

log = logging.getLogger(__name__)

#: How often a failed re-open is retried (the listen port may still be held for a moment).
REOPEN_RETRY_S = 0.5
#: A ``safety/state`` older than this says nothing (the daemon publishes one per command tick).
SAFETY_STATE_MAX_AGE_S = 0.5


class ZenohLink:
    """A session and its input publisher that :meth:`toggle` closes and re-opens.

    Parameters
    ----------
    cfg
        The simulator's ``[zenoh]`` section.
    vehicle_id
        The key space of the inputs.
    opener
        Opens a session for ``cfg`` (:func:`drive.telemetry.open_session`).
    watch_safety_state
        Also subscribe to the daemon's ``safety/state`` (:meth:`gate_ready`).
    """

    def __init__(
        self,
        cfg: ZenohConfig,
        vehicle_id: str,
        opener: Callable[[ZenohConfig], Any],
        *,
        watch_safety_state: bool = False,
    ) -> None:
        self._cfg = cfg
        self._vehicle_id = vehicle_id
        self._opener = opener
        self._watch = watch_safety_state
        self._lock = threading.Lock()
        self._session: Any = None
        self._publisher: ZenohInputPublisher | None = None
        self._state_sub: Any = None
        self._ready = False
        self._ready_at = -math.inf
        self.bad_safety_states = 0  # safety/state payloads that did not validate
        self.published = 0  # over every session
        self.errors = 0
        self.withheld = 0  # messages not sent while the session was down
        self.sessions = 0
        self.open_failures = 0
        self.outages: list[dict[str, int | None]] = []
        self._wanted_up = True
        self._wake = threading.Event()
        self._closing = False
        self._open()  # the first session opens here: a failure is the caller's error
        self._thread = threading.Thread(target=self._run, name="sim-zenoh-link", daemon=True)
        self._thread.start()

    @property
    def up(self) -> bool:
        """Whether a session is open and publishing."""
        with self._lock:
            return self._publisher is not None

    def publish(self, message: InputMessage) -> None:
        """Put one message on the open session, or count it withheld while down."""
        with self._lock:  # held during the put: a close never races a put
            pub = self._publisher
            if pub is None:
                self.withheld += 1
                return
            before = pub.errors
            pub.publish(message)
            if pub.errors == before:
                self.published += 1
            else:
                self.errors += 1

    def gate_ready(self) -> bool:
        """Whether the newest ``safety/state``, received within :data:`SAFETY_STATE_MAX_AGE_S`,
        says a press would engage once the driver lets go of the pedals and the wheel
        (``ready_once_released``). ``False`` before any, once the daemon has gone quiet, while
        the session is down, and without ``watch_safety_state``."""
        now = time.monotonic()
        with self._lock:
            sub = self._state_sub
            if sub is None:
                return False
            sample = sub.try_recv()
            if sample is not None:
                try:
                    msg = SafetyStateMsg.model_validate_json(sample.payload.to_bytes())
                    self._ready, self._ready_at = msg.ready_once_released, now
                except ValidationError as e:
                    self.bad_safety_states += 1
                    self._ready = False
                    if self.bad_safety_states == 1:
                        log.warning("zenoh: a safety/state that does not validate: %s", e)
            return self._ready and now - self._ready_at <= SAFETY_STATE_MAX_AGE_S

    def toggle(self) -> None:
        """Take the session down, or bring it back (async-signal safe: sets a flag)."""
        self._wanted_up = not self._wanted_up
        self._wake.set()

    def close(self) -> None:
        """Stop the worker, close the session. Idempotent."""
        self._closing = True
        self._wake.set()
        self._thread.join(10.0)
        self._down(outage=False)

    def as_json(self) -> dict[str, Any]:
        """Counters and outages for the simulator's exit line."""
        return {
            "published": self.published,
            "errors": self.errors,
            "withheld": self.withheld,
            "sessions": self.sessions,
            "open_failures": self.open_failures,
            "outages": list(self.outages),
            "bad_safety_states": self.bad_safety_states,
        }

    # ------------------------------------------------------------------ the worker
    def _run(self) -> None:
        while True:
            self._wake.wait(REOPEN_RETRY_S)
            self._wake.clear()
            if self._closing:
                return
            if not self._wanted_up and self.up:
                self._down()
                log.warning("zenoh: session closed (peer gone)")
            elif self._wanted_up and not self.up:
                try:
                    self._open()
                except Exception as e:  # retried: the listen port may still be held
                    self.open_failures += 1
                    log.warning("zenoh: re-open failed (%d so far): %s", self.open_failures, e)
                    continue
                log.warning("zenoh: session open again (peer back)")

    def _open(self) -> None:
        import zenoh

        session = self._opener(self._cfg)
        try:
            publisher = ZenohInputPublisher(session, self._vehicle_id)
            state_sub = (
                session.declare_subscriber(
                    key(self._vehicle_id, "safety/state"), zenoh.handlers.RingChannel(1)
                )
                if self._watch
                else None
            )
        except Exception:
            session.close()
            raise
        with self._lock:
            self._session, self._publisher = session, publisher
            self._state_sub, self._ready = state_sub, False
            self.sessions += 1
            if self.outages and self.outages[-1]["up_mono_ns"] is None:
                self.outages[-1]["up_mono_ns"] = time.monotonic_ns()

    def _down(self, *, outage: bool = True) -> None:
        with self._lock:
            session, publisher, state_sub = self._session, self._publisher, self._state_sub
            self._session = self._publisher = self._state_sub = None
            self._ready = False
            if publisher is not None and outage:
                self.outages.append({"down_mono_ns": time.monotonic_ns(), "up_mono_ns": None})
        # closing (which may take a while) outside the lock: publish() only counts meanwhile
        if publisher is not None:
            publisher.close()
        if state_sub is not None:
            try:
                state_sub.undeclare()
            except Exception as e:
                log.debug("undeclare: %s", e)
        if session is not None:
            try:
                session.close()
            except Exception as e:
                log.debug("zenoh session close: %s", e)
