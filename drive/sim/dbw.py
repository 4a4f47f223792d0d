"""The drive-by-wire kit of the simulated car: a PACMod-like state machine, pure, clock injected.

The ECU emulator feeds it every command frame it receives (:meth:`DbwKit.receive`, already
decoded into the contract's SI quantities, with ``valid`` telling whether counter and checksum
were good) and calls :meth:`DbwKit.update` on every tick with the driver's inputs; the kit
answers with what the car's actuators get (:class:`~drive.sim.plant.PlantCommand`) and the
``DBW_STATUS`` quantities.

Modes
    ``DISABLED``  the driver drives: pedals go to the actuators, the steering is held.
    ``ENABLED``   amdrive drives: each system follows its command frame while that frame's
                  enable bit is set (throttle/brake 0 and steering held otherwise).
    ``STOPPING``  after a command timeout or a fault while enabled: the kit is disengaged
                  (``dbw_enabled`` false), ramps the brake to ``stop_brake_pct``, holds the
                  steering, and keeps the car braked at standstill until the driver presses a
                  pedal (takes over) or a new enable handshake succeeds.

Enable handshake
    ``DISABLED``/``STOPPING`` -> ``ENABLED`` when the driver pressed ENGAGE (a rising edge) no
    longer than ``engage_window_s`` ago, a valid ``AMD_HEARTBEAT`` asks ``enable_request``, all
    four command frames are fresh, no fault is latched and no override input is active. Each
    press allows one engagement; a press while enabled, or while a pedal or the wheel is held,
    does not count (re-engaging always needs a new press after the disengagement).

Disengage
    Override: brake pedal above ``brake_override_pct``, accelerator above
    ``accel_override_pct``, or steering torque above ``steer_override_torque_nm`` for
    ``steer_override_time_s`` -> ``DISABLED`` with that system's override flag set (the flags
    stay set until the next engagement, so the reason can be read). CANCEL or
    ``enable_request`` false -> ``DISABLED``. Any command frame (or the heartbeat) without a
    valid frame for ``cmd_timeout_s`` -> ``STOPPING`` with ``dbw_cmd_timeout`` set. A latched
    fault -> ``STOPPING``.

Faults (:class:`FaultCode`, the ``FAULT_CODE`` value table of the DBC) latch, with what
caused them (:attr:`DbwKit.fault_detail`); a CANCEL press clears them while the kit is not
enabled and the car is at standstill. The kit itself latches ``COMMAND_INTEGRITY`` for
``invalid_frames_to_fault`` consecutive bad frames of one kind, for a NaN or out-of-range value
in a frame with a good checksum (that frame is then ignored), and for a second sender: two
nodes sending one message interleave two counter sequences, so the sequence breaks at nearly
every frame, where one sender's lost frame breaks it once (two lost frames close together,
twice). ``counter_breaks_to_fault`` breaks
within the last ``counter_window_frames`` frames of a message latch the fault, and after any
break the values of that message are not taken until ``counter_resync_frames`` frames came in
sequence (a frame of the other sender that happens to continue the sequence is not applied).
A log of an earlier drive replayed onto the bus beside the live sender is such a second
sender. Actuator and sensor faults are injected by the simulator (:meth:`DbwKit.inject_fault`).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum, StrEnum

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drive.sim.errors import SimConfigError, SimError
from drive.sim.plant import PlantCommand
from drive.sim.sensors import DriverInputs


class FaultCode(IntEnum):
    """``DBW_STATUS.FAULT_CODE``: the DBC's value table, names and values."""

    NONE = 0
    BRAKE = 1
    THROTTLE = 2
    STEER = 3
    SENSOR = 4
    COMMAND_INTEGRITY = 5
    POWER = 6
    WATCHDOG = 7


