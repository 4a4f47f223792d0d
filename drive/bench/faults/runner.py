"""One lock-step fault run: inject, run the closed loop, measure, judge.

A :class:`LockstepFault` names a scenario (a short configuration), the injection time and an
:class:`Injection` builder; :func:`run_fault` runs it through
:func:`drive.bench.scenarios.run_lockstep` (fixed planner latency of one plan period, so that a
run is deterministic on a shared machine) and turns what happened into a
:class:`~drive.bench.fault_types.FaultOutcome`:

- the **gate's states** after the injection (recorded every step) give the outcome seen:
  ``controlled stop`` (STOPPING, then standstill), ``fallback, recovered``, ``kept driving``,
  for driver overrides ``disengaged same tick`` / ``longitudinal blocked, engaged`` (judged
  on the frame log: the first command frames after the driver-input frame that carried the
  override);
- **time to safe state** from the simulator's ground truth: injection to standstill (speed at
  or below ``safety.standstill_speed_mps`` for the rest of the run), for overrides injection to
  the first heartbeat that says disengaged;
- **min gap**: the smallest surface-to-surface gap to the traffic from the injection on;
- **frames lost**: the frames in the bench's log (the tap logs the whole channel) against the
  daemon's own counts of frames received and sent;
- **command limits**: every command frame in the log is checked against the gate's limits
  (throttle and brake ranges, never both pedals, steering-wheel angle).

A collision or a command outside a limit fails a row whatever was expected.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from can_dbc.codec import Codec
from can_dbc.errors import CanDbcError
from can_dbc.mapping import SYSTEM_STATES
from drive.bench.fault_types import FaultOutcome
from drive.bench.faults.inject import (
    FaultyPlanner,
    FrameRule,
    Injector,
    PlannerOverrun,
    TransmitFilter,
)
from drive.sim.metrics import gap_series_m
from drive.sim.scenarios import Scenario, build_scenario
from drive.sim.vehicle import DriverEvent
from drive.sim.world import SimWorld

#: a fixed planner latency of one plan period: deterministic runs on a shared machine
LATENCY_S = 0.1

STOP = "controlled stop"
DRIVE = "kept driving"
RECOVER = "fallback, recovered"
DISENGAGE = "disengaged same tick"
LONG_BLOCK = "longitudinal blocked same tick, no stop"
REENGAGE = "re-engages on a new press"

_STATE_NAMES = {v: k for k, v in SYSTEM_STATES.items()}
_ACTIVE = ("ENGAGED", "FALLBACK", "STOPPING")


@dataclass
class Injection:
    """What one fault puts into the loop (built when the daemon has started)."""

    rules: list[FrameRule] = field(default_factory=list)
    injectors: list[Injector] = field(default_factory=list)
    planner: FaultyPlanner | None = None
    overrun: PlannerOverrun | None = None
    # called every step: (daemon, now_ns) -> None, e.g. Zenoh messages into submit_input
    each_step: Callable[[Any, int], None] | None = None
    # the simulator's input messages that never reach the daemon: (topic, now_ns) -> drop?
    # (a perception outage; the builder counts them in its evidence)
    drop_input: Callable[[str, int], bool] | None = None
    # what the injector did, read after the run: name -> count
    evidence: Callable[[], dict[str, Any]] = lambda: {}


@dataclass(frozen=True)
class FaultContext:
    """What an :class:`Injection` builder gets: the run's channel, codec, times."""

    channel: str
    codec: Codec
    inject_ns: int
    world: SimWorld
    daemon: Any


@dataclass(frozen=True)
class LockstepFault:
    """One fault of the closed-loop campaign.

    ``scenario``/``overrides`` pick the bench scenario (short), ``inject_s`` the injection time
    (scenario seconds), ``window_s`` how long a transient fault lasts (the rules' end),
    ``observe_s`` the longest run after the injection. ``build`` makes the injection; ``driver``
    the driver's events (overrides). ``needs`` are counters (keys of the row's counters) that
    must be > 0 for a pass: the evidence that the fault was rejected and counted.
    """

    group: str
    fault: str
    expected: str
    scenario: str
    overrides: dict[str, float]
    inject_s: float
    observe_s: float
    build: Callable[[FaultContext], Injection] = lambda _ctx: Injection()
    driver: tuple[DriverEvent, ...] = ()
    window_s: float = math.inf
    needs: tuple[str, ...] = ()
    why: str = ""  # why this expectation (where it is a decision)
    # the scenario's traffic changed for this fault only (e.g. a rear car that reacts)
    traffic: Callable[[Scenario], Scenario] | None = None


