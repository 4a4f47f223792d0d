"""Process, bus-load and frame-log faults with real processes (groups ``process``, ``bus-load``,
``logs`` of ``amdrive bench faults``).

The simulated car (``amdrive sim``) and the daemon (``amdrive run``) run as two processes on a
``udp_multicast`` bus of their own (a fresh group and port; the sandbox has no SocketCAN), the
daemon's inputs (obstacles, goal) over Zenoh on loopback, as on a bench. A third participant,
:class:`~drive.bench.process_harness.BusObserver`, records what really went over the bus. The
safety driver is the simulator's: ``SIGUSR1`` makes it press ENGAGE (a new press each time).

One campaign, in this order, on one simulated car (the scenario ``sudden-braking`` with the
lead never braking: a car to follow at 15 m/s):

1. daemon 1 engaged and driving; a quiet window, then foreign traffic filling 100 % of
   500 kbit/s (:mod:`drive.bench.busload_flood`, its own process); then SIGTERM. Read: every
   frame of the vehicle's messages the daemon got (rolling counters in its log, its monitor's
   counts, the observer's record), the command period (heartbeat send stamps in its log),
   the log against its own counters and the observer, the neutral frames at the end, exit 0.
2. daemon 2 engaged and driving, then SIGKILL. Read from the simulator's ground truth (its exit
   JSON, ``CLOCK_MONOTONIC``): kill to the DBW kit's timeout stop (ENABLED -> STOPPING) and to
   standstill; from the log: what a kill lost (the tail since the last flush, no holes).
3. daemon 3 started 2 s after the kill (``RestartSec=2s`` of ``deploy/amdrive.service``) with
   daemon 2's config and log path: its start must keep daemon 2's log; it must not engage
   without a new ENGAGE press however long it runs, and must engage after one.

Every child is killed in ``finally``; every wait has a bound.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from can_dbc.codec import Codec
from drive.bench.fault_types import FaultOutcome
from drive.bench.process_harness import (
    BusObserver,
    Child,
    counter_losses,
    free_port,
    in_order,
    missing,
    period_jitter,
    read_log,
    read_log_file,
    toml_text,
    wait_until,
)
from drive.framelog import log_files, rotated_files
from sysid.files import write_atomic

NEUTRAL_ROUNDS = 5  # drive.daemon.NEUTRAL_ROUNDS (not imported: no daemon in this process)
COMMAND_PERIOD_S = 0.02
JITTER_TARGET_MS = 2.0
REALTIME_PRIORITY = 50  # deploy/car.toml [realtime] priority
RESTART_SEC_S = 2.0  # deploy/amdrive.service RestartSec
_ENGAGED = 1.0  # SYSTEM_STATE value of ENGAGED
_COMMAND_IDS = frozenset({0x100, 0x101, 0x102, 0x110, 0x111})


@dataclass(frozen=True)
class Timing:
    """How long each phase lasts (``quick`` for tests)."""

    quiet_s: float
    load_s: float
    drive_s: float
    restart_window_s: float
    flush_s: float
    start_timeout_s: float = 90.0

    @classmethod
    def of(cls, quick: bool) -> Timing:
        if quick:
            return cls(quiet_s=2.0, load_s=4.0, drive_s=2.0, restart_window_s=3.0, flush_s=1.0)
        return cls(quiet_s=5.0, load_s=10.0, drive_s=3.0, restart_window_s=6.0, flush_s=1.0)


@dataclass
class _Net:
    group: str
    udp_port: int
    daemon_zenoh: int
    sim_zenoh: int

    @classmethod
    def fresh(cls) -> _Net:
        pid = os.getpid()
        return cls(
            group=f"239.74.{(pid >> 8) & 0xFF}.{pid & 0xFF or 1}",
            udp_port=free_port(),
            daemon_zenoh=free_port(),
            sim_zenoh=free_port(),
        )


def udp_bus(net: _Net) -> dict[str, Any]:
    """The ``[bus]`` table of both processes on this campaign's ``udp_multicast`` group."""
    return {"interface": "udp_multicast", "channel": net.group, "udp_port": net.udp_port}


