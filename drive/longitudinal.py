"""Longitudinal control: commanded velocity -> throttle and brake pedal.

A speed controller: the acceleration demand is a feed-forward acceleration plus PI feedback on
the speed error; the demand is turned into a pedal position through the calibration maps
(throttle and brake pedal over speed and acceleration, tables in ``[control]``), which is the
feed-forward inverse model of the car. Between throttle and brake a dead band around the
car's coasting acceleration keeps the pedals from chattering. Anti-windup: the integrator is
clamped, integrates only while the speed error is within ``control.integral_band_mps`` (during a
speed change the error is the actuator's lag by design), and stops integrating while the pedal it
drives is saturated in the direction of the error (conditional integration).

The closed-loop response of this controller plus the car, from speed setpoint to speed, is the
first-order actuator the planner models and the identification tool measures (tau).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from drive.config import CalibrationMap, ControlConfig


class PedalMap:
    """A calibration map: pedal % at (speed, acceleration), bilinear, clipped to the grid.

    Evaluated once or twice every command tick: plain-Python bilinear interpolation on the
    validated, strictly increasing grid, ~4 µs a call (scipy's ``RegularGridInterpolator``
    gave the same values in ~30 µs).
    """

    def __init__(self, table: CalibrationMap) -> None:
        self._speeds = tuple(float(v) for v in table.speeds_mps)
        self._accels = tuple(float(a) for a in table.accels_mps2)
        self._pedal = tuple(tuple(float(p) for p in row) for row in table.pedal_pct)
        self.max_accel_mps2 = self._accels[-1]

    @staticmethod
    def _cell(grid: tuple[float, ...], x: float) -> tuple[int, float]:
        """Index ``i`` of the cell ``[grid[i], grid[i+1]]`` holding ``x`` and the weight of
        ``grid[i+1]`` (``x`` clipped to the grid; the config validates >= 2 increasing points)."""
        x = min(max(x, grid[0]), grid[-1])
        i = min(bisect.bisect_right(grid, x) - 1, len(grid) - 2)
        return i, (x - grid[i]) / (grid[i + 1] - grid[i])

    def __call__(self, speed_mps: float, accel_mps2: float) -> float:
        """Pedal % for a speed and an acceleration (both clipped to the table's range)."""
        i, wv = self._cell(self._speeds, float(speed_mps))
        j, wa = self._cell(self._accels, float(accel_mps2))
        row, above = self._pedal[i], self._pedal[i + 1]
        low = row[j] + wa * (row[j + 1] - row[j])
        high = above[j] + wa * (above[j + 1] - above[j])
        return low + wv * (high - low)


@dataclass(frozen=True, slots=True)
class LongitudinalOutput:
    """One step of the speed controller."""

    throttle_pct: float
    brake_pct: float
    accel_demand_mps2: float
    integral_mps2: float  # the integrator's contribution ki * integral
    saturated: bool


class SpeedController:
    """PI speed controller with calibration-map feed-forward, dead band and anti-windup.

    Parameters
    ----------
    control
        The ``control`` config section (maps, gains, dead band, standstill hold).
    max_throttle_pct, max_brake_pct
        Pedal limits (the safety gate's); the integrator does not wind up against them.
    """

    def __init__(
        self, control: ControlConfig, *, max_throttle_pct: float, max_brake_pct: float
    ) -> None:
        self._cfg = control
        self._throttle_map = PedalMap(control.throttle_map)
        self._brake_map = PedalMap(control.brake_map)
        self._max_throttle = max_throttle_pct
        self._max_brake = max_brake_pct
        self._integral_m_s = 0.0  # integral of the speed error

    def reset(self) -> None:
        """Forget the integrator (on disengage or while the driver has the accelerator)."""
        self._integral_m_s = 0.0

    def brake_pct_for_decel(self, speed_mps: float, decel_mps2: float) -> float:
        """Brake pedal % for a deceleration (positive) at a speed, coasting included."""
        extra = decel_mps2 + self._cfg.coast_accel_mps2  # the car coasts at coast_accel < 0
        return min(self._brake_map(speed_mps, max(extra, 0.0)), self._max_brake)

    def update(
        self,
        speed_cmd_mps: float,
        speed_mps: float,
        dt_s: float,
        accel_ff_mps2: float = 0.0,
    ) -> LongitudinalOutput:
        """One control step.

        Parameters
        ----------
        speed_cmd_mps
            The commanded velocity (the plan's ``v_cmd_mps`` sampled now).
        speed_mps
            The estimated speed.
        dt_s
            Time since the previous step.
        accel_ff_mps2
            Feed-forward acceleration (0 when the setpoint is the planner's ``v_cmd``).

        Non-finite inputs give zero throttle and the brake of the standstill hold, and leave
        the integrator untouched; the safety gate faults on the same values.
        """
        cfg = self._cfg
        if not (math.isfinite(speed_cmd_mps) and math.isfinite(speed_mps)):
            return LongitudinalOutput(0.0, cfg.standstill_brake_pct, 0.0, 0.0, False)
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            dt_s = 0.0
        if not math.isfinite(accel_ff_mps2):
            accel_ff_mps2 = 0.0

        if speed_cmd_mps <= cfg.standstill_cmd_mps and speed_mps <= cfg.standstill_speed_mps:
            # hold the car at standstill: neither creep on the throttle nor integrate
            self.reset()
            brake = min(cfg.standstill_brake_pct, self._max_brake)
            return LongitudinalOutput(0.0, brake, cfg.coast_accel_mps2, 0.0, False)

        error = speed_cmd_mps - speed_mps
        integral_limit = cfg.integral_limit_mps2 / cfg.ki_per_s2 if cfg.ki_per_s2 > 0 else 0.0
        integrating = abs(error) <= cfg.integral_band_mps
        step = error * dt_s if integrating else 0.0
        candidate = min(max(self._integral_m_s + step, -integral_limit), integral_limit)
        throttle, brake, demand, saturated = self._pedals(
            speed_mps, accel_ff_mps2 + cfg.kp_per_s * error + cfg.ki_per_s2 * candidate
        )
        winding_up = (saturated > 0 and error > 0.0) or (saturated < 0 and error < 0.0)
        if winding_up:
            # conditional integration: keep the old integral, recompute with it
            throttle, brake, demand, saturated = self._pedals(
                speed_mps,
                accel_ff_mps2 + cfg.kp_per_s * error + cfg.ki_per_s2 * self._integral_m_s,
            )
        else:
            self._integral_m_s = candidate
        return LongitudinalOutput(
            throttle_pct=throttle,
            brake_pct=brake,
            accel_demand_mps2=demand,
            integral_mps2=cfg.ki_per_s2 * self._integral_m_s,
            saturated=saturated != 0,
        )

    def _pedals(self, speed_mps: float, demand_mps2: float) -> tuple[float, float, float, int]:
        """Pedals for a demand; the last item is +1/-1 when throttle/brake saturate, else 0."""
        cfg = self._cfg
        half_band = cfg.dead_band_mps2 / 2.0
        if demand_mps2 > cfg.coast_accel_mps2 + half_band:
            throttle = self._throttle_map(speed_mps, demand_mps2)
            saturated = (
                throttle >= self._max_throttle or demand_mps2 >= self._throttle_map.max_accel_mps2
            )
            return min(throttle, self._max_throttle), 0.0, demand_mps2, 1 if saturated else 0
        if demand_mps2 < cfg.coast_accel_mps2 - half_band:
            decel = cfg.coast_accel_mps2 - demand_mps2
            brake = self._brake_map(speed_mps, decel)
            saturated = brake >= self._max_brake or decel >= self._brake_map.max_accel_mps2
            return 0.0, min(brake, self._max_brake), demand_mps2, -1 if saturated else 0
        return 0.0, 0.0, demand_mps2, 0
