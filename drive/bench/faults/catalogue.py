"""The closed-loop faults of the campaign, each with its expected outcome.

Groups (the campaign's ``--group`` names): ``sensor``, ``corrupt``, ``planner``, ``zenoh``,
``override``. Every fault runs in a short bench scenario (:data:`FOLLOW`: following a lead car
at 10 m/s on a straight road, so that a stop is the safe answer and the gap to the lead is
measured; the override phases use the lane change and the lead's braking too), injected at
:data:`INJECT_S`, after the car has engaged (about 1.1 s into the run).

Where the expectation is a decision, ``why`` says it (it goes into the row's detail):

- one wheel reading garbage keeps driving: the estimator takes the speed from the wheels that
  agree with the median (three good wheels out-vote one, :mod:`drive.estimator`), which is the
  point of having four; the rejected wheel is counted (``rejected_wheels``) as the evidence.
  Stopping for it would turn every broken wheel-speed sensor into an emergency stop;
- sensor frames late in bursts: longer than the 50 ms watchdog, the inputs are stale between
  bursts, so it is a fault and a controlled stop; a burst period inside the watchdog keeps
  driving (both are in the campaign);
- random payloads at a high rate on the sensor IDs: every bad frame breaks the message's good
  streak (the monitor, like opendbc's CANParser, trusts a message only after consecutive good
  frames), so while one arrives between every two real frames the real frames are never
  valid: the inputs time out and the car stops. The bus is not trustworthy then; a stop is the
  safe answer. On foreign IDs the same flood is ignored (``unknown IDs``);
- a planner failing ten times in a row (raising or infeasible) fails for ten plan periods,
  1.0 s, which is not longer than the 1 s fallback horizon: the gate falls back at the first
  failed result and the eleventh plan arrives on the fallback's last tick, so the car
  recovers (on the boundary; the row's detail gives the time spent in FALLBACK). Ten solves
  that overrun (0.35 s each) leave 3.5 s of late plans: fallback, then a controlled stop.
  Once recovers on the next good plan; permanently stops.
- a perception outage (the simulator's obstacle lists withheld for :data:`OUTAGE_S`) while the
  lead brakes hard 0.5 s into it: the obstacle input goes stale, the gate falls back and
  stops the car; the lead's braking is never seen, so the outcome is what the stale-input
  stop alone does against it (no collision is the expectation);
- the brake override during the lane change collides with the scenario's scripted rear car,
  which never reacts to the ego's braking (that row is kept as it is). A second row, clearly
  named, gives the rear car a human driver (:func:`_rear_driver_reacts`: brake-light reaction
  :data:`REAR_REACTION_S`, then :data:`REAR_DECEL_MPS2` to a stop) to show the handover itself.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable
from typing import Any

from can_dbc.codec import Codec
from drive.bench.faults.inject import (
    BadChecksum,
    CounterFault,
    DropFrames,
    FaultyPlanner,
    FrameInjector,
    GarbageSignal,
    LateBursts,
    PlannerOverrun,
    Replay,
    WrongLength,
    command_frames,
    random_frames,
)
from drive.bench.faults.runner import (
    DISENGAGE,
    DRIVE,
    LONG_BLOCK,
    RECOVER,
    REENGAGE,
    STOP,
    FaultContext,
    Injection,
    LockstepFault,
    amdrive_frame_ids,
)
from drive.sim.scenarios import Scenario
from drive.sim.traffic import SpeedEvent
from drive.sim.vehicle import DriverEvent

GROUPS: tuple[str, ...] = ("sensor", "corrupt", "planner", "zenoh", "override", "integrity")

INJECT_S = 2.0
#: following a lead at 10 m/s, 25 m ahead (centres), which does not brake during the run
FOLLOW: dict[str, float] = {
    "ego_speed_mps": 10.0,
    "lead_speed_mps": 10.0,
    "lead_gap_m": 25.0,
    "brake_time_s": 1000.0,
}
_STOP_OBSERVE_S = 7.0  # 10 m/s at 3 m/s^2 is 3.3 s, plus the watchdog and the hold
_SENSOR_IDS = {"wheel_speeds": (0x0B0, 0x0B2), "imu": (0x0B1,), "steering": (0x0C0,)}
_INPUT_IDS = (0x0B0, 0x0B1, 0x0B2, 0x0C0, 0x0D0, 0x0E0)


def _ns(ctx: FaultContext, after_inject_s: float) -> int:
    return ctx.inject_ns + round(after_inject_s * 1e9)


def _rules(*rules: Any) -> Callable[[FaultContext], Injection]:
    """An injection of frame rules made by ``rule(ctx)`` callables."""

    def build(ctx: FaultContext) -> Injection:
        made = [r(ctx) for r in rules]
        return Injection(
            rules=made, evidence=lambda: {"frames_injected": sum(r.done for r in made)}
        )

    return build


def _sensor_faults() -> list[LockstepFault]:
    wheels = _SENSOR_IDS["wheel_speeds"]
    sensors = (*wheels, *_SENSOR_IDS["imu"], *_SENSOR_IDS["steering"])
    common: dict[str, Any] = {
        "group": "sensor",
        "scenario": "sudden-braking",
        "overrides": FOLLOW,
        "inject_s": INJECT_S,
    }
    return [
        LockstepFault(
            fault="wheel-speed frames stop",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=_rules(lambda c: DropFrames(wheels, c.inject_ns)),
            **common,
        ),
        LockstepFault(
            fault="IMU frames stop",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=_rules(lambda c: DropFrames(_SENSOR_IDS["imu"], c.inject_ns)),
            **common,
        ),
        LockstepFault(
            fault="one wheel reads garbage",
            expected=DRIVE,
            observe_s=3.0,
            build=_rules(
                lambda c: GarbageSignal(
                    "WHEEL_SPEEDS_REAR", "WHEEL_SPEED_RL", c.inject_ns, codec=c.codec, seed=7
                )
            ),
            needs=("rejected_wheels",),
            why="three agreeing wheels out-vote one (median), the bad wheel is counted",
            **common,
        ),
        LockstepFault(
            fault="sensor frames late in 200 ms bursts",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=_rules(lambda c: LateBursts(sensors, c.inject_ns, period_ns=200_000_000)),
            why="bursts longer than the 50 ms watchdog leave the inputs stale in between",
            **common,
        ),
        LockstepFault(
            fault="sensor frames late in 30 ms bursts",
            expected=DRIVE,
            observe_s=3.0,
            build=_rules(lambda c: LateBursts(sensors, c.inject_ns, period_ns=30_000_000)),
            needs=("frames_injected",),
            why="bursts inside the 50 ms watchdog: every input stays fresh",
            **common,
        ),
        LockstepFault(
            fault="DBW kit reports a sensor fault",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=_dbw_fault,
            **common,
        ),
    ]


def _dbw_fault(ctx: FaultContext) -> Injection:
    from drive.sim.dbw import FaultCode

    # the kit latches the code itself (EcuEmulator.schedule_fault goes through the same call)
    done = {"n": 0}

    def each_step(daemon: Any, now_ns: int) -> None:
        if not done["n"]:
            ctx.world.vehicle.dbw.inject_fault(FaultCode.SENSOR)
            done["n"] = 1

    return Injection(each_step=each_step, evidence=lambda: {"dbw_faults_injected": done["n"]})


def _corrupt_faults() -> list[LockstepFault]:
    wheels_imu = (*_SENSOR_IDS["wheel_speeds"], *_SENSOR_IDS["imu"])
    window = 2.0
    common: dict[str, Any] = {
        "group": "corrupt",
        "scenario": "sudden-braking",
        "overrides": FOLLOW,
        "inject_s": INJECT_S,
        "window_s": window,
    }

    def until(c: FaultContext) -> int:
        return _ns(c, window)

    def inject_frames(make: Callable[[FaultContext], Any]) -> Callable[[FaultContext], Injection]:
        def build(ctx: FaultContext) -> Injection:
            injector = FrameInjector(ctx.channel, make(ctx), ctx.inject_ns, until(ctx))
            return Injection(
                injectors=[injector], evidence=lambda: {"frames_injected": injector.done}
            )

        return build

    drive_after = 3.0
    return [
        LockstepFault(
            fault="bad checksums (every 3rd wheel/IMU frame)",
            expected=DRIVE,
            observe_s=drive_after,
            build=_rules(lambda c: BadChecksum(wheels_imu, c.inject_ns, until(c), every=3)),
            needs=("bad_checksum",),
            **common,
        ),
        LockstepFault(
            fault="bad checksums (every 2nd wheel/IMU frame)",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=_rules(lambda c: BadChecksum(wheels_imu, c.inject_ns, until(c), every=2)),
            needs=("bad_checksum",),
            why="no two good frames in a row: the messages never become valid, the watchdog stops",
            **common,
        ),
        LockstepFault(
            fault="repeated counters (every 5th wheel/IMU frame)",
            expected=DRIVE,
            observe_s=drive_after,
            build=_rules(
                lambda c: CounterFault(
                    wheels_imu, c.inject_ns, until(c), every=5, mode="repeat", codec=c.codec
                )
            ),
            needs=("bad_counter",),
            **common,
        ),
        LockstepFault(
            fault="skipped counters (every 5th wheel/IMU frame)",
            expected=DRIVE,
            observe_s=drive_after,
            build=_rules(
                lambda c: CounterFault(
                    wheels_imu, c.inject_ns, until(c), every=5, mode="skip", codec=c.codec
                )
            ),
            needs=("bad_counter",),
            **common,
        ),
        LockstepFault(
            fault="wrong DLC (every 4th wheel/IMU frame)",
            expected=DRIVE,
            observe_s=drive_after,
            build=_rules(lambda c: WrongLength(wheels_imu, c.inject_ns, until(c), every=4)),
            needs=("wrong_dlc",),
            **common,
        ),
        LockstepFault(
            fault="unknown IDs at 5 kHz",
            expected=DRIVE,
            observe_s=drive_after,
            build=inject_frames(
                lambda c: random_frames((0x7E0, 0x7E1, 0x7E2, 0x123, 0x0B3), seed=3)
            ),
            needs=("unknown_id",),
            **common,
        ),
        LockstepFault(
            fault="random payloads on the input IDs at 6 kHz",
            expected=STOP,
            observe_s=_STOP_OBSERVE_S,
            build=inject_frames(lambda c: random_frames(_INPUT_IDS, seed=5)),
            needs=("bad_checksum",),
            why="garbage between the real frames breaks every good streak: inputs time out",
            **common,
        ),
    ]


def _planner_faults() -> list[LockstepFault]:
    out: list[LockstepFault] = []
    counts: tuple[tuple[str, int | None], ...] = (
        ("once", 1),
        ("ten times", 10),
        ("permanently", None),
    )
    for mode in ("raise", "infeasible", "overrun"):
        for label, count in counts:
            name = {
                "raise": "solver raises",
                "infeasible": "solver returns infeasible",
                "overrun": "solve overruns its deadline (0.35 s)",
            }[mode]
            # a failed solve is known one plan period after its request; ten of them end
            # within the 1 s fallback horizon (the 11th plan lands on its last tick), ten
            # overrunning solves (0.35 s each) do not
            recovers = count == 1 or (count == 10 and mode != "overrun")
            out.append(
                LockstepFault(
                    group="planner",
                    fault=f"{name} {label}",
                    expected=RECOVER if recovers else STOP,
                    scenario="sudden-braking",
                    overrides=FOLLOW,
                    inject_s=INJECT_S,
                    window_s=0.0 if count is None else count * 0.1 + 0.4,
                    observe_s=3.0 if count == 1 else _STOP_OBSERVE_S,
                    build=_planner_build(mode, count),
                    needs=("planner_overruns",) if mode == "overrun" else ("planner_failures",),
                    why=_TEN_WHY[mode] if count == 10 else "",
                )
            )
    return out


_TEN_WHY = {
    "raise": "ten failed solves (1.0 s) are not longer than the 1 s fallback horizon",
    "infeasible": "ten failed solves (1.0 s) are not longer than the 1 s fallback horizon",
    "overrun": "ten solves of 0.35 s: 3.5 s of late plans, beyond the 1 s fallback horizon",
}


def _planner_build(mode: str, count: int | None) -> Callable[[FaultContext], Injection]:
    def build(ctx: FaultContext) -> Injection:
        if mode == "overrun":
            overrun = PlannerOverrun(from_ns=ctx.inject_ns, count=count, solve_s=0.35)
            return Injection(overrun=overrun, evidence=lambda: {"faulty_solves": overrun.done})
        planner = FaultyPlanner(None, mode=mode, from_ns=ctx.inject_ns, count=count)
        return Injection(planner=planner, evidence=lambda: {"faulty_solves": planner.done})

    return build


# ------------------------------------------------------------------------------ Zenoh
def _wall_ns(now_ns: int) -> int:
    from drive.bench.scenarios import START_NS, WALL_EPOCH_NS

    return WALL_EPOCH_NS + (now_ns - START_NS)


def _obstacle(stamp_ns: int, x_m: float = 500.0) -> dict[str, Any]:
    return {
        "stamp_ns": stamp_ns,
        "obstacles": [
            {"id": "cone", "radius_m": 0.5, "trajectory": [{"t_s": 0.0, "x_m": x_m, "y_m": -8.0}]}
        ],
    }


def _hostile_payloads(stamp_ns: int) -> list[bytes]:
    ok = _obstacle(stamp_ns)
    bad_radius = json.loads(json.dumps(ok))
    bad_radius["obstacles"][0]["radius_m"] = -1.0
    extra = {**ok, "admin": True}
    return [
        b"",
        b"{",
        b"\xff\xfe\x00garbage",
        b"[]",
        b"null",
        b'"obstacles"',
        b"[" * 100_000,  # deep nesting: the JSON parser's recursion limit
        b'{"stamp_ns": 1e999, "obstacles": []}',
        json.dumps({"stamp_ns": stamp_ns, "obstacles": "all"}).encode(),
        json.dumps(bad_radius).encode(),
        json.dumps(extra).encode(),
        b'{"stamp_ns": %d, "obstacles": [{"id": "x", "radius_m": NaN, "trajectory": []}]}'
        % stamp_ns,
        json.dumps({"stamp_ns": -5, "obstacles": []}).encode(),
    ]


def _zenoh_faults() -> list[LockstepFault]:
    window = 1.0
    common: dict[str, Any] = {
        "group": "zenoh",
        "scenario": "sudden-braking",
        "overrides": FOLLOW,
        "inject_s": INJECT_S,
        "window_s": window,
        "observe_s": window + 1.5,
        "expected": DRIVE,
    }

    def submitting(
        per_step: Callable[[Any, int], list[tuple[str, bytes]]], every_ms: int = 1
    ) -> Callable[[FaultContext], Injection]:
        def build(ctx: FaultContext) -> Injection:
            sent = {"messages": 0, "bytes": 0, "wall_s": 0.0}
            end_ns = _ns(ctx, window)

            def each_step(daemon: Any, now_ns: int) -> None:
                import time

                if now_ns >= end_ns or ((now_ns - ctx.inject_ns) // 1_000_000) % every_ms:
                    return
                for topic, payload in per_step(daemon, now_ns):
                    t0 = time.perf_counter()
                    daemon.submit_input(topic, payload, now_ns)
                    sent["wall_s"] += time.perf_counter() - t0
                    sent["messages"] += 1
                    sent["bytes"] += len(payload)

            return Injection(each_step=each_step, evidence=lambda: dict(sent))

        return build

    stuck: dict[str, bytes] = {}

    def flood(daemon: Any, now_ns: int) -> list[tuple[str, bytes]]:
        # a publisher stuck in a loop: the perception's list of the injection time, 20 times
        # per ms (valid until it is older than zenoh.input_max_age_s, then stale)
        if "payload" not in stuck:
            latest = daemon.inputs.latest("input/obstacles")
            stuck["payload"] = latest.message.model_dump_json().encode()
        return [("input/obstacles", stuck["payload"])] * 20

    def hostile(_daemon: Any, now_ns: int) -> list[tuple[str, bytes]]:
        stamp = _wall_ns(now_ns)
        return [
            (topic, p)
            for p in _hostile_payloads(stamp)
            for topic in ("input/obstacles", "input/goal", "input/pose")
        ]

    def huge(_daemon: Any, now_ns: int) -> list[tuple[str, bytes]]:
        stamp = _wall_ns(now_ns)
        many = {"stamp_ns": stamp, "obstacles": [_obstacle(stamp)["obstacles"][0]] * 20_000}
        long_id = _obstacle(stamp)
        long_id["obstacles"][0]["id"] = "x" * 8_000_000
        return [
            ("input/obstacles", json.dumps(many).encode()),
            ("input/obstacles", json.dumps(long_id).encode()),
        ]

    def stale(_daemon: Any, now_ns: int) -> list[tuple[str, bytes]]:
        wall = _wall_ns(now_ns)
        return [
            ("input/obstacles", json.dumps(_obstacle(wall - 5_000_000_000, x_m=30.0)).encode()),
            ("input/obstacles", json.dumps(_obstacle(wall + 5_000_000_000, x_m=30.0)).encode()),
            ("input/goal", json.dumps({"stamp_ns": wall - 10**10, "x_m": 0, "y_m": 0,
                                       "theta_rad": math.pi}).encode()),
        ]  # fmt: skip

    outage = [
        LockstepFault(
            group="zenoh",
            fault=f"lead brakes hard during a perception outage (no obstacles for "
            f"{OUTAGE_S:.0f} s)",
            expected=STOP,
            scenario="sudden-braking",
            # the lead brakes 0.5 s into the outage, 6 m/s^2 to a standstill
            overrides={
                **FOLLOW,
                "brake_time_s": INJECT_S + 0.5,
                "brake_decel_mps2": 6.0,
                "lead_final_speed_mps": 0.0,
            },
            inject_s=INJECT_S,
            window_s=OUTAGE_S,
            observe_s=_STOP_OBSERVE_S,
            build=_perception_outage,
            needs=("obstacle_lists_withheld",),
            why="no planning request once the obstacle list is older than zenoh.input_max_age_s "
            "(0.5 s): fallback on the last plan; at safety.perception_timeout_s (1 s) the "
            "controlled stop, with the lead's braking unseen; the route goal and pose still come",
        )
    ]
    return [
        *outage,
        LockstepFault(
            fault="obstacle flood (a stuck publisher, 20 lists per ms)",
            build=submitting(flood),
            needs=("inputs_rejected",),
            why="a repeat older than the latest list is rejected (stale), never put back",
            **common,
        ),
        LockstepFault(
            fault="malformed and hostile JSON",
            build=submitting(hostile, every_ms=10),
            needs=("inputs_rejected",),
            **common,
        ),
        LockstepFault(
            fault="huge payloads (8 MB, 20000 obstacles)",
            build=submitting(huge, every_ms=100),
            needs=("inputs_rejected",),
            **common,
        ),
        LockstepFault(
            fault="stale and future timestamps",
            build=submitting(stale),
            needs=("inputs_rejected",),
            **common,
        ),
    ]


OUTAGE_S = 3.0


def _perception_outage(ctx: FaultContext) -> Injection:
    """The simulator's obstacle lists never reach the daemon for :data:`OUTAGE_S`."""
    end_ns = _ns(ctx, OUTAGE_S)
    withheld = {"obstacle_lists_withheld": 0}

    def drop(topic: str, now_ns: int) -> bool:
        if topic == "input/obstacles" and ctx.inject_ns <= now_ns < end_ns:
            withheld["obstacle_lists_withheld"] += 1
            return True
        return False

    return Injection(drop_input=drop, evidence=lambda: dict(withheld))


