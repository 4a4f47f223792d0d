"""A minimal bus-side loop around the simulated car, for the daemon's tests and ``bench loop``.

:class:`BusVehicle` puts a :class:`drive.sim.vehicle.SimulatedVehicle` on a python-can bus the
way the car would be: command frames received are checked by a
:class:`can_dbc.monitor.ReceptionMonitor` (checksum and counter: ``valid``), converted to the
contract's SI quantities with the mapping's units and handed to the vehicle; the vehicle frames
that fall due are encoded by the codec (counters and checksums by the packer) and sent. The full
emulator with the world, traffic and perception is :mod:`drive.sim.ecu` (stream ``ecu``); this
one is only the car, so the daemon's tests do not depend on it.

Fault hooks for tests: :attr:`BusVehicle.drop` (message names not sent: a sensor dropout) and
:attr:`BusVehicle.corrupt` (message names sent with a wrong checksum byte).
"""

from __future__ import annotations

import functools
import time
from typing import Any

import can
import numpy as np

from can_dbc.codec import Codec
from can_dbc.mapping import COMMANDS, INPUTS, UNITS, default_mapping
from can_dbc.monitor import ReceptionMonitor
from drive.config import DriveConfig, validate_config
from drive.sim.dbw import COMMAND_FRAMES
from drive.sim.plant import PlantCommand, PlantParams, VehiclePlant
from drive.sim.vehicle import SimulatedVehicle, SimVehicleParams


class BusVehicle:
    """The simulated car speaking the DBC on ``bus`` (drained and sent in :meth:`step`)."""

    def __init__(self, bus: can.BusABC, vehicle: SimulatedVehicle, codec: Codec | None = None):
        self.bus = bus
        self.vehicle = vehicle
        self.codec = codec or Codec.default()
        mapping = default_mapping()
        self._bound = mapping.bind(self.codec)
        self.monitor = ReceptionMonitor(self.codec, self._bound.command_messages)
        # command message -> [(quantity, signal, factor to SI, is flag/enum)]
        self._commands: dict[str, list[tuple[str, str, float, bool]]] = {}
        for quantity, ref in mapping.commands.items():
            spec = self.codec.spec(ref.message)
            unit = ref.unit if ref.unit is not None else (
                spec.message.get_signal_by_name(ref.signal).unit or ""
            )  # fmt: skip
            discrete = COMMANDS[quantity] in ("flag", "enum")
            factor = 1.0 if discrete else UNITS[unit][1] * ref.scale
            self._commands.setdefault(ref.message, []).append(
                (quantity, ref.signal, factor, discrete)
            )
        # input message -> [(quantity, signal, factor to SI, kind)]
        self._inputs: dict[str, list[tuple[str, str, float, str]]] = {}
        for in_quantity, ref in mapping.inputs.items():
            spec = self.codec.spec(ref.message)
            unit = ref.unit if ref.unit is not None else (
                spec.message.get_signal_by_name(ref.signal).unit or ""
            )  # fmt: skip
            kind = INPUTS[in_quantity]
            factor = 1.0 if kind in ("flag", "enum") else UNITS[unit][1] * ref.scale
            self._inputs.setdefault(ref.message, []).append((in_quantity, ref.signal, factor, kind))
        self.drop: set[str] = set()
        self.corrupt: set[str] = set()
        self.sent = 0
        self.received = 0
        self.invalid = 0

    def step(self, now_ns: int) -> None:
        """Take the command frames received, advance the car to ``now_ns``, send what is due."""
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            spec = self.codec.spec_for(msg.arbitration_id, msg.is_extended_id)
            if spec is None or spec.name not in COMMAND_FRAMES:
                continue  # AMD_CONTROL_STATUS is for logging and sysid, the kit ignores it
            self.received += 1
            decoded = self.monitor.update(msg, now_ns)
            signals: dict[str, float | bool] = {}
            if decoded is not None:
                for quantity, signal, factor, discrete in self._commands[spec.name]:
                    raw = decoded.signals[signal]
                    signals[quantity] = bool(raw) if COMMANDS[quantity] == "flag" else (
                        raw if discrete else raw * factor
                    )  # fmt: skip
            else:
                self.invalid += 1
            self.vehicle.receive(spec.name, signals, valid=decoded is not None, now_ns=now_ns)
        for frame in self.vehicle.advance(now_ns):
            if frame.name in self.drop:
                continue
            values: dict[str, float | int] = {}
            for quantity, signal, factor, kind in self._inputs[frame.name]:
                value = frame.signals[quantity]
                values[signal] = int(value) if kind in ("flag", "enum") else float(value) / factor
            encoded = self.codec.encode(frame.name, values)
            data = bytearray(encoded.data)
            if frame.name in self.corrupt:
                data[-1] ^= 0x5A  # the checksum byte (byte 7 in the contract's DBC)
            msg = can.Message(
                timestamp=time.time(), arbitration_id=encoded.frame_id, data=bytes(data),
                is_extended_id=encoded.is_extended_id,
            )  # fmt: skip
            self.bus.send(msg)
            self.sent += 1


