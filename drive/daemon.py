"""The drive daemon: the I/O around :class:`drive.core.DriveCore`.

One :meth:`Daemon.step` at ``now_ns`` (monotonic) does, in this order:

1. **receive** -- takes the frames received since the last step without blocking: from the bus
   given to the constructor (``recv(timeout=0)``, each frame stamped with ``now_ns``), or from
   the :class:`drive.bus.CanLink` receive thread, which stamps each frame on arrival, logs it
   and checks it there (off the command path). Every frame is logged and passed through the
   :class:`can_dbc.monitor.ReceptionMonitor`: only a good frame (checksum, counter) of a
   *valid* message (on time, good streak) reaches the core, as SI quantities of the mapping
   layer grouped by watchdog input;
2. **command tick** when due (``control.command_rate_hz`` on an absolute grid): the core's
   tick, the command quantities encoded by the mapping/codec (counters and checksums filled by
   the packer) and sent; then the tick's telemetry and safety events are queued;
3. **planning**, after the frames of the step went out (so it can never delay them): a
   finished solve is taken (``"process"`` mode: a non-blocking poll of the planner process)
   and, at ``control.plan_rate_hz``, the core's planning request is submitted, or in
   ``"inline"`` mode solved right here (lock-step benches on a simulated clock). See
   :mod:`drive.daemon_planning`: a solved plan goes to the core stamped with the state time it
   was planned from (its age is compensated at every use); an exception, a failure status or
   an overrun goes to the core as a planner failure (fallback, then a stop).

:meth:`Daemon.run` is the real-time loop: a :class:`drive.realtime.RateKeeper` at the command
rate on the monotonic clock, ``sd_notify`` ``READY=1``/``WATCHDOG=1``/``STOPPING=1``, and on
SIGTERM/SIGINT: disengage, neutral command frames for ``NEUTRAL_ROUNDS`` periods, flush the
frame log, exit status 0. Without a bus given it opens one from ``[bus]`` through a
:class:`~drive.bus.CanLink`, which reopens it after bus errors: while it is gone the inputs time
out, the gate stops and disengages, and the loop keeps ticking, so the first frames after the
bus comes back are the neutral/stop frames.

Telemetry goes through :class:`drive.telemetry.TelemetryPublisher`; when Zenoh cannot be opened
the daemon runs on with a :class:`~drive.telemetry.NullPublisher` (counted in
``counters.zenoh_unavailable`` and logged). Inputs (goal, obstacles, pose) arrive over Zenoh or
through :meth:`Daemon.submit_input` -- the same validation and store either way.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Callable
from types import FrameType
from typing import Any, Literal

import can
from pydantic import ValidationError

from can_dbc.errors import CanDbcError
from can_dbc.mapping import SYSTEM_STATES
from can_dbc.monitor import ReceptionMonitor
from drive import sdnotify
from drive.bus import BusConfig as LinkConfig
from drive.bus import CanLink, can_filters, frame_message
from drive.config import DriveConfig
from drive.core import INPUT_GROUPS, DriveCore, TickOutput
from drive.daemon_planning import PlanningDriver
from drive.daemon_support import (
    DaemonCounters,
    ThreadClock,
    TickRecord,
    link_config,
    neutral_values,
    shutdown_event,
    vehicle_contract,
)
from drive.errors import ConfigError, TelemetryError
from drive.framelog import FrameLog, FrameLogConfig
from drive.messages import CanMessageStatsMsg, CanStatsMsg
from drive.planner_adapter import planner_config
from drive.realtime import RateKeeper, RealtimeOutcome, config_realtime, set_fifo
from drive.telemetry import NullPublisher, TelemetryPublisher
from drive.telemetry_builders import safety_event_msg
from drive.zenoh_inputs import InputStore

log = logging.getLogger(__name__)

PlannerMode = Literal["process", "inline"]
_Groups = tuple[list[tuple[str, dict[str, float], str]], int, float]

#: The AM-MPC on the validated ``[planner]`` section.
DEFAULT_PLANNER_FACTORY = "drive.planner_adapter:make_planner"
#: Command periods of neutral frames sent on shutdown.
NEUTRAL_ROUNDS = 5
#: A command frame sent later than this after its due time is late.
LATE_TOLERANCE_NS = 2_000_000
#: Frames taken per step at most (a flood cannot starve the command tick).
MAX_FRAMES_PER_STEP = 2000
_CAN_STATS_PERIOD_NS = 1_000_000_000
_SENSOR_GROUPS = frozenset({"wheel_speeds", "imu", "steering"})


class Daemon:
    """The drive loop with its I/O: bus, planner, telemetry, inputs, frame log.

    Parameters
    ----------
    cfg
        The validated config (``[planner]`` is validated here by ``planner.PlannerConfig``).
    bus
        An open python-can bus to use as is (the caller owns and closes it); ``None``: start()
        opens ``[bus]`` through a reconnecting :class:`~drive.bus.CanLink`. A given bus must
        not return the daemon's own frames (``virtual`` or ``socketcan`` with
        ``receive_own_messages`` off): one would latch ``command_id_seen``.
    planner_mode
        ``"process"``: a spawned planner process (default on the car); ``"inline"``: solved in
        :meth:`step` (lock-step benches on a simulated clock).
    clock_ns, wall_clock_ns
        Monotonic clock (control, used by :meth:`run`) and wall clock (telemetry stamps, input
        ages).
    planner_factory
        ``"module:callable"`` building the planner from the ``[planner]`` table.
    publisher
        Telemetry publisher to use; ``None``: open Zenoh from ``[zenoh]`` in :meth:`start`
        (a :class:`NullPublisher` if disabled or unavailable).
    record_ticks
        Keep a :class:`TickRecord` per command tick (benchmarks).

    Raises
    ------
    ConfigError
        A bad ``[planner]``, ``[bus]`` or ``[logging]`` value; the message names the field.
    """

    def __init__(
        self,
        cfg: DriveConfig,
        *,
        bus: can.BusABC | None = None,
        planner_mode: PlannerMode = "process",
        clock_ns: Callable[[], int] = time.monotonic_ns,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        planner_factory: str = DEFAULT_PLANNER_FACTORY,
        publisher: TelemetryPublisher | NullPublisher | None = None,
        record_ticks: bool = False,
    ) -> None:
        if planner_mode not in ("process", "inline"):
            raise ValueError(f"planner_mode must be 'process' or 'inline', got {planner_mode!r}")
        self.cfg = cfg
        self.planner_mode: PlannerMode = planner_mode
        self.planner_config = planner_config(cfg.planner)
        self._clock = clock_ns
        self._wall = wall_clock_ns
        codec, self.mapping = vehicle_contract(cfg)
        self.codec = codec
        # the frames only amdrive may send: one of them received means another sender
        self.own_ids: frozenset[tuple[int, bool]] = frozenset(
            (spec.frame_id, spec.message.is_extended_frame)
            for spec in map(codec.spec, self.mapping.command_messages)
        )
        self.monitor = ReceptionMonitor(codec, self.mapping.input_messages)
        # message -> [(watchdog group, quantities of the group in that message)]
        self._groups: dict[str, list[tuple[str, tuple[str, ...]]]] = {}
        for spec in self.mapping.input_specs():
            by_group: dict[str, list[str]] = {}
            for quantity, group in INPUT_GROUPS.items():
                try:
                    if self.mapping.input_message(quantity) == spec.name:
                        by_group.setdefault(group, []).append(quantity)
                except CanDbcError:
                    continue  # not mapped on this car
            self._groups[spec.name] = [(g, tuple(q)) for g, q in by_group.items()]
        self._input_clock = ThreadClock(clock_ns)
        self.inputs = InputStore(
            max_age_s=cfg.zenoh.input_max_age_s,
            wall_clock_ns=wall_clock_ns,
            mono_clock_ns=self._input_clock,
        )
        group_messages: dict[str, list[str]] = {}
        for message, entries in self._groups.items():
            for group, _ in entries:
                group_messages.setdefault(group, []).append(message)
        self.core = DriveCore(
            cfg,
            inputs=self.inputs,
            fault_names=self.mapping.value_labels("dbw_fault_code"),
            group_messages=group_messages,
        )
        # the CanLink's settings (reconnect back-off, udp_multicast port): may be replaced
        # before start()
        self.link_config: LinkConfig | None = link_config(cfg) if bus is None else None
        self._frame_log_config: FrameLogConfig | None = None
        if cfg.logging.frame_log_path is not None:
            try:
                self._frame_log_config = FrameLogConfig(
                    path=cfg.logging.frame_log_path,
                    max_bytes=cfg.logging.rotation_max_bytes,
                    flush_interval_s=cfg.logging.frame_log_flush_s,
                    keep=cfg.logging.rotation_keep,
                )
            except ValidationError as e:
                msg = e.errors()[0]["msg"].removeprefix("Value error, ")
                raise ConfigError(f"logging.frame_log_path: {msg}") from e
        self.counters = DaemonCounters()
        self.ticks: list[TickRecord] = []
        self._record = record_ticks
        self._bus = bus
        self._link: CanLink | None = None
        # decoded frames from the CanLink receive thread: (groups, stamp, bus timestamp)
        self._rx_queue: collections.deque[_Groups] = collections.deque()
        self.frame_log: FrameLog | None = None
        self.publisher: TelemetryPublisher | NullPublisher | None = publisher
        self._own_publisher = publisher is None
        self._session: Any = None
        self._zenoh_inputs: Any = None
        self.planning = PlanningDriver(
            self.core, self.counters, mode=planner_mode, factory=planner_factory,
            section=dict(cfg.planner), publish=self._publish, warn=self._warn,
            wall_clock_ns=wall_clock_ns, record=record_ticks,
        )  # fmt: skip
        self._started = False
        self._closed = False
        self._stop = threading.Event()
        self._cmd_period_ns = round(1e9 / cfg.control.command_rate_hz)
        self._plan_period_ns = round(1e9 / cfg.control.plan_rate_hz)
        self._next_cmd_ns: int | None = None
        self._next_plan_ns: int | None = None
        self._next_stats_ns: int | None = None
        self._last_out: TickOutput | None = None
        self._sensor_rx_ns: int | None = None
        self._sensor_bus_ts: float | None = None
        self._was_valid: dict[str, bool] = dict.fromkeys(self.monitor.messages, False)
        self._last_log_s: dict[str, float] = {}
        self._prev_planner_ns = 0
        self._prev_step_end_ns: int | None = None
        self._realtime: RealtimeOutcome | None = None  # what [realtime] got from the OS
        self._planner_fifo: bool | None = None  # [realtime] planner_priority granted
        self._thaw_at_close = False  # start() froze the process's objects (gc.freeze)
        if cfg.realtime.enabled and cfg.realtime.planner_priority is not None:
            self.planning.on_started = self._planner_realtime

    # ------------------------------------------------------------------ life cycle
    def start(self) -> None:
        """Start the planner, open the frame log, the bus (if none given) and Zenoh.

        Raises
        ------
        DriveError
            The planner cannot be built, or the frame log or bus config is unusable.
        """
        if self._started:
            return
        self.planning.start()
        # after the planner process (it stays SCHED_OTHER), before the threads started below:
        # they inherit it, so no thread holding the GIL is preempted by ordinary processes
        self._enter_realtime()
        if self._frame_log_config is not None:
            self.frame_log = FrameLog(self._frame_log_config)
        if self._bus is None and self.link_config is not None:
            sent = [self.frame_log.log_sent] if self.frame_log is not None else []
            self._link = CanLink(
                self.link_config,
                [self._on_link_frame],
                filters=can_filters((*self.monitor.frame_ids, *self.own_ids)),
                sent_listeners=sent,
            )
            self._link.start()
        if self.publisher is None:
            self.publisher = self._open_zenoh()
        # the start-up's objects (the DBC, numpy, the Zenoh session...) stay out of the cyclic
        # garbage collector's passes until close: a pass of its oldest generation over them
        # takes longer than a command period. What the loop makes is collected as usual. The
        # process's first freezer thaws at its close (gc.freeze is process-wide)
        self._thaw_at_close = gc.get_freeze_count() == 0
        gc.collect()
        gc.freeze()
        self._started = True

    def _open_zenoh(self) -> TelemetryPublisher | NullPublisher:
        zcfg = self.cfg.zenoh
        if not zcfg.enabled:
            return NullPublisher("zenoh disabled in config")
        from drive.telemetry import open_session
        from drive.zenoh_inputs import ZenohInputs

        try:
            self._session = open_session(zcfg)
            publisher = TelemetryPublisher(
                self._session, self.cfg.vehicle_id, queue_size=zcfg.publish_queue
            )
            self._zenoh_inputs = ZenohInputs(self._session, self.cfg.vehicle_id, self.inputs)
        except (TelemetryError, ImportError) as e:
            self.counters.zenoh_unavailable += 1
            log.warning("zenoh unavailable, running without telemetry and Zenoh inputs: %s", e)
            self._close_session()
            return NullPublisher(str(e))
        return publisher

    def _close_session(self) -> None:
        if self._zenoh_inputs is not None:
            self._zenoh_inputs.close()
            self._zenoh_inputs = None
        if self._session is not None:
            try:
                self._session.close()
            except Exception as e:  # closing a broken session must not stop the shutdown
                log.debug("zenoh session close: %s", e)
            self._session = None

    def close(self) -> None:
        """Stop the planner, the bus link, telemetry and the frame log (flushed). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.planning.close()
        if self._link is not None:
            self._link.stop()
        if self.publisher is not None and self._own_publisher:
            self.publisher.close()
        self._close_session()
        if self.frame_log is not None:
            self.frame_log.stop()
        if self._started and self._thaw_at_close:
            gc.unfreeze()

    def __enter__(self) -> Daemon:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def link(self) -> CanLink | None:
        """The reconnecting bus link (``None`` when a bus was given)."""
        return self._link

    @property
    def last_tick(self) -> TickOutput | None:
        """The latest command tick (commands, events, state)."""
        return self._last_out

    @property
    def planner_pid(self) -> int | None:
        """Process id of the planner process (``"process"`` mode)."""
        return self.planning.pid

    @property
    def solve_times_s(self) -> list[float]:
        """Every solve's own time (kept with ``record_ticks``)."""
        return self.planning.solve_times_s

    # ------------------------------------------------------------------ inputs
    def submit_input(self, topic: str, payload: bytes, now_ns: int) -> bool:
        """Offer a Zenoh input message (``input/goal``, ``input/obstacles``, ``input/pose``).

        The same validation as the Zenoh subscription (rejections counted by reason in
        ``inputs``); ``now_ns`` is its monotonic reception time. Returns whether it was accepted.
        """
        self._input_clock.set(now_ns)
        try:
            return self.inputs.offer(topic, payload)
        finally:
            self._input_clock.set(None)

    # ------------------------------------------------------------------ the step
    def _on_link_frame(self, msg: can.Message) -> None:
        # the CanLink receive thread: stamp on arrival, log, check and decode here (the monitor
        # is fed from one thread, this one), hand the quantities over to the loop
        stamp = self._clock()
        groups = self._decode(msg, stamp)
        if groups:
            self._rx_queue.append((groups, stamp, msg.timestamp))

    def step(self, now_ns: int) -> None:
        """Receive, send the command frames when due, then take a plan and plan when due.

        Nothing blocks except an ``"inline"`` solve. The planner's work comes after the command
        frames of the step, so it can never delay them; a plan taken here is used from the
        next command tick on (its age compensated).
        """
        if not self._started:
            self.start()
        self.counters.steps += 1
        if self._next_cmd_ns is None:
            self._next_cmd_ns = now_ns
            self._next_plan_ns = now_ns
            self._next_stats_ns = now_ns + _CAN_STATS_PERIOD_NS
        self._receive(now_ns)
        if now_ns >= self._next_cmd_ns:
            self._command_tick(now_ns)
        t0 = time.perf_counter_ns()
        self.planning.poll(now_ns)
        if self._next_plan_ns is not None and now_ns >= self._next_plan_ns:
            self._next_plan_ns = self._advance(self._next_plan_ns, self._plan_period_ns, now_ns)
            self.planning.plan(now_ns)
        self._prev_planner_ns = time.perf_counter_ns() - t0
        self._prev_step_end_ns = self._clock()
        if self._next_stats_ns is not None and now_ns >= self._next_stats_ns:
            self._next_stats_ns += _CAN_STATS_PERIOD_NS
            self._publish("can/stats", self.can_stats())
            if self.publisher is not None and not isinstance(self.publisher, NullPublisher):
                self.publisher.publish_stats()

    @staticmethod
    def _advance(due_ns: int, period_ns: int, now_ns: int) -> int:
        nxt = due_ns + period_ns
        if now_ns >= nxt:  # more than a period behind: skip ahead, never burst
            nxt += ((now_ns - nxt) // period_ns + 1) * period_ns
        return nxt

    def _receive(self, now_ns: int) -> None:
        bus = self._bus
        for _ in range(MAX_FRAMES_PER_STEP):
            if bus is not None:
                try:
                    msg = bus.recv(timeout=0.0)
                except (can.CanError, OSError) as e:
                    self._warn("rx", "receive failed: %s", e)
                    return
                if msg is None:
                    return
                groups = self._decode(msg, now_ns)
                if groups:
                    self._feed(groups, now_ns, msg.timestamp)
            else:
                if not self._rx_queue:
                    return
                self._feed(*self._rx_queue.popleft())

    def _decode(
        self, msg: can.Message, stamp_ns: int
    ) -> list[tuple[str, dict[str, float], str]] | None:
        """Log a received frame; its quantities by watchdog group if it is good and valid."""
        self.counters.rx_frames += 1
        if self.frame_log is not None:
            self.frame_log.on_message_received(msg)
        if (msg.arbitration_id, msg.is_extended_id) in self.own_ids:
            self._foreign_command(msg)
            return None
        decoded = self.monitor.update(msg, stamp_ns)
        if decoded is None:
            self.counters.rx_rejected += 1
            return None
        name = decoded.message
        if not self.monitor.valid(name, stamp_ns):
            self.counters.rx_not_valid += 1
            return None
        quantities = self.mapping.inputs_from(decoded)
        return [
            (group, {q: float(quantities[q]) for q in names}, name)
            for group, names in self._groups.get(name, ())
        ]

    def _foreign_command(self, msg: can.Message) -> None:
        # no node gets its own frames back (CanLink drops the echoes a bus gives back): this
        # one came from another sender
        self.counters.foreign_command_frames += 1
        spec = self.codec.spec_for(msg.arbitration_id, msg.is_extended_id)
        detail = (
            f"{spec.name if spec else hex(msg.arbitration_id)} (0x{msg.arbitration_id:X}#"
            f"{bytes(msg.data).hex().upper()}) from another sender"
        )
        if self.core.foreign_sender is None:
            log.error("another node sends amdrive's command frames: %s", detail)
        self.core.on_foreign_command(detail)

    def _feed(
        self, groups: list[tuple[str, dict[str, float], str]], stamp_ns: int, bus_ts: float
    ) -> None:
        for group, values, message in groups:
            self.core.on_frame(group, values, stamp_ns, message=message)
            if group in _SENSOR_GROUPS:
                self._sensor_rx_ns = stamp_ns
                self._sensor_bus_ts = bus_ts
        self.counters.rx_to_core += 1

    # ------------------------------------------------------------------ act
    def _command_tick(self, now_ns: int) -> None:
        due = self._next_cmd_ns if self._next_cmd_ns is not None else now_ns
        nxt = self._advance(due, self._cmd_period_ns, now_ns)
        self.counters.skipped_ticks += (nxt - due) // self._cmd_period_ns - 1
        self._next_cmd_ns = nxt
        out = self.core.tick(now_ns)
        self._last_out = out
        self._send_quantities(out.quantities)
        sent_ns = self._clock()
        self.counters.command_ticks += 1
        if sent_ns - due > LATE_TOLERANCE_NS:
            self.counters.late_ticks += 1
        if self._record:
            self.ticks.append(
                TickRecord(
                    due_ns=due,
                    sent_ns=sent_ns,
                    sensor_rx_ns=self._sensor_rx_ns,
                    sensor_bus_ts_s=self._sensor_bus_ts,
                    sent_wall_s=time.time(),
                    planner_ns=self._prev_planner_ns,
                    prev_step_end_ns=self._prev_step_end_ns,
                    planner_busy=self.planning.busy,
                    state=out.commands.system_state,
                )
            )
        self._check_timeouts(now_ns)
        wall = self._wall()
        offset = wall - now_ns
        for event in out.events:
            self._publish("safety/event", safety_event_msg(event, mono_to_wall_ns=offset))
        for topic, message in self.core.telemetry(out, now_ns=now_ns, wall_ns=wall):
            self._publish(topic, message)

    def _send_quantities(self, quantities: dict[str, float | bool | str]) -> None:
        values: dict[str, float | int | bool] = {
            k: v for k, v in quantities.items() if not isinstance(v, str)
        }
        values["system_state"] = SYSTEM_STATES[str(quantities["system_state"])]
        try:
            frames = self.mapping.encode(values)
        except CanDbcError as e:
            # the gate keeps every value in range; if one is not, send nothing half-made but
            # the neutral frames (which disengage the DBW kit), and count it
            self.counters.encode_errors += 1
            self._warn("encode", "command frames could not be encoded, sending neutral: %s", e)
            frames = self.mapping.encode(self._neutral_values())
        for frame in frames:
            self._send(frame_message(frame))

    def _send(self, msg: can.Message) -> None:
        if self._link is not None:
            ok = self._link.send(msg)
        elif self._bus is not None:
            try:
                self._bus.send(msg)
                ok = True
            except (can.CanError, OSError) as e:
                ok = False
                self._warn("tx", "send 0x%X failed: %s", msg.arbitration_id, e)
            if ok and self.frame_log is not None:
                self.frame_log.log_sent(msg)
        else:
            ok = False
        if ok:
            self.counters.tx_frames += 1
        else:
            self.counters.tx_failed += 1

    def _neutral_values(self) -> dict[str, float | int | bool]:
        return neutral_values(self.cfg, self.core.gate, self._last_out)

    def send_neutral(self) -> None:
        """Send one round of neutral command frames (every enable off, DISENGAGED)."""
        for frame in self.mapping.encode(self._neutral_values()):
            self._send(frame_message(frame))

    def _check_timeouts(self, now_ns: int) -> None:
        for name in self.monitor.messages:
            valid = self.monitor.valid(name, now_ns)
            if self._was_valid[name] and not valid:
                self.counters.timeouts[name] = self.counters.timeouts.get(name, 0) + 1
            self._was_valid[name] = valid

    # ------------------------------------------------------------------ plan
    # ------------------------------------------------------------------ telemetry
    def _publish(self, topic: str, message: Any) -> None:
        if self.publisher is not None:
            self.publisher.publish(topic, message)

    def can_stats(self) -> CanStatsMsg:
        """The monitor's reception counts per message and the transmission counts."""
        now = self._clock()
        rx = {}
        for name in self.monitor.messages:
            errors = self.monitor.message_errors(name)
            age = self.monitor.age_ns(name, now)
            rx[name] = CanMessageStatsMsg(
                received=errors.good,
                bad_checksum=errors.bad_checksum,
                bad_counter=errors.bad_counter,
                timeouts=self.counters.timeouts.get(name, 0),
                age_s=None if age is None else age / 1e9,
            )
        link = self._link
        return CanStatsMsg(
            stamp_ns=self._wall(),
            rx=rx,
            tx_frames=self.counters.tx_frames,
            tx_errors=self.counters.tx_failed,
            bus_errors=0 if link is None else link.stats.bus_errors,
            foreign_command_frames=self.counters.foreign_command_frames,
        )

    def _warn(self, key: str, message: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last_log_s.get(key, -math.inf) >= 1.0:
            self._last_log_s[key] = now
            log.warning(message, *args)

    # ------------------------------------------------------------------ real time
    def request_stop(self) -> None:
        """Ask :meth:`run` to stop after the current step (thread- and signal-safe)."""
        self._stop.set()

    def run(self, *, duration_s: float | None = None) -> int:
        """The real-time loop until SIGTERM/SIGINT, :meth:`request_stop` or ``duration_s``.

        Returns the exit status (0): the car is disengaged, neutral frames were sent and the
        frame log is flushed and closed.
        """
        previous: dict[int, Any] = {}  # signal number -> handler
        if threading.current_thread() is threading.main_thread():

            def on_signal(signum: int, frame: FrameType | None) -> None:
                del frame
                log.info("signal %d: disengaging and stopping", signum)
                self._stop.set()

            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[int(sig)] = signal.signal(sig, on_signal)
        try:
            self.start()
            keeper = RateKeeper(
                self.cfg.control.command_rate_hz,
                lag_tolerance_s=LATE_TOLERANCE_NS / 1e9,
                clock_ns=self._clock,
            )
            self._next_cmd_ns = keeper.next_due_ns
            self._next_plan_ns = keeper.next_due_ns
            self._next_stats_ns = keeper.next_due_ns + _CAN_STATS_PERIOD_NS
            watchdog_s = sdnotify.watchdog_period_s()
            next_watchdog = 0
            sdnotify.notify("READY=1")
            log.info(
                "amdrive running: %s bus %r, planner %s, %.0f Hz commands, %.0f Hz planning",
                self.cfg.bus.interface, self.cfg.bus.channel, self.planner_mode,
                self.cfg.control.command_rate_hz, self.cfg.control.plan_rate_hz,
            )  # fmt: skip
            start = self._clock()
            end = None if duration_s is None else start + int(duration_s * 1e9)
            while not self._stop.is_set():
                keeper.keep_time()
                now = self._clock()
                self.step(now)
                if watchdog_s is not None and now >= next_watchdog:
                    sdnotify.notify("WATCHDOG=1")
                    next_watchdog = now + int(watchdog_s * 1e9 / 2)
                if end is not None and now >= end:
                    break
            sdnotify.notify("STOPPING=1")
            self.shutdown()
        finally:
            self.close()
            for signum, handler in previous.items():
                signal.signal(signum, handler)
        # one line a bench (or a reader of the journal) can hold against the frame log
        log.info("counters at exit: %s", json.dumps(self.exit_summary(), sort_keys=True))
        return 0

    def _enter_realtime(self) -> None:
        """``[realtime]``: this thread (the control loop's) and the ones it starts from now on
        (CAN receive, Zenoh) pinned and at SCHED_FIFO; the planner process is already running.
        A planner process restarted after a crash inherits both: it drops the policy
        (:func:`drive.realtime.leave_realtime`), the pinning stays.
        """
        rt = self.cfg.realtime
        if not rt.enabled:
            return
        outcome = config_realtime(rt)
        self._realtime = outcome
        self.counters.realtime_refused += len(outcome.refused)
        for reason in outcome.refused:
            log.warning("realtime: %s; the control loop runs on without it", reason)
        if outcome.fifo or outcome.pinned:
            log.info(
                "realtime: control loop %s%s",
                f"at SCHED_FIFO {rt.priority}" if outcome.fifo else "at normal priority",
                f", on CPUs {list(rt.cpus)}" if outcome.pinned else "",
            )

    def _planner_realtime(self, pid: int) -> None:
        """``[realtime] planner_priority``: a (re)started planner process at SCHED_FIFO."""
        priority = self.cfg.realtime.planner_priority
        if priority is None:
            return
        reason = set_fifo(pid, priority)
        self._planner_fifo = reason is None
        if reason is None:
            log.info("realtime: planner process %d at SCHED_FIFO %d", pid, priority)
        else:
            self.counters.realtime_refused += 1
            log.warning("realtime: planner process %s; it runs on without", reason)

    def exit_summary(self) -> dict[str, Any]:
        """JSON-ready counts: the daemon's counters, the monitor's, the frames logged."""
        return {
            # the inputs as the store counted them, whichever path they came by
            "counters": {
                **dataclasses.asdict(self.counters),
                "inputs_accepted": self.inputs.accepted_total,
                "inputs_rejected": self.inputs.rejected_total,
            },
            "monitor": self.monitor.errors.as_dict(),
            "received": {n: self.monitor.message_errors(n).good for n in self.monitor.messages},
            "frames_logged": None if self.frame_log is None else self.frame_log.frames,
            "telemetry": None if self.publisher is None else self.publisher.stats().model_dump(),
            "realtime": None
            if self._realtime is None
            else {**self._realtime.as_json(), "planner_fifo": self._planner_fifo},
        }

    def shutdown(self) -> None:
        """Disengage: neutral command frames for :data:`NEUTRAL_ROUNDS` command periods."""
        state = self.core.gate.state.value
        log.info("shutdown: disengaging from %s, sending neutral commands", state)
        self._publish(
            "safety/event",
            safety_event_msg(
                shutdown_event(self._clock(), state), mono_to_wall_ns=self._wall() - self._clock()
            ),
        )
        for k in range(NEUTRAL_ROUNDS):
            if k:
                time.sleep(self._cmd_period_ns / 1e9)
            self._receive(self._clock())
            self.send_neutral()