# ------------------------------------------------------------------------------ overrides
#: (phase, scenario, overrides, injection time): the manoeuvre's phases
PHASES: tuple[tuple[str, str, dict[str, float], float], ...] = (
    ("cruise", "sudden-braking", FOLLOW, INJECT_S),
    ("lane change", "lane-change", {}, 5.0),  # 0.5 m into the 3.5 m move, 0.2 m/s sideways
    (
        "braking",
        "sudden-braking",
        {**FOLLOW, "brake_time_s": 1.6, "brake_decel_mps2": 3.0, "lead_final_speed_mps": 3.0},
        2.3,
    ),
    (
        "standstill",
        "sudden-braking",
        {"ego_speed_mps": 0.0, "lead_speed_mps": 0.0, "lead_gap_m": 25.0, "brake_time_s": 1000.0},
        INJECT_S,
    ),
)

OVERRIDES: tuple[tuple[str, dict[str, Any]], ...] = (
    ("brake", {"brake_pedal_pct": 30.0}),
    ("accelerator", {"accel_pedal_pct": 30.0}),
    ("steering torque", {"steer_torque_nm": 5.0}),
    ("cancel", {"cancel_button": True}),
)


#: The reacting rear driver: brake-light reaction time and braking (Green 2000, "How long does
#: it take to stop?": about 0.7 s expected, 1.25 s unexpected, 1.5 s surprised).
REAR_REACTION_S = 1.0
REAR_DECEL_MPS2 = 6.0


