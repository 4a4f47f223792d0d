"""Zenoh trouble with real processes and real sessions (group ``zenoh`` of ``amdrive bench
faults``, beside the lock-step ``zenoh`` rows of bad input).

The simulated car (``amdrive sim``) and the daemon (``amdrive run``) run as in
:mod:`drive.bench.faults_process`: a ``udp_multicast`` bus of their own, the simulator's Zenoh
peer connected to the daemon's listen endpoint on loopback, publishing obstacles, goal and the
ego's pose. ``SIGUSR2`` to the simulator closes its session (the peer is gone: the TCP link to
the daemon closes, nothing is published) and the next ``SIGUSR2`` opens a new one
(:class:`drive.sim.zenoh_link.ZenohLink`). On one car, in this order:

1. **peer gone while engaged**: the daemon's inputs go stale (obstacles older than
   ``zenoh.input_max_age_s``: no planning request) -> FALLBACK on the last plan -> at
   ``safety.perception_timeout_s`` the fault ``input_stale:obstacles`` -> controlled stop.
   Measured from the simulator's own stamp of the close (``CLOCK_MONOTONIC``): to a FALLBACK
   heartbeat if one came first (a late plan), to the first STOPPING one, to true standstill.
2. **peer back**: the same daemon process (no restart) must not engage by itself, then engage on
   a new ENGAGE press (which needs a fresh plan, so fresh inputs over the new session) and drive.
   Then a **blip**: the peer gone for 200 ms, less than the inputs take to go stale, and back:
   the car drives on (at most a FALLBACK on the last plan, never the stop).
3. **the daemon's listen port taken** (something else holds it): a new daemon runs without
   Zenoh (``counters.zenoh_unavailable``), sends its heartbeats and refuses to engage (no
   inputs, no plan), exits 0 on SIGTERM. The in-process twin is
   ``tests/drive/test_daemon_loop.py::test_zenoh_unavailable_...``, where inputs come in
   through ``submit_input``; here it is what a bench operator would see.

The detection does not rest on Zenoh noticing the link is gone (a lease of seconds, or never
for a silent router): every input carries its stamp and goes stale by age on its own.
"""

from __future__ import annotations

import json
import math
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import can

from drive.bench.fault_types import FaultOutcome
from drive.bench.faults_process import ProcessCampaign, _Daemon, refusals
from drive.bench.process_harness import wait_until