class DbwMode(StrEnum):
    """State of the kit."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    STOPPING = "STOPPING"


#: Command frames the kit consumes and the SI quantities each carries, with their valid ranges
#: (None: any finite value; booleans are checked to be 0/1).
COMMAND_FRAMES: dict[str, dict[str, tuple[float, float] | None]] = {
    "THROTTLE_CMD": {"throttle_pct": (0.0, 100.0), "throttle_enable": (0.0, 1.0)},
    "BRAKE_CMD": {"brake_pct": (0.0, 100.0), "brake_enable": (0.0, 1.0)},
    "STEERING_CMD": {
        "steer_wheel_angle_cmd_rad": (-4 * math.pi, 4 * math.pi),
        "steer_wheel_rate_limit_radps": (0.0, 4 * math.pi),
        "steer_enable": (0.0, 1.0),
    },
    "AMD_HEARTBEAT": {"enable_request": (0.0, 1.0), "system_state": None},
}


class DbwParams(BaseModel):
    """Thresholds and timings of the kit (PACMod-like defaults)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cmd_timeout_s: float = Field(0.2, gt=0.0)
    engage_window_s: float = Field(2.0, gt=0.0)
    brake_override_pct: float = Field(5.0, ge=0.0, le=100.0)
    accel_override_pct: float = Field(5.0, ge=0.0, le=100.0)
    steer_override_torque_nm: float = Field(3.0, gt=0.0)
    steer_override_time_s: float = Field(0.05, ge=0.0)
    invalid_frames_to_fault: int = Field(5, ge=1)
    counter_window_frames: int = Field(8, ge=2)
    counter_breaks_to_fault: int = Field(3, ge=2)
    counter_resync_frames: int = Field(2, ge=1)

    @model_validator(mode="after")
    def _breaks_fit_the_window(self) -> DbwParams:
        if self.counter_breaks_to_fault > self.counter_window_frames:
            raise ValueError(
                f"counter_breaks_to_fault ({self.counter_breaks_to_fault}) cannot happen within "
                f"counter_window_frames ({self.counter_window_frames})"
            )
        return self

    stop_brake_pct: float = Field(40.0, gt=0.0, le=100.0)
    stop_brake_ramp_pctps: float = Field(100.0, gt=0.0)
    standstill_speed_mps: float = Field(0.05, ge=0.0)


@dataclass(frozen=True)
class DbwStatus:
    """The ``DBW_STATUS`` quantities."""

    dbw_enabled: bool
    override_brake: bool
    override_throttle: bool
    override_steer: bool
    dbw_fault_code: int
    dbw_cmd_timeout: bool

    def as_signals(self) -> dict[str, bool | int]:
        """The quantities by their contract names."""
        return {
            "dbw_enabled": self.dbw_enabled,
            "override_brake": self.override_brake,
            "override_throttle": self.override_throttle,
            "override_steer": self.override_steer,
            "dbw_fault_code": self.dbw_fault_code,
            "dbw_cmd_timeout": self.dbw_cmd_timeout,
        }


@dataclass(frozen=True)
class DbwOutput:
    """What one :meth:`DbwKit.update` decided."""

    command: PlantCommand
    status: DbwStatus
    mode: DbwMode


@dataclass(frozen=True)
class DbwTransition:
    """A mode change with its reason."""

    now_ns: int
    from_mode: DbwMode
    to_mode: DbwMode
    reason: str


@dataclass
class _Overrides:
    brake: bool = False
    throttle: bool = False
    steer: bool = False

    def any(self) -> bool:
        return self.brake or self.throttle or self.steer


@dataclass
class _FrameTrack:
    last_valid_ns: int | None = None
    consecutive_invalid: int = 0
    signals: dict[str, float] = field(default_factory=dict)
    #: per recent frame, whether its counter broke the sequence (newest last)
    breaks: deque[bool] = field(default_factory=deque)
    #: frames in sequence still needed before the values are taken again
    resync: int = 0


