"""``amdrive bench scenarios``: the paper's scenarios in closed loop through the real stack.

One run is one scenario (:mod:`drive.sim.scenarios`) with one actuator model in the planner:

- the daemon (:class:`drive.daemon.Daemon`, planner inline) and the simulated car
  (:class:`drive.sim.ecu.EcuEmulator`: plant, DBW kit, sensors, traffic) each on their own
  python-can ``virtual`` bus on one channel, unique to the run, so every frame between them is
  a real DBC frame with counter and checksum;
- a simulated clock steps both (:data:`STEP_NS`, 1 ms: the simulator's tick and the frame
  grid), faster than real time; ``realtime=True`` paces the same loop on the monotonic clock;
- the perception objects of the simulator, the goal and the localization pose go to the daemon
  through the input validation of its Zenoh inputs (:mod:`drive.bench.scenario_inputs`),
  without a network;
- a third bus on the channel taps every frame into ``DIR/<scenario>-<actuator>-<seed>.log``
  (candump format, python-can's writer through :class:`drive.framelog.FrameLog`), stamped with
  the simulated time (seconds since the run's start), so the log replays with the run's own
  timing and ``amdrive-sysid`` fits from it.

Latency of the planner (simulated clock): a solve runs synchronously, so the simulated clock
stands still during it. The plan is nevertheless handed to the command path only once its
measured solve time (wall clock) has elapsed in simulated time after the state it was solved
from — as it would on the car, where the loop keeps commanding from the previous plan while the
planner process solves. A solve slower than the plan period therefore delays the next request
too (one solve at a time, as with the planner process).

The planner's actuator model for a run is the ``[planner.actuator]`` section built by
:func:`actuator_section`; τ comes from an :class:`ActuatorIdentification` (see there).
"""

from __future__ import annotations

import collections
import math
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drive.bench.loop_vehicle import sim_calibration, sim_steer_lookahead_s
from drive.bench.scenario_inputs import GapChoice, RouteInputs
from drive.bench.scenario_summary import run_row
from drive.config import PRODUCT_ACCEL_BOUND, DriveConfig, validate_config
from drive.framelog import FrameLog, FrameLogConfig
from drive.planner_adapter import planner_config
from drive.sim.driver import DriverModelParams, EngagePress
from drive.sim.metrics import gap_series_m, plan_tracking_m
from drive.sim.progress import progress
from drive.sim.scenarios import Scenario
from drive.sim.vehicle import DriverEvent, DriverScript
from drive.sim.world import SimWorld, WorldParams

ACTUATOR_NAMES: tuple[str, ...] = ("linear", "first-order", "tau-v")

#: the simulated clock's step: the simulator's tick, a divisor of every frame cycle
STEP_NS = 1_000_000
#: the simulated monotonic clock at the start of a run (any value > 0 works)
START_NS = 1_000_000_000_000
#: the simulated wall clock at START_NS (stamps of the input messages)
WALL_EPOCH_NS = 1_800_000_000_000_000_000

#: amdrive starts this long after the simulated car (every input frame has been sent twice)
DAEMON_START_DELAY_NS = 45_000_000
_ENGAGE_RETRY_NS = 1_000_000_000  # a press that did not take is repeated after 1 s
_ROUTE_PERIOD_NS = 50_000_000  # localization pose and route goal at 20 Hz


@dataclass(frozen=True)
class ActuatorIdentification:
    """τ of the simulated car's closed speed loop, for the ``first-order`` and ``tau-v`` models.

    ``source`` says where the numbers come from (a sysid fit on a simulated step-test log, or
    a fixed value and its origin). ``tau_v`` holds the ``[planner.actuator]`` keys of the
    ``tau-v`` model (``speed_centres_mps``, ``tau_weights_s``, ``rbf_width_mps``,
    ``tau_offset_s``) in the planner's RBF convention ``exp(-((v - c) / width)²)``.
    """

    tau_s: float
    tau_v: Mapping[str, Any]
    source: str


