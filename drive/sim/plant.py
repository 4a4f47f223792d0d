"""The simulated vehicle's physics: longitudinal force balance and a dynamic bicycle model.

It is deliberately *not* the planner's first-order velocity model (as in the paper, where the
simulator's actuators were second-order): the MPC's actuator model must be earned against it.

Longitudinal
    Throttle pedal % and brake pedal % each pass a dead time (a delay line) and a first-order
    lag of their own. The lagged throttle fraction scales the drive force available at the
    current speed (``min(max_drive_force_n, max_drive_power_w / v)``); the lagged brake
    fraction scales ``max_brake_force_n``. Aerodynamic drag ``0.5·rho·c_d·A·v²`` and rolling
    resistance ``c_rr·m·g`` oppose motion. Brakes and resistances never reverse the car: at
    standstill they hold it, and there is no reverse gear. A PI speed loop closed around this
    (a lag plus dead time before an integrator) responds like a second-order system, with
    overshoot.

Lateral
    A dynamic bicycle model with linear tyres (front and rear axle cornering stiffness, yaw
    inertia) that blends linearly to the kinematic bicycle between ``kinematic_below_mps`` and
    ``dynamic_above_mps``, where the tyre model's time constants ``m·v/C`` vanish. The lateral
    states are integrated by backward Euler (A-stable at every speed); the rest by
    semi-implicit Euler on a fixed sub-step (1 ms by default). The steering actuator turns the
    steering wheel towards the command through a first-order lag and a rate limit (the
    smaller of the actuator's and the commanded limit); the road-wheel angle is the steering
    wheel angle over the steering ratio.

The pose is that of the centre of gravity, which is also taken as the footprint's centre.
Longitudinal/lateral coupling through the tyre forces (cornering drag) is neglected.

Randomness: an optional Ornstein-Uhlenbeck disturbance force (gusts, road roughness) drawn
from ``seed``; with its standard deviation at 0 (the default) the plant is exactly
deterministic, and for any seed the run is reproducible.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from drive.sim.errors import SimConfigError, SimError

GRAVITY_MPS2 = 9.80665


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class LongitudinalParams(_Frozen):
    """Mass, resistances and pedal actuators of a mid-size petrol sedan."""

    mass_kg: float = Field(1650.0, gt=0.0)
    drag_coefficient: float = Field(0.30, ge=0.0)
    frontal_area_m2: float = Field(2.3, ge=0.0)
    air_density_kgpm3: float = Field(1.2, ge=0.0)
    rolling_resistance_coeff: float = Field(0.012, ge=0.0)
    max_drive_force_n: float = Field(5500.0, gt=0.0)
    max_drive_power_w: float = Field(110_000.0, gt=0.0)
    max_brake_force_n: float = Field(14_500.0, gt=0.0)
    throttle_tau_s: float = Field(0.30, gt=0.0)
    throttle_dead_time_s: float = Field(0.10, ge=0.0)
    brake_tau_s: float = Field(0.15, gt=0.0)
    brake_dead_time_s: float = Field(0.06, ge=0.0)

    def drag_force_n(self, speed_mps: float) -> float:
        """Aerodynamic drag at a forward speed."""
        return (
            (0.5 * self.air_density_kgpm3 * self.drag_coefficient * self.frontal_area_m2)
            * speed_mps
            * speed_mps
        )

    def rolling_force_n(self) -> float:
        """Rolling resistance while moving."""
        return self.rolling_resistance_coeff * self.mass_kg * GRAVITY_MPS2

    def drive_force_available_n(self, speed_mps: float) -> float:
        """Drive force at full throttle: force limited at low speed, power limited above."""
        return min(self.max_drive_force_n, self.max_drive_power_w / max(speed_mps, 0.1))


class LateralParams(_Frozen):
    """Bicycle-model geometry and linear tyres (understeering, as road cars are)."""

    wheelbase_m: float = Field(2.8, gt=0.0)
    cg_to_front_axle_m: float = Field(1.25, gt=0.0)
    track_width_m: float = Field(1.6, gt=0.0)
    yaw_inertia_kgm2: float = Field(2700.0, gt=0.0)
    cornering_stiffness_front_npr: float = Field(90_000.0, gt=0.0)
    cornering_stiffness_rear_npr: float = Field(110_000.0, gt=0.0)
    kinematic_below_mps: float = Field(3.0, gt=0.0)
    dynamic_above_mps: float = Field(5.0, gt=0.0)

    @property
    def cg_to_rear_axle_m(self) -> float:
        """Distance from the centre of gravity to the rear axle."""
        return self.wheelbase_m - self.cg_to_front_axle_m

    @model_validator(mode="after")
    def _check(self) -> LateralParams:
        if not self.cg_to_front_axle_m < self.wheelbase_m:
            raise ValueError("cg_to_front_axle_m must be < wheelbase_m")
        if not self.kinematic_below_mps < self.dynamic_above_mps:
            raise ValueError("kinematic_below_mps must be < dynamic_above_mps")
        return self


class SteeringParams(_Frozen):
    """Steering column and the DBW kit's steering actuator."""

    steering_ratio: float = Field(15.5, gt=0.0)
    max_steer_wheel_angle_rad: float = Field(math.radians(500.0), gt=0.0)
    max_steer_wheel_rate_radps: float = Field(math.radians(500.0), gt=0.0)
    steer_tau_s: float = Field(0.08, gt=0.0)