def _rear_driver_reacts(scenario: Scenario, *, brake_lights_s: float) -> Scenario:
    """The scenario with every traffic vehicle behind the ego braking to a stop
    :data:`REAR_REACTION_S` after ``brake_lights_s`` at :data:`REAR_DECEL_MPS2`."""
    reaction = SpeedEvent(
        t_s=brake_lights_s + REAR_REACTION_S, target_speed_mps=0.0, accel_mps2=REAR_DECEL_MPS2
    )
    traffic = tuple(
        v.model_copy(update={"speed_events": (*v.speed_events, reaction)}) if v.s0_m < 0 else v
        for v in scenario.traffic
    )
    return scenario.model_copy(update={"traffic": traffic})


def _override_faults() -> list[LockstepFault]:
    out = []
    for phase, scenario, overrides, t_s in PHASES:
        for name, inputs in OVERRIDES:
            hold_s = 0.6
            out.append(
                LockstepFault(
                    group="override",
                    fault=f"{name} during {phase}",
                    expected=LONG_BLOCK if name == "accelerator" else DISENGAGE,
                    scenario=scenario,
                    overrides=overrides,
                    inject_s=t_s,
                    window_s=hold_s + 0.2,
                    observe_s=hold_s + 0.4,
                    driver=(DriverEvent(t_s=t_s, **inputs), DriverEvent(t_s=t_s + hold_s)),
                    why="the accelerator blocks longitudinal commands only"
                    if name == "accelerator"
                    else "",
                )
            )
    # the same brake override during the lane change, but the rear car's driver reacts (the
    # row above keeps the scenario's scripted rear car, which does not): the handover itself
    lane_t = next(t for phase, _, _, t in PHASES if phase == "lane change")
    out.append(
        LockstepFault(
            group="override",
            fault="brake during lane change, the rear car's driver reacts",
            expected=DISENGAGE,
            scenario="lane-change",
            overrides={},
            inject_s=lane_t,
            window_s=0.8,
            observe_s=4.0,  # until the rear car has stopped closing in
            driver=(
                DriverEvent(t_s=lane_t, brake_pedal_pct=30.0),
                DriverEvent(t_s=lane_t + 0.6),
            ),
            traffic=functools.partial(_rear_driver_reacts, brake_lights_s=lane_t),
            why=f"reaction model: the rear driver brakes {REAR_REACTION_S:.1f} s after the "
            f"ego's brake lights, at {REAR_DECEL_MPS2:.0f} m/s^2, to a stop (a surprised "
            "driver's brake-light reaction time, firm braking below an emergency stop)",
        )
    )
    # after an override and its release, a new ENGAGE press (the bench's safety driver presses
    # once amdrive is ready again) must engage again
    out.append(
        LockstepFault(
            group="override",
            fault="brake, released, new ENGAGE press",
            expected=REENGAGE,
            scenario="sudden-braking",
            overrides=FOLLOW,
            inject_s=INJECT_S,
            window_s=0.6,
            observe_s=3.0,
            driver=(
                DriverEvent(t_s=INJECT_S, brake_pedal_pct=30.0),
                DriverEvent(t_s=INJECT_S + 0.6),
            ),
        )
    )
    return out