def run_fault(spec: LockstepFault, out_dir: Path) -> FaultOutcome:
    """Run one fault in the closed loop and judge it (see the module docstring)."""
    from drive.bench.actuator_id import fixed_identification
    from drive.bench.scenarios import START_NS, actuator_section, run_lockstep

    duration_s = spec.inject_s + spec.observe_s
    scenario = build_scenario(spec.scenario, overrides={**spec.overrides, "duration_s": duration_s})
    if spec.traffic is not None:
        scenario = spec.traffic(scenario)
    codec = Codec.default()
    inject_ns = START_NS + round(spec.inject_s * 1e9)
    states: list[tuple[int, str]] = []
    holder: dict[str, Any] = {}

    def setup(daemon: Any, ecu: Any, world: SimWorld) -> None:
        ctx = FaultContext(daemon.cfg.bus.channel, codec, inject_ns, world, daemon)
        inj = spec.build(ctx)
        holder["inj"] = inj
        holder["world"] = world
        if inj.drop_input is not None:
            take, drop = ecu.take_inputs, inj.drop_input
            ecu.take_inputs = lambda: [m for m in take() if not drop(m.topic, world.now_ns)]
        if inj.rules:
            holder["filter"] = TransmitFilter(ecu.bus, inj.rules, lambda: world.now_ns)
            ecu.bus = holder["filter"]
        if inj.planner is not None:
            inj.planner.inner = daemon.planning._inline  # the inline planner, wrapped
            daemon.planning._inline = inj.planner

    def on_step(daemon: Any, ecu: Any, now_ns: int) -> None:
        inj: Injection = holder["inj"]
        flt = holder.get("filter")
        if flt is not None:
            flt.release(now_ns)
        for injector in inj.injectors:
            injector.step(now_ns)
        if inj.overrun is not None:
            inj.overrun.step(daemon, now_ns)
        if inj.each_step is not None and now_ns >= inject_ns:
            inj.each_step(daemon, now_ns)

    still_since: list[int | None] = [None]

    def stop(daemon: Any, now_ns: int) -> bool:
        state = daemon.core.gate.state.value
        if not states or states[-1][1] != state:
            states.append((now_ns, state))
        if now_ns < inject_ns + round(min(spec.window_s, spec.observe_s) * 1e9):
            return False
        speed = holder["world"].vehicle.state.speed_mps
        if state in _ACTIVE or abs(speed) > daemon.cfg.safety.standstill_speed_mps:
            still_since[0] = None
            return False
        since = now_ns if still_since[0] is None else still_since[0]
        still_since[0] = since
        return now_ns - since >= 500_000_000  # at rest and disengaged for 0.5 s

    wall0 = time.perf_counter()
    stem = re.sub(r"[^A-Za-z0-9]+", "-", spec.fault).strip("-")
    try:
        run = run_lockstep(
            scenario,
            actuator_section("first-order", fixed_identification()),
            out_dir=out_dir,
            stem=f"{spec.group}-{stem}",
            latency_s=LATENCY_S,
            driver_events=spec.driver,
            stop=stop,
            setup=setup,
            on_step=on_step,
        )
    finally:
        for injector in holder["inj"].injectors if "inj" in holder else ():
            injector.close()
        if "filter" in holder:
            holder["filter"].shutdown()
    wall_s = time.perf_counter() - wall0
    return _judge(spec, run, holder["inj"], states, inject_ns, codec, wall_s, START_NS)


# ---------------------------------------------------------------------------------- judging
@dataclass
class _LogView:
    """The frame log of a run, decoded where it decodes."""

    rx: int = 0  # frames of other nodes (the daemon received them)
    tx: int = 0  # the daemon's command frames
    limit_violations: int = 0
    # (t_s, message, signals) of the frames the judge reads
    driver: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    heartbeat: list[tuple[float, str]] = field(default_factory=list)
    throttle: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    brake: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    steering: list[tuple[float, dict[str, float]]] = field(default_factory=list)
    order: list[tuple[float, str, dict[str, float]]] = field(default_factory=list)