class DisturbanceParams(_Frozen):
    """Ornstein-Uhlenbeck disturbance forces (0 = none, the default)."""

    longitudinal_force_std_n: float = Field(0.0, ge=0.0)
    lateral_force_std_n: float = Field(0.0, ge=0.0)
    correlation_time_s: float = Field(2.0, gt=0.0)


class PlantParams(_Frozen):
    """Every parameter of the simulated vehicle; defaults are a mid-size car."""

    longitudinal: LongitudinalParams = LongitudinalParams()
    lateral: LateralParams = LateralParams()
    steering: SteeringParams = SteeringParams()
    disturbance: DisturbanceParams = DisturbanceParams()
    substep_s: float = Field(0.001, gt=0.0, le=0.01)

    @property
    def understeer_gradient_radpmps2(self) -> float:
        """``K = m/L·(b/C_f - a/C_r)`` in rad of road-wheel angle per m/s² of lateral accel."""
        lat = self.lateral
        return (
            self.longitudinal.mass_kg
            / lat.wheelbase_m
            * (
                lat.cg_to_rear_axle_m / lat.cornering_stiffness_front_npr
                - lat.cg_to_front_axle_m / lat.cornering_stiffness_rear_npr
            )
        )


@dataclass(frozen=True)
class PlantCommand:
    """What the DBW kit applies to the car's actuators."""

    throttle_pct: float = 0.0
    brake_pct: float = 0.0
    steer_wheel_angle_cmd_rad: float = 0.0
    steer_wheel_rate_limit_radps: float | None = None  # None: the actuator's own limit


@dataclass(frozen=True)
class VehicleState:
    """The true state of the simulated car after a step (accelerations are step averages)."""

    t_s: float
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float  # body longitudinal speed, never negative
    lateral_speed_mps: float
    yaw_rate_radps: float
    accel_lon_mps2: float
    accel_lat_mps2: float
    steer_wheel_angle_rad: float
    steer_wheel_rate_radps: float
    road_wheel_angle_rad: float
    drive_force_n: float
    brake_force_n: float
    wheel_speeds_mps: tuple[float, float, float, float]  # FL, FR, RL, RR