def _integrity_faults() -> list[LockstepFault]:
    common: dict[str, Any] = {
        "group": "integrity",
        "scenario": "sudden-braking",
        "overrides": FOLLOW,
        "inject_s": INJECT_S,
        "window_s": 2.0,
        "observe_s": _STOP_OBSERVE_S,
        "expected": STOP,
        "needs": ("foreign_command_frames",),
        "why": "another node commands the car: fault command_id_seen, latched until a restart",
    }

    def second_sender(checksums: bool) -> Callable[[FaultContext], Injection]:
        def build(ctx: FaultContext) -> Injection:
            # its own codec: its own rolling counters, not the daemon's
            make = command_frames(Codec.default(), period_ns=20_000_000, checksums=checksums)
            injector = FrameInjector(ctx.channel, make, ctx.inject_ns, _ns(ctx, 2.0))
            return Injection(
                injectors=[injector], evidence=lambda: {"frames_injected": injector.done}
            )

        return build

    def replay(ctx: FaultContext) -> Injection:
        # every frame amdrive sends (commands, heartbeat, status), as a candump of it holds
        player = Replay(ctx.channel, sorted(amdrive_frame_ids(ctx.codec)), ctx.inject_ns)
        return Injection(injectors=[player], evidence=lambda: {"frames_injected": player.done})

    return [
        LockstepFault(
            fault="a second sender of the command frames at 50 Hz (good counters, checksums)",
            build=second_sender(True),
            **common,
        ),
        LockstepFault(
            fault="a second sender of the command frames at 50 Hz (bad checksums)",
            build=second_sender(False),
            **common,
        ),
        LockstepFault(
            fault="the drive's command frames replayed onto the bus (canplayer-like)",
            build=replay,
            **common,
        ),
    ]


def catalogue() -> list[LockstepFault]:
    """Every closed-loop fault, in group order."""
    return [
        *_sensor_faults(),
        *_corrupt_faults(),
        *_planner_faults(),
        *_zenoh_faults(),
        *_override_faults(),
        *_integrity_faults(),
    ]


#: ``--quick``: one fault of each group (a test-sized campaign)
QUICK: tuple[str, ...] = (
    "wheel-speed frames stop",
    "bad checksums (every 3rd wheel/IMU frame)",
    "solver raises once",
    "malformed and hostile JSON",
    "brake during cruise",
    "a second sender of the command frames at 50 Hz (good counters, checksums)",
)