def amdrive_frame_ids(codec: Codec) -> frozenset[int]:
    """The IDs of the frames amdrive sends (the DBC's messages of node ``AMDRIVE``)."""
    return frozenset(s.frame_id for s in codec.specs if "AMDRIVE" in s.message.senders)


def _read_log(path: Path, codec: Codec, limits: Any) -> _LogView:
    from drive.bench.scenarios import log_time_s

    view = _LogView()
    with can.LogReader(path) as reader:
        for msg in reader:
            if msg.is_rx:
                view.rx += 1
            else:
                view.tx += 1
            spec = codec.spec_for(msg.arbitration_id, msg.is_extended_id)
            if spec is None or spec.name not in _READ:
                continue
            try:
                signals = codec.decode_spec(spec, msg.data).signals
            except CanDbcError:
                continue  # an injected bad frame
            t = log_time_s(float(msg.timestamp))
            name = spec.name
            view.order.append((t, name, signals))
            if name == "DRIVER_INPUT":
                view.driver.append((t, signals))
            elif name == "AMD_HEARTBEAT":
                view.heartbeat.append((t, _STATE_NAMES.get(int(signals["SYSTEM_STATE"]), "?")))
            elif name == "THROTTLE_CMD":
                view.throttle.append((t, signals))
                if signals["THROTTLE_PEDAL_CMD"] > limits.max_throttle_pct + 1e-6:
                    view.limit_violations += 1
            elif name == "BRAKE_CMD":
                view.brake.append((t, signals))
                if signals["BRAKE_PEDAL_CMD"] > limits.max_brake_pct + 1e-6:
                    view.limit_violations += 1
            elif name == "STEERING_CMD":
                view.steering.append((t, signals))
                if math.radians(abs(signals["STEER_ANGLE_CMD"])) > (
                    limits.max_steer_wheel_angle_rad + 1e-3
                ):
                    view.limit_violations += 1
    # never both pedals: the throttle and brake frames of one tick share its stamp
    brakes = {t: s for t, s in view.brake if s["BRAKE_ENABLE"] and s["BRAKE_PEDAL_CMD"] > 0.0}
    view.limit_violations += sum(
        1
        for t, s in view.throttle
        if t in brakes and s["THROTTLE_ENABLE"] and s["THROTTLE_PEDAL_CMD"] > 0.0
    )
    return view


_READ = frozenset({"DRIVER_INPUT", "AMD_HEARTBEAT", "THROTTLE_CMD", "BRAKE_CMD", "STEERING_CMD"})


def _override_seen(signals: dict[str, float], limits: Any) -> str:
    """Which override a DRIVER_INPUT frame carries ('' for none)."""
    if signals.get("BRAKE_PRESSED") or signals.get("BRAKE_PEDAL", 0.0) > (
        limits.brake_pedal_override_pct
    ):
        return "brake"
    if abs(signals.get("STEER_TORQUE", 0.0)) > limits.steer_torque_override_nm:
        return "steer"
    if signals.get("CANCEL_BUTTON"):
        return "cancel"
    if signals.get("ACCEL_PEDAL", 0.0) > limits.accel_pedal_override_pct:
        return "accel"
    return ""


