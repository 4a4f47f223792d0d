"""The safety gate between the controllers and the command frames.

One small module, independent of the planner, modelled on panda's safety layer and Autoware's
``vehicle_cmd_gate``. It is pure: :meth:`SafetyGate.update` takes the inputs of one command tick
and the time (an injected monotonic clock, ns) and returns the commands to send and the events
to publish. It does no I/O apart from logging each event.

States (the ``SYSTEM_STATE`` value table of ``AMD_HEARTBEAT``):

``DISENGAGED``
    Nothing is commanded: neutral values, every enable off.
``ENGAGED``
    The controllers' request is sent through the limits.
``FALLBACK``
    The plan is late or the planner failed: the controllers keep following the previous plan
    shifted in time (the daemon samples it at the current time) for at most
    ``safety.fallback_horizon_s``, then a controlled stop.
``STOPPING``
    Controlled stop: throttle zero, brake ramped to the pedal for ``safety.stop_decel_mps2``,
    steering held, then disengage once at standstill (or after a deadline without speed).
    Also the state of autonomous emergency braking (below), at full brake authority.
``FAULT``
    Disengaged with a latched fault; engaging is refused until every fault has cleared (its
    cause absent for ``safety.fault_clear_s``).

Transitions:

- DISENGAGED → ENGAGED only on a rising edge of the engage request while every required input
  is fresh, the plan is fresh, no pedal or steering override is active, no fault is latched
  and, when AEB is on and the car is at or above ``aeb.min_speed_mps``, the emergency-braking
  check sees no imminent collision on the plan's path: engaging never hands the car straight
  to the AEB.
  A held button never re-engages: re-engaging needs a new press.
- Brake pedal, steering torque above threshold, a DBW override of brake or steering, or the
  cancel button → disengaged at once (the driver has the car). The accelerator pedal (or the
  DBW throttle override) only blocks the longitudinal commands while pressed; if the DBW kit
  itself disengages on it (reports the throttle override and not enabled), the gate
  disengages too.
- A required input older than its timeout, a non-finite input or request, a DBW fault or command
  timeout, or the DBW kit not enabled after engaging (and not reporting a driver override) →
  fault latched → STOPPING.
- A frame with one of amdrive's own transmit IDs sent by another node (``foreign_sender``: a
  stock ECU still connected, a relay that did not switch, a replayed log; panda's relay
  malfunction) → fault ``command_id_seen`` → STOPPING, or FAULT while disengaged. It never
  clears while the process runs: the bus is not trusted again before a restart.
- Obstacles received once and then older than ``safety.perception_timeout_s`` → fault
  ``input_stale:obstacles`` → STOPPING (the plan was made from what can no longer be seen: it
  is not followed for the whole fallback horizon; a lead braking during the outage was hit).
- Plan older than ``safety.plan_timeout_s`` or a failed solve → FALLBACK; fresh plan → ENGAGED;
  fallback longer than the horizon → fault ``planner_timeout`` → STOPPING.
- Autonomous emergency braking (``safety.aeb``, the check of :mod:`drive.aeb` in
  ``GateInputs.aeb``): while active (ENGAGED, FALLBACK or a controlled stop) and faster than
  ``aeb.min_speed_mps``, an imminent collision → STOPPING with the brake at
  ``safety.max_brake_pct`` (full authority, pressed at ``safety.brake_rate_pct_per_s``, not the
  controlled stop's gentle ramp; the check assumes ``aeb.decel_mps2``, which the brake map must
  reach below that pedal), throttle zero, the lateral controller still steering. It is
  held until standstill (then disengaged, reason ``aeb_stop_complete``: the driver takes over),
  or until the check has been clear for ``aeb.release_clear_s`` (while braking the daemon
  checks whether the plan's path and the arc are clear at constant speed, not under braking;
  then back to ENGAGED on a fresh plan, FALLBACK without one, the controlled stop if a fault is
  latched). Each activation counts in ``counters.aeb_activations`` and as an intervention of
  the bench.

Limits on every active command: throttle and brake ranges, never both pedals, throttle rise and
brake rates (the actuator-side jerk limit), acceleration setpoint range and jerk, steering-wheel
angle, lateral acceleration (``v^2 tan(delta)/L``) and the speed-dependent steering rate. Rate
limits use the elapsed time clamped to two nominal periods, so a stalled loop never buys a
large step. The angle and lateral-acceleration limits are hard: where the lateral limit shrinks
faster than the rate limit allows (speed rising), the angle sits on the limit.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drive.aeb import AebVerdict
from drive.config import SafetyConfig, VehicleConfig
from drive.safety_types import (
    ActuatorRequest,
    GateCommands,
    GateCounters,
    GateInputs,
    SafetyEvent,
    SystemState,
)

__all__ = [
    "ActuatorRequest",
    "GateCommands",
    "GateCounters",
    "GateInputs",
    "SafetyEvent",
    "SafetyGate",
    "SystemState",
]

log = logging.getLogger(__name__)

# speed below which the lateral-acceleration limit is evaluated at this speed
_LAT_LIMIT_MIN_SPEED_MPS = 1.0


#: the ``GateInputs.input_stamps_ns`` key of the newest obstacle list (``perception_timeout_s``)
PERCEPTION_INPUT = "obstacles"
_ACTIVE = frozenset({SystemState.ENGAGED, SystemState.FALLBACK, SystemState.STOPPING})


@dataclass(frozen=True)
class _DriverHold:
    """The driver's own inputs that refuse an engagement (none by default: let go)."""

    brake: bool = False
    steer: bool = False
    accel: bool = False
    cancel: bool = False