class VehiclePlant:
    """The simulated car, stepped by :meth:`step` with a command held over the step.

    Parameters
    ----------
    params
        Vehicle parameters.
    x_m, y_m, heading_rad, speed_mps
        Initial pose of the centre of gravity and forward speed.
    initial_throttle_pct
        Throttle the delay line and lag start from (``steady_state_throttle_pct(speed)``
        starts the car trimmed at its initial speed).
    steer_wheel_angle_rad
        Initial steering wheel angle.
    seed
        Seed of the disturbance forces.
    """

    def __init__(
        self,
        params: PlantParams | None = None,
        *,
        x_m: float = 0.0,
        y_m: float = 0.0,
        heading_rad: float = 0.0,
        speed_mps: float = 0.0,
        initial_throttle_pct: float = 0.0,
        steer_wheel_angle_rad: float = 0.0,
        seed: int = 0,
    ) -> None:
        self.params = params or PlantParams()
        if speed_mps < 0.0 or not math.isfinite(speed_mps):
            raise SimConfigError("initial speed_mps must be finite and >= 0 (no reversing)")
        p = self.params
        lon = p.longitudinal
        self._t_s = 0.0
        self._step_count = 0
        self._x, self._y, self._psi = x_m, y_m, heading_rad
        self._vx, self._vy, self._r = speed_mps, 0.0, 0.0
        thr0 = min(max(initial_throttle_pct, 0.0), 100.0) / 100.0
        self._thr_line: deque[float] = deque([thr0] * round(lon.throttle_dead_time_s / p.substep_s))
        self._brk_line: deque[float] = deque([0.0] * round(lon.brake_dead_time_s / p.substep_s))
        self._thr = thr0
        self._brk = 0.0
        self._sw = steer_wheel_angle_rad
        self._sw_rate = 0.0
        self._dist_lon_n = 0.0
        self._dist_lat_n = 0.0
        self._rng = np.random.default_rng(seed)
        if self._lateral_weight(speed_mps) == 0.0:
            self._vy, self._r = self._kinematic_lateral(speed_mps, self._road_wheel())
        self._state = self._make_state(0.0, 0.0, 0.0, 0.0)

    @property
    def state(self) -> VehicleState:
        """The state after the last step (or the initial state)."""
        return self._state

    def steady_state_throttle_pct(self, speed_mps: float) -> float:
        """Throttle that holds ``speed_mps`` on a flat road (straight ahead)."""
        lon = self.params.longitudinal
        need = lon.drag_force_n(speed_mps) + lon.rolling_force_n()
        return 100.0 * min(need / lon.drive_force_available_n(speed_mps), 1.0)

    def _road_wheel(self) -> float:
        return self._sw / self.params.steering.steering_ratio

    def _lateral_weight(self, vx: float) -> float:
        lat = self.params.lateral
        w = (vx - lat.kinematic_below_mps) / (lat.dynamic_above_mps - lat.kinematic_below_mps)
        return min(max(w, 0.0), 1.0)

    def _kinematic_lateral(self, vx: float, delta: float) -> tuple[float, float]:
        lat = self.params.lateral
        r = vx * math.tan(delta) / lat.wheelbase_m
        return lat.cg_to_rear_axle_m * r, r

    def step(self, command: PlantCommand, dt_s: float) -> VehicleState:
        """Advance by ``dt_s`` (a whole number of sub-steps) holding ``command``."""
        p = self.params
        h = p.substep_s
        n_float = dt_s / h
        n = round(n_float)
        if n < 1 or abs(n_float - n) > 1e-6:
            raise SimConfigError(f"dt_s={dt_s} must be a positive multiple of substep_s={h}")
        values = (
            command.throttle_pct,
            command.brake_pct,
            command.steer_wheel_angle_cmd_rad,
            0.0
            if command.steer_wheel_rate_limit_radps is None
            else command.steer_wheel_rate_limit_radps,
        )
        if not all(math.isfinite(v) for v in values):
            raise SimError(f"non-finite actuator command {command}")
        lon, lat, st, dist = p.longitudinal, p.lateral, p.steering, p.disturbance
        thr_cmd = min(max(command.throttle_pct, 0.0), 100.0) / 100.0
        brk_cmd = min(max(command.brake_pct, 0.0), 100.0) / 100.0
        sw_cmd = min(
            max(command.steer_wheel_angle_cmd_rad, -st.max_steer_wheel_angle_rad),
            st.max_steer_wheel_angle_rad,
        )
        rate_lim = st.max_steer_wheel_rate_radps
        if command.steer_wheel_rate_limit_radps is not None:
            rate_lim = min(rate_lim, max(command.steer_wheel_rate_limit_radps, 0.0))
        k_thr = 1.0 - math.exp(-h / lon.throttle_tau_s)
        k_brk = 1.0 - math.exp(-h / lon.brake_tau_s)
        k_sw = 1.0 - math.exp(-h / st.steer_tau_s)
        ou_decay = math.exp(-h / dist.correlation_time_s)
        ou_gain = math.sqrt(1.0 - ou_decay * ou_decay)
        noisy = dist.longitudinal_force_std_n > 0.0 or dist.lateral_force_std_n > 0.0
        m, iz = lon.mass_kg, lat.yaw_inertia_kgm2
        a, b = lat.cg_to_front_axle_m, lat.cg_to_rear_axle_m
        cf, cr = lat.cornering_stiffness_front_npr, lat.cornering_stiffness_rear_npr
        f_roll = lon.rolling_force_n()
        sum_ax = sum_ay = 0.0
        f_drive = f_brake = 0.0
        for _ in range(n):
            # Actuators: dead time (delay line of sub-steps), then first-order lag.
            thr_in = thr_cmd
            if self._thr_line:
                self._thr_line.append(thr_cmd)
                thr_in = self._thr_line.popleft()
            brk_in = brk_cmd
            if self._brk_line:
                self._brk_line.append(brk_cmd)
                brk_in = self._brk_line.popleft()
            self._thr += k_thr * (thr_in - self._thr)
            self._brk += k_brk * (brk_in - self._brk)
            step_sw = min(max(k_sw * (sw_cmd - self._sw), -rate_lim * h), rate_lim * h)
            self._sw += step_sw
            self._sw_rate = step_sw / h
            delta = self._road_wheel()
            if noisy:
                z = self._rng.standard_normal(2)
                self._dist_lon_n = ou_decay * self._dist_lon_n + (
                    ou_gain * dist.longitudinal_force_std_n * float(z[0])
                )
                self._dist_lat_n = ou_decay * self._dist_lat_n + (
                    ou_gain * dist.lateral_force_std_n * float(z[1])
                )

            # Longitudinal: force balance; dissipative forces stop the car, never reverse it.
            vx0, vy0, r0 = self._vx, self._vy, self._r
            f_drive = self._thr * lon.drive_force_available_n(vx0)
            f_brake = self._brk * lon.max_brake_force_n
            motive = f_drive + self._dist_lon_n
            if vx0 > 0.0:
                acc = (motive - lon.drag_force_n(vx0) - f_roll - f_brake) / m
                vx1 = max(vx0 + acc * h, 0.0)
            else:
                vx1 = max(motive - f_roll - f_brake, 0.0) / m * h

            # Lateral: dynamic bicycle (backward Euler) blended to the kinematic bicycle.
            w = self._lateral_weight(vx1)
            vy_k, r_k = self._kinematic_lateral(vx1, delta)
            if w > 0.0:
                v = max(vx1, lat.kinematic_below_mps)
                cfc = cf * math.cos(delta)
                a11 = -(cfc + cr) / (m * v)
                a12 = -(a * cfc - b * cr) / (m * v) - v
                a21 = -(a * cfc - b * cr) / (iz * v)
                a22 = -(a * a * cfc + b * b * cr) / (iz * v)
                rhs1 = vy0 + h * (cfc * delta + self._dist_lat_n) / m
                rhs2 = r0 + h * (a * cfc * delta) / iz
                m11, m12, m21, m22 = 1.0 - h * a11, -h * a12, -h * a21, 1.0 - h * a22
                det = m11 * m22 - m12 * m21
                vy_d = (m22 * rhs1 - m12 * rhs2) / det
                r_d = (m11 * rhs2 - m21 * rhs1) / det
                vy1 = w * vy_d + (1.0 - w) * vy_k
                r1 = w * r_d + (1.0 - w) * r_k
            else:
                vy1, r1 = vy_k, r_k

            # Pose: semi-implicit Euler with the mid-step heading.
            psi_mid = self._psi + 0.5 * h * r1
            c, s = math.cos(psi_mid), math.sin(psi_mid)
            self._x += h * (vx1 * c - vy1 * s)
            self._y += h * (vx1 * s + vy1 * c)
            self._psi += h * r1
            sum_ax += (vx1 - vx0) / h - vy1 * r1
            sum_ay += (vy1 - vy0) / h + vx1 * r1
            self._vx, self._vy, self._r = vx1, vy1, r1
        self._step_count += n
        self._t_s = self._step_count * h
        self._state = self._make_state(sum_ax / n, sum_ay / n, f_drive, f_brake)
        return self._state

    def _make_state(
        self, accel_lon: float, accel_lat: float, f_drive: float, f_brake: float
    ) -> VehicleState:
        lat = self.params.lateral
        delta = self._road_wheel()
        half_track = 0.5 * lat.track_width_m
        vx, vy, r = self._vx, self._vy, self._r
        rear_l = vx - r * half_track
        rear_r = vx + r * half_track
        lat_front = vy + lat.cg_to_front_axle_m * r
        cd, sd = math.cos(delta), math.sin(delta)
        front_l = rear_l * cd + lat_front * sd
        front_r = rear_r * cd + lat_front * sd
        return VehicleState(
            t_s=self._t_s,
            x_m=self._x,
            y_m=self._y,
            heading_rad=self._psi,
            speed_mps=vx,
            lateral_speed_mps=vy,
            yaw_rate_radps=r,
            accel_lon_mps2=accel_lon,
            accel_lat_mps2=accel_lat,
            steer_wheel_angle_rad=self._sw,
            steer_wheel_rate_radps=self._sw_rate,
            road_wheel_angle_rad=delta,
            drive_force_n=f_drive,
            brake_force_n=f_brake,
            wheel_speeds_mps=(
                max(front_l, 0.0),
                max(front_r, 0.0),
                max(rear_l, 0.0),
                max(rear_r, 0.0),
            ),
        )