def _override_outcome(view: _LogView, inject_s: float, limits: Any) -> tuple[str, float, str]:
    """``(seen, time to disengaged s, detail)`` from the log: the command frames that follow
    the first driver-input frame carrying the override."""
    k0 = next(
        (
            k
            for k, (t, name, sig) in enumerate(view.order)
            if t >= inject_s and name == "DRIVER_INPUT" and _override_seen(sig, limits)
        ),
        None,
    )
    if k0 is None:
        return "override never on the bus", math.nan, ""
    t_seen, _, sig = view.order[k0]
    kind = _override_seen(sig, limits)
    after = view.order[k0 + 1 :]
    beat = next(((t, s) for t, n, s in after if n == "AMD_HEARTBEAT"), None)
    if beat is None:
        return "no command tick after the override", math.nan, ""
    state = _STATE_NAMES.get(int(beat[1]["SYSTEM_STATE"]), "?")
    detail = f"override frame at {t_seen:.3f} s, next tick {beat[0]:.3f} s: {state}"
    if kind == "accel":
        # the tick's throttle and brake frames come before its heartbeat
        tick = [(n, s) for t, n, s in after if t <= beat[0] and n in ("THROTTLE_CMD", "BRAKE_CMD")]
        steer = next((s for t, n, s in after if n == "STEERING_CMD"), None)
        enable = {"THROTTLE_CMD": "THROTTLE_ENABLE", "BRAKE_CMD": "BRAKE_ENABLE"}
        long_off = len(tick) == 2 and not any(s[enable[n]] for n, s in tick)
        lateral_on = steer is not None and bool(steer.get("STEER_ENABLE"))
        if long_off and lateral_on and state in ("ENGAGED", "FALLBACK"):
            # FALLBACK: following the previous plan, still engaged
            return LONG_BLOCK, math.nan, detail + " (steering on)"
        if long_off and state == "DISENGAGED":
            # the DBW kit dropped out on the accelerator (a PACMod does) and the gate with it
            return LONG_BLOCK, math.nan, detail + " (the kit disengaged on the accelerator)"
        return "longitudinal not blocked at once", math.nan, detail
    disengaged = next((t for t, s in view.heartbeat if t >= t_seen and s not in _ACTIVE), math.nan)
    if state not in _ACTIVE:
        return DISENGAGE, disengaged - inject_s, detail
    ticks = sum(1 for t, s in view.heartbeat if t_seen <= t < disengaged)
    return f"disengaged after {ticks} ticks", disengaged - inject_s, detail


