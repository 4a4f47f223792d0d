"""Map amdrive's quantities (SI units) onto the signals of any vehicle's DBC.

amdrive reads a fixed set of **input** quantities (wheel speeds, yaw rate, steering, pedals,
drive-by-wire status) and writes a fixed set of **command** quantities (throttle, brake,
steering, enable), all named with their SI unit (``wheel_speed_fl_mps``, ``steer_wheel_angle_rad``
...; the list is :data:`INPUTS` and :data:`COMMANDS`). A :class:`VehicleMapping` says for each one
which ``message.signal`` of the car's DBC carries it, in which unit, with which extra factor
(``scale``, e.g. ``-1`` where the car counts steering clockwise-positive). So a real car's DBC
(an opendbc one, say) is used by writing a mapping, not code::

    [can.mapping.inputs.wheel_speed_fl_mps]
    message = "WHEEL_SPEEDS_FRONT"
    signal = "WHEEL_SPEED_FL"
    unit = "mph"

:meth:`VehicleMapping.bind` checks the mapping against the DBC once (every message and signal
exists, the units are of the right kind, every command message is fully covered) and returns a
:class:`BoundMapping` that converts decoded frames to SI quantities and SI commands to frames.
:func:`default_mapping` is the mapping of the packaged ``amdrive_vehicle.dbc``;
:func:`load_mapping` reads another car's from its TOML file (which names its DBC), what the
daemon's ``[vehicle] mapping`` points to.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from can_dbc.codec import Codec, Decoded, Frame, IntegrityConfig, MessageSpec
from can_dbc.errors import DatabaseError, EncodeError, MappingError

Kind = Literal[
    "speed", "angle", "angular_rate", "acceleration", "percent", "torque", "flag", "enum"
]

InputName = Literal[
    "wheel_speed_fl_mps",
    "wheel_speed_fr_mps",
    "wheel_speed_rl_mps",
    "wheel_speed_rr_mps",
    "yaw_rate_radps",
    "accel_lon_mps2",
    "accel_lat_mps2",
    "steer_wheel_angle_rad",
    "steer_wheel_rate_radps",
    "brake_pressed",
    "brake_pedal_pct",
    "accel_pedal_pct",
    "steer_torque_nm",
    "engage_button",
    "cancel_button",
    "dbw_enabled",
    "override_brake",
    "override_throttle",
    "override_steer",
    "dbw_fault_code",
    "dbw_cmd_timeout",
]
CommandName = Literal[
    "throttle_pct",
    "throttle_enable",
    "brake_pct",
    "brake_enable",
    "steer_wheel_angle_cmd_rad",
    "steer_wheel_rate_limit_radps",
    "steer_enable",
    "enable_request",
    "system_state",
    "speed_setpoint_mps",
    "accel_setpoint_mps2",
    "yaw_rate_setpoint_radps",
]

#: Kind of every input quantity.
INPUTS: dict[str, Kind] = {
    "wheel_speed_fl_mps": "speed",
    "wheel_speed_fr_mps": "speed",
    "wheel_speed_rl_mps": "speed",
    "wheel_speed_rr_mps": "speed",
    "yaw_rate_radps": "angular_rate",
    "accel_lon_mps2": "acceleration",
    "accel_lat_mps2": "acceleration",
    "steer_wheel_angle_rad": "angle",
    "steer_wheel_rate_radps": "angular_rate",
    "brake_pressed": "flag",
    "brake_pedal_pct": "percent",
    "accel_pedal_pct": "percent",
    "steer_torque_nm": "torque",
    "engage_button": "flag",
    "cancel_button": "flag",
    "dbw_enabled": "flag",
    "override_brake": "flag",
    "override_throttle": "flag",
    "override_steer": "flag",
    "dbw_fault_code": "enum",
    "dbw_cmd_timeout": "flag",
}
#: Kind of every command quantity.
COMMANDS: dict[str, Kind] = {
    "throttle_pct": "percent",
    "throttle_enable": "flag",
    "brake_pct": "percent",
    "brake_enable": "flag",
    "steer_wheel_angle_cmd_rad": "angle",
    "steer_wheel_rate_limit_radps": "angular_rate",
    "steer_enable": "flag",
    "enable_request": "flag",
    "system_state": "enum",
    "speed_setpoint_mps": "speed",
    "accel_setpoint_mps2": "acceleration",
    "yaw_rate_setpoint_radps": "angular_rate",
}

#: amdrive's system states (the ``SystemState`` value table of amdrive_vehicle.dbc).
SYSTEM_STATES = {"DISENGAGED": 0, "ENGAGED": 1, "FALLBACK": 2, "STOPPING": 3, "FAULT": 4}

_DEG = math.pi / 180.0
#: Unit spelling -> (kind, factor to SI). Percent is amdrive's unit for pedals (0..100).
UNITS: dict[str, tuple[Kind, float]] = {
    "m/s": ("speed", 1.0),
    "km/h": ("speed", 1 / 3.6),
    "kph": ("speed", 1 / 3.6),
    "mph": ("speed", 0.44704),
    "rad": ("angle", 1.0),
    "deg": ("angle", _DEG),
    "rad/s": ("angular_rate", 1.0),
    "deg/s": ("angular_rate", _DEG),
    "m/s^2": ("acceleration", 1.0),
    "m/s2": ("acceleration", 1.0),
    "g": ("acceleration", 9.80665),
    "%": ("percent", 1.0),
    "ratio": ("percent", 100.0),
    "Nm": ("torque", 1.0),
    "N.m": ("torque", 1.0),
    "": ("flag", 1.0),
}


class SignalRef(BaseModel):
    """Where one quantity lives in the DBC.

    ``SI value = DBC physical value x factor(unit) x scale``.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    message: str = Field(min_length=1)
    signal: str = Field(min_length=1)
    unit: str | None = Field(None, description="unit of the DBC signal; None: the DBC's own")
    scale: float = Field(1.0, description="extra factor, e.g. -1 to flip a sign convention")
    value_map: dict[int, int] | None = Field(
        None, description="enums: amdrive value -> DBC raw value (identity if absent)"
    )

    @field_validator("scale")
    @classmethod
    def _scale_nonzero(cls, value: float) -> float:
        if value == 0 or not math.isfinite(value):
            raise ValueError("must be finite and non-zero")
        return value

    @field_validator("unit")
    @classmethod
    def _known_unit(cls, value: str | None) -> str | None:
        if value is not None and value not in UNITS:
            raise ValueError(f"unknown unit {value!r}; known: {sorted(UNITS)}")
        return value


