"""The safety driver who drives the simulated car until amdrive has it: pure, no I/O.

A bench run measures amdrive, not a car left to coast until the first plan: until the DBW kit
is first enabled, the driver drives as a person would.

- Longitudinal: the Intelligent Driver Model (Treiber, Hennecke & Helbing, "Congested traffic
  states in empirical observations and microscopic simulations", Phys. Rev. E 62, 2000) holds
  the speed the car had at the start and a safe gap to the vehicle ahead in the car's lane,
  through the pedals: the acceleration it asks for becomes throttle or brake by the car's
  longitudinal model (drive force, rolling resistance, drag and brake force inverted, as a
  calibration drive measures them).
- Lateral: the wheel is held where it was (the DBW kit holds it while disabled); every bench
  scenario starts on a straight road.
- Handing over: the driver hands the car over only when the traffic is calm (the IDM asks no
  harder braking than :attr:`DriverModelParams.calm_decel_mps2`): it lifts off the pedals
  (:meth:`DriverModel.lift_off`), presses ENGAGE a moment later, and drives on if amdrive did
  not take the car, or at once if the traffic stops being calm before the press. Once the kit
  has been enabled the driver never drives again: what follows is amdrive's, and after a stop
  the kit's standstill hold. The driver holds the speed it started with (not the scenario's
  schedule) and does not steer: it hands over within a second or two on every bench scenario.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence

from pydantic import BaseModel, ConfigDict, Field

from drive.sim.plant import LongitudinalParams, VehicleState
from drive.sim.sensors import DriverInputs
from drive.sim.traffic import TrafficState


class DriverModelParams(BaseModel):
    """The driver's IDM and hand-over (defaults: Treiber's highway set, a shorter headway).

    Treiber and Kesting's highway parameters are a 1.5 s headway, 2 m jam gap, 1.0 m/s^2
    acceleration and 1.5 m/s^2 comfortable braking; a driver who is about to hand over to
    an automated system in moderate traffic is modelled a little brisker (1.2 s, 1.5 and
    2.0 m/s^2), and brakes at most at 6 m/s^2 (a firm emergency stop on dry asphalt).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    time_headway_s: float = Field(1.2, gt=0.0)
    min_gap_m: float = Field(2.0, ge=0.0)
    max_accel_mps2: float = Field(1.5, gt=0.0)
    comfort_decel_mps2: float = Field(2.0, gt=0.0)
    max_decel_mps2: float = Field(6.0, gt=0.0)
    accel_exponent: float = Field(4.0, gt=0.0)
    #: the driver hands over only while its own demand is no harder braking than this
    calm_decel_mps2: float = Field(1.0, ge=0.0)
    #: pedals released this long before ENGAGE is pressed, so that the press sees none held
    lift_off_s: float = Field(0.3, ge=0.0)
    #: after a press that did not take, the driver drives again this long after the press
    retake_after_s: float = Field(0.6, gt=0.0)


