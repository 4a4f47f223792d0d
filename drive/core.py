"""The daemon's pure core: input quantities in, command quantities out.

Everything of the loop except I/O, coded against the quantity names of the CAN mapping layer
(CONTRACT.md) so that the loop only moves data:

- the bus side decodes each *valid* frame (good counter and checksum, checked by the CAN
  monitor) into SI quantities and calls :meth:`DriveCore.on_frame` with its input group
  (``wheel_speeds``, ``imu``, ``steering``, ``driver_input``, ``dbw_status``; the watchdog keys of
  ``safety.input_timeouts_s``) and the monotonic reception time;
- at the plan rate the loop asks :meth:`DriveCore.planning_request` for what to plan from (state,
  goal, obstacles on the plan's grid; ``None`` with a reason when there is nothing to plan
  from), hands it to the planner process and gives the result back with :meth:`on_plan` or
  :meth:`on_planner_failure`;
- at the command rate the loop calls :meth:`DriveCore.tick` and encodes the returned command
  quantities (``throttle_pct`` ... ``yaw_rate_setpoint_radps``) into the command frames, and
  publishes the returned events.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel

from drive.aeb import AebObstacle, AebVerdict, EmergencyBrakeCheck
from drive.config import DriveConfig
from drive.controller import CommandController
from drive.estimator import StateEstimator, VehicleState
from drive.messages import GoalMsg, ObstaclesMsg, PoseMsg
from drive.plan_sampler import PlanHolder, StampedPlan
from drive.planner_adapter import planner_config
from drive.safety import (
    PERCEPTION_INPUT,
    GateCommands,
    GateInputs,
    SafetyEvent,
    SafetyGate,
    SystemState,
)
from drive.telemetry_builders import ObstacleTrack, safety_state_msg, state_msg
from drive.zenoh_inputs import InputStore

# which frame (watchdog group) each input quantity of the CAN mapping arrives in
INPUT_GROUPS: dict[str, str] = {
    "wheel_speed_fl_mps": "wheel_speeds",
    "wheel_speed_fr_mps": "wheel_speeds",
    "wheel_speed_rl_mps": "wheel_speeds",
    "wheel_speed_rr_mps": "wheel_speeds",
    "yaw_rate_radps": "imu",
    "accel_lon_mps2": "imu",
    "accel_lat_mps2": "imu",
    "steer_wheel_angle_rad": "steering",
    "steer_wheel_rate_radps": "steering",
    "brake_pressed": "driver_input",
    "brake_pedal_pct": "driver_input",
    "accel_pedal_pct": "driver_input",
    "steer_torque_nm": "driver_input",
    "engage_button": "driver_input",
    "cancel_button": "driver_input",
    "dbw_enabled": "dbw_status",
    "override_brake": "dbw_status",
    "override_throttle": "dbw_status",
    "override_steer": "dbw_status",
    "dbw_fault_code": "dbw_status",
    "dbw_cmd_timeout": "dbw_status",
}

_WHEELS = ("wheel_speed_fl_mps", "wheel_speed_fr_mps", "wheel_speed_rl_mps", "wheel_speed_rr_mps")


@dataclass(frozen=True, slots=True)
class PlanningRequest:
    """What to plan from; picklable for the planner process.

    ``ego`` has the fields of ``planner.EgoState``, ``goal`` of ``planner.Goal``, every entry of
    ``obstacles`` the keyword arguments of ``planner.Obstacle`` on the plan's grid.
    """

    stamp_ns: int  # the state's time: the plan's t = 0
    ego: dict[str, float]
    goal: dict[str, float]
    obstacles: list[dict[str, Any]]


@dataclass(frozen=True, slots=True)
class TickOutput:
    """One command tick."""

    commands: GateCommands
    quantities: dict[str, float | bool | str]
    events: list[SafetyEvent]
    state: VehicleState


@dataclass(slots=True)
class CoreCounters:
    """Counts since start."""

    frames: dict[str, int] = field(default_factory=dict)
    unknown_quantities: int = 0
    requests: int = 0
    no_request: dict[str, int] = field(default_factory=dict)


class DriveCore:
    """Estimator, plan holder, controllers and safety gate, wired on quantity names."""

    def __init__(
        self,
        cfg: DriveConfig,
        *,
        inputs: InputStore | None = None,
        fault_names: Mapping[int, str] | None = None,
        group_messages: Mapping[str, Sequence[str]] | None = None,
    ) -> None:
        self.cfg = cfg
        self.inputs = inputs
        # the kit's fault codes by the DBC's names (BoundMapping.value_labels)
        self.fault_names = dict(fault_names or {})
        # the messages each watchdog group's quantities come in (the car's mapping): a group
        # is as fresh as its stalest message, so one message of several that stops (the rear
        # wheel speeds, say) is stale input, not hidden by the others
        self._group_messages = {g: tuple(m) for g, m in (group_messages or {}).items()}
        self._message_stamps: dict[tuple[str, str], int] = {}
        self.estimator = StateEstimator(cfg.estimator, use_external_pose=cfg.zenoh.external_pose)
        self.plans = PlanHolder()
        self.controller = CommandController(cfg.vehicle, cfg.control, cfg.safety)
        self.gate = SafetyGate(
            cfg.safety,
            cfg.vehicle,
            command_period_s=1.0 / cfg.control.command_rate_hz,
            brake_pct_for_decel=self.controller.speed.brake_pct_for_decel,
        )
        self.aeb: EmergencyBrakeCheck | None = None
        if cfg.safety.aeb.enabled:
            ego = planner_config(cfg.planner).ego
            self.aeb = EmergencyBrakeCheck(
                cfg.safety.aeb,
                ego_circle_offsets_m=ego.circle_offsets_m,
                ego_circle_radius_m=ego.circle_radius_m,
            )
        self._values: dict[str, float] = {}
        self._stamps: dict[str, int | None] = dict.fromkeys(cfg.safety.input_timeouts_s)
        self._last_tick_ns: int | None = None
        self._last_pose_stamp: int | None = None
        # the first frame another node sent with one of amdrive's transmit IDs (on_foreign_command)
        self.foreign_sender: str | None = None
        # the obstacle message last read as arrays (the AEB resamples it every command tick)
        self._tracks: tuple[ObstaclesMsg, list[ObstacleTrack]] | None = None
        n = int(cfg.planner.get("horizon_steps", 50))
        dt = float(cfg.planner.get("dt_s", 0.1))
        self._plan_grid_s: NDArray[np.float64] = np.asarray(np.arange(n + 1) * dt, np.float64)
        self.counters = CoreCounters()

    # ------------------------------------------------------------------ sense
    def on_frame(
        self,
        group: str,
        values: Mapping[str, float],
        stamp_ns: int,
        *,
        message: str | None = None,
    ) -> None:
        """A valid decoded input frame: its quantities (SI), its monotonic reception time and
        the message it came in (the group's watchdog then waits for each of its messages)."""
        self.counters.frames[group] = self.counters.frames.get(group, 0) + 1
        for name, value in values.items():
            if INPUT_GROUPS.get(name) is None:
                self.counters.unknown_quantities += 1
                continue
            self._values[name] = float(value)
        self._stamps[group] = stamp_ns
        if message is not None:
            self._message_stamps[(group, message)] = stamp_ns
        v = self._values
        if group == "wheel_speeds" and all(w in v for w in _WHEELS):
            self.estimator.on_wheel_speeds([v[w] for w in _WHEELS], stamp_ns)
        elif group == "imu" and "yaw_rate_radps" in v:
            self.estimator.on_imu(v["yaw_rate_radps"], v.get("accel_lon_mps2", 0.0), stamp_ns)
        elif group == "steering" and "steer_wheel_angle_rad" in v:
            self.estimator.on_steering(v["steer_wheel_angle_rad"], stamp_ns)

    def on_foreign_command(self, detail: str) -> None:
        """Another node sent a frame with one of amdrive's transmit IDs (``detail`` says which
        and when). The first is kept until the process ends: the gate's fault
        ``command_id_seen`` stays latched."""
        if self.foreign_sender is None:
            self.foreign_sender = detail

    def _latest_input(self, topic: str, now_ns: int) -> tuple[BaseModel, float] | None:
        if self.inputs is None:
            return None
        got = self.inputs.latest(topic)
        if got is None:
            return None
        age_s = got.age_s(now_ns)
        if age_s > self.cfg.zenoh.input_max_age_s and topic != "input/goal":
            return None  # a goal holds until replaced; obstacles and poses go stale
        return got.message, age_s

    def _obstacle_tracks(self, message: ObstaclesMsg) -> list[ObstacleTrack]:
        """The obstacles of ``message`` as arrays, read once per message."""
        if self._tracks is None or self._tracks[0] is not message:
            self._tracks = (message, [ObstacleTrack.of(o) for o in message.obstacles])
        return self._tracks[1]

    def _update_external_pose(self, now_ns: int) -> None:
        if self.inputs is None or not self.cfg.zenoh.external_pose:
            return
        got = self.inputs.latest("input/pose")
        if got is None or got.stamp_mono_ns == self._last_pose_stamp:
            return
        self._last_pose_stamp = got.stamp_mono_ns
        pose = got.message
        if isinstance(pose, PoseMsg):
            self.estimator.on_external_pose(pose.x_m, pose.y_m, pose.theta_rad, got.stamp_mono_ns)

    # ------------------------------------------------------------------ plan
    def planning_request(self, now_ns: int) -> tuple[PlanningRequest | None, str]:
        """What to plan from now, or ``(None, reason)``."""
        self._update_external_pose(now_ns)
        state = self.estimator.state(now_ns)
        reason = ""
        if not (math.isfinite(state.speed_mps) and math.isfinite(state.yaw_rate_radps)):
            reason = "no speed or yaw rate"
        elif state.pose_source == "none":
            reason = "no pose"
        goal = self._latest_input("input/goal", now_ns)
        obstacles = self._latest_input("input/obstacles", now_ns)
        if not reason and goal is None:
            reason = "no goal"
        if not reason and obstacles is None and self.inputs is not None:
            latest = self.inputs.latest("input/obstacles")
            if latest is not None:
                reason = "obstacles stale"  # had obstacles, lost them: do not plan blind
        goal_msg = None if goal is None else goal[0]
        if not reason and not isinstance(goal_msg, GoalMsg):
            reason = "no goal"
        if reason or not isinstance(goal_msg, GoalMsg):
            self.counters.no_request[reason] = self.counters.no_request.get(reason, 0) + 1
            return None, reason
        obstacle_kwargs: list[dict[str, Any]] = []
        if obstacles is not None and isinstance(obstacles[0], ObstaclesMsg):
            obstacle_kwargs = [
                track.arrays(age_s=obstacles[1], t_grid_s=self._plan_grid_s)
                for track in self._obstacle_tracks(obstacles[0])
            ]
        self.counters.requests += 1
        return (
            PlanningRequest(
                stamp_ns=now_ns,
                ego={
                    "x_m": state.x_m,
                    "y_m": state.y_m,
                    "theta_rad": state.theta_rad,
                    "theta_dot_radps": state.yaw_rate_radps,
                    "v_mps": max(state.speed_mps, 0.0),
                },
                goal={"x_m": goal_msg.x_m, "y_m": goal_msg.y_m, "theta_rad": goal_msg.theta_rad},
                obstacles=obstacle_kwargs,
            ),
            "",
        )

    def on_plan(self, plan: Any, stamp_ns: int) -> bool:
        """A plan solved from the request stamped ``stamp_ns``; return whether it is followed."""
        return self.plans.offer(StampedPlan(plan, stamp_ns))

    def on_planner_failure(self, reason: str) -> None:
        """The planner raised, overran or there was nothing to plan from."""
        self.plans.mark_failed(reason)

    # ------------------------------------------------------------------ act
    def tick(self, now_ns: int) -> TickOutput:
        """One command tick at ``now_ns`` (monotonic)."""
        dt_s = 1.0 / self.cfg.control.command_rate_hz
        if self._last_tick_ns is not None:
            dt_s = max((now_ns - self._last_tick_ns) / 1e9, 0.0)
        self._last_tick_ns = now_ns
        self._update_external_pose(now_ns)
        state = self.estimator.state(now_ns)
        v = self._values
        control = self.cfg.control
        sample = self.plans.sample(now_ns, lookahead_s=control.lookahead_s)
        request = None
        if sample is not None:
            steer_sample = None
            if control.steer_lookahead_s > 0.0:
                steer_sample = self.plans.sample(
                    now_ns, lookahead_s=control.lookahead_s + control.steer_lookahead_s
                )
            request = self.controller.update(sample, state.speed_mps, dt_s, steer_sample)
        aeb = None
        active = (SystemState.ENGAGED, SystemState.FALLBACK, SystemState.STOPPING)
        # while ENGAGE is held too: the gate refuses to engage into a collision the AEB would
        # have to brake for at once
        if self.gate.state in active or v.get("engage_button", 0.0):
            aeb = self.aeb_check(state, now_ns)
        stamps: dict[str, int | None] = dict(self._stamps)
        for group, messages in self._group_messages.items():
            if group in stamps:
                heard = [self._message_stamps.get((group, m)) for m in messages]
                stamps[group] = None if None in heard else min(h for h in heard if h is not None)
        if self.inputs is not None and (seen := self.inputs.latest("input/obstacles")) is not None:
            stamps[PERCEPTION_INPUT] = seen.stamp_mono_ns
        commands, events = self.gate.update(
            GateInputs(
                input_stamps_ns=stamps,
                speed_mps=state.speed_mps,
                steer_wheel_angle_rad=v.get("steer_wheel_angle_rad", math.nan),
                brake_pressed=bool(v.get("brake_pressed", 0.0)),
                brake_pedal_pct=v.get("brake_pedal_pct", 0.0),
                accel_pedal_pct=v.get("accel_pedal_pct", 0.0),
                steer_torque_nm=v.get("steer_torque_nm", 0.0),
                engage_button=bool(v.get("engage_button", 0.0)),
                cancel_button=bool(v.get("cancel_button", 0.0)),
                dbw_enabled=bool(v.get("dbw_enabled", 0.0)),
                override_brake=bool(v.get("override_brake", 0.0)),
                override_throttle=bool(v.get("override_throttle", 0.0)),
                override_steer=bool(v.get("override_steer", 0.0)),
                dbw_fault_code=(code := int(v.get("dbw_fault_code", 0.0))),
                dbw_fault_name=self.fault_names.get(code, ""),
                dbw_cmd_timeout=bool(v.get("dbw_cmd_timeout", 0.0)),
                plan_stamp_ns=self.plans.stamp_ns,
                planner_ok=self.plans.planner_ok,
                request=request,
                aeb=aeb,
                foreign_sender=self.foreign_sender,
            ),
            now_ns,
        )
        if self.gate.state not in (SystemState.ENGAGED, SystemState.FALLBACK) or not (
            commands.throttle_enable
        ):
            self.controller.reset()  # no integrator windup while not in control
        return TickOutput(commands, commands.as_quantities(), events, state)

    def aeb_check(self, state: VehicleState, now_ns: int) -> AebVerdict | None:
        """The emergency-braking check of ``now_ns`` (:mod:`drive.aeb`) against the validated
        obstacles; ``None`` when AEB is off or there is no fresh obstacle input.

        The paths are those the gate will drive: the plan's while it steers along a fresh plan
        (ENGAGED); in FALLBACK the stale plan's and the constant-yaw-rate arc (it gives the
        plan up within ``safety.fallback_horizon_s`` and stops with the steering held); the arc
        alone in a controlled stop (the steering held). While the gate's AEB is braking, the
        check is whether the plan's path and the arc are both clear at constant speed (its
        release)."""
        if self.aeb is None:
            return None
        got = self._latest_input("input/obstacles", now_ns)
        if got is None:
            return None
        message, age_s = got
        if not isinstance(message, ObstaclesMsg):
            return None
        grid = self.aeb.t_grid_s
        obstacles = []
        for track in self._obstacle_tracks(message):
            arrays = track.arrays(age_s=age_s, t_grid_s=grid)
            obstacles.append(
                AebObstacle(
                    id=track.obstacle.id,
                    x_m=arrays["x_m"],
                    y_m=arrays["y_m"],
                    theta_rad=arrays["theta_rad"],
                    circle_offsets_m=tuple(arrays["circle_offsets_m"]),
                    radius_m=float(arrays["radius_m"]),
                )
            )
        gate = self.gate
        state_now = gate.state
        plan_xy = None
        current = self.plans.current
        steering_held = state_now is SystemState.STOPPING and not gate.aeb_active
        if current is not None and not steering_held:
            plan = current.plan
            t = np.asarray(plan.t_s, dtype=float)
            ahead = t > (now_ns - current.stamp_ns) / 1e9
            if ahead.any():
                plan_xy = np.column_stack(
                    [
                        np.asarray(plan.x_m, dtype=float)[ahead],
                        np.asarray(plan.y_m, dtype=float)[ahead],
                    ]
                )
        return self.aeb.check(
            x_m=state.x_m,
            y_m=state.y_m,
            theta_rad=state.theta_rad,
            speed_mps=state.speed_mps,
            yaw_rate_radps=state.yaw_rate_radps,
            plan_xy_m=plan_xy,
            obstacles=obstacles,
            # braking under way: is the path clear at all (the gate's release test)
            braking=not gate.aeb_active,
            with_arc=gate.aeb_active or state_now is SystemState.FALLBACK,
        )

    def telemetry(self, out: TickOutput, *, now_ns: int, wall_ns: int) -> list[tuple[str, Any]]:
        """The per-tick telemetry messages ``(topic, message)`` of a tick."""
        messages: list[tuple[str, Any]] = [
            ("state", state_msg(out.state, now_mono_ns=now_ns, wall_ns=wall_ns)),
            ("safety/state", safety_state_msg(self.gate, out.commands, wall_ns=wall_ns)),
        ]
        if self.inputs is not None:
            messages.append(("inputs/stats", self.inputs.stats(wall_ns)))
        return messages