class VehicleMapping(BaseModel):
    """Quantities -> DBC signals for one vehicle, plus its counter/checksum signal names.

    ``defaults`` gives fixed values for signals of command messages that carry no amdrive
    quantity (a mode bit, say); every other signal of a command message must be mapped.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    #: the car's DBC, relative to the mapping file (:func:`load_mapping`); None: given apart
    dbc: str | None = None
    integrity: IntegrityConfig = IntegrityConfig()
    inputs: dict[InputName, SignalRef] = Field(default_factory=dict)
    commands: dict[CommandName, SignalRef] = Field(default_factory=dict)
    defaults: dict[str, dict[str, float]] = Field(default_factory=dict)

    def bind(self, codec: Codec) -> BoundMapping:
        """Check the mapping against ``codec``'s DBC and return the converter.

        Raises
        ------
        MappingError
            A message or signal is missing, a unit is unknown or of the wrong kind, or a
            command message has a signal that is neither mapped nor defaulted.
        """
        return BoundMapping(self, codec)


class _Resolved:
    __slots__ = ("factor", "kind", "quantity", "ref", "reverse_map", "signal")

    def __init__(self, quantity: str, kind: Kind, ref: SignalRef, codec: Codec) -> None:
        where = f"{quantity} -> {ref.message}.{ref.signal}"
        try:
            spec = codec.spec(ref.message)
        except DatabaseError as e:
            raise MappingError(f"{where}: {e}") from e
        if ref.signal not in spec.payload_signals:
            raise MappingError(f"{where}: no such payload signal in {ref.message}")
        signal = spec.message.get_signal_by_name(ref.signal)
        dbc_unit = signal.unit or ""
        unit = ref.unit if ref.unit is not None else dbc_unit
        if unit not in UNITS:
            raise MappingError(f"{where}: DBC unit {dbc_unit!r} unknown; give the mapping a unit")
        unit_kind, factor = UNITS[unit]
        wanted = "flag" if kind == "enum" else kind
        if unit_kind != wanted:
            raise MappingError(f"{where}: unit {unit!r} does not measure {kind}")
        if ref.unit is not None and dbc_unit and dbc_unit in UNITS and UNITS[dbc_unit][1] != factor:
            raise MappingError(f"{where}: mapping says {ref.unit!r}, the DBC says {dbc_unit!r}")
        if ref.value_map is not None and kind != "enum":
            raise MappingError(f"{where}: value_map is only for enums")
        self.quantity = quantity
        self.kind = kind
        self.ref = ref
        self.signal = ref.signal
        self.factor = factor * ref.scale
        self.reverse_map = (
            None if ref.value_map is None else {raw: ours for ours, raw in ref.value_map.items()}
        )

    def to_si(self, value: float) -> float | int | bool:
        if math.isnan(value):
            # "signal not available" (the codec's NaN): neither a number nor True/False
            return math.nan
        if self.kind == "flag":
            return value != 0
        if self.kind == "enum":
            raw = int(value)
            return raw if self.reverse_map is None else self.reverse_map.get(raw, raw)
        return value * self.factor

    def to_dbc(self, value: float | int | bool) -> float | int:
        if self.kind == "flag":
            if value not in (0, 1):  # True/False, 0/1
                raise EncodeError(f"{self.quantity}: a flag takes True/False, not {value!r}")
            return int(value)
        if self.kind == "enum":
            code = int(value)
            if code != value:
                raise EncodeError(f"{self.quantity}: an enum takes an integer, not {value!r}")
            if self.ref.value_map is None:
                return code
            if code not in self.ref.value_map:
                raise EncodeError(f"{self.quantity}: value {code} has no DBC value in value_map")
            return self.ref.value_map[code]
        if isinstance(value, bool) or not math.isfinite(value):
            raise EncodeError(f"{self.quantity}: {value!r} is not a finite number")
        return value / self.factor


class BoundMapping:
    """A :class:`VehicleMapping` checked against one DBC: SI quantities <-> frames."""

    def __init__(self, mapping: VehicleMapping, codec: Codec) -> None:
        if codec.integrity != mapping.integrity:
            raise MappingError("the codec's counter/checksum names differ from the mapping's")
        self.mapping = mapping
        self.codec = codec
        self._inputs: dict[str, list[_Resolved]] = {}
        for quantity, ref in mapping.inputs.items():
            resolved = _Resolved(quantity, INPUTS[quantity], ref, codec)
            self._inputs.setdefault(ref.message, []).append(resolved)
        self._commands: dict[str, _Resolved] = {}
        by_message: dict[str, list[_Resolved]] = {}
        for command, ref in mapping.commands.items():
            resolved = _Resolved(command, COMMANDS[command], ref, codec)
            self._commands[command] = resolved
            by_message.setdefault(ref.message, []).append(resolved)
        self._command_messages = by_message
        for message, defaults in mapping.defaults.items():
            if message not in by_message:
                raise MappingError(f"defaults.{message}: not a command message of the mapping")
            spec = codec.spec(message)
            for name in defaults:
                if name not in spec.payload_signals:
                    raise MappingError(f"defaults.{message}.{name}: no such payload signal")
        for message, resolved_list in by_message.items():
            spec = codec.spec(message)
            covered = [r.signal for r in resolved_list] + list(mapping.defaults.get(message, {}))
            duplicate = {s for s in covered if covered.count(s) > 1}
            if duplicate:
                raise MappingError(f"{message}: signal(s) {sorted(duplicate)} set twice")
            missing = set(spec.payload_signals) - set(covered)
            if missing:
                raise MappingError(
                    f"{message}: signal(s) {sorted(missing)} neither mapped nor in defaults"
                )

    @property
    def input_messages(self) -> tuple[str, ...]:
        """Messages carrying at least one input quantity (what the daemon must receive)."""
        return tuple(self._inputs)

    @property
    def command_messages(self) -> tuple[str, ...]:
        """Messages carrying command quantities (what the daemon sends)."""
        return tuple(self._command_messages)

    def input_message(self, quantity: str) -> str:
        """The message carrying input ``quantity``: its validity is the quantity's validity.

        Raises
        ------
        MappingError
            The quantity is not mapped.
        """
        for message, resolved_list in self._inputs.items():
            if any(r.quantity == quantity for r in resolved_list):
                return message
        raise MappingError(f"input {quantity!r} is not mapped")

    def value_labels(self, quantity: str) -> dict[int, str]:
        """An enum input's values (amdrive's codes) and the DBC's names for them (its value
        table); empty where the quantity is not mapped or its signal has no table."""
        for message, resolved_list in self._inputs.items():
            for r in resolved_list:
                if r.quantity != quantity:
                    continue
                signal = self.codec.spec(message).message.get_signal_by_name(r.signal)
                back = r.reverse_map or {}
                choices: Mapping[int, object] = signal.choices or {}
                return {back.get(int(raw), int(raw)): str(label) for raw, label in choices.items()}
        return {}

    def input_specs(self) -> tuple[MessageSpec, ...]:
        """The input messages' specs (IDs, cycle times) for bus filters and monitors."""
        return tuple(self.codec.spec(name) for name in self._inputs)

    def inputs_from(self, decoded: Decoded) -> dict[str, float | int | bool]:
        """The SI input quantities carried by one decoded frame (empty for other messages).

        A quantity whose signal carried its "signal not available" code (see
        :mod:`can_dbc.codec`) is NaN, whatever its kind: never a number, never a flag's
        True/False; :meth:`unavailable_inputs` names them.
        """
        signals = decoded.signals
        return {
            r.quantity: r.to_si(signals[r.signal]) for r in self._inputs.get(decoded.message, ())
        }

    def unavailable_inputs(self, decoded: Decoded) -> tuple[str, ...]:
        """The input quantities of ``decoded`` that carried "signal not available"."""
        if not decoded.unavailable:
            return ()
        gone = set(decoded.unavailable)
        return tuple(r.quantity for r in self._inputs.get(decoded.message, ()) if r.signal in gone)

    def messages_for(self, quantities: Mapping[str, float | int | bool]) -> list[str]:
        """Command messages that carry the given command quantities."""
        unknown = set(quantities) - set(self._commands)
        if unknown:
            raise EncodeError(f"no command mapping for {sorted(unknown)}")
        return sorted({self._commands[q].ref.message for q in quantities})

    def encode(self, commands: Mapping[str, float | int | bool]) -> list[Frame]:
        """Encode SI command quantities into frames, one per command message touched.

        Every quantity a touched message carries must be given: a half-filled command frame
        is never sent.

        Raises
        ------
        EncodeError
            An unknown or missing quantity, or a value outside the DBC signal's range.
        """
        frames = []
        for message in self.messages_for(commands):
            resolved_list = self._command_messages[message]
            missing = [r.quantity for r in resolved_list if r.quantity not in commands]
            if missing:
                raise EncodeError(f"{message} also needs {sorted(missing)}")
            values: dict[str, float | int] = dict(self.mapping.defaults.get(message, {}))
            for r in resolved_list:
                values[r.signal] = r.to_dbc(commands[r.quantity])
            try:
                frames.append(self.codec.encode(message, values))
            except EncodeError as e:
                quantities = ", ".join(r.quantity for r in resolved_list)
                raise EncodeError(f"{e} (quantities {quantities})") from e
        return frames