def actuator_section(name: str, ident: ActuatorIdentification) -> dict[str, Any]:
    """The ``[planner.actuator]`` table of a run with actuator model ``name``."""
    if name == "linear":
        return {"model": "linear"}
    if name == "first-order":
        return {"model": "first-order", "tau_s": ident.tau_s}
    if name == "tau-v":
        return {"model": "tau-v", "tau_s": ident.tau_s, **dict(ident.tau_v)}
    raise ValueError(f"--actuator: unknown model {name!r}; choose from {', '.join(ACTUATOR_NAMES)}")


def bench_config(
    channel: str,
    actuator: Mapping[str, Any],
    scenario: Scenario,
    world: WorldParams,
    *,
    aeb: bool = True,
    accel_bound: str = PRODUCT_ACCEL_BOUND,
    deadline: bool = True,
    vehicle_mapping: str | None = None,
) -> DriveConfig:
    """The daemon's config of a run: the ``virtual`` bus on ``channel``, the car's geometry
    and pedal calibration as the simulator has it (a calibrated car), the ego footprint of the
    scenario, the external pose of the bench's localization, and the run's actuator model. Zenoh
    is off: the inputs come in through :meth:`Daemon.submit_input`. ``aeb`` switches the safety
    gate's autonomous emergency braking (``safety.aeb.enabled``; on in the product);
    ``accel_bound`` is the planner's ``limits.accel_bound`` (:class:`planner.problem.Limits`:
    ``"body"`` on ``v_i - v_{i-1}``, the product's default, or ``"command"``, the paper's bound
    on ``v_c,i - v_{i-1}``). ``deadline`` keeps the product's planner deadline
    (``planner.solver.deadline_s``); off, a solve runs to its end whatever the machine's
    speed, as a run with a fixed planner latency needs to be deterministic.
    ``vehicle_mapping`` is ``vehicle.mapping``: the car's CAN contract (the simulated car
    speaks it too, :func:`run_lockstep`); ``None``: amdrive's own.

    The calibration maps are the simulated car's (:func:`drive.bench.loop_vehicle.
    sim_calibration`), not the car defaults of ``[control]``: those are a different car's, and
    on this plant their throttle map gives about a third of the acceleration it asks for, which
    made the closed speed loop ~3x slower (small-step τ 2.5 s instead of 0.9 s).
    """
    fp = scenario.ego_footprint
    plant = world.vehicle.plant
    timeouts: dict[str, float] = {}
    if vehicle_mapping is not None:
        # the input watchdogs a careful config of that car sets: 5 cycles of its messages
        from drive.daemon_support import DERIVED_TIMEOUT_CYCLES, input_cycles_s, mapped_contract

        cycles = input_cycles_s(mapped_contract(vehicle_mapping)[1])
        timeouts = {group: DERIVED_TIMEOUT_CYCLES * c for group, c in cycles.items()}
    return validate_config(
        {
            "control": {
                **sim_calibration(plant),
                "steer_lookahead_s": sim_steer_lookahead_s(plant),
            },
            "vehicle": {
                "wheelbase_m": plant.lateral.wheelbase_m,
                "steering_ratio": plant.steering.steering_ratio,
                "understeer_gradient_radpmps2": plant.understeer_gradient_radpmps2,
                "mapping": vehicle_mapping,
            },
            "bus": {"interface": "virtual", "channel": channel},
            "planner": {
                "actuator": dict(actuator),
                "limits": {"accel_bound": accel_bound},
                **({} if deadline else {"solver": {"deadline_s": None}}),
                "ego": {
                    "circle_offsets_m": [float(o) for o in fp.offsets_m],
                    "circle_radius_m": fp.radius_m,
                },
            },
            "zenoh": {"enabled": False, "external_pose": True},
            "safety": {
                "aeb": {"enabled": aeb},
                **({"input_timeouts_s": timeouts} if timeouts else {}),
            },
        },
        source="bench scenarios",
    )


