"""A scenario's whole simulated world, without I/O: the ego car, the traffic, perception and
the ground-truth log the metrics are computed from.

:meth:`SimWorld.advance` runs everything up to ``now_ns`` and returns what the simulator
publishes on the way: the vehicle frames (for the ECU emulator to encode and send) and the
perception object lists (for the Zenoh publisher), each stamped. The driver presses ENGAGE
at ``engage_at_s`` (the DBW kit then engages as soon as amdrive requests it). The ground truth
is logged every ``log_period_ms``; :meth:`SimWorld.metrics` summarizes it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from drive.sim.driver import DriverModel, DriverModelParams
from drive.sim.geometry import FloatArray
from drive.sim.metrics import RunMetrics, summarize_run
from drive.sim.perception import PerceivedObject, PerceptionModel, PerceptionParams
from drive.sim.plant import VehicleState
from drive.sim.scenarios import Scenario
from drive.sim.sensors import DriverInputs, EmissionScheduler
from drive.sim.vehicle import DriverScript, SimulatedVehicle, SimVehicleParams, VehicleFrame


class WorldParams(BaseModel):
    """Parameters of the simulated world around the car."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    vehicle: SimVehicleParams = SimVehicleParams()
    perception: PerceptionParams = PerceptionParams()
    perception_period_ms: int = Field(100, ge=1)
    log_period_ms: int = Field(10, ge=1)
    engage_at_s: float | None = Field(0.05, ge=0.0)  # None: the driver never engages
    # None: the driver does nothing but press buttons (the car coasts until amdrive drives);
    # else the safety driver of drive.sim.driver drives until amdrive engages
    driver_model: DriverModelParams | None = None


@dataclass(frozen=True)
class ObjectList:
    """One perception output."""

    stamp_ns: int
    objects: list[PerceivedObject]


@dataclass
class WorldOutput:
    """What fell due during one :meth:`SimWorld.advance`."""

    frames: list[VehicleFrame] = field(default_factory=list)
    object_lists: list[ObjectList] = field(default_factory=list)


@dataclass
class GroundTruthLog:
    """Ground truth sampled every log period (arrays from :meth:`arrays`)."""

    t_s: list[float] = field(default_factory=list)
    ego: list[tuple[float, float, float, float, float, float]] = field(default_factory=list)
    dbw_enabled: list[bool] = field(default_factory=list)
    traffic: list[list[tuple[float, float, float, float]]] = field(default_factory=list)

    def arrays(self) -> dict[str, FloatArray]:
        """``t_s`` (T,), ``ego`` (T, 6) as x, y, heading, speed, yaw rate, accel_lon,
        ``dbw_enabled`` (T,), ``traffic`` (n, T, 4) as x, y, heading, speed."""
        n = len(self.traffic[0]) if self.traffic else 0
        traffic = np.array(self.traffic, dtype=np.float64).reshape(len(self.t_s), n, 4)
        return {
            "t_s": np.array(self.t_s),
            "ego": np.array(self.ego, dtype=np.float64).reshape(-1, 6),
            "dbw_enabled": np.array(self.dbw_enabled, dtype=np.float64),
            "traffic": traffic.transpose(1, 0, 2),
        }


class SimWorld:
    """The world of one scenario run (see the module docstring)."""

    def __init__(
        self, scenario: Scenario, params: WorldParams | None = None, *, start_ns: int = 0
    ) -> None:
        self.scenario = scenario
        self.params = params or WorldParams()
        p = self.params
        ego = scenario.ego_start
        driver = DriverScript() if p.engage_at_s is None else DriverScript.engage_at(p.engage_at_s)
        self.traffic = scenario.traffic_model()
        self.driver_model: DriverModel | None = None
        manual = None
        if p.driver_model is not None:
            fp = scenario.ego_footprint
            model = DriverModel(
                p.driver_model,
                p.vehicle.plant.longitudinal,
                desired_speed_mps=ego.speed_mps,
                lane_width_m=scenario.lane_width_m,
                ego_front_m=max(fp.offsets_m) + fp.radius_m,
            )
            traffic = self.traffic

            def manual(
                t_s: float, scripted: DriverInputs, state: VehicleState, enabled: bool
            ) -> DriverInputs:
                return model.inputs(
                    t_s, scripted, state, lambda: traffic.states(t_s), enabled=enabled
                )

            self.driver_model = model
        self.vehicle = SimulatedVehicle(
            p.vehicle,
            x_m=ego.x_m,
            y_m=ego.y_m,
            heading_rad=ego.heading_rad,
            speed_mps=ego.speed_mps,
            seed=scenario.seed,
            driver=driver,
            manual=manual,
            start_ns=start_ns,
        )
        self.perception = PerceptionModel(p.perception, seed=scenario.seed)
        self.log = GroundTruthLog()
        self._start_ns = start_ns
        self._events = EmissionScheduler(
            {"OBJECTS": p.perception_period_ms, "LOG": p.log_period_ms},
            start_ns=start_ns,
            stagger=False,
        )

    @property
    def now_ns(self) -> int:
        """Simulated time reached."""
        return self.vehicle.now_ns

    def t_s(self, now_ns: int) -> float:
        """Scenario time of a clock value."""
        return (now_ns - self._start_ns) * 1e-9

    @property
    def done(self) -> bool:
        """Whether the scenario's duration has elapsed."""
        return self.t_s(self.now_ns) >= self.scenario.duration_s

    def advance(self, now_ns: int) -> WorldOutput:
        """Run the world up to ``now_ns``."""
        out = WorldOutput()
        while True:
            target = min(self._events.next_due_ns(), now_ns)
            out.frames += self.vehicle.advance(target)
            t = self.vehicle.now_ns
            for name in self._events.due(t):
                if name == "OBJECTS":
                    out.object_lists.append(ObjectList(t, self.observe(t)))
                else:
                    self._record(t)
            if target >= now_ns:
                return out

    def observe(self, now_ns: int) -> list[PerceivedObject]:
        """The perception object list at ``now_ns`` from the ego's current pose."""
        s = self.vehicle.state
        states = self.traffic.states(self.t_s(now_ns))
        return self.perception.observe(s.x_m, s.y_m, s.heading_rad, states, now_ns)

    def _record(self, now_ns: int) -> None:
        s = self.vehicle.state
        self.log.t_s.append(self.t_s(now_ns))
        self.log.ego.append(
            (s.x_m, s.y_m, s.heading_rad, s.speed_mps, s.yaw_rate_radps, s.accel_lon_mps2)
        )
        self.log.dbw_enabled.append(self.vehicle.dbw_output.status.dbw_enabled)
        self.log.traffic.append(
            [
                (v.x_m, v.y_m, v.heading_rad, v.speed_mps)
                for v in self.traffic.states(self.t_s(now_ns))
            ]
        )

    def metrics(self) -> RunMetrics:
        """The run's metrics from the ground-truth log so far."""
        a = self.log.arrays()
        sc = self.scenario
        step = (
            None if sc.speed_step is None else (sc.speed_step.t_s, sc.speed_step.target_speed_mps)
        )
        return summarize_run(
            a["t_s"],
            a["ego"][:, :3],
            a["ego"][:, 3],
            a["ego"][:, 4],
            sc.ego_footprint,
            other_poses=a["traffic"],
            other_footprints=[v.footprint for v in sc.traffic],
            road_edges=[np.array(e) for e in sc.road_edges],
            speed_step=step,
        )
