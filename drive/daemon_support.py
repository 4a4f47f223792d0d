"""The daemon's plain parts: counters, tick records, the input clock, config conversions, the
neutral commands and the shutdown event (:mod:`drive.daemon` does the I/O with them)."""

from __future__ import annotations

import importlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from can_dbc.codec import Codec
from can_dbc.errors import CanDbcError
from can_dbc.mapping import SYSTEM_STATES, BoundMapping, default_mapping, load_mapping
from drive.bus import BusConfig as LinkConfig
from drive.config import DriveConfig
from drive.core import TickOutput
from drive.errors import ConfigError
from drive.safety import SafetyEvent, SafetyGate


@dataclass(slots=True)
class DaemonCounters:
    """Counts since start (the core, monitor, gate and planner runner count their own too)."""

    steps: int = 0
    rx_frames: int = 0
    rx_to_core: int = 0
    rx_rejected: int = 0  # bad checksum/counter/length/ID: counted by reason in the monitor
    rx_not_valid: int = 0  # good frame of a message not (yet) valid: not given to the core
    foreign_command_frames: int = 0  # frames of amdrive's transmit IDs from another sender
    command_ticks: int = 0
    late_ticks: int = 0
    skipped_ticks: int = 0
    tx_frames: int = 0
    tx_failed: int = 0
    encode_errors: int = 0
    plan_requests: int = 0
    plans_accepted: int = 0
    planner_failures: int = 0
    planner_overruns: int = 0
    planner_deaths: int = 0
    no_request: int = 0
    zenoh_unavailable: int = 0
    realtime_refused: int = 0  # [realtime] calls the OS refused (warned at start)
    timeouts: dict[str, int] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class TickRecord:
    """One command tick, for the loop benchmark (kept only with ``record_ticks``)."""

    due_ns: int
    sent_ns: int  # monotonic, after the last command frame went out
    sensor_rx_ns: int | None  # monotonic reception of the newest sensor frame before the tick
    sensor_bus_ts_s: float | None  # its bus timestamp (wall, set by the sender's bus)
    sent_wall_s: float
    planner_ns: int  # planner work (poll, hand-over, submit or inline solve) of the step before
    prev_step_end_ns: int | None  # when that step ended (after its due time: it delayed this one)
    planner_busy: bool  # the planner process was solving at send time
    state: str


class ThreadClock:
    """The input store's monotonic clock: the stamp given to submit_input, else the clock."""

    def __init__(self, clock_ns: Callable[[], int]) -> None:
        self._clock = clock_ns
        self._local = threading.local()

    def set(self, now_ns: int | None) -> None:
        self._local.now = now_ns

    def __call__(self) -> int:
        now = getattr(self._local, "now", None)
        return self._clock() if now is None else int(now)


def link_config(cfg: DriveConfig) -> LinkConfig:
    """The CanLink settings for ``[bus]`` (:class:`ConfigError` naming ``bus.<field>``)."""
    try:
        return LinkConfig(
            interface=cfg.bus.interface,
            channel=cfg.bus.channel,
            bitrate=cfg.bus.bitrate,
            udp_port=cfg.bus.udp_port,
        )
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise ConfigError(f"bus.{loc}: {first['msg']}") from e


def vehicle_contract(cfg: DriveConfig) -> tuple[Codec, BoundMapping]:
    """The car's codec and mapping, bound: ``vehicle.mapping``'s (its DBC, or ``bus.dbc``) or
    amdrive's own (``bus.dbc``, amdrive's DBC when unset). A :class:`ConfigError` names the
    field whose file cannot be read, or whose DBC lacks a message or signal the mapping needs.
    """
    if cfg.vehicle.mapping is None:
        try:
            codec = Codec.from_file(cfg.bus.dbc) if cfg.bus.dbc else Codec.default()
            return codec, default_mapping().bind(codec)
        except CanDbcError as e:
            raise ConfigError(f"bus.dbc: {e}") from e
    codec, bound = mapped_contract(cfg.vehicle.mapping, cfg.bus.dbc)
    _check_input_timeouts(cfg, input_cycles_s(bound))
    return codec, bound