class DriverModel:
    """The driver of one run.

    Parameters
    ----------
    params
        The IDM and the hand-over.
    longitudinal
        The car's longitudinal model (pedal forces, resistances).
    desired_speed_mps
        The speed the driver holds on a free road (the car's speed at the start).
    lane_width_m
        Vehicles whose centre is within half of it across the car's heading are in its lane.
    ego_front_m
        From the car's reference point to its front (the footprint's front circle's edge).
    """

    def __init__(
        self,
        params: DriverModelParams,
        longitudinal: LongitudinalParams,
        *,
        desired_speed_mps: float,
        lane_width_m: float,
        ego_front_m: float,
    ) -> None:
        if not (math.isfinite(desired_speed_mps) and desired_speed_mps >= 0.0):
            raise ValueError(f"desired_speed_mps: must be >= 0, got {desired_speed_mps}")
        self.params = params
        self.lon = longitudinal
        self.desired_speed_mps = desired_speed_mps
        self.lane_width_m = lane_width_m
        self.ego_front_m = ego_front_m
        self.handed_over = False
        self._lift_from_s: float | None = None
        self.demand_mps2 = 0.0

    # -- the car ahead and the IDM -----------------------------------------------------------
    def gap_ahead(
        self, x_m: float, y_m: float, heading_rad: float, traffic: Sequence[TrafficState]
    ) -> tuple[float, float] | None:
        """``(gap, speed)`` of the nearest vehicle ahead in the car's lane (bumper to bumper,
        along the car's heading), or ``None`` on a free road."""
        c, s = math.cos(heading_rad), math.sin(heading_rad)
        best: tuple[float, float] | None = None
        for v in traffic:
            across = -s * (v.x_m - x_m) + c * (v.y_m - y_m)
            if abs(across) >= 0.5 * self.lane_width_m:
                continue
            rears = [c * (cx - x_m) + s * (cy - y_m) - r for cx, cy, r in v.circles]
            gap = min(rears) - self.ego_front_m
            if min(rears) <= 0.0:
                continue  # beside or behind the car's reference point: not ahead
            speed = v.speed_mps * math.cos(v.heading_rad - heading_rad)
            if best is None or gap < best[0]:
                best = (gap, speed)
        return best

    def idm_accel(self, speed_mps: float, ahead: tuple[float, float] | None) -> float:
        """The IDM's acceleration, clipped to the driver's braking."""
        p = self.params
        v = max(speed_mps, 0.0)
        v0 = self.desired_speed_mps
        # a car the driver holds at rest: the brake, not a creep
        free = 1.0 - (v / v0) ** p.accel_exponent if v0 > 0.0 else -1.0
        interaction = 0.0
        if ahead is not None:
            gap, v_lead = ahead
            dv = v - v_lead
            desired = p.min_gap_m + max(
                0.0,
                v * p.time_headway_s
                + v * dv / (2.0 * math.sqrt(p.max_accel_mps2 * p.comfort_decel_mps2)),
            )
            interaction = (desired / max(gap, 0.1)) ** 2
        accel = p.max_accel_mps2 * (free - interaction)
        return min(max(accel, -p.max_decel_mps2), p.max_accel_mps2)

    def pedals(self, accel_mps2: float, speed_mps: float) -> tuple[float, float]:
        """``(throttle %, brake %)`` for ``accel_mps2`` at ``speed_mps`` on a flat road."""
        lon = self.lon
        force = lon.mass_kg * accel_mps2 + lon.rolling_force_n() + lon.drag_force_n(speed_mps)
        if force >= 0.0:
            return min(100.0 * force / lon.drive_force_available_n(speed_mps), 100.0), 0.0
        return 0.0, min(-100.0 * force / lon.max_brake_force_n, 100.0)

    # -- the hand-over -----------------------------------------------------------------------
    @property
    def calm(self) -> bool:
        """Whether the driver would hand the car over now (its last demand is gentle)."""
        return not self.handed_over and self.demand_mps2 >= -self.params.calm_decel_mps2

    @property
    def hand_over_s(self) -> float:
        """How long a hand-over keeps the driver off the pedals if it does not take."""
        return self.params.lift_off_s + self.params.retake_after_s

    def lift_off(self, t_s: float) -> float:
        """Release the pedals at ``t_s`` to hand over; returns when to press ENGAGE. The driver
        takes the pedals back at once if the traffic stops being calm meanwhile (and then does
        not press)."""
        self._lift_from_s = t_s
        return t_s + self.params.lift_off_s

    def inputs(
        self,
        t_s: float,
        scripted: DriverInputs,
        state: VehicleState,
        traffic: Callable[[], Sequence[TrafficState]],
        *,
        enabled: bool,
    ) -> DriverInputs:
        """The driver's inputs at ``t_s``: the script's buttons, and the IDM's pedals while the
        driver has the car (not while lifting off to hand over, never once it was enabled);
        ``traffic`` gives the other vehicles' ground truth (asked only while driving)."""
        if enabled:
            self.handed_over = True
        if self.handed_over:
            return scripted
        ahead = self.gap_ahead(state.x_m, state.y_m, state.heading_rad, traffic())
        self.demand_mps2 = self.idm_accel(state.speed_mps, ahead)
        lift = self._lift_from_s
        if lift is not None and t_s < lift + self.hand_over_s and self.calm:
            return scripted
        self._lift_from_s = None
        throttle, brake = self.pedals(self.demand_mps2, state.speed_mps)
        return dataclasses.replace(
            scripted,
            brake_pedal_pct=max(brake, scripted.brake_pedal_pct),
            accel_pedal_pct=max(throttle, scripted.accel_pedal_pct),
        )


class EngagePress:
    """When the safety driver presses ENGAGE: when amdrive says it is ready (its "ready"
    lamp), and, for a driver who drives (:class:`DriverModel`), only in calm traffic and a
    moment after lifting off the pedals (:meth:`DriverModel.lift_off`); a press that did not
    take is repeated after ``retry_ns`` (or once the driver has the pedals back). No press is
    made while the driver took the pedals back because the traffic stopped being calm, and a
    driver who drives hands over once: after the kit was first enabled it presses no more
    (:attr:`DriverModel.calm`); without one, a press follows whenever amdrive is ready again.

    ``world_ns(t_s)`` turns the world's time in seconds into the clock of :meth:`due`.
    """

    def __init__(
        self,
        driver: DriverModel | None,
        *,
        retry_ns: int,
        world_ns: Callable[[float], int],
    ) -> None:
        self._driver = driver
        self._retry_ns = retry_ns
        self._world_ns = world_ns
        self._next_ns: int | None = None
        self._press_at_ns: int | None = None

    def due(self, now_ns: int, t_s: float, ready: Callable[[], bool]) -> bool:
        """Whether ENGAGE is pressed at ``now_ns`` (world time ``t_s``); ``ready()`` is asked
        only when a press could start."""
        driver = self._driver
        if (
            self._press_at_ns is None
            and (self._next_ns is None or now_ns >= self._next_ns)
            and ready()
            and (driver is None or driver.calm)
        ):
            self._next_ns = now_ns + self._retry_ns
            self._press_at_ns = now_ns
            if driver is not None:
                self._press_at_ns = self._world_ns(driver.lift_off(t_s))
                # not again before the driver has the pedals back from this one
                hand_over_ns = round(driver.hand_over_s * 1e9)
                self._next_ns = now_ns + max(self._retry_ns, hand_over_ns)
        if self._press_at_ns is not None and driver is not None and not driver.calm:
            self._press_at_ns = None  # the driver took the pedals back: no press
        if self._press_at_ns is not None and now_ns >= self._press_at_ns:
            self._press_at_ns = None
            return True
        return False
