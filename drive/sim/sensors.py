"""Sensor models of the simulated car and the schedule on which its frames go out.

Each model turns the plant's true :class:`~drive.sim.plant.VehicleState` into the SI
quantities of the CAN contract (``wheel_speed_fl_mps``, ``yaw_rate_radps``, ...), the names
the DBC mapping layer encodes. Noise is white Gaussian per sample; biases are drawn once per
car from the seed (a wheel's bias is a scale error, as a worn or under-inflated tyre gives);
wheel speeds are quantized to the DBC's 0.01 km/h. Each sensor has its own random stream
(spawned from the seed), so the values of one frame do not depend on how often another was
sampled; the front and the rear wheel speeds, which go out in two frames
(``WHEEL_SPEEDS_FRONT``, ``WHEEL_SPEEDS_REAR``), have a stream each.

:class:`EmissionScheduler` says which vehicle frames are due at a time, on an absolute
schedule at each frame's DBC cycle time (:data:`VEHICLE_FRAME_CYCLES_MS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drive.sim.errors import SimConfigError
from drive.sim.plant import VehicleState

KPH_PER_MPS = 3.6

#: Cycle times of the frames the vehicle sends (CONTRACT.md, ``can_dbc/amdrive_vehicle.dbc``).
VEHICLE_FRAME_CYCLES_MS: dict[str, int] = {
    "WHEEL_SPEEDS_FRONT": 10,
    "WHEEL_SPEEDS_REAR": 10,
    "IMU": 10,
    "STEERING_FEEDBACK": 10,
    "DRIVER_INPUT": 20,
    "DBW_STATUS": 20,
}

#: SI quantities carried by each vehicle frame (the DBC mapping layer's names).
VEHICLE_FRAME_QUANTITIES: dict[str, tuple[str, ...]] = {
    "WHEEL_SPEEDS_FRONT": ("wheel_speed_fl_mps", "wheel_speed_fr_mps"),
    "WHEEL_SPEEDS_REAR": ("wheel_speed_rl_mps", "wheel_speed_rr_mps"),
    "IMU": ("yaw_rate_radps", "accel_lon_mps2", "accel_lat_mps2"),
    "STEERING_FEEDBACK": ("steer_wheel_angle_rad", "steer_wheel_rate_radps"),
    "DRIVER_INPUT": (
        "brake_pressed",
        "brake_pedal_pct",
        "accel_pedal_pct",
        "steer_torque_nm",
        "engage_button",
        "cancel_button",
    ),
    "DBW_STATUS": (
        "dbw_enabled",
        "override_brake",
        "override_throttle",
        "override_steer",
        "dbw_fault_code",
        "dbw_cmd_timeout",
    ),
}


class SensorParams(BaseModel):
    """Noise, bias and quantization of the car's sensors (automotive-grade defaults)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    wheel_speed_noise_std_mps: float = Field(0.02, ge=0.0)
    wheel_speed_scale_bias_std: float = Field(0.003, ge=0.0)  # per-wheel, relative
    wheel_speed_quantum_kph: float = Field(0.01, ge=0.0)  # 0 = no quantization
    yaw_rate_noise_std_radps: float = Field(0.002, ge=0.0)
    yaw_rate_bias_std_radps: float = Field(0.001, ge=0.0)
    accel_noise_std_mps2: float = Field(0.05, ge=0.0)
    accel_bias_std_mps2: float = Field(0.02, ge=0.0)
    steer_angle_noise_std_rad: float = Field(0.001, ge=0.0)
    steer_rate_noise_std_radps: float = Field(0.005, ge=0.0)
    brake_pressed_threshold_pct: float = Field(2.0, ge=0.0, le=100.0)


@dataclass(frozen=True)
class DriverInputs:
    """What the safety driver does (the simulator scripts it; all idle by default)."""

    brake_pedal_pct: float = 0.0
    accel_pedal_pct: float = 0.0
    steer_torque_nm: float = 0.0
    engage_button: bool = False
    cancel_button: bool = False


def _quantize(value: float, quantum: float) -> float:
    if quantum <= 0.0:
        return value
    return round(value / quantum) * quantum


