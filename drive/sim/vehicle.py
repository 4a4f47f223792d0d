"""The simulated car as the bus sees it, without the bus: plant + DBW kit + sensors + schedule.

:class:`SimulatedVehicle` is what the ECU emulator wraps: it takes the command frames it
receives (:meth:`SimulatedVehicle.receive`, SI quantities plus the counter/checksum verdict)
and, advanced to a time (:meth:`SimulatedVehicle.advance`), returns the vehicle frames that
fell due on the way, each with its SI quantities and its stamp, ready to be encoded by the
codec. Internally it runs on a fixed tick (1 ms): the DBW kit decides the actuator command at
the start of each tick from the driver's inputs (a :class:`DriverScript`) and the frames
received so far, and the plant integrates over the tick. The clock is the caller's
(``now_ns``), so the same object runs faster than real time or paced by a real-time loop.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field, model_validator

from drive.sim.dbw import DbwKit, DbwMode, DbwOutput, DbwParams
from drive.sim.errors import SimConfigError, SimError
from drive.sim.plant import PlantParams, VehiclePlant, VehicleState
from drive.sim.sensors import DriverInputs, EmissionScheduler, SensorParams, SensorSuite


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class DriverEvent(_Frozen):
    """From ``t_s`` on, the driver's inputs are these (until the next event)."""

    t_s: float = Field(ge=0.0)
    brake_pedal_pct: float = Field(0.0, ge=0.0, le=100.0)
    accel_pedal_pct: float = Field(0.0, ge=0.0, le=100.0)
    steer_torque_nm: float = 0.0
    engage_button: bool = False
    cancel_button: bool = False


#: a closed-loop driver: (time s, the script's inputs, the car's state, kit enabled) -> inputs
ManualDriver = Callable[[float, DriverInputs, VehicleState, bool], DriverInputs]


class DriverScript:
    """Piecewise-constant driver inputs over time (idle before the first event)."""

    def __init__(self, events: tuple[DriverEvent, ...] | list[DriverEvent] = ()) -> None:
        self.events = tuple(sorted(events, key=lambda e: e.t_s))
        self._t = [e.t_s for e in self.events]
        self._inputs = [
            DriverInputs(
                brake_pedal_pct=e.brake_pedal_pct,
                accel_pedal_pct=e.accel_pedal_pct,
                steer_torque_nm=e.steer_torque_nm,
                engage_button=e.engage_button,
                cancel_button=e.cancel_button,
            )
            for e in self.events
        ]

    @classmethod
    def engage_at(cls, t_s: float, hold_s: float = 0.2) -> DriverScript:
        """The safety driver presses ENGAGE at ``t_s`` for ``hold_s`` and then lets go."""
        return cls([DriverEvent(t_s=t_s, engage_button=True), DriverEvent(t_s=t_s + hold_s)])

    def at(self, t_s: float) -> DriverInputs:
        """The driver's inputs at ``t_s``."""
        k = bisect.bisect_right(self._t, t_s) - 1
        return DriverInputs() if k < 0 else self._inputs[k]


class SimVehicleParams(_Frozen):
    """Parameters of the whole simulated car."""

    plant: PlantParams = PlantParams()
    sensors: SensorParams = SensorParams()
    dbw: DbwParams = DbwParams()
    tick_s: float = Field(0.001, gt=0.0, le=0.01)

    @model_validator(mode="after")
    def _tick_is_whole_substeps(self) -> SimVehicleParams:
        n = self.tick_s / self.plant.substep_s
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError("tick_s must be a whole number of plant.substep_s")
        if abs(1e-3 / self.tick_s - round(1e-3 / self.tick_s)) > 1e-6:
            raise ValueError("tick_s must divide 1 ms (the frame cycles are whole ms)")
        return self


@dataclass(frozen=True)
class VehicleFrame:
    """A vehicle frame that fell due: its DBC message name, SI quantities and stamp."""

    name: str
    signals: dict[str, float | bool | int]
    stamp_ns: int