@dataclass
class RunTrace:
    """The time series of a run the plots draw (ground truth every 10 ms)."""

    scenario: Scenario
    actuator: str
    seed: int
    t_s: np.ndarray
    ego: np.ndarray  # (T, 6): x, y, heading, speed, yaw rate, accel_lon
    traffic: np.ndarray  # (n, T, 4): x, y, heading, speed
    gaps_m: np.ndarray  # (n, T) surface to surface
    plan_t_s: list[float] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    plan_status: list[str] = field(default_factory=list)


@dataclass
class RunResult:
    """One run: its summary row and its trace."""

    row: dict[str, Any]
    trace: RunTrace

    @property
    def actuator_name(self) -> str:
        """The planner's actuator model of the run."""
        return str(self.row["actuator"])


def run_name(
    scenario: Scenario, actuator: str, *, aeb: bool = True, accel_bound: str = PRODUCT_ACCEL_BOUND
) -> str:
    """``<scenario>-<actuator>-<seed>``: the stem of the run's files (``-aeb-off`` appended for
    a run without the gate's emergency braking, ``-command-accel`` for the paper's acceleration
    bound on the command step instead of the product's on the body speed)."""
    stem = f"{scenario.name}-{actuator}-{scenario.seed}"
    bound = "" if accel_bound == PRODUCT_ACCEL_BOUND else f"-{accel_bound}-accel"
    return stem + ("" if aeb else "-aeb-off") + bound


#: a bench frame log's stamps: the simulated wall clock (:data:`WALL_EPOCH_NS` at the run's
#: start), seconds since 1970 as can-utils and python-can take them, the same in every run
LOG_EPOCH_S = WALL_EPOCH_NS / 1e9


def log_time_s(stamp_s: float) -> float:
    """A bench frame log's stamp as seconds since the run's start (to the microsecond the
    candump format keeps)."""
    return round((stamp_s - LOG_EPOCH_S) * 1e6) / 1e6


class _FrameTap:
    """Every frame on the channel into the frame log, stamped with the simulated wall clock,
    as the daemon's side sees the bus: the frames it sent are marked sent (``T``), every other
    frame received (``R``)."""

    def __init__(self, channel: str, path: Path, *, epoch_ns: int = WALL_EPOCH_NS) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.log = FrameLog(FrameLogConfig(path=path, max_bytes=0))
        self._sent: collections.deque[tuple[int, bytes]] = collections.deque()
        self._epoch_ns = epoch_ns

    def watch(self, bus: can.BusABC) -> None:
        """Mark what ``bus`` (the daemon's) sends as sent: each frame it sends is matched, in
        order, with the next one of the same ID and data the tap takes from the channel."""
        send = bus.send

        def sending(msg: can.Message, timeout: float | None = None) -> None:
            self._sent.append((msg.arbitration_id, bytes(msg.data)))
            try:
                send(msg, timeout)
            except BaseException:
                self._sent.pop()  # never on the channel
                raise

        bus.send = sending  # type: ignore[method-assign]

    def drain(self, now_ns: int) -> None:
        stamp = (self._epoch_ns + now_ns - START_NS) / 1e9
        while (msg := self.bus.recv(0.0)) is not None:
            msg.timestamp = stamp
            msg.channel = "can0"
            key = (msg.arbitration_id, bytes(msg.data))
            msg.is_rx = not (self._sent and self._sent[0] == key)
            if not msg.is_rx:
                self._sent.popleft()
            self.log.on_message_received(msg)

    def close(self) -> None:
        self.log.stop()
        self.bus.shutdown()


@dataclass
class LockstepRun:
    """What one lock-step run leaves: the daemon and world (their counters, the ground
    truth), the frame log and the timing."""

    daemon: Any
    world: SimWorld
    log_path: Path
    frames_logged: int
    wall_s: float
    engage_s: float  # when the safety driver first pressed ENGAGE (NaN: never ready)
    engage_presses: int