class InputWatch:
    """The daemon's own count of accepted inputs (its ``inputs/stats`` telemetry), watched by a
    Zenoh session of the bench connected to the daemon's listen endpoint."""

    def __init__(self, endpoint: str, vehicle_id: str = "bench") -> None:
        from drive.config import ZenohConfig
        from drive.messages import key
        from drive.telemetry import open_session

        self.seen: list[tuple[int, int]] = []  # (mono_ns, obstacles accepted so far)
        self._lock = threading.Lock()
        cfg = ZenohConfig(listen=(), connect=(endpoint,), multicast_scouting=False)
        self._session = open_session(cfg)
        self.solves: list[tuple[int, float]] = []  # (mono_ns, solve_time_s) of each solve
        self._subs = [
            self._session.declare_subscriber(key(vehicle_id, "inputs/stats"), self._on),
            self._session.declare_subscriber(key(vehicle_id, "solver"), self._on_solver),
        ]

    def _on(self, sample: Any) -> None:
        try:
            accepted = json.loads(sample.payload.to_bytes())["accepted"]["input/obstacles"]
        except (ValueError, KeyError, TypeError):
            return
        with self._lock:
            self.seen.append((time.monotonic_ns(), int(accepted)))

    def _on_solver(self, sample: Any) -> None:
        try:
            solve_s = float(json.loads(sample.payload.to_bytes())["solve_time_s"])
        except (ValueError, KeyError, TypeError):
            return
        with self._lock:
            self.solves.append((time.monotonic_ns(), solve_s))

    def solve_times(self, from_ns: int, to_ns: int) -> dict[str, float]:
        """Median and largest solve time reported between two instants."""
        with self._lock:
            got = [s for t, s in self.solves if from_ns <= t < to_ns]
        if not got:
            return {"n": 0.0}
        got.sort()
        return {"n": float(len(got)), "p50_s": got[len(got) // 2], "max_s": got[-1]}

    def accepted_at(self, mono_ns: int) -> int | None:
        """The latest count reported at or before ``mono_ns``."""
        with self._lock:
            before = [n for t, n in self.seen if t <= mono_ns]
        return before[-1] if before else None

    def first_increase_after(self, mono_ns: int) -> int | None:
        """When the count first grew past its value at ``mono_ns``."""
        base = self.accepted_at(mono_ns)
        with self._lock:
            for t, n in self.seen:
                if t > mono_ns and base is not None and n > base:
                    return t
        return None

    def close(self) -> None:
        """Undeclare and close (a session left open hangs the interpreter at exit)."""
        try:
            for sub in self._subs:
                sub.undeclare()
        finally:
            self._session.close()


_STATE = {"DISENGAGED": 0.0, "ENGAGED": 1.0, "FALLBACK": 2.0, "STOPPING": 3.0, "FAULT": 4.0}
SPEED_AT_GONE_MPS = 8.0
BLIP_S = 0.2
REENGAGE_TIMEOUT_S = 40.0  # a bound: a loaded machine's planner may overrun for a while
_EXIT_KEYS = ("plans_accepted", "planner_overruns", "planner_failures", "late_ticks",
              "command_ticks", "no_request")  # fmt: skip
BLIP_FAULT = f"Zenoh peer gone for {BLIP_S * 1e3:.0f} ms while engaged, then back"
STOP_TIMEOUT_S = 30.0  # the stop from 15 m/s at 3 m/s^2 takes ~6 s; a bound, not a target


class ZenohCampaign(ProcessCampaign):
    """The steps of the module docstring; :meth:`run` returns the outcome rows."""

    def run(self) -> list[FaultOutcome]:
        """Run the steps; every child process is gone when this returns."""
        try:
            self.bus = can.Bus(
                interface="udp_multicast", channel=self.net.group, port=self.net.udp_port
            )
        except (OSError, can.CanError) as e:
            return [self._not_run("zenoh", f"udp_multicast unavailable here: {e}")]
        notes: dict[str, Any] = {}
        truth: dict[str, Any] | None = None
        self.watch: InputWatch | None = None
        try:
            from drive.bench.process_harness import BusObserver

            self.observer = BusObserver(self.bus, self.codec)
            if not self._start_sim("sim-zenoh"):
                return [self._not_run("zenoh", "the simulator sent no frames")]
            d = self._start_daemon("daemon-zenoh")
            if self._drive(d):
                self.watch = InputWatch(f"tcp/127.0.0.1:{self.net.daemon_zenoh}")
                try:
                    self._peer_gone(d, notes)
                    if self._peer_back(d, notes):
                        self._blip(d)
                    else:
                        self.rows.append(self._not_run_blip())
                finally:
                    self.watch.close()
            else:
                self.rows.append(self._failed_start("zenoh", d))
            d.child.stop()
            summary = d.child.exit_summary() or {}
            self.record["daemon-zenoh"] = {"summary": summary, "notes": notes}
            # why a re-engagement may take long on a loaded machine: plans late or overrun
            c = summary.get("counters", {})
            for row in self.rows:
                row.counters["daemon_exit"] = {k: c.get(k) for k in _EXIT_KEYS}
            self._port_taken()
            truth = self._stop_sim()
        finally:
            self._teardown()
        if "gone_ns" in notes:
            self._gone_rows(notes, truth)
        self._write_rows("zenoh_faults.json")
        return self.rows

    # ------------------------------------------------------------------ helpers
    def _drive(self, d: _Daemon) -> bool:
        """Engaged and still engaged after ``drive_s`` (re-engaged up to 3 times, counted)."""
        for attempt in range(4):
            if not self._engage(d, self.timing.start_timeout_s):
                return False
            time.sleep(self.timing.drive_s)
            if self._engaged_since(time.monotonic_ns() - 60_000_000):
                d.notes["re_engagements"] = attempt
                return True
        return False

    def _states_since(self, since_ns: int) -> list[tuple[int, float]]:
        """``(observer mono_ns, SYSTEM_STATE)`` of every heartbeat since ``since_ns``."""
        return [
            (s.mono_ns, self.codec.decode(s.frame_id, s.data).signals.get("SYSTEM_STATE", -1.0))
            for s in self._frames_from(frozenset({0x110}), since_ns)
        ]

    def _first(self, since_ns: int, state: str) -> int | None:
        for mono_ns, value in self._states_since(since_ns):
            if value == _STATE[state]:
                return mono_ns
        return None

    def _stale_fallback(self, since_ns: int, stopping_ns: int | None) -> int | None:
        """The start of the FALLBACK that ended in the controlled stop at ``stopping_ns``
        (a FALLBACK that recovered before, a late plan on a loaded machine, is not it)."""
        start = None
        for mono_ns, value in self._states_since(since_ns):
            if stopping_ns is not None and mono_ns >= stopping_ns:
                break
            if value == _STATE["FALLBACK"]:
                start = mono_ns if start is None else start
            else:
                start = None
        return start

    def _latest_state(self) -> float | None:
        return self._obs().value("AMD_HEARTBEAT", "SYSTEM_STATE", time.monotonic_ns() - 100_000_000)

    # ------------------------------------------------------------------ 1. gone
    def _peer_gone(self, d: _Daemon, notes: dict[str, Any]) -> None:
        sim = self.sim
        if sim is None:
            return
        # at speed: the ego starts from standstill behind a lead at 15 m/s (a bound, no target)
        wait_until(lambda: self._speed_mps() >= SPEED_AT_GONE_MPS, 20.0)
        if self.watch is not None:  # the daemon's inputs/stats reach the bench
            watch = self.watch
            wait_until(lambda: watch.accepted_at(time.monotonic_ns()) is not None, 10.0)
        notes["speed_at_gone_mps"] = self._speed_mps()
        notes["gone_ns"] = sim.signal(signal.SIGUSR2)
        # the stop is over when the gate has left the controlled stop (DISENGAGED or FAULT)
        notes["stopped"] = wait_until(
            lambda: (
                self._first(notes["gone_ns"], "STOPPING") is not None
                and self._latest_state() in (_STATE["DISENGAGED"], _STATE["FAULT"])
            ),
            STOP_TIMEOUT_S,
        )
        # still gone for a while: it must stay stopped (nothing to plan from, no press)
        time.sleep(self.timing.restart_window_s / 2)
        notes["down_states"] = sorted({v for _, v in self._states_since(notes["gone_ns"])})

    # ------------------------------------------------------------------ 2. back
    def _peer_back(self, d: _Daemon, notes: dict[str, Any]) -> bool:
        """The peer back; whether the car is driven again (engaged, in control)."""
        sim = self.sim
        if sim is None:
            return False
        back_ns = sim.signal(signal.SIGUSR2)
        notes["back_ns"] = back_ns
        presses_before = d.presses
        time.sleep(self.timing.restart_window_s)  # back, but no press: no engagement
        unasked = [v for _, v in self._states_since(back_ns)]
        again_ns = None if self.watch is None else self.watch.first_increase_after(back_ns)
        back_to_accepted_s = math.nan if again_ns is None else (again_ns - back_ns) / 1e9
        engaged_unasked = _STATE["ENGAGED"] in unasked
        pressed_ns = time.monotonic_ns()
        engaged = self._engage(d, REENGAGE_TIMEOUT_S)
        engaged_ns = time.monotonic_ns() if engaged else None
        drove = False
        if engaged and engaged_ns is not None:
            time.sleep(self.timing.drive_s)
            # in control all along: ENGAGED, or FALLBACK on a late plan (a loaded machine)
            in_control = {_STATE["ENGAGED"], _STATE["FALLBACK"]}
            drove = {v for _, v in self._states_since(engaged_ns)} <= in_control
        alive = d.child.alive()
        ok = (
            not engaged_unasked
            and engaged
            and drove
            and alive
            and len(unasked) > 0
            and again_ns is not None
        )
        self.rows.append(
            FaultOutcome(
                "zenoh",
                "Zenoh peer back (a new session of the simulator)",
                "the same daemon takes inputs again without a restart: no engagement until a new "
                "press, engages after one and drives on",
                f"obstacles accepted again {back_to_accepted_s:.2f} s after the new session "
                f"opened; {len(unasked)} heartbeats over {self.timing.restart_window_s:.0f} s "
                "without "
                f"a press: {'ENGAGED' if engaged_unasked else 'never engaged'}; after "
                f"{d.presses - presses_before} press(es): "
                f"{'engaged' if engaged else 'NOT engaged'}"
                + (
                    f" {(engaged_ns - pressed_ns) / 1e9:.2f} s after the first"
                    if engaged_ns is not None
                    else ""
                )
                + f", {'in control' if drove else 'NOT in control'} for the "
                f"{self.timing.drive_s:.0f} s after; daemon {'same process' if alive else 'DIED'}",
                ok,
                counters={
                    "back_to_inputs_accepted_s": back_to_accepted_s,
                    "heartbeats_back_unpressed": len(unasked),
                    "engaged_unpressed": engaged_unasked,
                    "presses_after_back": d.presses - presses_before,
                    "back_to_engaged_s": (
                        math.nan if engaged_ns is None else (engaged_ns - back_ns) / 1e9
                    ),
                    "press_to_engaged_s": (
                        math.nan if engaged_ns is None else (engaged_ns - pressed_ns) / 1e9
                    ),
                    "drove_after": drove,
                    "solve_times_back_to_engaged": self.watch.solve_times(
                        back_ns, engaged_ns or time.monotonic_ns()
                    )
                    if self.watch is not None
                    else {},
                    "refusals": refusals(d.child.stderr()),
                },
                detail="inputs accepted again: the daemon's own inputs/stats count, watched by a "
                "Zenoh session of the bench on the daemon's listen endpoint (time from the "
                "SIGUSR2; the new session opens within ms); ENGAGE pressed every 1.5 s",
            )
        )
        return ok

    # ------------------------------------------------------------------ 4. a blip
    def _not_run_blip(self) -> FaultOutcome:
        return FaultOutcome(
            "zenoh", BLIP_FAULT, "run", "not run: the car was not driven again after the peer "
            "came back", False,
        )  # fmt: skip

    def _blip(self, d: _Daemon) -> None:
        """The peer gone for less than the inputs take to go stale, then back: the car drives
        on (at most a FALLBACK on the last plan, never the stop)."""
        sim, watch = self.sim, self.watch
        if sim is None or watch is None:
            return
        gone_ns = sim.signal(signal.SIGUSR2)
        time.sleep(BLIP_S)
        back_ns = sim.signal(signal.SIGUSR2)
        time.sleep(self.timing.restart_window_s)
        states = {v for _, v in self._states_since(gone_ns)}
        in_control = states <= {_STATE["ENGAGED"], _STATE["FALLBACK"]}
        again_ns = watch.first_increase_after(back_ns)
        ok = in_control and again_ns is not None and d.child.alive()
        names = {v: k for k, v in _STATE.items()}
        self.rows.append(
            FaultOutcome(
                "zenoh",
                BLIP_FAULT,
                "loop unaffected: in control throughout (ENGAGED, at most FALLBACK on the last "
                "plan), no stop, inputs accepted again",
                f"states {', '.join(names.get(v, str(v)) for v in sorted(states))} over the "
                f"{self.timing.restart_window_s:.0f} s from the close; obstacles accepted again "
                + (
                    f"{(again_ns - back_ns) / 1e9:.2f} s after the return"
                    if again_ns is not None
                    else "NEVER"
                ),
                ok,
                counters={
                    "states": sorted(states),
                    "back_to_inputs_accepted_s": (
                        math.nan if again_ns is None else (again_ns - back_ns) / 1e9
                    ),
                    "outage_s": (back_ns - gone_ns) / 1e9,
                },
                detail="shorter than zenoh.input_max_age_s (0.5 s) minus the data's age at "
                "reception; the outage as the bench signalled it",
            )
        )

    def _gone_rows(self, notes: dict[str, Any], truth: dict[str, Any] | None) -> None:
        gone_ns: int = notes["gone_ns"]
        zenoh = (truth or {}).get("zenoh", {})
        outages = zenoh.get("outages") or []
        # the simulator's own stamp of the moment it stopped publishing (else the signal's)
        down_ns = outages[0]["down_mono_ns"] if outages else gone_ns
        stopping = self._first(gone_ns, "STOPPING")
        fallback = self._stale_fallback(gone_ns, stopping)
        back_ns = notes.get("back_ns", math.inf)
        still = [
            s["mono_ns"] for s in (truth or {}).get("standstill", []) if s["mono_ns"] >= gone_ns
        ]

        def since(t: int | None) -> float:
            return math.nan if t is None else (t - down_ns) / 1e9

        t_fb, t_stop = since(fallback), since(stopping)
        t_still = since(still[0]) if still and still[0] < back_ns else math.nan
        collision = bool((truth or {}).get("collision", True))
        gap = float((truth or {}).get("min_gap_m", math.nan))
        down = notes.get("down_states", [])
        # the daemon's count of accepted obstacles from just after the close to the return
        accepted_gone = None
        if self.watch is not None and isinstance(back_ns, int):
            a0 = self.watch.accepted_at(down_ns + 200_000_000)  # in flight at the close
            a1 = self.watch.accepted_at(back_ns)
            accepted_gone = None if a0 is None or a1 is None else a1 - a0
        # after the stop began and before the peer came back: never in control again
        re_engaged_down = any(
            v in (_STATE["ENGAGED"], _STATE["FALLBACK"])
            for t, v in self._states_since(stopping or gone_ns)
            if t < back_ns
        )
        ok = (
            truth is not None
            and stopping is not None
            and (fallback is None or fallback <= stopping)
            and math.isfinite(t_still)
            and not collision
            and not re_engaged_down
            and bool(outages)
            and accepted_gone == 0
        )
        self.rows.insert(
            0,  # first: it happened first
            FaultOutcome(
                "zenoh",
                "Zenoh peer gone while engaged (the simulator's session closed)",
                "obstacles stale -> FALLBACK -> controlled stop (input_stale:obstacles), no "
                "collision, "
                "no re-engagement while gone",
                f"FALLBACK {t_fb:.2f} s (nan: none) after the session closed, STOPPING "
                f"{t_stop:.2f} s, "
                f"standstill {t_still:.2f} s from {notes.get('speed_at_gone_mps', math.nan):.1f} "
                f"m/s; {'COLLISION' if collision else 'no collision'}, min gap {gap:.1f} m; "
                f"{zenoh.get('withheld', 0)} messages withheld",
                ok,
                time_to_safe_s=t_still,
                min_gap_m=gap,
                counters={
                    "gone_to_fallback_s": t_fb,
                    "gone_to_stopping_s": t_stop,
                    "gone_to_standstill_s": t_still,
                    "signal_to_close_s": (down_ns - gone_ns) / 1e9,
                    "speed_at_gone_mps": notes.get("speed_at_gone_mps"),
                    "states_while_gone": down,
                    "re_engaged_while_gone": re_engaged_down,
                    "obstacles_accepted_while_gone": accepted_gone,
                    "sim_zenoh": zenoh,
                    "sim_world_lag_max_s": (truth or {}).get("world_lag_max_s", math.nan),
                },
                detail="obstacles older than zenoh.input_max_age_s 0.5 s: no planning request, "
                "FALLBACK; older than safety.perception_timeout_s 1 s: input_stale:obstacles, "
                "the controlled stop at 3 m/s^2; times from the simulator's "
                "CLOCK_MONOTONIC stamp of the close; AEB has no "
                "obstacles while they are stale",
            ),
        )

    # ------------------------------------------------------------------ 3. port taken
    def _port_taken(self) -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
            taken.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                taken.bind(("127.0.0.1", self.net.daemon_zenoh))
            except OSError as e:
                self.rows.append(
                    self._not_run("zenoh", f"cannot take port {self.net.daemon_zenoh}: {e}")
                )
                return
            taken.listen()
            d = self._start_daemon("daemon-noport")
            started = d.child.started_ns
            beats = wait_until(
                lambda: bool(self._heartbeats_since(started)) or not d.child.alive(),
                self.timing.start_timeout_s,
            )
            engaged = self._engage(d, 4.0) if beats and d.child.alive() else False
            n_beats = len(self._heartbeats_since(started))
            status = d.child.stop()
            summary = d.child.exit_summary() or {}
            err = d.child.stderr()
        c = summary.get("counters", {})
        unavailable = c.get("zenoh_unavailable")
        dropped = (summary.get("telemetry") or {}).get("dropped")
        ok = (
            status == 0
            and unavailable == 1
            and n_beats > 0
            and not engaged
            and "Traceback" not in err
            and (dropped or 0) > 0
        )
        self.rows.append(
            FaultOutcome(
                "zenoh",
                "the daemon's Zenoh listen port taken by another process",
                "runs without Zenoh, counted (zenoh_unavailable 1, telemetry counted dropped); "
                "no inputs so no engagement; exit 0",
                f"{n_beats} heartbeats; zenoh_unavailable {unavailable}, {dropped} telemetry "
                f"messages counted dropped; {'ENGAGED' if engaged else 'refused to engage'} on "
                f"{d.presses} press(es); exit {status}"
                f"{'; TRACEBACK' if 'Traceback' in err else ''}",
                ok,
                counters={
                    "zenoh_unavailable": unavailable,
                    "telemetry_dropped": dropped,
                    "heartbeats": n_beats,
                    "presses": d.presses,
                    "refusals": refusals(err),
                    "exit_status": status,
                },
                detail="the in-process twin (inputs through submit_input, so it engages) is "
                "tests/drive/test_daemon_loop.py::test_zenoh_unavailable_the_daemon_runs_"
                "without_telemetry_and_counts_it",
            )
        )


def run_zenoh_faults(out_dir: Path, *, quick: bool) -> list[FaultOutcome]:
    """The ``zenoh`` rows with real processes: peer gone, peer back, listen port taken.

    Parameters
    ----------
    out_dir
        Where the configs, the children's output and ``zenoh_faults.json`` go.
    quick
        Short windows (about a minute in all on a quiet machine) instead of the full ones.
    """
    return ZenohCampaign(out_dir, quick=quick).run()