@dataclass(slots=True)
class _Last:
    throttle_pct: float = 0.0
    brake_pct: float = 0.0
    steer_rad: float = 0.0
    accel_mps2: float = 0.0
    longitudinal_on: bool = False


@dataclass(slots=True)
class _Fault:
    since_ns: int
    last_seen_ns: int
    detail: str = ""


def _finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def _request_finite(req: ActuatorRequest) -> bool:
    return _finite(
        req.throttle_pct,
        req.brake_pct,
        req.steer_wheel_angle_rad,
        req.speed_setpoint_mps,
        req.accel_setpoint_mps2,
        req.yaw_rate_setpoint_radps,
    )


class SafetyGate:
    """The engage state machine, the watchdogs and the command limits.

    Parameters
    ----------
    safety, vehicle
        The ``safety`` and ``vehicle`` config sections.
    command_period_s
        Nominal command period; rate limits use the elapsed time clamped to twice this.
    brake_pct_for_decel
        ``(speed_mps, decel_mps2) -> brake_pct``: the brake calibration map, used for the
        controlled stop (the longitudinal controller's feed-forward).
    """

    def __init__(
        self,
        safety: SafetyConfig,
        vehicle: VehicleConfig,
        *,
        command_period_s: float,
        brake_pct_for_decel: Callable[[float, float], float],
    ) -> None:
        if not command_period_s > 0.0:
            raise ValueError("command_period_s must be > 0")
        self._cfg = safety
        self._veh = vehicle
        self._period_s = command_period_s
        self._brake_for_decel = brake_pct_for_decel
        self._rate_speeds = np.asarray(safety.steer_rate_speeds_mps, dtype=float)
        self._rate_limits = np.asarray(safety.steer_rate_limits_radps, dtype=float)
        self._state = SystemState.DISENGAGED
        self._faults: dict[str, _Fault] = {}
        self._last = _Last()
        self._last_now_ns: int | None = None
        self._prev_engage_button = True  # a button held at start-up is not a press
        self._engaged_since_ns = 0
        # the DBW kit's override flags (brake, steer, throttle) as they stood before this
        # engagement: a PACMod-like kit keeps them latched until it is enabled again, so until
        # then they tell what happened last time, not what the driver does now
        self._stale_kit_flags = (False, False, False)
        self._kit_flags = (False, False, False)
        self._fallback_since_ns = 0
        self._stop_deadline_ns = 0
        self._standstill_since_ns: int | None = None
        self._last_finite_speed_mps = 0.0
        self._stop_brake_target_pct = 0.0
        self._aeb_active = False
        self._aeb_clear_since_ns: int | None = None
        self.last_aeb: AebVerdict | None = None
        self.counters = GateCounters()
        self._not_ready = self._not_ready_released = "no update yet"

    # ------------------------------------------------------------------ queries
    @property
    def state(self) -> SystemState:
        """The current state."""
        return self._state

    @property
    def aeb_active(self) -> bool:
        """Whether autonomous emergency braking is braking now."""
        return self._aeb_active

    @property
    def faults(self) -> frozenset[str]:
        """The names of the latched faults."""
        return frozenset(self._faults)

    @property
    def ready(self) -> bool:
        """Whether an ENGAGE press at the last tick would have engaged (the "ready" lamp a
        safety driver waits for)."""
        return not self._not_ready

    @property
    def ready_once_released(self) -> bool:
        """Whether a press would engage once the driver lets go of the pedals and the wheel
        (all else ready): what a safety driver who is driving waits for before handing over."""
        return not self._not_ready_released

    @property
    def not_ready(self) -> str:
        """Why an ENGAGE press at the last tick would not have engaged (the refusal it would
        have got, or the active state it is in); ``""`` when :attr:`ready`."""
        return self._not_ready

    def steer_rate_limit_radps(self, speed_mps: float) -> float:
        """The steering-wheel rate limit at a speed (interpolated over the config table)."""
        v = speed_mps if math.isfinite(speed_mps) else self._last_finite_speed_mps
        return float(np.interp(abs(v), self._rate_speeds, self._rate_limits))

    def steer_angle_limit_rad(self, speed_mps: float) -> float:
        """The steering-wheel angle limit at a speed: angle range and lateral acceleration."""
        v = max(abs(speed_mps), _LAT_LIMIT_MIN_SPEED_MPS)
        road_wheel = math.atan(self._cfg.max_lat_accel_mps2 * self._veh.wheelbase_m / (v * v))
        return min(self._cfg.max_steer_wheel_angle_rad, road_wheel * self._veh.steering_ratio)

    # ------------------------------------------------------------------ update
    def update(self, inputs: GateInputs, now_ns: int) -> tuple[GateCommands, list[SafetyEvent]]:
        """Run one command tick.

        Returns
        -------
        commands
            The commands to send now (neutral with every enable off unless active).
        events
            Transitions, faults and refusals of this tick, in order (each already logged).
        """
        events: list[SafetyEvent] = []
        dt_s = self._elapsed_s(now_ns)
        self.counters.ticks += 1
        speed = inputs.speed_mps
        if math.isfinite(speed):
            self._last_finite_speed_mps = speed
        speed_for_limits = self._last_finite_speed_mps

        press = inputs.engage_button and not self._prev_engage_button
        self._prev_engage_button = inputs.engage_button

        plan_fresh = (
            inputs.planner_ok
            and inputs.plan_stamp_ns is not None
            and 0 <= now_ns - inputs.plan_stamp_ns <= self._cfg.plan_timeout_s * 1e9
        )

        self._kit_flags = self._fresh_kit_flags(inputs)
        kit_brake, kit_steer, kit_throttle = self._kit_flags

        # faults: conditions of this tick, latched
        conditions = self._fault_conditions(inputs, now_ns, plan_fresh)
        for name, detail in conditions.items():
            self._latch(name, detail, now_ns, events)

        steer_override = (
            kit_steer
            or not math.isfinite(inputs.steer_torque_nm)
            or abs(inputs.steer_torque_nm) > self._cfg.steer_torque_override_nm
        )
        brake_override = (
            inputs.brake_pressed
            or kit_brake
            or not math.isfinite(inputs.brake_pedal_pct)
            or inputs.brake_pedal_pct > self._cfg.brake_pedal_override_pct
        )
        accel_pressed = (
            not math.isfinite(inputs.accel_pedal_pct)
            or inputs.accel_pedal_pct > self._cfg.accel_pedal_override_pct
        )
        # any throttle flag of the kit, stale or not, keeps the throttle off (only longitudinal)
        accel_override = inputs.override_throttle or accel_pressed

        # a kit that disengages on the accelerator (PACMod does) has handed the car to the
        # driver: that is the driver's override, not a kit fault to stop for
        kit_throttle_override = kit_throttle and not inputs.dbw_enabled

        aeb = inputs.aeb if self._cfg.aeb.enabled else None
        self.last_aeb = aeb
        aeb_imminent = (
            aeb is not None
            and aeb.imminent
            and math.isfinite(speed)
            and speed >= self._cfg.aeb.min_speed_mps
        )

        # what of the driver's a press is refused for, and a collision it would brake for
        held = _DriverHold(brake_override, steer_override, accel_pressed, inputs.cancel_button)
        imminent = aeb if aeb_imminent else None

        # state machine
        if self._state in _ACTIVE:
            if brake_override or steer_override or inputs.cancel_button or kit_throttle_override:
                reason = (
                    "brake_override"
                    if brake_override
                    else "steer_override"
                    if steer_override
                    else "cancel"
                    if inputs.cancel_button
                    else "throttle_override"
                )
                if reason != "cancel":
                    self.counters.overrides += 1
                self._disengage(reason, now_ns, events)
            elif aeb is not None and aeb_imminent and not self._aeb_active:
                self._start_aeb(aeb, now_ns, events)
            elif self._aeb_active:
                self._continue_aeb(inputs, aeb_imminent, plan_fresh, now_ns, events)
            elif self._state is SystemState.STOPPING:
                if self._stop_done(inputs, now_ns):
                    self._disengage("stop_complete", now_ns, events)
            elif self._faults:
                self._start_stop(", ".join(sorted(self._faults)), inputs, now_ns, events)
            elif self._state is SystemState.ENGAGED and not plan_fresh:
                self.counters.fallbacks += 1
                self._fallback_since_ns = now_ns
                self._go(SystemState.FALLBACK, "plan_late_or_failed", now_ns, events)
            elif self._state is SystemState.FALLBACK:
                if plan_fresh:
                    self._go(SystemState.ENGAGED, "plan_recovered", now_ns, events)
                elif now_ns - self._fallback_since_ns >= self._cfg.fallback_horizon_s * 1e9:
                    self._latch("planner_timeout", "fallback horizon exceeded", now_ns, events)
                    self._start_stop("planner_timeout", inputs, now_ns, events)
        else:
            self._clear_faults(now_ns, events)
            resting = SystemState.FAULT if self._faults else SystemState.DISENGAGED
            if self._state is not resting:
                self._go(
                    resting, "faults latched" if self._faults else "faults cleared", now_ns, events
                )
            if press:
                refusal = self._engage_refusal(inputs, plan_fresh, held, imminent)
                if refusal:
                    self.counters.engage_refused += 1
                    st = self._state.value
                    self._event(events, SafetyEvent(now_ns, "engage_refused", st, st, refusal))
                else:
                    self.counters.engagements += 1
                    self._engaged_since_ns = now_ns
                    self._last = _Last(steer_rad=self._measured_steer(inputs))
                    self._go(SystemState.ENGAGED, "engage_request", now_ns, events)

        # the ready lamp, after this tick's transitions: the refusal a press would get now,
        # and the one it would get once the driver has let go of the pedals and the wheel
        if self._state in _ACTIVE:
            self._not_ready = self._not_ready_released = f"already {self._state.value}"
        else:
            self._not_ready = self._engage_refusal(inputs, plan_fresh, held, imminent)
            self._not_ready_released = self._engage_refusal(
                inputs, plan_fresh, _DriverHold(), imminent
            )
        commands = self._commands(inputs, speed_for_limits, dt_s, accel_override)
        return commands, events

    def _fresh_kit_flags(self, inputs: GateInputs) -> tuple[bool, bool, bool]:
        """The kit's override flags (brake, steer, throttle) that are news: while disengaged
        none (the driver's own pedals and torque decide whether engaging is safe; what the kit
        still shows is remembered as stale), while active those not latched from before this
        engagement; once the kit reports enabled every flag is news again."""
        flags = (inputs.override_brake, inputs.override_steer, inputs.override_throttle)
        if self._state not in _ACTIVE:
            self._stale_kit_flags = flags
            return (False, False, False)
        if inputs.dbw_enabled:
            self._stale_kit_flags = (False, False, False)
        stale = self._stale_kit_flags
        return (flags[0] and not stale[0], flags[1] and not stale[1], flags[2] and not stale[2])

    # ------------------------------------------------------------------ faults
    def _fault_conditions(
        self, inputs: GateInputs, now_ns: int, plan_fresh: bool
    ) -> dict[str, str]:
        found: dict[str, str] = {}
        if "planner_timeout" in self._faults and not plan_fresh:
            # latched by the fallback expiring; it clears only once plans are fresh again
            found["planner_timeout"] = "plan still late or failed"
        for name, timeout_s in self._cfg.input_timeouts_s.items():
            stamp = inputs.input_stamps_ns.get(name)
            if stamp is None:
                found[f"input_stale:{name}"] = "never received"
            elif now_ns - stamp > timeout_s * 1e9:
                found[f"input_stale:{name}"] = f"age {(now_ns - stamp) / 1e9:.3f} s"
        # perception: stale only once it has been received (a clear test track has none)
        seen = inputs.input_stamps_ns.get(PERCEPTION_INPUT)
        limit_s = self._cfg.perception_timeout_s
        if seen is not None and limit_s is not None and now_ns - seen > limit_s * 1e9:
            found[f"input_stale:{PERCEPTION_INPUT}"] = f"age {(now_ns - seen) / 1e9:.3f} s"
        if not _finite(inputs.speed_mps, inputs.steer_wheel_angle_rad):
            found["nonfinite_input"] = (
                f"speed {inputs.speed_mps}, steer {inputs.steer_wheel_angle_rad}"
            )
        if inputs.dbw_fault_code != 0:
            name = f" ({inputs.dbw_fault_name})" if inputs.dbw_fault_name else ""
            found["dbw_fault"] = f"code {inputs.dbw_fault_code}{name}"
        if inputs.foreign_sender is not None:
            found["command_id_seen"] = inputs.foreign_sender
        if self._state in _ACTIVE:
            # Only while we command: a kit keeps its timeout flag latched after a timeout stop
            # until the next engagement (PACMod-like), so checked while disengaged it would
            # refuse every new press for ever, e.g. after a restart of a killed daemon.
            if inputs.dbw_cmd_timeout:
                found["dbw_cmd_timeout"] = "the DBW kit reports our commands late"
            req = inputs.request
            if req is None:
                found["no_request"] = "no controller request while engaged"
            elif not _request_finite(req):
                found["nonfinite_request"] = repr(req)
            kit_override = any(self._kit_flags)
            if (
                not inputs.dbw_enabled
                and not kit_override  # the kit handed the car to the driver: not a kit fault
                and now_ns - self._engaged_since_ns > self._cfg.dbw_enable_timeout_s * 1e9
            ):
                found["dbw_not_enabled"] = "the DBW kit does not report enabled"
        return found

    def _latch(self, name: str, detail: str, now_ns: int, events: list[SafetyEvent]) -> None:
        fault = self._faults.get(name)
        if fault is not None:
            fault.last_seen_ns = now_ns
            return
        self._faults[name] = _Fault(since_ns=now_ns, last_seen_ns=now_ns, detail=detail)
        self.counters.faults += 1
        self.counters.by_fault[name] = self.counters.by_fault.get(name, 0) + 1
        st = self._state.value
        self._event(events, SafetyEvent(now_ns, "fault", st, st, name, detail))

    def _clear_faults(self, now_ns: int, events: list[SafetyEvent]) -> None:
        clear_ns = self._cfg.fault_clear_s * 1e9
        for name in sorted(self._faults):
            if now_ns - self._faults[name].last_seen_ns >= clear_ns:
                del self._faults[name]
                st = self._state.value
                self._event(events, SafetyEvent(now_ns, "fault_cleared", st, st, name))

    def _engage_refusal(
        self,
        inputs: GateInputs,
        plan_fresh: bool,
        held: _DriverHold,
        imminent: AebVerdict | None,
    ) -> str:
        reasons = [f"fault {name}" for name in sorted(self._faults)]
        if held.brake:
            reasons.append("brake pressed")
        if held.steer:
            reasons.append("steering torque")
        if held.accel:
            reasons.append("accelerator pressed")
        if held.cancel:
            reasons.append("cancel pressed")
        if not plan_fresh:
            reasons.append("no fresh plan")
        req = inputs.request
        if req is None or not _request_finite(req):
            reasons.append("no usable controller request")
        angle = inputs.steer_wheel_angle_rad
        if math.isfinite(angle) and abs(angle) > self.steer_angle_limit_rad(inputs.speed_mps):
            # engaging would have to yank the wheel back inside the limit
            reasons.append("steering angle beyond the limit at this speed")
        if imminent is not None:
            # engaging would hand the car to emergency braking at once: the driver brakes first
            reasons.append(
                f"collision imminent: {imminent.obstacle_id} in "
                f"{imminent.time_to_collision_s:.2f} s on the {imminent.path} path"
            )
        return "; ".join(reasons)

    # ------------------------------------------------------------------ transitions
    def _go(self, to: SystemState, reason: str, now_ns: int, events: list[SafetyEvent]) -> None:
        self._event(events, SafetyEvent(now_ns, "transition", self._state.value, to.value, reason))
        self._state = to

    def _disengage(self, reason: str, now_ns: int, events: list[SafetyEvent]) -> None:
        self._go(
            SystemState.FAULT if self._faults else SystemState.DISENGAGED, reason, now_ns, events
        )
        self._last = _Last()
        self._aeb_active = False

    def _start_aeb(self, verdict: AebVerdict, now_ns: int, events: list[SafetyEvent]) -> None:
        cfg = self._cfg
        self.counters.aeb_activations += 1
        self._aeb_active = True
        self._aeb_clear_since_ns = None
        v0 = abs(self._last_finite_speed_mps)
        stop_s = 1.5 * v0 / cfg.aeb.decel_mps2 + cfg.standstill_hold_s + 1.0
        self._stop_deadline_ns = now_ns + int(stop_s * 1e9)
        self._standstill_since_ns = None
        # full authority: the check assumes aeb.decel_mps2, which the brake map reaches below
        # this pedal (validated with the config); a car that brakes harder than the map says
        # gains the difference, a lead that brakes harder than assumed eats into it
        self._stop_brake_target_pct = cfg.max_brake_pct
        detail = (
            f"{verdict.obstacle_id} in {verdict.time_to_collision_s:.2f} s on the "
            f"{verdict.path} path, stopping distance {verdict.stopping_distance_m:.1f} m"
        )
        self._event(
            events,
            SafetyEvent(now_ns, "transition", self._state.value, "STOPPING", "aeb", detail),
        )
        self._state = SystemState.STOPPING

    def _continue_aeb(
        self,
        inputs: GateInputs,
        imminent: bool,
        plan_fresh: bool,
        now_ns: int,
        events: list[SafetyEvent],
    ) -> None:
        if self._stop_done(inputs, now_ns):
            self._disengage("aeb_stop_complete", now_ns, events)
            return
        if imminent:
            self._aeb_clear_since_ns = None
            return
        if self._aeb_clear_since_ns is None:
            self._aeb_clear_since_ns = now_ns
        if now_ns - self._aeb_clear_since_ns < self._cfg.aeb.release_clear_s * 1e9:
            return
        self._aeb_active = False
        if self._faults:
            # a controlled stop was under way (or a fault latched meanwhile): continue it
            self._start_stop(", ".join(sorted(self._faults)), inputs, now_ns, events)
        elif plan_fresh:
            self._go(SystemState.ENGAGED, "aeb_released", now_ns, events)
        else:
            self.counters.fallbacks += 1
            self._fallback_since_ns = now_ns
            self._go(SystemState.FALLBACK, "aeb_released_plan_late", now_ns, events)

    def _start_stop(
        self, reason: str, inputs: GateInputs, now_ns: int, events: list[SafetyEvent]
    ) -> None:
        self.counters.stops += 1
        v0 = abs(self._last_finite_speed_mps)
        stop_s = 1.5 * v0 / self._cfg.stop_decel_mps2 + self._cfg.standstill_hold_s + 1.0
        self._stop_deadline_ns = now_ns + int(stop_s * 1e9)
        self._standstill_since_ns = None
        target = self._brake_for_decel(v0, self._cfg.stop_decel_mps2)
        if not math.isfinite(target):
            target = self._cfg.max_brake_pct
        self._stop_brake_target_pct = min(max(target, 0.0), self._cfg.max_brake_pct)
        self._go(SystemState.STOPPING, reason, now_ns, events)

    def _stop_done(self, inputs: GateInputs, now_ns: int) -> bool:
        stamp = inputs.input_stamps_ns.get("wheel_speeds")
        timeout = self._cfg.input_timeouts_s.get("wheel_speeds")
        speed_valid = math.isfinite(inputs.speed_mps) and (
            timeout is None or (stamp is not None and now_ns - stamp <= timeout * 1e9)
        )
        if speed_valid and abs(inputs.speed_mps) <= self._cfg.standstill_speed_mps:
            if self._standstill_since_ns is None:
                self._standstill_since_ns = now_ns
            if now_ns - self._standstill_since_ns >= self._cfg.standstill_hold_s * 1e9:
                return True
        else:
            self._standstill_since_ns = None
        return now_ns >= self._stop_deadline_ns

    def _event(self, events: list[SafetyEvent], event: SafetyEvent) -> None:
        events.append(event)
        level = logging.INFO if event.kind in ("transition", "fault_cleared") else logging.WARNING
        log.log(
            level,
            "safety %s %s -> %s: %s %s",
            event.kind,
            event.state_from,
            event.state_to,
            event.reason,
            event.detail,
        )

    # ------------------------------------------------------------------ commands
    def _elapsed_s(self, now_ns: int) -> float:
        last = self._last_now_ns
        self._last_now_ns = now_ns
        if last is None:
            return self._period_s
        return min(max(now_ns - last, 0) / 1e9, 2.0 * self._period_s)

    def _measured_steer(self, inputs: GateInputs) -> float:
        angle = inputs.steer_wheel_angle_rad
        if not math.isfinite(angle):
            return 0.0
        limit = self._cfg.max_steer_wheel_angle_rad
        return min(max(angle, -limit), limit)

    def _commands(
        self, inputs: GateInputs, speed_mps: float, dt_s: float, accel_override: bool
    ) -> GateCommands:
        cfg = self._cfg
        rate_limit = self.steer_rate_limit_radps(speed_mps)
        if self._state not in _ACTIVE:
            self._last = _Last(steer_rad=self._measured_steer(inputs))
            return GateCommands(
                throttle_pct=0.0,
                throttle_enable=False,
                brake_pct=0.0,
                brake_enable=False,
                steer_wheel_angle_cmd_rad=self._last.steer_rad,
                steer_wheel_rate_limit_radps=rate_limit,
                steer_enable=False,
                enable_request=False,
                system_state=self._state.value,
                speed_setpoint_mps=0.0,
                accel_setpoint_mps2=0.0,
                yaw_rate_setpoint_radps=0.0,
            )

        last = self._last
        stopping = self._state is SystemState.STOPPING
        req = inputs.request
        if self._aeb_active:
            # emergency braking: full rate on the brake; the lateral controller keeps steering
            want_throttle = 0.0
            want_brake = self._stop_brake_target_pct
            want_accel = -cfg.aeb.decel_mps2
            steer_ok = req is not None and _request_finite(req)
            want_steer = (
                req.steer_wheel_angle_rad if req is not None and steer_ok else last.steer_rad
            )
            speed_sp, yaw_sp = 0.0, 0.0
            brake_rate = cfg.brake_rate_pct_per_s
        elif stopping or req is None or not _request_finite(req):
            want_throttle = 0.0
            want_brake = self._stop_brake_target_pct
            want_accel = -cfg.stop_decel_mps2
            want_steer = last.steer_rad  # held
            speed_sp, yaw_sp = 0.0, 0.0
            brake_rate = min(cfg.stop_brake_rate_pct_per_s, cfg.brake_rate_pct_per_s)
        else:
            want_throttle = req.throttle_pct
            want_brake = req.brake_pct
            want_accel = req.accel_setpoint_mps2
            want_steer = req.steer_wheel_angle_rad
            speed_sp = min(max(req.speed_setpoint_mps, 0.0), self._veh.max_speed_mps)
            yaw_limit = cfg.max_lat_accel_mps2 / max(abs(speed_mps), _LAT_LIMIT_MIN_SPEED_MPS)
            yaw_sp = min(max(req.yaw_rate_setpoint_radps, -yaw_limit), yaw_limit)
            brake_rate = cfg.brake_rate_pct_per_s

        # longitudinal
        if accel_override:
            throttle, brake, long_on = 0.0, 0.0, False
        else:
            long_on = True
            prev_throttle = last.throttle_pct if last.longitudinal_on else 0.0
            prev_brake = last.brake_pct if last.longitudinal_on else 0.0
            throttle = min(max(want_throttle, 0.0), cfg.max_throttle_pct)
            brake = min(max(want_brake, 0.0), cfg.max_brake_pct)
            # releasing the throttle is always allowed; pressing it is rate limited
            throttle = min(throttle, prev_throttle + cfg.throttle_rate_pct_per_s * dt_s)
            step = brake_rate * dt_s
            brake = min(max(brake, prev_brake - step), prev_brake + step)
            if brake > 0.0:
                # never both pedals: the brake wins, and the throttle waits for its release
                throttle = 0.0
        accel = min(max(want_accel, cfg.min_accel_mps2), cfg.max_accel_mps2)
        jerk_step = cfg.max_jerk_mps3 * dt_s
        accel = min(max(accel, last.accel_mps2 - jerk_step), last.accel_mps2 + jerk_step)

        # lateral: angle and lateral-acceleration limits are hard, the rate limit applies inside
        angle_limit = self.steer_angle_limit_rad(speed_mps)
        steer = min(max(want_steer, -angle_limit), angle_limit)
        step = rate_limit * dt_s
        steer = min(max(steer, last.steer_rad - step), last.steer_rad + step)
        steer = min(max(steer, -angle_limit), angle_limit)

        self._last = _Last(
            throttle_pct=throttle,
            brake_pct=brake,
            steer_rad=steer,
            accel_mps2=accel,
            longitudinal_on=long_on,
        )
        return GateCommands(
            throttle_pct=throttle,
            throttle_enable=long_on,
            brake_pct=brake,
            brake_enable=long_on,
            steer_wheel_angle_cmd_rad=steer,
            steer_wheel_rate_limit_radps=rate_limit,
            steer_enable=True,
            enable_request=True,
            system_state=self._state.value,
            speed_setpoint_mps=speed_sp,
            accel_setpoint_mps2=accel,
            yaw_rate_setpoint_radps=yaw_sp,
        )