def _ref(message: str, signal: str, **extra: object) -> SignalRef:
    return SignalRef.model_validate({"message": message, "signal": signal, **extra})


def load_mapping(path: str | Path) -> tuple[VehicleMapping, Path | None]:
    """A mapping TOML file and the path of the DBC it names (``dbc``, relative to the file).

    Raises
    ------
    MappingError
        The file cannot be read, is not TOML, or does not validate (the message names the
        field).
    """
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise MappingError(f"{path}: cannot read: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise MappingError(f"{path}: not TOML: {e}") from e
    except UnicodeDecodeError as e:
        raise MappingError(f"{path}: not TOML: not UTF-8 ({e.reason}, byte {e.start})") from e
    except RecursionError as e:
        raise MappingError(f"{path}: not TOML: arrays or tables nested too deeply") from e
    except ValueError as e:  # an integer of more than 4300 digits (sys.int_max_str_digits)
        raise MappingError(f"{path}: not TOML: {str(e)[:80]}") from e
    try:
        mapping = VehicleMapping.model_validate(doc)
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        message = str(first["msg"]).removeprefix("Value error, ")
        raise MappingError(f"{path}: {where}: {message}") from e
    return mapping, None if mapping.dbc is None else path.parent / mapping.dbc


def default_mapping() -> VehicleMapping:
    """The mapping of the packaged ``amdrive_vehicle.dbc`` (units taken from the DBC)."""
    inputs = {
        "wheel_speed_fl_mps": _ref("WHEEL_SPEEDS_FRONT", "WHEEL_SPEED_FL"),
        "wheel_speed_fr_mps": _ref("WHEEL_SPEEDS_FRONT", "WHEEL_SPEED_FR"),
        "wheel_speed_rl_mps": _ref("WHEEL_SPEEDS_REAR", "WHEEL_SPEED_RL"),
        "wheel_speed_rr_mps": _ref("WHEEL_SPEEDS_REAR", "WHEEL_SPEED_RR"),
        "yaw_rate_radps": _ref("IMU", "YAW_RATE"),
        "accel_lon_mps2": _ref("IMU", "ACCEL_LON"),
        "accel_lat_mps2": _ref("IMU", "ACCEL_LAT"),
        "steer_wheel_angle_rad": _ref("STEERING_FEEDBACK", "STEER_ANGLE"),
        "steer_wheel_rate_radps": _ref("STEERING_FEEDBACK", "STEER_RATE"),
        "brake_pressed": _ref("DRIVER_INPUT", "BRAKE_PRESSED"),
        "brake_pedal_pct": _ref("DRIVER_INPUT", "BRAKE_PEDAL"),
        "accel_pedal_pct": _ref("DRIVER_INPUT", "ACCEL_PEDAL"),
        "steer_torque_nm": _ref("DRIVER_INPUT", "STEER_TORQUE"),
        "engage_button": _ref("DRIVER_INPUT", "ENGAGE_BUTTON"),
        "cancel_button": _ref("DRIVER_INPUT", "CANCEL_BUTTON"),
        "dbw_enabled": _ref("DBW_STATUS", "DBW_ENABLED"),
        "override_brake": _ref("DBW_STATUS", "OVERRIDE_BRAKE"),
        "override_throttle": _ref("DBW_STATUS", "OVERRIDE_THROTTLE"),
        "override_steer": _ref("DBW_STATUS", "OVERRIDE_STEER"),
        "dbw_fault_code": _ref("DBW_STATUS", "FAULT_CODE"),
        "dbw_cmd_timeout": _ref("DBW_STATUS", "CMD_TIMEOUT"),
    }
    commands = {
        "throttle_pct": _ref("THROTTLE_CMD", "THROTTLE_PEDAL_CMD"),
        "throttle_enable": _ref("THROTTLE_CMD", "THROTTLE_ENABLE"),
        "brake_pct": _ref("BRAKE_CMD", "BRAKE_PEDAL_CMD"),
        "brake_enable": _ref("BRAKE_CMD", "BRAKE_ENABLE"),
        "steer_wheel_angle_cmd_rad": _ref("STEERING_CMD", "STEER_ANGLE_CMD"),
        "steer_wheel_rate_limit_radps": _ref("STEERING_CMD", "STEER_RATE_LIMIT"),
        "steer_enable": _ref("STEERING_CMD", "STEER_ENABLE"),
        "enable_request": _ref("AMD_HEARTBEAT", "ENABLE_REQUEST"),
        "system_state": _ref("AMD_HEARTBEAT", "SYSTEM_STATE"),
        "speed_setpoint_mps": _ref("AMD_CONTROL_STATUS", "SPEED_SETPOINT"),
        "accel_setpoint_mps2": _ref("AMD_CONTROL_STATUS", "ACCEL_SETPOINT"),
        "yaw_rate_setpoint_radps": _ref("AMD_CONTROL_STATUS", "YAW_RATE_SETPOINT"),
    }
    return VehicleMapping.model_validate({"inputs": inputs, "commands": commands})