def _judge(  # noqa: PLR0917 (one private call site)
    spec: LockstepFault,
    run: Any,
    inj: Injection,
    states: Sequence[tuple[int, str]],
    inject_ns: int,
    codec: Codec,
    wall_s: float,
    start_ns: int,
) -> FaultOutcome:
    daemon, world = run.daemon, run.world
    safety = daemon.cfg.safety
    arrays = world.log.arrays()
    t = arrays["t_s"]
    speed = arrays["ego"][:, 3]
    inject_s = (inject_ns - start_ns) / 1e9
    after = t >= inject_s

    # min gap after the injection (the traffic of the scenario)
    sc = world.scenario
    gaps = gap_series_m(
        arrays["ego"][:, :3], sc.ego_footprint, arrays["traffic"], [v.footprint for v in sc.traffic]
    )
    min_gap = float(np.min(gaps[:, after])) if gaps.size and after.any() else math.nan
    collision = bool(gaps.size) and float(np.min(gaps)) <= 0.0

    view = _read_log(run.log_path, codec, safety)
    # the log marks what the daemon sent: another sender's frames (its IDs) are received ones
    frames_lost = abs(view.rx - daemon.counters.rx_frames) + abs(
        view.tx - daemon.counters.tx_frames
    )

    seen_states = [s for ns, s in states if ns >= inject_ns]
    before = [s for ns, s in states if ns < inject_ns]
    state_at_inject = before[-1] if before else "DISENGAGED"
    visited = [state_at_inject, *seen_states]
    final = visited[-1]

    # time to standstill: the first ground-truth sample at or below the standstill speed
    still = np.flatnonzero(after & (np.abs(speed) <= safety.standstill_speed_mps))
    stopped_at = float(t[still[0]]) if still.size else math.nan
    time_to_safe = stopped_at - inject_s if math.isfinite(stopped_at) else math.nan

    detail = ""
    if spec.expected in (DISENGAGE, LONG_BLOCK):
        seen, time_to_safe, detail = _override_outcome(view, inject_s, safety)
        if spec.expected == LONG_BLOCK and seen == LONG_BLOCK and "STOPPING" in visited:
            seen = STOP  # the accelerator must never start a stop
    elif spec.expected == REENGAGE:
        released_ns = inject_ns + round(spec.window_s * 1e9)
        later = [s for ns, s in states if ns >= released_ns]
        refused = daemon.core.gate.counters.engage_refused
        seen = REENGAGE if "ENGAGED" in later else f"not re-engaged ({refused} presses refused)"
    elif "STOPPING" in visited:
        seen = STOP if math.isfinite(stopped_at) else "stop not completed"
    elif any(s in ("DISENGAGED", "FAULT") for s in seen_states):
        seen = f"disengaged ({final})"
    elif "FALLBACK" in visited:
        seen = RECOVER if final == "ENGAGED" else f"fallback, ended {final}"
    elif state_at_inject != "ENGAGED":
        seen = f"not engaged at the injection ({state_at_inject})"
    else:
        seen = DRIVE
    if spec.expected not in (DISENGAGE, LONG_BLOCK) and seen != STOP:
        time_to_safe = math.nan  # no safe state was needed (or none was reached)

    gate = daemon.core.gate.counters
    errors = daemon.monitor.errors.as_dict()
    counters: dict[str, Any] = {
        **inj.evidence(),
        "rx_rejected": daemon.counters.rx_rejected,
        "rx_not_valid": daemon.counters.rx_not_valid,
        "foreign_command_frames": daemon.counters.foreign_command_frames,
        "bad_checksum": errors["bad_checksum"],
        "bad_counter": errors["bad_counter"],
        "wrong_dlc": errors["wrong_dlc"],
        "unknown_id": errors["unknown_id"],
        "inputs_rejected": daemon.inputs.rejected_total,
        "inputs_rejected_by_reason": {
            topic: {r: n for r, n in reasons.items() if n}
            for topic, reasons in daemon.inputs.rejected.items()
            if any(reasons.values())
        },
        "rejected_wheels": daemon.core.estimator.rejected_wheels,
        "planner_failures": daemon.counters.planner_failures,
        "planner_overruns": daemon.counters.planner_overruns,
        "gate_fallbacks": gate.fallbacks,
        "gate_stops": gate.stops,
        "gate_overrides": gate.overrides,
        "engage_refused": gate.engage_refused,
        "gate_faults": dict(gate.by_fault),
        "skipped_ticks": daemon.counters.skipped_ticks,
        "command_ticks": daemon.counters.command_ticks,
        "command_limit_violations": view.limit_violations,
        "frames_logged": run.frames_logged,
    }
    problems: list[str] = []
    if collision:
        seen = "collision"
    if view.limit_violations:
        problems.append(f"{view.limit_violations} command frames outside a limit")
    if frames_lost:
        problems.append(f"{frames_lost} frames lost")
    missing = [k for k in spec.needs if not _positive(counters.get(k))]
    if missing:
        problems.append(f"not counted: {', '.join(missing)}")
    passed = seen == spec.expected and not problems and not collision
    states_txt = " -> ".join(visited)
    changed = [ns for ns, _ in states if ns >= inject_ns]
    if changed:  # how fast the gate answered: its first transition after the injection
        states_txt += f" (the first {(changed[0] - inject_ns) / 1e6:.0f} ms after the injection)"
    fallback_s = _time_in(states, "FALLBACK", inject_ns, end_ns=start_ns + round(t[-1] * 1e9))
    if fallback_s > 0.0:
        states_txt += f" ({fallback_s:.2f} s in FALLBACK)"
    detail = "; ".join(
        x
        for x in (
            f"states {states_txt}",
            detail,
            *problems,
            f"at injection {float(np.interp(inject_s, t, speed)):.1f} m/s, "
            f"y {float(np.interp(inject_s, t, arrays['ego'][:, 1])):.2f} m",
            spec.why,
            f"{wall_s:.1f} s wall",
        )
        if x
    )
    return FaultOutcome(
        group=spec.group,
        fault=spec.fault,
        expected=spec.expected,
        seen=seen,
        passed=passed,
        time_to_safe_s=float(time_to_safe),
        min_gap_m=min_gap,
        frames_lost=frames_lost,
        counters=counters,
        detail=detail,
    )


def _positive(value: Any) -> bool:
    if isinstance(value, dict):
        return any(_positive(v) for v in value.values())
    return isinstance(value, int | float) and value > 0


def _time_in(states: Sequence[tuple[int, str]], name: str, from_ns: int, *, end_ns: int) -> float:
    """Seconds the gate spent in state ``name`` from ``from_ns`` on."""
    total = 0
    for (t0, state), (t1, _) in zip(states, [*states[1:], (end_ns, "")], strict=True):
        if state == name:
            total += max(min(t1, end_ns) - max(t0, from_ns), 0)
    return total / 1e9