def sim_config(bus: dict[str, Any], *, daemon_zenoh: int, sim_zenoh: int) -> dict[str, Any]:
    """``amdrive sim``'s config: a lead at 15 m/s that never brakes, 35 m ahead (centres):
    outside the car's following distance (about 21 m at 15 m/s, planner.safety), so the car
    follows it from the start; ENGAGE only on SIGUSR1."""
    return {
        "scenario": "sudden-braking",
        "seed": 0,
        "engage_on_request": False,
        "overrides": {"brake_time_s": 1.0e5, "lead_gap_m": 35.0},
        "bus": dict(bus),
        "zenoh": {
            "listen": [f"tcp/127.0.0.1:{sim_zenoh}"],
            "connect": [f"tcp/127.0.0.1:{daemon_zenoh}"],
        },
    }


def daemon_config(
    bus: dict[str, Any],
    *,
    zenoh_port: int,
    log_path: Path,
    flush_s: float,
    max_bytes: int,
    realtime: bool = True,
) -> dict[str, Any]:
    """``amdrive run``'s config: the simulated car calibrated as a bench engineer would
    (:func:`drive.bench.loop_vehicle.bench_config`: pedal maps, geometry, the IMU's yaw-rate
    bias), the scenario's ego footprint, the bus and Zenoh of this campaign, a text frame log,
    and ``[realtime]`` as ``deploy/car.toml`` has it (SCHED_FIFO 50, the planner not, no
    pinning) unless ``realtime`` is false."""
    from drive.bench.actuator_id import fixed_identification
    from drive.bench.loop_vehicle import bench_config
    from drive.sim.scenarios import build_scenario
    from drive.sim.world import SimWorld, WorldParams

    scenario = build_scenario("sudden-braking", seed=0, randomize=False, overrides={})
    car = SimWorld(scenario, WorldParams(), start_ns=0).vehicle
    data: dict[str, Any] = bench_config(car).model_dump(mode="json")
    footprint = scenario.ego_footprint
    data["vehicle"]["id"] = "bench"
    data["bus"] = dict(bus)
    data["planner"] = {
        "actuator": {"model": "first-order", "tau_s": fixed_identification().tau_s},
        "ego": {
            "circle_offsets_m": [float(o) for o in footprint.offsets_m],
            "circle_radius_m": footprint.radius_m,
        },
    }
    data["zenoh"] = {
        "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
        "multicast_scouting": False,
        "external_pose": True,  # the simulator publishes its localization pose
    }
    data["realtime"] = {"enabled": realtime, "priority": REALTIME_PRIORITY}
    data["logging"] = {
        "level": "INFO",
        "frame_log_path": str(log_path),
        "frame_log_format": "log",
        "rotation_max_bytes": max_bytes,
        "rotation_keep": 1000,
        "frame_log_flush_s": flush_s,
    }
    return data


@dataclass
class _Daemon:
    child: Child
    log_path: Path
    config: Path
    engaged_ns: int | None = None
    presses: int = 0
    notes: dict[str, Any] = field(default_factory=dict)


def fresh_log(path: Path) -> None:
    """Delete the frame log at ``path`` and its rotated files, left by an earlier campaign in
    the same folder: the daemon keeps an earlier run's log (rotated away), and this campaign
    judges the files of its own run only."""
    for old in log_files(path):
        old.unlink()