class SensorSuite:
    """The car's sensors with their per-car biases drawn from ``seed``."""

    def __init__(self, params: SensorParams | None = None, seed: int = 0) -> None:
        self.params = params or SensorParams()
        p = self.params
        root = np.random.SeedSequence(seed)
        # Children 0..3 as before the rear wheels got their own frame (child 4), so a seed
        # keeps its biases and its front-wheel, IMU and steering noise.
        bias_rng, front_ss, imu_ss, steer_ss, rear_ss = (
            np.random.default_rng(s) for s in root.spawn(5)
        )
        self._rng_front, self._rng_rear = front_ss, rear_ss
        self._rng_imu, self._rng_steer = imu_ss, steer_ss
        self.wheel_scale = tuple(
            float(x) for x in 1.0 + p.wheel_speed_scale_bias_std * bias_rng.standard_normal(4)
        )
        self.yaw_rate_bias_radps = float(p.yaw_rate_bias_std_radps * bias_rng.standard_normal())
        self.accel_bias_mps2 = tuple(
            float(x) for x in p.accel_bias_std_mps2 * bias_rng.standard_normal(2)
        )

    def wheel_speeds(self, state: VehicleState) -> dict[str, float]:
        """All four wheel speeds (front then rear, one sample of each stream)."""
        return {**self.front_wheel_speeds(state), **self.rear_wheel_speeds(state)}

    def front_wheel_speeds(self, state: VehicleState) -> dict[str, float]:
        """``WHEEL_SPEEDS_FRONT`` quantities: scaled, noisy, quantized, never < 0."""
        return self._wheels(state, "WHEEL_SPEEDS_FRONT", 0, self._rng_front)

    def rear_wheel_speeds(self, state: VehicleState) -> dict[str, float]:
        """``WHEEL_SPEEDS_REAR`` quantities: scaled, noisy, quantized, never < 0."""
        return self._wheels(state, "WHEEL_SPEEDS_REAR", 2, self._rng_rear)

    def _wheels(
        self, state: VehicleState, frame: str, first: int, rng: np.random.Generator
    ) -> dict[str, float]:
        p = self.params
        names = VEHICLE_FRAME_QUANTITIES[frame]
        noise = p.wheel_speed_noise_std_mps * rng.standard_normal(len(names))
        out: dict[str, float] = {}
        for k, name in enumerate(names):
            i = first + k
            true = state.wheel_speeds_mps[i]
            # A wheel at rest reads exactly zero (the sensor sees no teeth pass).
            raw = 0.0 if true <= 0.0 else max(true * self.wheel_scale[i] + float(noise[k]), 0.0)
            out[name] = _quantize(raw * KPH_PER_MPS, p.wheel_speed_quantum_kph) / KPH_PER_MPS
        return out

    def imu(self, state: VehicleState) -> dict[str, float]:
        """``IMU`` quantities in the body frame with bias and noise."""
        p = self.params
        z = self._rng_imu.standard_normal(3)
        return {
            "yaw_rate_radps": state.yaw_rate_radps
            + self.yaw_rate_bias_radps
            + p.yaw_rate_noise_std_radps * float(z[0]),
            "accel_lon_mps2": state.accel_lon_mps2
            + self.accel_bias_mps2[0]
            + p.accel_noise_std_mps2 * float(z[1]),
            "accel_lat_mps2": state.accel_lat_mps2
            + self.accel_bias_mps2[1]
            + p.accel_noise_std_mps2 * float(z[2]),
        }

    def steering(self, state: VehicleState) -> dict[str, float]:
        """``STEERING_FEEDBACK`` quantities: steering-wheel angle and rate."""
        p = self.params
        z = self._rng_steer.standard_normal(2)
        return {
            "steer_wheel_angle_rad": state.steer_wheel_angle_rad
            + p.steer_angle_noise_std_rad * float(z[0]),
            "steer_wheel_rate_radps": state.steer_wheel_rate_radps
            + p.steer_rate_noise_std_radps * float(z[1]),
        }

    def driver(self, inputs: DriverInputs) -> dict[str, float | bool]:
        """``DRIVER_INPUT`` quantities; ``brake_pressed`` is the brake light switch."""
        brake = min(max(inputs.brake_pedal_pct, 0.0), 100.0)
        return {
            "brake_pressed": brake > self.params.brake_pressed_threshold_pct,
            "brake_pedal_pct": brake,
            "accel_pedal_pct": min(max(inputs.accel_pedal_pct, 0.0), 100.0),
            "steer_torque_nm": inputs.steer_torque_nm,
            "engage_button": inputs.engage_button,
            "cancel_button": inputs.cancel_button,
        }


class EmissionScheduler:
    """Which frames are due, on an absolute schedule that never drifts.

    Frame ``name`` is due at ``start_ns + offset + k * cycle`` for k = 0, 1, ...; :meth:`due`
    returns each frame at most once per call and, when the caller fell behind by more than a
    cycle, skips the missed slots (counted in :attr:`skipped`) instead of bursting them.

    Parameters
    ----------
    cycles_ms
        Cycle time per frame name.
    start_ns
        Time of the first slot.
    stagger
        Offset the frames within their cycle (1 ms apart, in the order given) so that they
        do not all go out in the same instant, as the ECUs of a real car do not.
    """

    def __init__(
        self,
        cycles_ms: dict[str, int] | None = None,
        start_ns: int = 0,
        *,
        stagger: bool = True,
    ) -> None:
        cycles = dict(VEHICLE_FRAME_CYCLES_MS if cycles_ms is None else cycles_ms)
        if not cycles or any(c <= 0 for c in cycles.values()):
            raise SimConfigError("every frame cycle must be > 0 ms")
        self.cycles_ns = {name: ms * 1_000_000 for name, ms in cycles.items()}
        self._next_ns = {
            name: start_ns + (i * 1_000_000 if stagger else 0) % self.cycles_ns[name]
            for i, name in enumerate(cycles)
        }
        self.skipped = dict.fromkeys(cycles, 0)

    def next_due_ns(self) -> int:
        """The earliest time a frame is due."""
        return min(self._next_ns.values())

    def due(self, now_ns: int) -> list[str]:
        """Frames due at ``now_ns`` (in their configured order), advancing their slots."""
        out = []
        for name, nxt in self._next_ns.items():
            if now_ns < nxt:
                continue
            cycle = self.cycles_ns[name]
            missed = (now_ns - nxt) // cycle
            self.skipped[name] += missed
            self._next_ns[name] = nxt + (missed + 1) * cycle
            out.append(name)
        return out
