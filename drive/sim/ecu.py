"""The ECU emulator: the simulated car on a python-can bus, speaking the DBC like the real one.

:class:`EcuEmulator` wraps a :class:`~drive.sim.world.SimWorld` (the car, its DBW kit, the
traffic, perception and the ground truth) and a python-can bus:

- **receive**: the kit's acceptance filter (a CAN controller's hardware filter) passes only
  the IDs of the mapping's command messages; every other frame is dropped before any decoding
  and counted (:attr:`EcuStats.rx_filtered`). On ``socketcan`` the kernel does that first
  (:meth:`EcuEmulator.install_filters`); python-can's own filtering is not used on buses that
  filter in Python (``udp_multicast``, ``virtual``): their ``recv(timeout=0)`` returns None at
  the first frame it filters out, which ended a drain there -- under foreign traffic the
  commands queued up behind it and the kit's command timeout fired. Each frame passed goes
  through a :class:`~can_dbc.monitor.ReceptionMonitor` over the mapping's command messages
  (checksum, length, rolling counter, as the DBW kit's parser does). A command frame the kit
  consumes reaches :meth:`~drive.sim.vehicle.SimulatedVehicle.receive` with ``valid=True``
  and its command quantities, or ``valid=False`` (bad checksum, repeated or skipped counter,
  wrong length); the rejections are counted per message (:attr:`EcuEmulator.rejected`, and
  by reason in the monitor's error counts). The kit's own command timeout is the kit's
  (``dbw.cmd_timeout_s``): when command frames stop, it disengages and brakes the car.
- **send**: every vehicle message of the mapping goes out at its DBC ``GenMsgCycleTime`` on an
  absolute schedule (staggered 1 ms apart within the cycle, as separate ECUs are), its
  quantities sampled from the car at the due time (sensor noise drawn then) and encoded by the
  codec (counter and checksum filled).
- **perception**: each object list the world produces becomes an ``input/obstacles`` and an
  ``input/goal`` message (:mod:`drive.sim.ecu_perception`), queued for :meth:`take_inputs`
  (lock-step) or handed to the ``publish`` callback of :meth:`run` (Zenoh, real time).

:meth:`EcuEmulator.step` runs everything up to ``now_ns`` on the caller's clock (lock-step
benches on a simulated clock); :meth:`EcuEmulator.run` is the real-time loop on the monotonic
clock (a :class:`~drive.realtime.RateKeeper` at ``tick_hz``). The world's clock is the one the
emulator is stepped with, so build the world with ``start_ns`` on that clock.

Faults: :meth:`EcuEmulator.schedule_fault` makes the kit latch a fault code (actuator or
sensor failure) at a scenario time; it shows in ``DBW_STATUS`` and the kit brings the car to
a stop.

The driver model: the world's car follows a :class:`~drive.sim.vehicle.DriverScript`; pass
``driver`` to replace the world's default (press ENGAGE at ``engage_at_s``) with a script that
also presses the brake pedal, the accelerator or applies steering torque at given times. The
inputs go out in the ``DRIVER_INPUT`` quantities and drive the kit's overrides.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from can_dbc.codec import Codec
from can_dbc.mapping import VehicleMapping, default_mapping
from can_dbc.monitor import MonitorConfig, ReceptionMonitor
from drive.bus import can_filters, frame_message
from drive.realtime import RateKeeper, RateStats
from drive.sim.dbw import DbwMode, FaultCode
from drive.sim.ecu_frames import CommandDecoder, VehicleFrameEncoder
from drive.sim.ecu_perception import InputMessage, PerceptionOutput, PerceptionOutputParams
from drive.sim.errors import SimError
from drive.sim.perception import PerceivedObject
from drive.sim.sensors import EmissionScheduler
from drive.sim.vehicle import DriverEvent, DriverScript
from drive.sim.world import SimWorld

log = logging.getLogger(__name__)

MAX_REALTIME_STEP_NS = 50_000_000  # the most world time one real-time step advances


@dataclass
class EcuStats:
    """What the emulator did (read from any thread)."""

    rx_frames: int = 0  # frames the acceptance filter passed (command IDs)
    rx_filtered: int = 0  # foreign frames the acceptance filter dropped
    tx_frames: dict[str, int] = field(default_factory=dict)
    tx_errors: int = 0
    object_lists: int = 0
    inputs_dropped: int = 0  # input messages nobody took before the queue filled


class EcuEmulator:
    """The simulated vehicle on a bus (see the module docstring).

    Parameters
    ----------
    bus
        An open python-can bus (``virtual`` in lock-step benches; ``socketcan``/``udp_multicast``
        for ``amdrive sim``). The emulator only sends and reads with ``recv(timeout=0)``.
    world
        The scenario's world, built with ``start_ns`` on the clock the emulator is stepped with.
    codec, mapping
        The vehicle DBC's codec (default: the packaged DBC) and its mapping (default:
        :func:`can_dbc.mapping.default_mapping`).
    monitor
        Strictness of the command reception (timeouts only affect the monitor's validity
        report; the kit judges each frame by its checksum and counter).
    perception
        How object lists and the goal become the daemon's input messages.
    driver
        Replaces the world's driver script (None: keep the world's).
    engage_on_request
        The driver presses ENGAGE (once) when the first valid heartbeat asking to engage
        arrives while the kit is not enabled, as a safety driver does when the system says it
        is ready (:meth:`press_engage`).
    stamp_offset_ns
        Added to the world clock to stamp the input messages (their ``stamp_ns`` is wall
        time: :meth:`run` sets it to wall minus monotonic; a lock-step bench passes what
        matches its daemon's wall clock).
    """

    def __init__(
        self,
        bus: can.BusABC,
        world: SimWorld,
        *,
        codec: Codec | None = None,
        mapping: VehicleMapping | None = None,
        monitor: MonitorConfig | None = None,
        perception: PerceptionOutputParams | None = None,
        driver: DriverScript | None = None,
        engage_on_request: bool = False,
        stamp_offset_ns: int = 0,
    ) -> None:
        self.bus = bus
        self.world = world
        self.codec = codec or Codec.default()
        self.mapping = mapping or default_mapping()
        self.encoder = VehicleFrameEncoder(self.codec, self.mapping)
        self.commands = CommandDecoder(self.codec, self.mapping)
        self.monitor = ReceptionMonitor(self.codec, self.commands.messages, config=monitor)
        self.perception = PerceptionOutput(world.scenario, perception)
        if driver is not None:
            world.vehicle.driver = driver
        self.stamp_offset_ns = stamp_offset_ns
        self._engage_presses_left = 1 if engage_on_request else 0
        # Frames go out at the end of the world's 1 ms ticks: the first slot is one tick in.
        self._schedule = EmissionScheduler(
            self.encoder.cycles_ms(), start_ns=world.now_ns + 1_000_000
        )
        self._faults: list[tuple[int, FaultCode]] = []
        self._world_start_ns = world.now_ns - round(world.t_s(world.now_ns) * 1e9)
        self._accept = frozenset(self.monitor.frame_ids)
        self.rejected = dict.fromkeys(self.commands.messages, 0)
        self.stats = EcuStats(tx_frames=dict.fromkeys(self.encoder.messages, 0))
        self._inputs: deque[InputMessage] = deque(maxlen=1000)
        self.rate: RateStats | None = None
        self.world_lag_max_ns = 0  # real time: how far the world fell behind the wall clock

    @property
    def frame_ids(self) -> tuple[tuple[int, bool], ...]:
        """``(frame_id, is_extended_id)`` of the command messages (for the bus filters)."""
        return self.monitor.frame_ids

    def filters(self) -> list[can.typechecking.CanFilter]:
        """python-can filters passing only the command messages."""
        return can_filters(self.frame_ids)

    def install_filters(self) -> bool:
        """Set :meth:`filters` on the bus if its interface filters natively; True if it did.

        ``socketcan`` filters in the kernel (and hardware interfaces in their controller): the
        foreign frames never reach Python. An interface without that (``udp_multicast``,
        ``virtual``) would filter inside ``recv``, whose ``recv(timeout=0)`` returns None at
        the first frame it drops -- a drain would stop there with the commands still queued
        behind it. There the emulator's own acceptance filter drops them instead (each frame's
        ID looked up in a set, before any decoding).
        """
        if type(self.bus)._apply_filters is can.BusABC._apply_filters:
            return False  # python-can's hook for kernel/hardware filtering is not implemented
        self.bus.set_filters(self.filters())
        return True

    @property
    def skipped_slots(self) -> dict[str, int]:
        """Frame slots missed because the caller fell more than a cycle behind."""
        return dict(self._schedule.skipped)

    def schedule_fault(self, t_s: float, code: FaultCode) -> None:
        """The kit latches ``code`` at scenario time ``t_s`` (an actuator or sensor failure)."""
        self._faults.append((self._world_start_ns + round(t_s * 1e9), code))
        self._faults.sort()

    # -- lock-step ------------------------------------------------------------------------
    def step(self, now_ns: int, *, catch_up: bool = True) -> None:
        """Drain the received frames, advance the world to ``now_ns``, send the frames due.

        With ``catch_up`` (lock-step) every frame slot up to ``now_ns`` is sent, each sampled
        at its own slot time, however far one step reaches. Without it (real time) the frames
        due go out once, sampled now, and slots missed by more than a cycle are skipped and
        counted (:attr:`skipped_slots`), as a late ECU does rather than bursting.
        """
        if now_ns < self.world.now_ns:
            raise SimError(f"cannot step backwards to {now_ns} ns from {self.world.now_ns} ns")
        self._drain(now_ns)
        while True:
            target = min(self._schedule.next_due_ns(), now_ns) if catch_up else now_ns
            if self._faults:
                target = min(target, max(self._faults[0][0], self.world.now_ns))
            out = self.world.advance(target)
            while self._faults and self._faults[0][0] <= self.world.now_ns:
                self.world.vehicle.dbw.inject_fault(self._faults.pop(0)[1])
            for object_list in out.object_lists:
                self._perceive(object_list.objects, object_list.stamp_ns)
            t = self.world.now_ns
            for message in self._schedule.due(t):
                self._send(message)
            if target >= now_ns:
                return

    def take_inputs(self) -> list[InputMessage]:
        """The input messages produced since the last call (oldest first)."""
        out = list(self._inputs)
        self._inputs.clear()
        return out

    def _drain(self, now_ns: int) -> None:
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as e:
                raise SimError(f"the bus failed: {e}") from e
            if msg is None:
                return
            if (msg.arbitration_id, msg.is_extended_id) not in self._accept:
                self.stats.rx_filtered += 1  # the acceptance filter: before any decoding
                continue
            self.stats.rx_frames += 1
            self._take(msg, now_ns)

    def _take(self, msg: can.Message, now_ns: int) -> None:
        spec = self.codec.spec_for(msg.arbitration_id, msg.is_extended_id)
        known = spec is not None and spec.name in self.rejected
        breaks = self.monitor.message_errors(spec.name).bad_counter if known and spec else 0
        decoded = self.monitor.update(msg, now_ns)
        if spec is None or not known:
            return  # not a command message (the monitor counted it as unknown)
        # the frame's rolling counter did not continue its message's sequence
        counter_break = self.monitor.message_errors(spec.name).bad_counter > breaks
        if decoded is None:
            self.rejected[spec.name] += 1
        kit_frames = self.commands.kit_frames.get(spec.name)
        if kit_frames is None:
            return  # a command message the kit does not consume (AMD_CONTROL_STATUS)
        vehicle = self.world.vehicle
        if decoded is None:
            for kit_frame in kit_frames:
                vehicle.receive(
                    kit_frame, {}, valid=False, now_ns=now_ns, counter_break=counter_break
                )
        else:
            quantities = self.commands.quantities(decoded)
            for kit_frame in kit_frames:
                vehicle.receive(kit_frame, dict(quantities), valid=True, now_ns=now_ns)
            if (
                self._engage_presses_left > 0
                and quantities.get("enable_request", 0.0) == 1.0
                and vehicle.mode is not DbwMode.ENABLED
            ):
                self._engage_presses_left -= 1
                self.press_engage(now_ns)

    def press_engage(self, now_ns: int, hold_s: float = 0.2) -> None:
        """The driver presses ENGAGE at ``now_ns`` for ``hold_s`` (on top of the script)."""
        vehicle = self.world.vehicle
        script = vehicle.driver
        t_s = self.world.t_s(now_ns)
        at_press = script.at(t_s)
        at_release = script.at(t_s + hold_s)
        press = DriverEvent(
            t_s=t_s,
            brake_pedal_pct=at_press.brake_pedal_pct,
            accel_pedal_pct=at_press.accel_pedal_pct,
            steer_torque_nm=at_press.steer_torque_nm,
            engage_button=True,
            cancel_button=at_press.cancel_button,
        )
        release = DriverEvent(
            t_s=t_s + hold_s,
            brake_pedal_pct=at_release.brake_pedal_pct,
            accel_pedal_pct=at_release.accel_pedal_pct,
            steer_torque_nm=at_release.steer_torque_nm,
            engage_button=at_release.engage_button,
            cancel_button=at_release.cancel_button,
        )
        events = [e for e in script.events if not t_s <= e.t_s <= t_s + hold_s]
        vehicle.driver = DriverScript([*events, press, release])

    def _send(self, message: str) -> None:
        vehicle = self.world.vehicle
        quantities: dict[str, float | bool | int] = {}
        for group in self.encoder.sources[message]:
            quantities.update(vehicle.signals(group))
        frame = self.encoder.encode(message, quantities)
        try:
            self.bus.send(frame_message(frame))
        except can.CanError as e:
            self.stats.tx_errors += 1
            if self.stats.tx_errors == 1 or self.stats.tx_errors % 1000 == 0:
                log.warning("send %s failed (%d so far): %s", message, self.stats.tx_errors, e)
            return
        self.stats.tx_frames[message] += 1

    def _perceive(self, objects: list[PerceivedObject], stamp_ns: int) -> None:
        s = self.world.vehicle.state
        self.stats.object_lists += 1
        new = self.perception.messages(
            objects, s.x_m, s.y_m, stamp_ns + self.stamp_offset_ns, ego_heading_rad=s.heading_rad
        )
        maxlen = self._inputs.maxlen or 0
        self.stats.inputs_dropped += max(len(self._inputs) + len(new) - maxlen, 0)
        self._inputs.extend(new)

    # -- real time ------------------------------------------------------------------------
    def run(
        self,
        stop: threading.Event,
        *,
        publish: Callable[[InputMessage], None] | None = None,
        tick_hz: float = 1000.0,
        until_ns: int | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_tick: Callable[[int], None] | None = None,
    ) -> RateStats:
        """Run in real time until ``stop`` is set (or the clock reaches ``until_ns``).

        Each tick (absolute schedule, ``tick_hz``) is one :meth:`step` at the tick's due time;
        the input messages go to ``publish``; then ``on_tick`` gets the world's time (the
        caller's hook on the loop's thread: driver inputs, observers). The world must have been
        built with ``start_ns`` on ``clock_ns`` (:func:`time.monotonic_ns` by default).

        Returns
        -------
        RateStats
            The loop's ticks, late ticks, skipped ticks and worst lag.
        """
        self.stamp_offset_ns = time.time_ns() - time.monotonic_ns()
        keeper = RateKeeper(tick_hz, clock_ns=clock_ns)
        self.rate = keeper.stats
        while not stop.is_set():
            due, _ = keeper.keep_time()
            if until_ns is not None and due >= until_ns:
                break
            # A world slower than real time (an emulated guest, a loaded machine) falls
            # behind the wall clock instead of trying to catch up in ever longer steps: each
            # step advances at most MAX_REALTIME_STEP_NS, so a stop request is seen promptly.
            target = min(max(due, self.world.now_ns), self.world.now_ns + MAX_REALTIME_STEP_NS)
            self.world_lag_max_ns = max(self.world_lag_max_ns, due - target)
            self.step(target, catch_up=False)
            for message in self.take_inputs():
                if publish is not None:
                    publish(message)
            if on_tick is not None:
                on_tick(self.world.now_ns)
        return keeper.stats

    def counters(self) -> dict[str, object]:
        """JSON-ready counters: frames sent and received, rejections, monitor errors."""
        return {
            "tx_frames": dict(self.stats.tx_frames),
            "tx_errors": self.stats.tx_errors,
            "rx_frames": self.stats.rx_frames,
            "rx_filtered": self.stats.rx_filtered,
            "rejected": dict(self.rejected),
            "rx_errors": self.monitor.errors.as_dict(),
            "kit_invalid_frames": dict(self.world.vehicle.dbw.invalid_frames),
            "saturated": dict(self.encoder.saturated),
            "skipped_slots": self.skipped_slots,
            "object_lists": self.stats.object_lists,
            "inputs_dropped": self.stats.inputs_dropped,
            "world_time_s": self.world.t_s(self.world.now_ns),
            "world_lag_max_s": self.world_lag_max_ns * 1e-9,
        }