class ProcessCampaign:
    """The three phases of the module docstring; :meth:`run` returns the outcome rows."""

    def __init__(self, out_dir: Path, *, quick: bool, realtime: bool = True) -> None:
        self.out = out_dir
        self.realtime = realtime
        self.out.mkdir(parents=True, exist_ok=True)
        self.timing = Timing.of(quick)
        self.net = _Net.fresh()
        self.codec = Codec.default()
        self.children: list[Child] = []
        self.sim: Child | None = None
        self.bus: can.BusABC | None = None
        self.observer: BusObserver | None = None
        self.rows: list[FaultOutcome] = []
        self.record: dict[str, Any] = {"net": vars(self.net), "timing": vars(self.timing)}

    # ------------------------------------------------------------------ plumbing
    def _teardown(self) -> None:
        """Stop every child (newest first), the bus observer and the bench's own bus."""
        for child in reversed(self.children):
            child.stop()
        if self.observer is not None:
            self.observer.close()
        if self.bus is not None:
            self.bus.shutdown()

    def _child(self, name: str, *args: str) -> Child:
        child = Child.amdrive(name, self.out, *args)
        self.children.append(child)
        return child

    def _obs(self) -> BusObserver:
        if self.observer is None:
            raise RuntimeError("the bus observer is not running")
        return self.observer

    def _frames_from(self, ids: frozenset[int], since_ns: int) -> list[Any]:
        return [s for s in self._obs().snapshot() if s.frame_id in ids and s.mono_ns >= since_ns]

    def _start_daemon(self, name: str, log_path: Path | None = None) -> _Daemon:
        log_path = log_path or self.out / name / "frames.log"
        fresh_log(log_path)
        config = self.out / f"{name}.toml"
        # daemon 1 rotates every 64 KiB (about 1.5 s of this bus): rotation is part of its test
        max_bytes = 64 * 1024 if name == "daemon1" else 64 * 1024 * 1024
        data = daemon_config(
            udp_bus(self.net), zenoh_port=self.net.daemon_zenoh, log_path=log_path,
            flush_s=self.timing.flush_s, max_bytes=max_bytes, realtime=self.realtime,
        )  # fmt: skip
        config.write_text(toml_text(data))
        return _Daemon(self._child(name, "run", "--config", str(config)), log_path, config)

    def _restart(self, name: str, previous: _Daemon) -> _Daemon:
        """A new process with the same config and log path (what systemd restarts)."""
        return _Daemon(
            self._child(name, "run", "--config", str(previous.config)),
            previous.log_path,
            previous.config,
        )

    def _heartbeats_since(self, since_ns: int) -> list[dict[str, float]]:
        out = []
        codec = self.codec
        for s in self._frames_from(frozenset({0x110}), since_ns):
            out.append(codec.decode(s.frame_id, s.data).signals)
        return out

    def _engage(self, d: _Daemon, timeout_s: float) -> bool:
        """Press ENGAGE (SIGUSR1 to the simulator) every 1.5 s until gate and kit are engaged."""
        obs = self._obs()
        sim = self.sim
        if sim is None:
            raise RuntimeError("no simulator")
        started = d.child.started_ns
        if not wait_until(
            lambda: (
                obs.value("AMD_HEARTBEAT", "SYSTEM_STATE", started) is not None
                or not d.child.alive()
            ),
            timeout_s,
        ):
            return False
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and d.child.alive():
            pressed = sim.signal(signal.SIGUSR1)
            d.presses += 1
            if wait_until(functools.partial(self._engaged_since, pressed), 1.5):
                d.engaged_ns = time.monotonic_ns()
                return True
        return False

    def _engaged_since(self, since_ns: int) -> bool:
        obs = self._obs()
        return (
            obs.value("AMD_HEARTBEAT", "SYSTEM_STATE", since_ns) == _ENGAGED
            and obs.value("DBW_STATUS", "DBW_ENABLED", since_ns) == 1.0
        )

    def _speed_mps(self) -> float:
        obs = self._obs()
        recent = time.monotonic_ns() - 100_000_000
        values = [
            obs.value("WHEEL_SPEEDS_FRONT", s, recent) for s in ("WHEEL_SPEED_FL", "WHEEL_SPEED_FR")
        ]
        finite = [v for v in values if v is not None and math.isfinite(v)]
        return sum(finite) / len(finite) / 3.6 if finite else math.nan

    def _start_sim(self, name: str) -> bool:
        """A fresh simulated car (15 m/s behind its lead); whether its frames arrive."""
        sim_toml = self.out / "sim.toml"
        cfg = sim_config(
            udp_bus(self.net), daemon_zenoh=self.net.daemon_zenoh, sim_zenoh=self.net.sim_zenoh
        )
        sim_toml.write_text(toml_text(cfg))
        self.sim = self._child(name, "sim", "--config", str(sim_toml))
        started = self.sim.started_ns
        return wait_until(
            lambda: self._obs().value("DBW_STATUS", "DBW_ENABLED", started) is not None, 60.0
        )

    def _stop_sim(self) -> dict[str, Any] | None:
        if self.sim is None:
            return None
        self.sim.stop()
        truth = self.sim.last_json()
        self.record[self.sim.name] = truth
        return truth

    # ------------------------------------------------------------------ the campaign
    def run(self) -> list[FaultOutcome]:
        """Run the phases; every child process is gone when this returns."""
        try:
            self.bus = can.Bus(
                interface="udp_multicast", channel=self.net.group, port=self.net.udp_port
            )
        except (OSError, can.CanError) as e:
            return [self._not_run(g, f"udp_multicast unavailable here: {e}") for g in _GROUPS]
        killed: _Daemon | None = None
        truth: dict[str, Any] | None = None
        try:
            self.observer = BusObserver(self.bus, self.codec)
            if not self._start_sim("sim1"):
                return [self._not_run(g, "the simulator sent no frames") for g in _GROUPS]
            self._phase_load_and_sigterm()
            self._stop_sim()
            # a fresh car at speed for the kill (the first one may stand braked by its kit)
            if self._start_sim("sim2"):
                killed = self._phase_sigkill()
                if killed is not None:
                    self._phase_restart(killed)
            truth = self._stop_sim()
        finally:
            self._teardown()
        if killed is not None:
            self._sigkill_row(killed, truth)
        self._write_rows("process_faults.json")
        return self.rows

    def _write_rows(self, name: str) -> None:
        """The rows and the raw record as ``out/name``, written atomically (a killed campaign
        leaves the previous file or none, never half of one)."""
        text = json.dumps(
            {"faults": [r.to_json() for r in self.rows], "record": self.record},
            indent=2,
            default=str,
        )
        write_atomic(self.out / name, text)

    def _not_run(self, group: str, why: str) -> FaultOutcome:
        return FaultOutcome(group, "(all)", "run", f"not run: {why}", False)

    # ------------------------------------------------------------------ phase 1
    def _phase_load_and_sigterm(self) -> None:
        t = self.timing
        d = self._start_daemon("daemon1")
        if not self._engage(d, t.start_timeout_s):
            self.rows.append(self._failed_start("bus-load", d))
            d.child.stop()
            return
        quiet_from = time.time()
        time.sleep(t.quiet_s)
        quiet_to = time.time()
        foreign0 = self._obs().foreign
        flood = Child(
            "flood",
            [sys.executable, "-m", "drive.bench.busload_flood", "--channel", self.net.group,
             "--port", str(self.net.udp_port), "--duration", str(t.load_s + 30.0)],
            self.out,
        )  # fmt: skip
        self.children.append(flood)
        wait_until(lambda: self._obs().foreign > foreign0 + 100, 20.0)
        load_from = time.time()
        time.sleep(t.load_s)
        load_to = time.time()
        foreign = self._obs().foreign - foreign0
        flood.stop()
        flood_stats = flood.last_json() or {}
        time.sleep(0.3)
        still_engaged = self._engaged_since(time.monotonic_ns() - 100_000_000)
        term_ns = d.child.signal(signal.SIGTERM)
        status = d.child.wait(30.0)
        exited_ns = time.monotonic_ns()
        if status is None:
            d.child.stop()
        summary = d.child.exit_summary() or {}
        err = d.child.stderr()
        frames = read_log(d.log_path)
        self.record["daemon1"] = {
            "status": status, "summary": summary, "flood": flood_stats,
            "foreign_seen_by_observer": foreign, "presses": d.presses,
            "sigterm_to_exit_s": (exited_ns - term_ns) / 1e9,
            "log_files": [p.name for p in rotated_files(d.log_path)] + [d.log_path.name],
        }  # fmt: skip
        self._bus_load_rows(
            d=d, frames=frames, summary=summary, quiet=(quiet_from, quiet_to),
            load=(load_from, load_to), flood=flood_stats, foreign=foreign,
            still_engaged=still_engaged,
        )  # fmt: skip
        self._sigterm_rows(
            d=d, frames=frames, summary=summary, status=status, err=err, term_ns=term_ns
        )

    def _failed_start(self, group: str, d: _Daemon) -> FaultOutcome:
        tail = d.child.stderr().strip().splitlines()[-3:]
        return FaultOutcome(
            group, f"{d.child.name}: engage", "engaged", "never engaged", False,
            detail=f"presses {d.presses}; stderr tail: {' | '.join(tail)}",
        )  # fmt: skip

    def _split(self, frames: list[can.Message]) -> tuple[list[can.Message], list[can.Message]]:
        rx = [m for m in frames if m.arbitration_id not in _COMMAND_IDS]
        tx = [m for m in frames if m.arbitration_id in _COMMAND_IDS]
        return rx, tx

    def _bus_load_rows(
        self,
        *,
        d: _Daemon,
        frames: list[can.Message],
        summary: dict[str, Any],
        quiet: tuple[float, float],
        load: tuple[float, float],
        flood: dict[str, Any],
        foreign: int,
        still_engaged: bool,
    ) -> None:
        rx, tx = self._split(frames)
        in_load = [m for m in rx if load[0] <= m.timestamp <= load[1]]
        lost_load = counter_losses(in_load, self.codec)
        lost_all = counter_losses(rx, self.codec)
        monitor = summary.get("monitor", {})
        # what the observer saw the car send during the load window, against the daemon's log
        seen = [
            (s.frame_id, s.data)
            for s in self._obs().snapshot()
            if s.frame_id not in _COMMAND_IDS and load[0] + 0.05 <= s.stamp_s <= load[1] - 0.05
        ]
        not_logged = missing(seen, [(m.arbitration_id, bytes(m.data)) for m in in_load])
        lost = sum(lost_load.values())
        plan = flood.get("plan", {})
        achieved = (
            flood.get("frames_per_s", 0.0) * plan.get("bits_per_frame", 0.0)
            + plan.get("dbc_bits_per_s", 0.0)
        ) / plan.get("bitrate", 1)
        counters = {
            "achieved_load": achieved,
            "vehicle_frames_in_load_window": len(in_load),
            "foreign_frames_seen_by_observer": foreign,
            "flood": flood,
            "counter_gaps_load_window": lost_load,
            "counter_gaps_whole_run": lost_all,
            "observer_frames_not_in_log": not_logged,
            "monitor": monitor,
        }
        self.rows.append(
            FaultOutcome(
                "bus-load",
                "foreign traffic at 100 % of 500 kbit/s (udp_multicast)",
                "bus >= 99 % loaded; no relevant frame missed; still engaged",
                f"bus {achieved:.0%} loaded; {lost} vehicle frames missed of {len(in_load)}, "
                f"{not_logged} seen on the bus but not logged; "
                f"{'still engaged' if still_engaged else 'NOT engaged'}",
                achieved >= 0.99 and lost == 0 and not_logged == 0 and still_engaged,
                frames_lost=lost + not_logged,
                counters=counters,
                detail=f"flood {flood.get('frames_per_s', math.nan):.0f} frames/s (planned "
                f"{plan.get('frames_per_s', math.nan):.0f}) for "
                f"{flood.get('elapsed_s', math.nan):.1f} s; on udp_multicast every foreign "
                "frame reaches each process and is filtered in Python (SocketCAN filters in "
                "the kernel)",
            )
        )
        beats = [m.timestamp for m in tx if m.arbitration_id == 0x110]
        quiet_j = period_jitter([s for s in beats if quiet[0] <= s <= quiet[1]], COMMAND_PERIOD_S)
        load_j = period_jitter([s for s in beats if load[0] <= s <= load[1]], COMMAND_PERIOD_S)
        p99 = load_j.get("lateness_ms_p99", math.nan)
        rt = summary.get("realtime")
        if not self.realtime:
            rt_text = "no RT priority ([realtime] off)"
        elif not rt:
            rt_text = "[realtime] on, the daemon reported nothing"
        elif rt.get("fifo"):
            rt_text = f"control loop at SCHED_FIFO {REALTIME_PRIORITY}" + (
                ", planner too" if rt.get("planner_fifo") else ", planner not"
            )
        else:
            rt_text = f"SCHED_FIFO refused: {'; '.join(rt.get('refused', []))}"
        self.rows.append(
            FaultOutcome(
                "bus-load",
                "command period jitter under 100 % bus load",
                f"p99 lateness <= {JITTER_TARGET_MS} ms on the 20 ms grid",
                f"p99 {p99:.2f} ms (quiet {quiet_j.get('lateness_ms_p99', math.nan):.2f} ms), "
                f"max {load_j.get('lateness_ms_max', math.nan):.2f} ms, "
                f"{load_j.get('skipped', 0):.0f} periods skipped",
                p99 <= JITTER_TARGET_MS,
                counters={
                    "load": load_j,
                    "quiet": quiet_j,
                    "late_ticks": summary.get("counters", {}).get("late_ticks"),
                    "realtime": rt,
                },
                detail="heartbeat send stamps of the daemon's log (wall clock after send); "
                f"{rt_text}; shared 2-core machine",
            )
        )

    def _sigterm_rows(
        self,
        *,
        d: _Daemon,
        frames: list[can.Message],
        summary: dict[str, Any],
        status: int | None,
        err: str,
        term_ns: int,
    ) -> None:
        rx, tx = self._split(frames)
        c = summary.get("counters", {})
        tail = tx[-5 * NEUTRAL_ROUNDS :]
        neutral = len(tail) == 5 * NEUTRAL_ROUNDS
        for msg in tail:
            signals = self.codec.decode(msg.arbitration_id, msg.data).signals
            for name in ("THROTTLE_ENABLE", "BRAKE_ENABLE", "STEER_ENABLE", "ENABLE_REQUEST"):
                neutral &= signals.get(name, 0) == 0
            neutral &= signals.get("SYSTEM_STATE", 0) == 0
        clean = status == 0 and "Traceback" not in err and bool(summary)
        self.rows.append(
            FaultOutcome(
                "process",
                "SIGTERM of the engaged daemon",
                f"orderly stop: {NEUTRAL_ROUNDS} rounds of neutral frames, exit 0, log complete",
                f"exit {status}; neutral tail {'yes' if neutral else 'NO'}; "
                f"{'no traceback' if 'Traceback' not in err else 'TRACEBACK'}",
                clean and neutral,
                counters={"tx_frames": c.get("tx_frames"), "rx_frames": c.get("rx_frames")},
            )
        )
        # the log against the daemon's own counts and the observer's record of its frames
        rx_gap = (c.get("rx_frames") or 0) - len(rx)
        tx_gap = (c.get("tx_frames") or 0) - len(tx)
        first = frames[0].timestamp if frames else math.inf
        sent_seen = [
            (s.frame_id, s.data)
            for s in self._obs().snapshot()
            if s.frame_id in _COMMAND_IDS and s.stamp_s >= first and s.mono_ns >= d.child.started_ns
        ]
        tx_not_logged = missing(sent_seen, [(m.arbitration_id, bytes(m.data)) for m in tx])
        tx_counter = counter_losses(tx, self.codec)
        rx_order = in_order([m.timestamp for m in rx])
        files = len(rotated_files(d.log_path)) + 1
        lost = abs(rx_gap) + abs(tx_gap) + tx_not_logged + sum(tx_counter.values())
        self.rows.append(
            FaultOutcome(
                "logs",
                "frame log under bus load, after SIGTERM, across rotation",
                "every frame received and sent in the log, in order",
                f"logged {len(rx)} received / {len(tx)} sent vs counted {c.get('rx_frames')} / "
                f"{c.get('tx_frames')}; {tx_not_logged} sent frames on the bus not logged; "
                f"{files} files, received stamps {'in order' if rx_order else 'OUT OF ORDER'}",
                lost == 0 and rx_order and files > 1,
                frames_lost=lost,
                counters={
                    "frames_logged": summary.get("frames_logged"),
                    "tx_counter_gaps": tx_counter,
                    "files": files,
                    "sigterm_to_exit_s": (time.monotonic_ns() - term_ns) / 1e9,
                },
                detail="rotation every 64 KiB; the files concatenate (rotated by sequence, then "
                "the current) with contiguous rolling counters",
            )
        )

    # ------------------------------------------------------------------ phase 2
    def _phase_sigkill(self) -> _Daemon | None:
        t = self.timing
        d = self._start_daemon("daemon2")
        # kill while engaged and driving: when the drive ended early (the kit timed out on
        # frames a loaded machine delayed, or the gate stopped), engage again first, counted
        kit_stops = -1
        engaged = False
        while kit_stops < 3 and d.child.alive():
            kit_stops += 1
            if not self._engage(d, t.start_timeout_s):
                break
            time.sleep(t.drive_s)
            if self._engaged_since(time.monotonic_ns() - 60_000_000):
                engaged = True
                break
        d.notes["re_engagements_before_kill"] = kit_stops
        if not engaged:
            self.rows.append(self._failed_start("process", d))
            d.child.stop()
            return None
        speed = self._speed_mps()
        kill_wall = time.time()
        kill_ns = d.child.signal(signal.SIGKILL)
        status = d.child.wait(10.0)
        d.notes.update(kill_ns=kill_ns, kill_wall=kill_wall, speed_at_kill_mps=speed,
                       status=status)  # fmt: skip
        size_before = d.log_path.stat().st_size if d.log_path.exists() else -1
        d.notes["log_bytes_at_kill"] = size_before
        # systemd restarts it RestartSec later
        time.sleep(max(RESTART_SEC_S - (time.monotonic_ns() - kill_ns) / 1e9, 0.0))
        return d

    def _sigkill_log_row(self, d: _Daemon, kept: Path | None) -> None:
        n = d.notes
        if kept is None:
            self.rows.append(
                FaultOutcome("logs", "frame log after SIGKILL", "kept", "log missing", False)
            )
            return
        frames = read_log_file(kept)
        kill_wall = n["kill_wall"]
        last = frames[-1].timestamp if frames else math.nan
        first = frames[0].timestamp if frames else math.nan
        logged = [(m.arbitration_id, bytes(m.data)) for m in frames]
        seen = [
            (s.frame_id, s.data, s.stamp_s)
            for s in self._obs().snapshot()
            if s.mono_ns >= d.child.started_ns and first + 0.05 <= s.stamp_s <= kill_wall
        ]
        # frames on the bus up to the last logged one must all be there (no holes)
        holes = missing([(i, b) for i, b, st in seen if st <= last - 0.05], logged)
        tail = missing([(i, b) for i, b, st in seen if st > last - 0.05], logged)
        window = kill_wall - last
        bound = self.timing.flush_s
        self.rows.append(
            FaultOutcome(
                "logs",
                "frame log after SIGKILL",
                f"everything up to the last flush (at most {bound:.1f} s before the kill) kept",
                f"{len(frames)} frames kept; {holes} missing before the last logged frame, "
                f"{tail} in the lost tail of {window * 1e3:.0f} ms",
                holes == 0 and window <= bound + 2 * COMMAND_PERIOD_S,
                frames_lost=holes + tail,
                counters={
                    "tail_lost_s": window,
                    "flush_interval_s": bound,
                    "bytes_at_kill": n.get("log_bytes_at_kill"),
                    "bytes_kept": kept.stat().st_size,
                },
                detail="bound: frames since the last flush_interval_s flush, at most one 8 KiB "
                "file buffer (~160 .log lines); configurable as logging.frame_log_flush_s",
            )
        )

    # ------------------------------------------------------------------ phase 3
    def _phase_restart(self, killed: _Daemon) -> None:
        t = self.timing
        before = set(rotated_files(killed.log_path))
        d = self._restart("daemon3", killed)
        kept: Path | None = None
        if wait_until(lambda: len(set(rotated_files(killed.log_path)) - before) == 1, 60.0):
            (kept,) = set(rotated_files(killed.log_path)) - before
        ok = wait_until(lambda: bool(self._heartbeats_since(d.child.started_ns)), t.start_timeout_s)
        if ok:
            first_beat_ns = time.monotonic_ns()
            # the new daemon runs with the car ready: no press, so no engagement, however long
            time.sleep(t.restart_window_s)
            beats = self._heartbeats_since(d.child.started_ns)
            dbw_enabled = [
                self.codec.decode(s.frame_id, s.data).signals.get("DBW_ENABLED")
                for s in self._frames_from(frozenset({0x0E0}), first_beat_ns)
            ]
            engaged_unasked = any(b.get("SYSTEM_STATE") == _ENGAGED for b in beats)
            requested = any(b.get("ENABLE_REQUEST") == 1 for b in beats)
            kit_on = any(v == 1 for v in dbw_enabled)
            re_engaged = self._engage(d, 20.0)
            self.rows.append(
                FaultOutcome(
                    "process",
                    "restart by systemd semantics (new daemon after SIGKILL)",
                    "no engagement until a new ENGAGE press; engages after one",
                    f"{len(beats)} heartbeats over {t.restart_window_s:.0f} s without a press: "
                    f"{'ENGAGED' if engaged_unasked else 'never engaged'}, enable request "
                    f"{'SENT' if requested else 'never sent'}, kit "
                    f"{'ENABLED' if kit_on else 'stayed off'}; after the press: "
                    f"{'engaged' if re_engaged else 'NOT engaged'} ({d.presses} presses)",
                    not (engaged_unasked or requested or kit_on) and re_engaged,
                    counters={
                        "heartbeats_unpressed": len(beats),
                        "engaged_unpressed": engaged_unasked,
                        "enable_request_unpressed": requested,
                        "kit_enabled_unpressed": kit_on,
                        "engaged_after_press": re_engaged,
                        "presses": d.presses,
                        "refusals": refusals(d.child.stderr()),
                    },
                )
            )
            time.sleep(0.5)
        else:
            self.rows.append(self._failed_start("process", d))
        status = d.child.stop()
        self.record["daemon3"] = {"status": status, "summary": d.child.exit_summary()}
        self._sigkill_log_row(killed, kept)

    # ------------------------------------------------------------------ the car's side
    def _sigkill_row(self, killed: _Daemon, truth: dict[str, Any] | None) -> None:
        n = killed.notes
        kill_ns = n["kill_ns"]
        if truth is None:
            self.rows.append(
                FaultOutcome(
                    "process",
                    "SIGKILL of the engaged daemon",
                    "the kit's own timeout brakes the car",
                    "no simulator output",
                    False,
                )
            )
            return
        stops = [
            tr for tr in truth["dbw_transitions"]
            if tr["mono_ns"] >= kill_ns and tr["to"] == "STOPPING"
        ]  # fmt: skip
        still = [s for s in truth["standstill"] if s["mono_ns"] >= kill_ns]
        brake_s = (stops[0]["mono_ns"] - kill_ns) / 1e9 if stops else math.nan
        stop_s = (still[0]["mono_ns"] - kill_ns) / 1e9 if still else math.nan
        reason = stops[0]["reason"] if stops else ""
        self.rows.append(
            FaultOutcome(
                "process",
                "SIGKILL of the engaged daemon",
                "the DBW kit's own 200 ms command timeout disengages and brakes to a stop",
                f"kit STOPPING {brake_s * 1e3:.0f} ms after the kill ({reason}); standstill "
                f"{stop_s:.2f} s after, from {n['speed_at_kill_mps']:.1f} m/s",
                bool(stops) and bool(still) and "timeout" in reason,
                time_to_safe_s=stop_s,
                counters={
                    "kill_to_dbw_stopping_s": brake_s,
                    "kill_to_standstill_s": stop_s,
                    "speed_at_kill_mps": n["speed_at_kill_mps"],
                    "exit_status": n["status"],
                    "re_engagements_before_kill": n.get("re_engagements_before_kill"),
                    "sim_world_lag_max_s": truth.get("world_lag_max_s", math.nan),
                },
                detail="times on CLOCK_MONOTONIC: the kill in the bench, the transitions and "
                "the standstill (true speed <= 0.05 m/s) in the simulator, whose world clock "
                f"lagged the machine's by up to {truth.get('world_lag_max_s', math.nan):.2f} s",
            )
        )


