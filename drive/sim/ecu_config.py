"""Configuration of ``amdrive sim``: one frozen pydantic tree, read from TOML, validated once.

Example (every field optional; the defaults run on any machine, on a ``virtual`` bus)::

    scenario = "sudden-braking"   # occluded-overtake | lane-change | sudden-braking | curve
    seed = 0
    randomize = false             # draw speeds, gaps and timing around the nominal values
    duration_s = 30.0             # stop (exit 0) after this long; absent: until SIGTERM

    [bus]                         # drive.bus.BusConfig
    interface = "udp_multicast"   # socketcan (vcan0, can0) | udp_multicast | virtual
    channel = "239.74.163.2"
    udp_port = 43113

    engage = "scripted"           # ENGAGE as [[driver]] says; "when_ready": once the
                                  # daemon's safety/state says a press would engage

    [zenoh]                       # drive.config.ZenohConfig: where the daemon listens
    listen = ["tcp/127.0.0.1:7448"]
    connect = ["tcp/127.0.0.1:7447"]

    [overrides]                   # scenario parameters
    lead_gap_m = 30.0

    [[driver]]                    # the safety driver: inputs from t_s on (DriverEvent)
    t_s = 0.05
    engage_button = true
    [[driver]]
    t_s = 0.25
    [[driver]]
    t_s = 8.0
    brake_pedal_pct = 30.0        # brake override at 8 s

    [[faults]]                    # the kit latches a fault (DBW_STATUS.FAULT_CODE name)
    t_s = 12.0
    code = "BRAKE"

An invalid value raises :class:`drive.errors.ConfigError` (a ``ValueError``: exit status 2)
naming its field, e.g. ``sim.toml: seed: Input should be a valid integer``.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from can_dbc.monitor import MonitorConfig
from drive.bus import BusConfig
from drive.config import ZenohConfig, read_config_text, validate_section
from drive.errors import ConfigError
from drive.sim.ecu_perception import PerceptionOutputParams
from drive.sim.scenarios import SCENARIO_NAMES
from drive.sim.vehicle import DriverEvent
from drive.sim.world import WorldParams


class FaultEvent(BaseModel):
    """The DBW kit latches fault ``code`` (``DBW_STATUS.FAULT_CODE`` name) at ``t_s``."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    t_s: Annotated[float, Field(ge=0.0)]
    code: Literal["BRAKE", "THROTTLE", "STEER", "SENSOR", "COMMAND_INTEGRITY", "POWER", "WATCHDOG"]


class SimConfig(BaseModel):
    """The whole ``amdrive sim`` configuration."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    scenario: str = "sudden-braking"
    seed: Annotated[int, Field(ge=0)] = 0
    randomize: bool = False
    overrides: dict[str, float] = Field(default_factory=dict)
    duration_s: Annotated[float, Field(gt=0.0)] | None = None
    tick_hz: Annotated[float, Field(gt=0.0, le=10_000.0)] = 1000.0
    vehicle_id: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")] = "bench"
    bus: BusConfig = BusConfig(interface="virtual", channel="amdrive-sim")
    zenoh: ZenohConfig = ZenohConfig(
        listen=("tcp/127.0.0.1:7448",), connect=("tcp/127.0.0.1:7447",)
    )
    world: WorldParams = WorldParams()
    perception: PerceptionOutputParams = PerceptionOutputParams()
    monitor: MonitorConfig = MonitorConfig()
    driver: list[DriverEvent] | None = None  # None: press ENGAGE at world.engage_at_s
    # The driver also presses ENGAGE once when amdrive first asks to engage (the daemon may
    # start after the simulator, later than engage_at_s plus the kit's engage window).
    engage_on_request: bool = True
    # When the safety driver presses ENGAGE: "scripted" at world.engage_at_s (or as the
    # [[driver]] events say); "when_ready" whenever the daemon's safety/state says a press would
    # engage and the car is not engaged (over Zenoh: needs zenoh.enabled; no scripted press)
    engage: Literal["scripted", "when_ready"] = "scripted"
    faults: list[FaultEvent] = Field(default_factory=list)

    @model_validator(mode="after")
    def _ready_needs_zenoh(self) -> SimConfig:
        if self.engage == "when_ready" and not self.zenoh.enabled:
            raise ValueError(
                "engage: 'when_ready' reads the daemon's safety/state over Zenoh; "
                "zenoh.enabled is false"
            )
        if self.engage == "when_ready" and self.driver is not None:
            raise ValueError(
                "engage: 'when_ready' presses ENGAGE itself; remove the [[driver]] events "
                "or use engage = 'scripted'"
            )
        return self

    @field_validator("scenario")
    @classmethod
    def _known_scenario(cls, value: str) -> str:
        if value not in SCENARIO_NAMES:
            raise ValueError(f"unknown scenario {value!r}; known: {', '.join(SCENARIO_NAMES)}")
        return value


def load_sim_config(path: str | Path | None) -> SimConfig:
    """Read and validate the TOML file at ``path`` (None: the defaults).

    Raises
    ------
    ConfigError
        The file is missing or not TOML, or a value is invalid (the message names the field).
    """
    if path is None:
        return SimConfig()
    file_path = Path(path)
    try:
        data: Any = tomllib.loads(read_config_text(file_path))
    except OSError as e:
        raise ConfigError(f"{file_path}: {e.strerror or e}") from e
    except (ValueError, RecursionError) as e:  # also not UTF-8, too deep, a 5000-digit int
        if isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{file_path}: not TOML: {str(e)[:120]}") from e
    return validate_section(SimConfig, data, path="", source=str(file_path))
