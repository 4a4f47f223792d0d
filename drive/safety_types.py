"""The data of the safety gate (:mod:`drive.safety`): its state, inputs, commands and events."""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass, field, fields

from drive.aeb import AebVerdict


class SystemState(enum.StrEnum):
    """The gate state; values are the ``SYSTEM_STATE`` value-table names of the DBC."""

    DISENGAGED = "DISENGAGED"
    ENGAGED = "ENGAGED"
    FALLBACK = "FALLBACK"
    STOPPING = "STOPPING"
    FAULT = "FAULT"


@dataclass(frozen=True, slots=True)
class ActuatorRequest:
    """What the controllers would like to send (before the gate)."""

    throttle_pct: float
    brake_pct: float
    steer_wheel_angle_rad: float
    speed_setpoint_mps: float = 0.0
    accel_setpoint_mps2: float = 0.0
    yaw_rate_setpoint_radps: float = 0.0


@dataclass(frozen=True, slots=True)
class GateInputs:
    """The inputs of one command tick.

    ``input_stamps_ns`` maps each required input (the keys of ``safety.input_timeouts_s``) to
    the monotonic time of its last *valid* frame (good counter and checksum), or ``None`` if
    none arrived yet. ``plan_stamp_ns`` is the stamp of the newest good plan; ``planner_ok`` is
    false when the last solve failed. ``request`` may be ``None`` while there is no plan.
    ``aeb`` is this tick's emergency-braking check (``None``: not run, e.g. no obstacle input).
    ``foreign_sender`` describes the first frame with one of amdrive's own transmit IDs that
    another node sent (``None``: none since start): another sender commands the car.
    """

    input_stamps_ns: Mapping[str, int | None]
    speed_mps: float
    steer_wheel_angle_rad: float
    brake_pressed: bool = False
    brake_pedal_pct: float = 0.0
    accel_pedal_pct: float = 0.0
    steer_torque_nm: float = 0.0
    engage_button: bool = False
    cancel_button: bool = False
    dbw_enabled: bool = False
    override_brake: bool = False
    override_throttle: bool = False
    override_steer: bool = False
    dbw_fault_code: int = 0
    #: the kit's name for the code (the DBC's value table), "" where it has none
    dbw_fault_name: str = ""
    dbw_cmd_timeout: bool = False
    plan_stamp_ns: int | None = None
    planner_ok: bool = True
    request: ActuatorRequest | None = None
    aeb: AebVerdict | None = None
    foreign_sender: str | None = None


@dataclass(frozen=True, slots=True)
class GateCommands:
    """The commands of one tick, named as the command quantities of the CAN mapping."""

    throttle_pct: float
    throttle_enable: bool
    brake_pct: float
    brake_enable: bool
    steer_wheel_angle_cmd_rad: float
    steer_wheel_rate_limit_radps: float
    steer_enable: bool
    enable_request: bool
    system_state: str
    speed_setpoint_mps: float
    accel_setpoint_mps2: float
    yaw_rate_setpoint_radps: float

    def as_quantities(self) -> dict[str, float | bool | str]:
        """The commands as a ``{quantity: value}`` mapping for the DBC mapping layer."""
        # every field is a scalar: no deep copy (~1.3 µs; ``dataclasses.asdict`` took ~20 µs)
        return {name: getattr(self, name) for name in _COMMAND_FIELDS}


_COMMAND_FIELDS = tuple(f.name for f in fields(GateCommands))


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """A state transition, a fault latched or cleared, or a refused engage request."""

    stamp_ns: int
    kind: str  # "transition" | "fault" | "fault_cleared" | "engage_refused"
    state_from: str
    state_to: str
    reason: str
    detail: str = ""


@dataclass(slots=True)
class GateCounters:
    """Counts since start, for telemetry."""

    ticks: int = 0
    engagements: int = 0
    engage_refused: int = 0
    overrides: int = 0
    faults: int = 0
    fallbacks: int = 0
    stops: int = 0
    aeb_activations: int = 0
    by_fault: dict[str, int] = field(default_factory=dict)