class SimulatedVehicle:
    """Plant, DBW kit, sensors and frame schedule of the simulated car.

    Parameters
    ----------
    params
        Car parameters.
    x_m, y_m, heading_rad, speed_mps
        Initial pose and speed.
    seed
        Seeds the sensors' noise and biases and the plant's disturbances.
    driver
        The driver's inputs over time (default: idle, so nothing engages).
    manual
        A closed-loop driver (:mod:`drive.sim.driver`): the script's inputs at a time, the
        car's state and whether the kit is enabled give the inputs the kit gets.
    start_ns
        The clock value the simulation starts at.
    """

    def __init__(
        self,
        params: SimVehicleParams | None = None,
        *,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_rad: float = 0.0,
        speed_mps: float = 0.0,
        seed: int = 0,
        driver: DriverScript | None = None,
        manual: ManualDriver | None = None,
        start_ns: int = 0,
    ) -> None:
        self.params = params or SimVehicleParams()
        p = self.params
        probe = VehiclePlant(p.plant, speed_mps=speed_mps)
        # At speed the driver has just lifted off the pedal that held it: the pedal's delay
        # line and lag still carry that throttle.
        self.plant = VehiclePlant(
            p.plant,
            x_m=x_m,
            y_m=y_m,
            heading_rad=heading_rad,
            speed_mps=speed_mps,
            initial_throttle_pct=probe.steady_state_throttle_pct(speed_mps) if speed_mps else 0.0,
            seed=seed,
        )
        self.dbw = DbwKit(p.dbw)
        self.sensors = SensorSuite(p.sensors, seed=seed)
        # Frames go out at the end of ticks: the first slot is after the first tick.
        self.scheduler = EmissionScheduler(start_ns=start_ns + round(p.tick_s * 1e9))
        self.driver = driver or DriverScript()
        self.manual = manual
        self._start_ns = start_ns
        self._t_ns = start_ns
        self._tick_ns = round(p.tick_s * 1e9)
        self._driver_now = DriverInputs()
        self._pending: deque[tuple[int, str, dict[str, float | bool], bool, bool]] = deque()
        self._last: DbwOutput = self.dbw.update(start_ns, self._driver_now, speed_mps)

    @property
    def now_ns(self) -> int:
        """Simulated time reached."""
        return self._t_ns

    @property
    def state(self) -> VehicleState:
        """True state of the car."""
        return self.plant.state

    @property
    def dbw_output(self) -> DbwOutput:
        """The DBW kit's latest decision."""
        return self._last

    @property
    def mode(self) -> DbwMode:
        """The DBW kit's mode."""
        return self.dbw.mode

    def receive(
        self,
        frame: str,
        signals: dict[str, float | bool],
        *,
        valid: bool,
        now_ns: int,
        counter_break: bool = False,
    ) -> None:
        """A command frame from amdrive arrived at ``now_ns`` (not before :attr:`now_ns`);
        ``counter_break``: its rolling counter broke its message's sequence.

        The kit sees it at the first tick at or after its arrival.
        """
        latest = self._pending[-1][0] if self._pending else self._t_ns
        if now_ns < latest:
            raise SimError(f"frame at {now_ns} ns arrived before the last one at {latest} ns")
        self._pending.append((now_ns, frame, dict(signals), valid, counter_break))

    def advance(self, now_ns: int) -> list[VehicleFrame]:
        """Run the car up to ``now_ns`` (whole ticks) and return the frames that fell due."""
        if now_ns < self._t_ns:
            raise SimError(f"cannot advance backwards to {now_ns} ns from {self._t_ns} ns")
        frames: list[VehicleFrame] = []
        while self._t_ns + self._tick_ns <= now_ns:
            while self._pending and self._pending[0][0] <= self._t_ns:
                stamp, name, signals, valid, broke = self._pending.popleft()
                self.dbw.receive(name, signals, valid=valid, now_ns=stamp, counter_break=broke)
            t_s = (self._t_ns - self._start_ns) * 1e-9
            self._driver_now = self.driver.at(t_s)
            if self.manual is not None:
                enabled = self.dbw.mode is DbwMode.ENABLED
                self._driver_now = self.manual(t_s, self._driver_now, self.plant.state, enabled)
            self._last = self.dbw.update(self._t_ns, self._driver_now, self.plant.state.speed_mps)
            self.plant.step(self._last.command, self.params.tick_s)
            self._t_ns += self._tick_ns
            for name in self.scheduler.due(self._t_ns):
                frames.append(VehicleFrame(name, self.signals(name), self._t_ns))
        return frames

    def signals(self, frame: str) -> dict[str, float | bool | int]:
        """The SI quantities of vehicle frame ``frame`` now (sensor noise drawn afresh)."""
        state = self.plant.state
        if frame == "WHEEL_SPEEDS_FRONT":
            return dict(self.sensors.front_wheel_speeds(state))
        if frame == "WHEEL_SPEEDS_REAR":
            return dict(self.sensors.rear_wheel_speeds(state))
        if frame == "IMU":
            return dict(self.sensors.imu(state))
        if frame == "STEERING_FEEDBACK":
            return dict(self.sensors.steering(state))
        if frame == "DRIVER_INPUT":
            return dict(self.sensors.driver(self._driver_now))
        if frame == "DBW_STATUS":
            return dict(self._last.status.as_signals())
        raise SimConfigError(f"the vehicle sends no frame named {frame!r}")
