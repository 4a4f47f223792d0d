"""The ECU emulator's side of the DBC mapping: vehicle quantities to frames, frames to commands.

The daemon reads the car's frames into SI *input* quantities and writes SI *command*
quantities into frames (:mod:`can_dbc.mapping`). The simulated car does the reverse, through
the same :class:`~can_dbc.mapping.VehicleMapping`: :class:`VehicleFrameEncoder` packs the
simulator's input quantities into the DBC messages that carry them (counter and checksum
filled by the codec), and :class:`CommandDecoder` turns a decoded command frame back into the
command quantities the DBW kit consumes. Everything is keyed by quantity names, never by frame
names, so a DBC that moves a quantity to another message (the wheel speeds split over two
frames, say) needs only its mapping.

A sensor reading outside its signal's DBC range is saturated to the range (a real sensor's
value saturates at what its frame can carry) and counted in
:attr:`VehicleFrameEncoder.saturated`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from can_dbc.codec import Codec, Decoded, Frame, MessageSpec
from can_dbc.mapping import COMMANDS, INPUTS, UNITS, Kind, SignalRef, VehicleMapping
from drive.sim.dbw import COMMAND_FRAMES
from drive.sim.errors import SimConfigError
from drive.sim.sensors import VEHICLE_FRAME_QUANTITIES

Quantity = float | int | bool


@dataclass(frozen=True, slots=True)
class _Field:
    """One quantity in one DBC signal: ``SI = DBC physical x factor``."""

    quantity: str
    signal: str
    kind: Kind
    factor: float
    value_map: dict[int, int] | None
    minimum: float | None
    maximum: float | None


def _fields(
    refs: Mapping[str, SignalRef], kinds: Mapping[str, Kind], codec: Codec
) -> dict[str, list[_Field]]:
    """The mapped quantities grouped by DBC message (the mapping is already bound/checked)."""
    out: dict[str, list[_Field]] = {}
    for quantity, ref in refs.items():
        spec = codec.spec(ref.message)
        signal = spec.message.get_signal_by_name(ref.signal)
        unit = ref.unit if ref.unit is not None else (signal.unit or "")
        factor = UNITS[unit][1] * ref.scale
        out.setdefault(ref.message, []).append(
            _Field(
                quantity=quantity,
                signal=ref.signal,
                kind=kinds[quantity],
                factor=factor,
                value_map=ref.value_map,
                minimum=None if signal.minimum is None else float(signal.minimum),
                maximum=None if signal.maximum is None else float(signal.maximum),
            )
        )
    return out


class VehicleFrameEncoder:
    """Packs the simulated car's input quantities into the DBC messages that carry them.

    Parameters
    ----------
    codec
        Codec of the vehicle's DBC (its rolling counters are this encoder's).
    mapping
        The vehicle mapping (default: the packaged DBC's).

    Raises
    ------
    SimConfigError
        A vehicle message has no cycle time, has a payload signal no quantity fills, or carries
        a quantity the simulator does not produce.
    """

    def __init__(self, codec: Codec, mapping: VehicleMapping) -> None:
        mapping.bind(codec)  # checks messages, signals and units once
        self.codec = codec
        self._fields = _fields({str(q): r for q, r in mapping.inputs.items()}, INPUTS, codec)
        produced = {q for quantities in VEHICLE_FRAME_QUANTITIES.values() for q in quantities}
        self.sources: dict[str, tuple[str, ...]] = {}
        for message, fields in self._fields.items():
            spec = codec.spec(message)
            if not spec.cycle_time_ms:
                raise SimConfigError(f"{message}: no GenMsgCycleTime in the DBC to send it at")
            missing = set(spec.payload_signals) - {f.signal for f in fields}
            if missing:
                raise SimConfigError(
                    f"{message}: signal(s) {sorted(missing)} carry no quantity of the mapping"
                )
            unknown = [f.quantity for f in fields if f.quantity not in produced]
            if unknown:
                raise SimConfigError(f"{message}: the simulator produces no {sorted(unknown)}")
            quantities = {f.quantity for f in fields}
            # The simulator's sensor groups that must be sampled to fill this message.
            self.sources[message] = tuple(
                group
                for group, qs in VEHICLE_FRAME_QUANTITIES.items()
                if quantities.intersection(qs)
            )
        self.saturated = dict.fromkeys(self._fields, 0)

    @property
    def messages(self) -> tuple[str, ...]:
        """The vehicle messages, in the DBC's order of the mapping."""
        return tuple(self._fields)

    def cycles_ms(self) -> dict[str, int]:
        """Each vehicle message's DBC cycle time."""
        return {m: int(self.codec.spec(m).cycle_time_ms or 0) for m in self._fields}

    def spec(self, message: str) -> MessageSpec:
        """The codec's spec of a vehicle message."""
        return self.codec.spec(message)

    def encode(self, message: str, quantities: Mapping[str, Quantity]) -> Frame:
        """Encode ``message`` from the input quantities (extra quantities are ignored).

        Raises
        ------
        SimConfigError
            A quantity of the message is missing.
        """
        values: dict[str, float | int] = {}
        for f in self._fields[message]:
            if f.quantity not in quantities:
                raise SimConfigError(f"{message} needs the quantity {f.quantity!r}")
            value = quantities[f.quantity]
            if f.kind == "flag":
                values[f.signal] = int(bool(value))
            elif f.kind == "enum":
                code = int(value)
                values[f.signal] = code if f.value_map is None else f.value_map.get(code, code)
            else:
                physical = float(value) / f.factor
                if not math.isfinite(physical):
                    physical = 0.0 if f.minimum is None else max(f.minimum, 0.0)
                    self.saturated[message] += 1
                if f.minimum is not None and physical < f.minimum:
                    physical = f.minimum
                    self.saturated[message] += 1
                elif f.maximum is not None and physical > f.maximum:
                    physical = f.maximum
                    self.saturated[message] += 1
                values[f.signal] = physical
        return self.codec.encode(message, values)


class CommandDecoder:
    """Turns decoded command frames into the DBW kit's frames and command quantities.

    The kit consumes the groups of :data:`drive.sim.dbw.COMMAND_FRAMES`; each group's
    quantities must be carried by one DBC message of the mapping (a kit accepts or rejects a
    frame as a whole).

    Raises
    ------
    SimConfigError
        A group's quantities are unmapped or spread over several messages.
    """

    def __init__(self, codec: Codec, mapping: VehicleMapping) -> None:
        mapping.bind(codec)
        commands = {str(q): r for q, r in mapping.commands.items()}
        self._fields = _fields(commands, COMMANDS, codec)
        # DBC message -> the kit frames it carries (a car may put throttle and brake in one)
        self.kit_frames: dict[str, tuple[str, ...]] = {}
        for kit_frame, quantities in COMMAND_FRAMES.items():
            messages = set()
            for quantity in quantities:
                ref = commands.get(quantity)
                if ref is None:
                    raise SimConfigError(f"the mapping has no command {quantity!r}")
                messages.add(ref.message)
            if len(messages) != 1:
                raise SimConfigError(
                    f"the DBW kit's {kit_frame} quantities are spread over {sorted(messages)}"
                )
            message = messages.pop()
            self.kit_frames[message] = (*self.kit_frames.get(message, ()), kit_frame)

    @property
    def messages(self) -> tuple[str, ...]:
        """Every command message of the mapping (the kit consumes :attr:`kit_frames`')."""
        return tuple(self._fields)

    def quantities(self, decoded: Decoded) -> dict[str, float]:
        """The command quantities of a decoded frame (flags as 0/1, enums as amdrive codes)."""
        out: dict[str, float] = {}
        for f in self._fields.get(decoded.message, ()):
            raw = decoded.signals[f.signal]
            if f.kind == "flag":
                out[f.quantity] = float(raw != 0)
            elif f.kind == "enum":
                code = int(raw)
                if f.value_map is not None:
                    code = {v: k for k, v in f.value_map.items()}.get(code, code)
                out[f.quantity] = float(code)
            else:
                out[f.quantity] = float(raw) * f.factor
        return out