def sim_calibration(params: PlantParams | None = None) -> dict[str, Any]:
    """The ``[control]`` calibration of the simulated car, from its longitudinal model.

    What a calibration drive on this car would measure: the throttle for an acceleration at a
    speed (drive force against mass, rolling resistance and drag, power-limited at speed), the
    brake for a deceleration, and the coasting deceleration at low speed.
    """
    lon = (params or PlantParams()).longitudinal
    speeds = (0.0, 5.0, 10.0, 20.0, 30.0)
    accels = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0)
    decels = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0)
    throttle = []
    brake = []
    for v in speeds:
        resist = lon.rolling_force_n() + lon.drag_force_n(v)
        drive = lon.drive_force_available_n(v)
        throttle.append([min(100.0, 100.0 * (lon.mass_kg * a + resist) / drive) for a in accels])
        brake.append(
            [min(100.0, max(0.0, 100.0 * (lon.mass_kg * d - resist) / lon.max_brake_force_n))
             for d in decels]
        )  # fmt: skip
    coast = -(lon.rolling_force_n() + lon.drag_force_n(5.0)) / lon.mass_kg
    return {
        "throttle_map": {"speeds_mps": speeds, "accels_mps2": accels, "pedal_pct": throttle},
        "brake_map": {"speeds_mps": speeds, "accels_mps2": decels, "pedal_pct": brake},
        "coast_accel_mps2": max(coast, -3.0),
    }


#: the speed at which :func:`sim_steer_lookahead_s` measures the yaw response
STEER_ID_SPEED_MPS = 15.0


@functools.lru_cache(maxsize=8)
def sim_steer_lookahead_s(
    params: PlantParams | None = None, *, command_rate_hz: float = 50.0
) -> float:
    """``control.steer_lookahead_s`` of the simulated car, measured on its plant.

    What a steering step test on this car would measure: at :data:`STEER_ID_SPEED_MPS`, the
    time from a step of the steering command (0.02 rad of road-wheel angle) to 63 % of the
    yaw rate it settles at (the steering actuator's lag, the tyres' and the body's yaw
    response; 0.18 s on the default plant), plus one command period (the command waits up
    to that long for the next frame). Measured once per plant (a run's config asks for it).
    """
    p = params or PlantParams()
    plant = VehiclePlant(p, speed_mps=STEER_ID_SPEED_MPS)
    dt = 0.001
    step = PlantCommand(steer_wheel_angle_cmd_rad=0.02 * p.steering.steering_ratio)
    rates = np.array([plant.step(step, dt).yaw_rate_radps for _ in range(round(3.0 / dt))])
    settled = float(rates[-1])
    t63 = (int(np.argmax(rates >= 0.632 * settled)) + 1) * dt
    return t63 + 1.0 / command_rate_hz


def bench_config(car: SimulatedVehicle | None = None, **sections: Any) -> DriveConfig:
    """The bench config for ``car``: its calibration, Zenoh off, the pose from "GNSS".

    The calibration a bench engineer would do on this car: pedal maps from its longitudinal
    model, its geometry, its IMU yaw-rate bias (measured at standstill). ``sections`` are
    merged over it (a table replaces the table of the same name).
    """
    geometry = SimVehicleParams().plant if car is None else car.params.plant
    data: dict[str, Any] = {
        "zenoh": {"enabled": False, "external_pose": True},
        "control": {**sim_calibration(geometry), "lookahead_s": 0.1},
        "vehicle": {
            "wheelbase_m": geometry.lateral.wheelbase_m,
            "steering_ratio": geometry.steering.steering_ratio,
        },
        "estimator": {
            "yaw_rate_bias_radps": 0.0 if car is None else car.sensors.yaw_rate_bias_radps
        },
    }
    data.update(sections)
    return validate_config(data)