def run_lockstep(
    scenario: Scenario,
    actuator: Mapping[str, Any],
    *,
    out_dir: Path,
    stem: str,
    realtime: bool = False,
    latency_s: float | None = None,
    world_params: WorldParams | None = None,
    planner_factory: str | None = None,
    driver_events: Sequence[DriverEvent] = (),
    stop: Callable[[Any, int], bool] | None = None,
    setup: Callable[[Any, Any, SimWorld], None] | None = None,
    on_step: Callable[[Any, Any, int], None] | None = None,
    aeb: bool = True,
    accel_bound: str = PRODUCT_ACCEL_BOUND,
    log_epoch_ns: int = WALL_EPOCH_NS,
    vehicle_mapping: str | None = None,
) -> LockstepRun:
    """Daemon and simulated car in lock-step on one ``virtual`` channel (module docstring).

    ``actuator`` is the ``[planner.actuator]`` table; ``latency_s`` the planner's latency in
    simulated time (``None``: each solve's measured time, :mod:`drive.bench.lockstep`);
    ``planner_factory`` replaces the AM-MPC (the step test); ``driver_events`` are the safety
    driver's inputs (pedals, buttons; seconds after the start) beside the ENGAGE presses;
    ``stop(daemon, now_ns)`` ends the run early when it returns true (checked every step);
    ``aeb`` switches the gate's autonomous emergency braking, ``accel_bound`` is the planner's
    acceleration bound (both :func:`bench_config`); ``log_epoch_ns`` stamps the frame log's
    start (the simulated wall clock; 0: seconds since the run's start). ``vehicle_mapping``:
    the car's CAN contract (``vehicle.mapping``), which the daemon and the simulated car both
    speak; ``None``: amdrive's own.
    Fault injection (:mod:`drive.bench.faults`): ``setup(daemon, ecu, world)`` runs once the
    daemon has started, before the first step (it may replace ``ecu.bus`` by a filter on the
    car's transmit path); ``on_step(daemon, ecu, now_ns)`` runs every step once the daemon is
    up, after the car's step and the inputs, before the daemon's step.
    """
    from drive.bench.lockstep import LockstepDaemon
    from drive.daemon_support import vehicle_contract
    from drive.sim.ecu import EcuEmulator

    # the safety driver presses ENGAGE once amdrive is ready (below), not on a script
    world_params = world_params or WorldParams(engage_at_s=None)
    channel = f"amdrive-bench-{uuid.uuid4().hex[:12]}"
    # a fixed latency stands for the solve's time: the solve itself then runs to its end, so
    # that the run does not depend on the machine; with the measured latency the deadline holds
    cfg = bench_config(
        channel,
        actuator,
        scenario,
        world_params,
        aeb=aeb,
        accel_bound=accel_bound,
        deadline=latency_s is None,
        vehicle_mapping=vehicle_mapping,
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / f"{stem}.log"

    world = SimWorld(scenario, world_params, start_ns=START_NS)
    if driver_events:
        world.vehicle.driver = DriverScript([*world.vehicle.driver.events, *driver_events])
    safety = planner_config(cfg.planner, source="bench scenarios").safety
    route = RouteInputs(scenario, _horizon_s(cfg), GapChoice(safety=safety))
    clock = _SimClock(START_NS)
    tap = _FrameTap(channel, log_path, epoch_ns=log_epoch_ns)
    ecu_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    daemon_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    tap.watch(daemon_bus)
    codec, bound = vehicle_contract(cfg)  # the car speaks the contract the daemon is given
    ecu = EcuEmulator(
        ecu_bus,
        world,
        codec=codec,
        mapping=bound.mapping,
        stamp_offset_ns=WALL_EPOCH_NS - START_NS,
    )
    extra = {} if planner_factory is None else {"planner_factory": planner_factory}
    daemon = LockstepDaemon(
        cfg,
        latency_s=latency_s,
        bus=daemon_bus,
        clock_ns=clock.monotonic_ns,
        wall_clock_ns=clock.wall_ns,
        **extra,
    )
    end_ns = START_NS + round(scenario.duration_s * 1e9)
    daemon_start_ns = START_NS + DAEMON_START_DELAY_NS
    wall0 = time.perf_counter()
    next_route_ns = START_NS
    engaged_at_ns: int | None = None
    # the safety driver who drives until amdrive engages, if any, and when it presses ENGAGE
    press = EngagePress(
        world.driver_model,
        retry_ns=_ENGAGE_RETRY_NS,
        world_ns=lambda t_s: START_NS + round(t_s * 1e9),
    )
    presses = 0
    pace = _Pacer(realtime)

    def ready_now() -> bool:
        return _ready_to_engage(daemon, clock.now_ns)

    try:
        daemon.start()
        if setup is not None:
            setup(daemon, ecu, world)
        now = START_NS
        while now < end_ns:
            now += STEP_NS
            clock.now_ns = now
            pace.wait(now - START_NS)
            ecu.step(now)
            if now < daemon_start_ns:
                tap.drain(now)
                continue  # the car's ECUs are up before amdrive starts
            for message in ecu.take_inputs():
                # the simulator's obstacles; the goal is the bench's route planner's (below)
                if message.topic == "input/obstacles":
                    daemon.submit_input(message.topic, message.payload, now)
            if now >= next_route_ns:
                next_route_ns += _ROUTE_PERIOD_NS
                _publish_route(daemon, world, route, clock.wall_ns(), now)
            if on_step is not None:
                on_step(daemon, ecu, now)
            daemon.step(now)
            tap.drain(now)
            # the safety driver presses ENGAGE when amdrive is ready (a driver who drives the
            # car first waits for calm traffic and lifts off the pedals), and again after a
            # while if it did not take (a refusal: the plan went stale in between)
            if press.due(now, world.t_s(now), ready_now):
                presses += 1
                engaged_at_ns = now if engaged_at_ns is None else engaged_at_ns
                ecu.press_engage(now)
            if stop is not None and stop(daemon, now):
                break
    finally:
        daemon.close()
        ecu_bus.shutdown()
        daemon_bus.shutdown()
        tap.close()
    return LockstepRun(
        daemon=daemon,
        world=world,
        log_path=log_path,
        frames_logged=tap.log.frames,
        wall_s=time.perf_counter() - wall0,
        engage_s=math.nan if engaged_at_ns is None else (engaged_at_ns - START_NS) / 1e9,
        engage_presses=presses,
    )


def run_scenario(
    scenario: Scenario,
    actuator: str,
    ident: ActuatorIdentification,
    *,
    out_dir: Path,
    realtime: bool = False,
    latency_s: float | None = None,
    world_params: WorldParams | None = None,
    aeb: bool = True,
    accel_bound: str = PRODUCT_ACCEL_BOUND,
) -> RunResult:
    """Run one scenario with one actuator model in closed loop; write its frame log
    ``out_dir/<scenario>-<actuator>-<seed>.log``.

    Raises
    ------
    ValueError
        Unknown actuator model.
    drive.errors.DriveError
        The daemon or the simulator could not be set up.
    """
    section = actuator_section(actuator, ident)
    # the safety driver drives the car until amdrive engages (drive.sim.driver)
    world_params = world_params or WorldParams(engage_at_s=None, driver_model=DriverModelParams())
    run = run_lockstep(
        scenario,
        section,
        out_dir=out_dir,
        stem=run_name(scenario, actuator, aeb=aeb, accel_bound=accel_bound),
        realtime=realtime,
        latency_s=latency_s,
        world_params=world_params,
        aeb=aeb,
        accel_bound=accel_bound,
    )
    return _result(
        scenario=scenario,
        actuator=actuator,
        section=section,
        run=run,
        ident=ident,
        latency_s=latency_s,
        aeb=aeb,
        accel_bound=accel_bound,
    )


def _ready_to_engage(daemon: Any, now_ns: int) -> bool:
    """What the safety driver waits for before pressing ENGAGE: amdrive disengaged without a
    latched fault, following a fresh plan (its "ready" lamp)."""
    from drive.safety import SystemState

    core = daemon.core
    stamp = core.plans.stamp_ns
    return (
        core.gate.state is SystemState.DISENGAGED
        and not core.gate.faults
        and core.plans.planner_ok
        and stamp is not None
        and now_ns - stamp <= daemon.cfg.safety.plan_timeout_s * 1e9
    )


def _horizon_s(cfg: DriveConfig) -> float:
    return float(cfg.planner.get("horizon_steps", 50)) * float(cfg.planner.get("dt_s", 0.1))


class _SimClock:
    """The simulated clock: monotonic ``now_ns`` and the wall clock beside it."""

    def __init__(self, now_ns: int) -> None:
        self.now_ns = now_ns

    def monotonic_ns(self) -> int:
        return self.now_ns

    def wall_ns(self) -> int:
        return WALL_EPOCH_NS + (self.now_ns - START_NS)


class _Pacer:
    """Real-time pacing of the simulated clock (a no-op when not real time)."""

    def __init__(self, realtime: bool) -> None:
        self.realtime = realtime
        self._t0 = time.monotonic_ns()
        self.late_s = 0.0

    def wait(self, elapsed_ns: int) -> None:
        if not self.realtime:
            return
        ahead_s = (self._t0 + elapsed_ns - time.monotonic_ns()) / 1e9
        if ahead_s > 0:
            time.sleep(ahead_s)
        else:
            self.late_s = max(self.late_s, -ahead_s)


def _publish_route(
    daemon: Any, world: SimWorld, route: RouteInputs, wall_ns: int, now_ns: int
) -> None:
    """The localization pose and the route goal of ``now_ns`` into the daemon's inputs."""
    s = world.vehicle.state
    daemon.submit_input(
        "input/pose", route.pose_payload(s.x_m, s.y_m, s.heading_rad, stamp_ns=wall_ns), now_ns
    )
    goal = route.goal_payload(
        s.x_m,
        s.y_m,
        stamp_ns=wall_ns,
        speed_mps=s.speed_mps,
        traffic=world.traffic.states(world.t_s(now_ns)),
    )
    daemon.submit_input("input/goal", goal, now_ns)


def _result(
    *,
    scenario: Scenario,
    actuator: str,
    section: Mapping[str, Any],
    run: LockstepRun,
    ident: ActuatorIdentification,
    latency_s: float | None,
    aeb: bool,
    accel_bound: str,
) -> RunResult:
    daemon, world, wall_s = run.daemon, run.world, run.wall_s
    metrics = world.metrics()
    arrays = world.log.arrays()
    footprints = [v.footprint for v in scenario.traffic]
    gaps = gap_series_m(arrays["ego"][:, :3], scenario.ego_footprint, arrays["traffic"], footprints)
    solves = _solve_records(daemon)
    solve_times = [s for _, s, _ in solves]
    statuses: dict[str, int] = {}
    for _, _, status in solves:
        statuses[status] = statuses.get(status, 0) + 1
    gate = daemon.core.gate.counters
    interventions = gate.faults + gate.fallbacks + gate.stops + gate.overrides
    interventions += gate.aeb_activations
    engaged = arrays["dbw_enabled"]
    extra = {
        "aeb": aeb,
        "aeb_interventions": gate.aeb_activations,
        "accel_bound": accel_bound,
        "actuator_section": dict(section),
        "tau_source": ident.source if actuator != "linear" else None,
        "duration_s": scenario.duration_s,
        "params": scenario.params,
        "gate_interventions": interventions,
        "gate_counters": {
            "faults": gate.faults,
            "fallbacks": gate.fallbacks,
            "stops": gate.stops,
            "overrides": gate.overrides,
            "aeb_activations": gate.aeb_activations,
            "engagements": gate.engagements,
            "engage_refused": gate.engage_refused,
            "by_fault": dict(gate.by_fault),
        },
        "engage_pressed_s": run.engage_s,
        "engaged_s": _first_true_s(arrays["t_s"], engaged),
        "engage_presses": run.engage_presses,
        "latency": "measured solve time" if latency_s is None else f"fixed {latency_s} s",
        "planner_failures": daemon.counters.planner_failures,
        "planner_overruns": daemon.counters.planner_overruns,
        "plans_accepted": daemon.counters.plans_accepted,
        "plan_statuses": statuses,
        "engaged_fraction": float(np.mean(engaged)) if len(engaged) else math.nan,
        "frames_logged": run.frames_logged,
        "frame_log": str(run.log_path),
        "wall_s": wall_s,
        "realtime_factor": scenario.duration_s / wall_s if wall_s > 0 else math.nan,
    }
    extra.update(progress(scenario, arrays["t_s"], arrays["ego"], arrays["traffic"]))
    plans = [(world.t_s(stamp), *rest) for stamp, *rest in getattr(daemon, "plan_log", [])]
    extra.update(plan_tracking_m(plans, arrays["t_s"], arrays["ego"][:, :2]))
    row = run_row(
        scenario=scenario.name,
        actuator=actuator,
        seed=scenario.seed,
        randomized=scenario.randomized,
        metrics=metrics,
        solve_times_s=solve_times,
        extra=extra,
    )
    trace = RunTrace(
        scenario=scenario,
        actuator=actuator,
        seed=scenario.seed,
        t_s=arrays["t_s"],
        ego=arrays["ego"],
        traffic=arrays["traffic"],
        gaps_m=gaps,
        plan_t_s=[(t - START_NS) / 1e9 for t, _, _ in solves],
        plan_status=[status for _, _, status in solves],
        solve_ms=[s * 1e3 for s in solve_times],
    )
    return RunResult(row, trace)


def _first_true_s(t_s: np.ndarray, flags: np.ndarray) -> float:
    """When ``flags`` first holds (NaN: never)."""
    hits = np.flatnonzero(flags > 0.5)
    return float(t_s[hits[0]]) if len(hits) else math.nan


def _solve_records(daemon: Any) -> list[tuple[int, float, str]]:
    """``(request stamp ns, solve time s, status)`` of every solve of the run."""
    return list(getattr(daemon, "solve_log", []))


#: ``duration_s`` of the default short run: each scenario's event and its aftermath
SHORT_DURATIONS_S: dict[str, float] = {
    "occluded-overtake": 6.5,
    "lane-change": 6.0,
    "sudden-braking": 6.5,
    "curve": 8.0,
}


def bench_scenarios(
    names: list[str],
    actuators: list[str],
    *,
    seeds: int,
    short: bool,
    ident: ActuatorIdentification,
    duration_s: float | None = None,
    latency_s: float | None = None,
    out_dir: Path,
    realtime: bool = False,
    aeb: bool = True,
    accel_bound: str = PRODUCT_ACCEL_BOUND,
    jobs: int = 1,
    cluster: tuple[str, int | str] | None = None,
    log: Callable[[str], None] = lambda _m: None,
    on_run: Callable[[Mapping[str, Any]], None] = lambda _r: None,
) -> tuple[list[RunResult], dict[str, Any]]:
    """Every scenario x actuator model x seed; return the runs and the ``summary.json`` doc.

    ``seeds == 1`` runs the nominal scenario (seed 0); ``seeds > 1`` runs the randomized
    variants 0..K-1 of :func:`drive.sim.scenarios.scenario_variants`. ``short`` replaces each
    scenario's duration by :data:`SHORT_DURATIONS_S`, ``duration_s`` by that one value.
    ``aeb`` switches the gate's emergency braking in every run (the paper's claims are about
    the planner: measured with it off; the product's safety with it on). ``jobs > 1`` runs that
    many runs at once in a process pool (each run is independent and deterministic for a fixed
    ``latency_s``; with the measured latency, parallel runs slow each other's solves down);
    the rows keep the serial order. ``cluster`` (:func:`drive.bench.cluster.parse_target`)
    runs them as tasks on a Dask cluster instead: the frame logs come back with the rows and
    are written to ``out_dir``, and a run that failed is a row with its ``error`` (only the
    finished runs are returned as :class:`RunResult`). ``accel_bound`` is the planner's
    acceleration bound in every run (:func:`bench_config`). ``on_run`` gets each run's row as
    it finishes (a progress bar's hook; on a cluster in the order they finish).
    """
    from drive.bench.scenario_summary import distribution
    from drive.sim.scenarios import build_scenario, scenario_variants

    runs: list[tuple[Scenario, str]] = []
    for name in names:
        overrides: dict[str, float] | None = None
        if duration_s is not None:
            overrides = {"duration_s": duration_s}
        elif short:
            overrides = {"duration_s": SHORT_DURATIONS_S[name]}
        variants = (
            [build_scenario(name, seed=0, overrides=overrides)]
            if seeds == 1
            else scenario_variants(name, seeds, overrides=overrides)
        )
        runs += [(sc, act) for sc in variants for act in actuators]
    kwargs: dict[str, Any] = {
        "out_dir": out_dir, "realtime": realtime, "latency_s": latency_s, "aeb": aeb,
        "accel_bound": accel_bound,
    }  # fmt: skip

    def report(res: RunResult) -> RunResult:
        r = res.row
        log(
            f"{run_name(res.trace.scenario, res.actuator_name, aeb=aeb, accel_bound=accel_bound)}"
            f": min gap "
            f"{r['min_gap_m']:.2f} m, collision {r['collision']}, overshoot "
            f"{r['overshoot_pct']:.1f} %, AEB brakes {r['aeb_interventions']}, solve p50 "
            f"{r['solve_ms_p50']:.0f} ms, {r['wall_s']:.1f} s wall"
        )
        on_run(r)
        return res

    results: list[RunResult] = []
    rows: list[dict[str, Any]] = []
    if cluster is not None:
        from drive.bench.cluster import client_for, error_row, map_runs

        tasks = [
            (run_name(sc, act, aeb=aeb, accel_bound=accel_bound), (sc, act, ident))
            for sc, act in runs
        ]
        remote = {k: v for k, v in kwargs.items() if k != "out_dir"}
        out_dir.mkdir(parents=True, exist_ok=True)

        def arrived(task: Any) -> None:
            # the frame log to its file as it arrives, not held for the whole campaign
            if task.result is None:
                log(f"{task.name}: FAILED: {task.error}")
                on_run({"error": task.error})
                return
            path = out_dir / f"{task.name}.log"
            path.write_bytes(task.frame_log)
            task.result.row["frame_log"] = str(path)
            report(task.result)

        with client_for(cluster) as client:
            done = map_runs(client, run_scenario, tasks, remote, on_done=arrived)
        for (sc, act), task in zip(runs, done, strict=True):
            if task.result is None:
                fields = {"scenario": sc.name, "actuator": act, "seed": sc.seed, "aeb": aeb}
                rows.append(error_row(task.name, fields, task.error))
                continue
            results.append(task.result)
            rows.append(task.result.row)
    elif jobs <= 1 or len(runs) <= 1:
        results = [report(run_scenario(sc, act, ident, **kwargs)) for sc, act in runs]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        # spawn: a fresh interpreter per worker (no forked bus threads or locks)
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(runs)), mp_context=context) as pool:
            futures = [pool.submit(run_scenario, sc, act, ident, **kwargs) for sc, act in runs]
            results = [report(f.result()) for f in futures]
    if cluster is None:
        rows = [r.row for r in results]
    doc: dict[str, Any] = {
        "runs": rows,
        "distribution": distribution(rows) if seeds > 1 else [],
        "settings": {
            "scenarios": names,
            "actuators": actuators,
            "seeds": seeds,
            "short": short,
            "duration_s": duration_s,
            "realtime": realtime,
            "aeb": aeb,
            "accel_bound": accel_bound,
            "jobs": jobs,
            "cluster": None if cluster is None else f"{cluster[0]}:{cluster[1]}",
            "step_ns": STEP_NS,
            "tau_s": ident.tau_s,
            "tau_v": dict(ident.tau_v),
            "tau_source": ident.source,
            "latency": "a plan reaches the command path after its measured solve time "
            "has elapsed in simulated time"
            if latency_s is None
            else f"a plan reaches the command path {latency_s} s after its request",
        },
    }
    return results, doc