def mapped_contract(mapping_path: str, dbc_path: str | None = None) -> tuple[Codec, BoundMapping]:
    """The codec and the bound mapping of a mapping file (``vehicle.mapping``) on the DBC it
    names, or on ``dbc_path`` (``bus.dbc``) when given. A :class:`ConfigError` names the field
    whose file cannot be read, or whose DBC lacks a message or signal the mapping needs."""
    try:
        mapping, dbc = load_mapping(mapping_path)
    except CanDbcError as e:
        raise ConfigError(f"vehicle.mapping: {e}") from e
    if dbc_path:
        dbc = Path(dbc_path)
    if dbc is None:
        raise ConfigError(
            f"vehicle.mapping: {mapping_path} names no dbc; set it there or in bus.dbc"
        )
    try:
        codec = Codec.from_file(dbc, mapping.integrity)
    except CanDbcError as e:
        raise ConfigError(f"{'bus.dbc' if dbc_path else 'vehicle.mapping'}: {e}") from e
    try:
        return codec, mapping.bind(codec)
    except CanDbcError as e:
        raise ConfigError(f"vehicle.mapping: {mapping_path} on {dbc}: {e}") from e


#: an input's timeout must span this many of its slowest message's cycles: shorter, it goes
#: stale between two frames on time
MIN_TIMEOUT_CYCLES = 2.0
#: the timeouts the bench derives for another car's contract (the monitor's own default,
#: and what amdrive's defaults are on its own DBC: 5 cycles of 10 ms and of 20 ms frames)
DERIVED_TIMEOUT_CYCLES = 5.0


def input_cycles_s(bound: BoundMapping) -> dict[str, float]:
    """Per watchdog group of the gate's inputs (:data:`drive.core.INPUT_GROUPS`) the longest
    DBC cycle time of the messages its quantities come in. A message without a cycle time in
    the DBC is not counted (the receive monitor refuses such a message unless its timeout is
    configured); a group none of whose messages has one is left out."""
    from drive.core import INPUT_GROUPS

    out: dict[str, float] = {}
    for quantity, ref in bound.mapping.inputs.items():
        group = INPUT_GROUPS.get(quantity)
        cycle_ms = bound.codec.spec(ref.message).cycle_time_ms
        if group is not None and cycle_ms:
            out[group] = max(out.get(group, 0.0), cycle_ms / 1000.0)
    return out


def _check_input_timeouts(cfg: DriveConfig, cycles_s: dict[str, float]) -> None:
    for group, timeout_s in cfg.safety.input_timeouts_s.items():
        cycle = cycles_s.get(group)
        if cycle is not None and timeout_s < MIN_TIMEOUT_CYCLES * cycle:
            raise ConfigError(
                f"safety.input_timeouts_s.{group}: {timeout_s:g} s is shorter than "
                f"{MIN_TIMEOUT_CYCLES:g} cycles of its messages on this car ({cycle * 1e3:g} ms): "
                "the input would go stale between two frames on time"
            )


def load_factory(factory: str) -> Callable[[Any], Any]:
    module_name, _, attr = factory.partition(":")
    if not module_name or not attr:
        raise ConfigError(f"planner factory must be 'module:callable', got {factory!r}")
    try:
        made: Callable[[Any], Any] = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as e:
        raise ConfigError(f"planner factory {factory!r}: {e}") from e
    return made


def neutral_values(
    cfg: DriveConfig, gate: SafetyGate, last: TickOutput | None
) -> dict[str, float | int | bool]:
    """Neutral command quantities: every enable off, DISENGAGED, the steering where it is."""
    steer = 0.0
    rate = gate.steer_rate_limit_radps(0.0)
    out = last
    if out is not None:
        measured = out.state.steer_wheel_angle_rad
        steer = measured if math.isfinite(measured) else out.commands.steer_wheel_angle_cmd_rad
        limit = cfg.safety.max_steer_wheel_angle_rad
        steer = min(max(steer, -limit), limit)
        rate = out.commands.steer_wheel_rate_limit_radps
    return {
        "throttle_pct": 0.0,
        "throttle_enable": False,
        "brake_pct": 0.0,
        "brake_enable": False,
        "steer_wheel_angle_cmd_rad": steer,
        "steer_wheel_rate_limit_radps": rate,
        "steer_enable": False,
        "enable_request": False,
        "system_state": SYSTEM_STATES["DISENGAGED"],
        "speed_setpoint_mps": 0.0,
        "accel_setpoint_mps2": 0.0,
        "yaw_rate_setpoint_radps": 0.0,
    }


def shutdown_event(now_ns: int, state: str) -> SafetyEvent:
    """The transition the daemon publishes when it disengages to stop."""
    return SafetyEvent(now_ns, "transition", state, "DISENGAGED", "shutdown")