class DbwKit:
    """The drive-by-wire kit; see the module docstring for its behaviour."""

    def __init__(
        self, params: DbwParams | None = None, *, steer_wheel_angle_rad: float = 0.0
    ) -> None:
        self.params = params or DbwParams()
        self.mode = DbwMode.DISABLED
        self.fault = FaultCode.NONE
        self.fault_detail = ""
        self.transitions: list[DbwTransition] = []
        self.invalid_frames = dict.fromkeys(COMMAND_FRAMES, 0)
        self._frames = {name: _FrameTrack() for name in COMMAND_FRAMES}
        self._latched_override = _Overrides()
        self._timeout_latched = False
        self._armed_until_ns: int | None = None
        self._prev_engage = False
        self._prev_cancel = False
        self._torque_since_ns: int | None = None
        self._stop_start_ns = 0
        self._steer_hold_rad = steer_wheel_angle_rad
        self._last_now_ns: int | None = None

    # -- inputs ---------------------------------------------------------------------------
    def receive(
        self,
        frame: str,
        signals: Mapping[str, float | bool],
        *,
        valid: bool,
        now_ns: int,
        counter_break: bool = False,
    ) -> None:
        """A command frame arrived; ``valid`` is the emulator's counter-and-checksum check,
        ``counter_break`` whether its rolling counter did not continue the message's sequence
        (the frame is then not valid either)."""
        if frame not in COMMAND_FRAMES:
            raise SimConfigError(f"the DBW kit consumes no frame named {frame!r}")
        self._check_clock(now_ns)
        p = self.params
        track = self._frames[frame]
        self._sequence(frame, track, counter_break)
        if not valid or counter_break:
            self.invalid_frames[frame] += 1
            track.consecutive_invalid += 1
            if track.consecutive_invalid >= p.invalid_frames_to_fault:
                self._latch(
                    FaultCode.COMMAND_INTEGRITY,
                    f"{track.consecutive_invalid} invalid {frame} frames in a row",
                )
            return
        if track.resync:  # in sequence again, but not yet for long enough to be taken
            track.resync -= 1
            return
        values: dict[str, float] = {}
        for name, bounds in COMMAND_FRAMES[frame].items():
            if name not in signals:
                raise SimConfigError(f"{frame} needs the quantity {name!r}")
            value = float(signals[name])
            if not math.isfinite(value) or (
                bounds is not None and not bounds[0] <= value <= bounds[1]
            ):
                self._latch(FaultCode.COMMAND_INTEGRITY, f"{frame}: {name} out of range")
                return
            values[name] = value
        track.consecutive_invalid = 0
        track.last_valid_ns = now_ns
        track.signals = values

    def _sequence(self, frame: str, track: _FrameTrack, counter_break: bool) -> None:
        """Follow the message's counter sequence: latch the second sender's fault, and after
        a break hold the message's values until it has come back in sequence."""
        p = self.params
        track.breaks.append(counter_break)
        while len(track.breaks) > p.counter_window_frames:
            track.breaks.popleft()
        breaks = sum(track.breaks)
        if breaks >= p.counter_breaks_to_fault:
            self._latch(
                FaultCode.COMMAND_INTEGRITY,
                f"{frame}: the counter sequence broke {breaks} times in {len(track.breaks)} "
                "frames (a second sender)",
            )
        if counter_break:
            track.resync = p.counter_resync_frames

    def inject_fault(self, code: FaultCode) -> None:
        """Latch a fault (an actuator or sensor failure the simulator plays)."""
        self._latch(code, "injected")

    # -- the tick -------------------------------------------------------------------------
    def update(self, now_ns: int, driver: DriverInputs, speed_mps: float) -> DbwOutput:
        """Advance the state machine to ``now_ns`` and decide the actuator command."""
        self._check_clock(now_ns)
        p = self.params
        engage_edge = driver.engage_button and not self._prev_engage
        cancel_edge = driver.cancel_button and not self._prev_cancel
        self._prev_engage, self._prev_cancel = driver.engage_button, driver.cancel_button
        if engage_edge and self.mode is not DbwMode.ENABLED:
            self._armed_until_ns = now_ns + round(p.engage_window_s * 1e9)
        standstill = speed_mps <= p.standstill_speed_mps

        overrides = self._override_inputs(now_ns, driver)
        stale = self._stale(now_ns)
        heartbeat = self._frames["AMD_HEARTBEAT"].signals
        enable_request = not stale and heartbeat.get("enable_request", 0.0) >= 0.5

        if self.mode is DbwMode.ENABLED:
            if self.fault is not FaultCode.NONE:
                self._enter_stopping(now_ns, f"fault {self.fault.name}: {self.fault_detail}")
            elif stale:
                self._timeout_latched = True
                self._enter_stopping(now_ns, "command timeout: " + ", ".join(sorted(stale)))
            elif overrides.any():
                self._latched_override = overrides
                names = [n for n in ("brake", "throttle", "steer") if getattr(overrides, n)]
                self._to(DbwMode.DISABLED, now_ns, "driver override: " + ", ".join(names))
            elif cancel_edge:
                self._to(DbwMode.DISABLED, now_ns, "cancel button")
            elif not enable_request:
                self._to(DbwMode.DISABLED, now_ns, "enable request withdrawn")
        else:
            if cancel_edge and standstill and self.fault is not FaultCode.NONE:
                self.fault, self.fault_detail = FaultCode.NONE, ""
            if self.mode is DbwMode.STOPPING and (
                driver.brake_pedal_pct > p.brake_override_pct
                or driver.accel_pedal_pct > p.accel_override_pct
            ):
                self._to(DbwMode.DISABLED, now_ns, "driver took over")
            # Hands on the wheel block engagement at once (the debounce is for bumps only),
            # and a press made while a pedal or the wheel is held does not count later.
            hands_on = abs(driver.steer_torque_nm) > p.steer_override_torque_nm
            if overrides.any() or hands_on:
                self._armed_until_ns = None
            armed = self._armed_until_ns is not None and now_ns <= self._armed_until_ns
            if armed and enable_request and self.fault is FaultCode.NONE:
                self._armed_until_ns = None
                self._latched_override = _Overrides()
                self._timeout_latched = False
                self._to(DbwMode.ENABLED, now_ns, "engaged")

        command = self._command(now_ns, driver)
        self._steer_hold_rad = command.steer_wheel_angle_cmd_rad
        lo = self._latched_override
        status = DbwStatus(
            dbw_enabled=self.mode is DbwMode.ENABLED,
            override_brake=lo.brake,
            override_throttle=lo.throttle,
            override_steer=lo.steer,
            dbw_fault_code=int(self.fault),
            dbw_cmd_timeout=self._timeout_latched or bool(stale),
        )
        return DbwOutput(command=command, status=status, mode=self.mode)

    # -- internals ------------------------------------------------------------------------
    def _check_clock(self, now_ns: int) -> None:
        if self._last_now_ns is not None and now_ns < self._last_now_ns:
            raise SimError(f"clock went backwards: {now_ns} < {self._last_now_ns} ns")
        self._last_now_ns = now_ns

    def _latch(self, code: FaultCode, detail: str) -> None:
        if self.fault is FaultCode.NONE and code is not FaultCode.NONE:
            self.fault, self.fault_detail = code, detail

    def _stale(self, now_ns: int) -> list[str]:
        limit = round(self.params.cmd_timeout_s * 1e9)
        return [
            name
            for name, track in self._frames.items()
            if track.last_valid_ns is None or now_ns - track.last_valid_ns > limit
        ]

    def _override_inputs(self, now_ns: int, driver: DriverInputs) -> _Overrides:
        p = self.params
        if abs(driver.steer_torque_nm) > p.steer_override_torque_nm:
            if self._torque_since_ns is None:
                self._torque_since_ns = now_ns
        else:
            self._torque_since_ns = None
        steer = self._torque_since_ns is not None and (
            now_ns - self._torque_since_ns >= round(p.steer_override_time_s * 1e9)
        )
        return _Overrides(
            brake=driver.brake_pedal_pct > p.brake_override_pct,
            throttle=driver.accel_pedal_pct > p.accel_override_pct,
            steer=steer,
        )

    def _enter_stopping(self, now_ns: int, reason: str) -> None:
        self._stop_start_ns = now_ns
        self._to(DbwMode.STOPPING, now_ns, reason)

    def _to(self, mode: DbwMode, now_ns: int, reason: str) -> None:
        if self.mode is DbwMode.ENABLED:
            self._armed_until_ns = None  # re-engaging needs a press after the disengagement
        self.transitions.append(DbwTransition(now_ns, self.mode, mode, reason))
        self.mode = mode

    def _command(self, now_ns: int, driver: DriverInputs) -> PlantCommand:
        p = self.params
        if self.mode is DbwMode.ENABLED:
            thr = self._frames["THROTTLE_CMD"].signals
            brk = self._frames["BRAKE_CMD"].signals
            steer = self._frames["STEERING_CMD"].signals
            steer_on = steer["steer_enable"] >= 0.5
            return PlantCommand(
                throttle_pct=thr["throttle_pct"] if thr["throttle_enable"] >= 0.5 else 0.0,
                brake_pct=brk["brake_pct"] if brk["brake_enable"] >= 0.5 else 0.0,
                steer_wheel_angle_cmd_rad=(
                    steer["steer_wheel_angle_cmd_rad"] if steer_on else self._steer_hold_rad
                ),
                steer_wheel_rate_limit_radps=(
                    steer["steer_wheel_rate_limit_radps"] if steer_on else None
                ),
            )
        if self.mode is DbwMode.STOPPING:
            ramp = (now_ns - self._stop_start_ns) * 1e-9 * p.stop_brake_ramp_pctps
            brake = max(min(ramp, p.stop_brake_pct), driver.brake_pedal_pct)
            return PlantCommand(brake_pct=brake, steer_wheel_angle_cmd_rad=self._steer_hold_rad)
        return PlantCommand(
            throttle_pct=driver.accel_pedal_pct,
            brake_pct=driver.brake_pedal_pct,
            steer_wheel_angle_cmd_rad=self._steer_hold_rad,
        )