def refusals(stderr: str) -> dict[str, int]:
    """The daemon's engage refusals by reason, from its log."""
    out: dict[str, int] = {}
    for line in stderr.splitlines():
        if "engage_refused" in line:
            for reason in line.split(": ", 2)[-1].strip().split("; "):
                out[reason] = out.get(reason, 0) + 1
    return out


_GROUPS = ("process", "bus-load", "logs")


def run_process_faults(out_dir: Path, *, quick: bool, realtime: bool = True) -> list[FaultOutcome]:
    """The ``process``, ``bus-load`` and ``logs`` fault rows, with real processes.

    Parameters
    ----------
    out_dir
        Where the configs, the children's output, the frame logs and
        ``process_faults.json`` go.
    quick
        Short windows (about a minute in all on a quiet machine) instead of the full ones.
    realtime
        The daemons' ``[realtime]`` on, as deployed (false: measure without it).
    """
    return ProcessCampaign(out_dir, quick=quick, realtime=realtime).run()


def _print(rows: list[FaultOutcome], write: Callable[[str], object] = print) -> None:
    for r in rows:
        write(f"{'PASS' if r.passed else 'FAIL'} [{r.group}] {r.fault}: {r.seen}")


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(prog="python -m drive.bench.faults_process")
    parser.add_argument("--out", type=Path, default=Path("bench-out/process-faults"))
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--no-zenoh", action="store_true", help="without the zenoh process rows")
    parser.add_argument(
        "--no-rt", action="store_true", help="the daemons without [realtime] (SCHED_FIFO)"
    )
    args = parser.parse_args()
    _print(run_process_faults(args.out, quick=args.quick, realtime=not args.no_rt))
    if not args.no_zenoh:
        from drive.bench.faults_zenoh import run_zenoh_faults

        _print(run_zenoh_faults(args.out / "zenoh", quick=args.quick))
