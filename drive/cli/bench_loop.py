"""``amdrive bench loop``: the whole daemon in real time against the simulated car.

The daemon runs as on the car -- :meth:`drive.daemon.Daemon.run` on the monotonic clock, the
AM-MPC (N = 50 by default) in its planner process at 10 Hz, commands at 50 Hz, the bus opened by
its :class:`~drive.bus.CanLink` -- on a python-can ``virtual`` channel. The simulated car
(:class:`drive.bench.loop_vehicle.BusVehicle`) runs on the same channel in a thread of its own
at 1 kHz and also plays the route planner (a goal 40 m ahead on the lane, 10 Hz) and GNSS (pose,
20 Hz) through the daemon's input validation. The safety driver presses ENGAGE after 2 s
(again every 0.5 s until it engages).

Measured (state whether the machine was shared when you quote them):

- command-period jitter: ``|period - 1/rate|`` between consecutive command rounds, p50/p99/max;
  and the lag of each round after its due time on the rate keeper's grid;
- sensor-frame-to-command latency: from the bus timestamp of the newest sensor frame (set when
  the car sent it) to the command round that used it being sent, p50/p99/max;
- CPU of the daemon: process CPU time over wall time, without the simulated car's thread (its
  own thread CPU time is subtracted); the planner process's CPU separately (``/proc``);
- late command rounds (lag > 2 ms) and, of those, how many were late because of the planner:
  the loop's step before ran into the round's due time with more than 0.5 ms of planner work
  (taking a result, submitting a request); and how many fell while the planner process was
  solving (CPU contention on a shared machine: the solve itself runs in another process).

Prints a table and writes ``<out>/loop.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

#: When the safety driver presses ENGAGE (the DBW kit's command watchdog has settled by then);
#: pressed again every 0.5 s until it engages (on a loaded machine a first plan may be late).
ENGAGE_S = 2.0


def _driver() -> Any:
    from drive.sim.vehicle import DriverEvent, DriverScript

    events = []
    for k in range(5):
        t = ENGAGE_S + 0.5 * k
        events += [DriverEvent(t_s=t, engage_button=True), DriverEvent(t_s=t + 0.2)]
    return DriverScript(events)


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "loop", help="the daemon in real time against the simulated car: jitter, latency, CPU"
    )
    parser.add_argument("--duration", type=float, default=20.0, help="seconds of driving")
    parser.add_argument("--horizon", type=int, default=50, help="planner horizon N")
    parser.add_argument("--seed", type=int, default=0, help="the simulated car's seed")
    parser.add_argument(
        "--zenoh-port",
        type=int,
        default=0,
        help="publish telemetry on tcp/127.0.0.1:PORT (0: a free port; -1: off)",
    )
    parser.add_argument(
        "--car", choices=("thread", "process"), default="thread",
        help="the simulated car in a thread of the daemon's process on a virtual bus (default), "
        "or in its own process on udp_multicast (no GIL shared with the daemon)",
    )  # fmt: skip
    parser.add_argument(
        "--rt-priority", type=int, default=0, metavar="N",
        help="run the daemon's process at SCHED_FIFO N, as the systemd unit does (the planner "
        "process and the car drop to SCHED_OTHER); 0: off (default)",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.set_defaults(func=_run)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _proc_cpu_s(pid: int | None) -> float | None:
    if pid is None:
        return None
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def _stats_ms(values_ns: Any) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=float) / 1e6
    if a.size == 0:
        return {"n": 0}
    return {
        "p50_ms": float(np.percentile(a, 50)),
        "p99_ms": float(np.percentile(a, 99)),
        "max_ms": float(a.max()),
        "n": int(a.size),
    }


def _drive_car(
    vehicle: Any, submit: Any, start_ns: int, halt: Any, on_second: Any = None
) -> tuple[int, int]:
    """The car at 1 kHz on the monotonic clock, plus route planner (10 Hz) and GNSS (20 Hz).

    ``submit(topic, payload, now_ns)`` delivers an input; returns ``(steps, late steps)``.
    """
    car = vehicle.vehicle
    step_ns = 1_000_000
    k = late = 0
    while not halt():
        k += 1
        due = start_ns + k * step_ns
        now = time.monotonic_ns()
        if due > now:
            time.sleep((due - now) / 1e9)
        elif now - due > 5 * step_ns:
            late += 1
        now = max(time.monotonic_ns(), due)
        vehicle.step(now)
        if k % 100 == 0:
            st = car.state
            goal = {"stamp_ns": time.time_ns(), "x_m": st.x_m + 40.0, "y_m": 0.0, "theta_rad": 0.0}
            submit("input/goal", json.dumps(goal).encode(), now)
        if k % 50 == 0:
            st = car.state
            pose = {"stamp_ns": time.time_ns(), "x_m": st.x_m, "y_m": st.y_m,
                    "theta_rad": st.heading_rad}  # fmt: skip
            submit("input/pose", json.dumps(pose).encode(), now)
        if on_second is not None and k % 1000 == 0:
            on_second()
    return k, late


class _Car(threading.Thread):
    """The simulated car in a thread of the daemon's process (``virtual`` bus)."""

    def __init__(self, daemon: Any, vehicle: Any, start_ns: int) -> None:
        super().__init__(name="bench-car", daemon=True)
        self.daemon_ = daemon
        self.vehicle = vehicle
        self.start_ns = start_ns
        self.cpu_s = 0.0
        self.late_steps = 0
        self.error: BaseException | None = None
        self.state: Any = None
        self._halt = threading.Event()

    def stop(self) -> None:
        self._halt.set()

    def run(self) -> None:
        from drive.realtime import leave_realtime

        leave_realtime()  # this thread only: the car is not part of the daemon
        cpu0 = time.thread_time()
        try:
            _, self.late_steps = _drive_car(
                self.vehicle, self.daemon_.submit_input, self.start_ns, self._halt.is_set
            )
        except BaseException as e:  # reported by the bench, never lost in a thread
            self.error = e
        self.state = self.vehicle.vehicle.state
        self.cpu_s = time.thread_time() - cpu0


def _car_process(channel: str, port: int, seed: int, queues: tuple[Any, Any, Any]) -> None:
    """The simulated car in a process of its own (``udp_multicast`` bus); inputs via a queue."""
    import can

    from drive.realtime import leave_realtime

    leave_realtime()  # the car is not part of the daemon: never at its priority
    inputs, halt, result = queues

    from drive.bench.loop_vehicle import BusVehicle
    from drive.sim.vehicle import SimulatedVehicle

    bus = can.Bus(interface="udp_multicast", channel=channel, port=port)
    try:
        start_ns = time.monotonic_ns()  # CLOCK_MONOTONIC is the same in every process
        car = SimulatedVehicle(seed=seed, y_m=0.5, driver=_driver(), start_ns=start_ns)
        vehicle = BusVehicle(bus, car)
        _, late = _drive_car(vehicle, lambda t, p, n: inputs.put((t, p, n)), start_ns, halt.is_set)
        st = car.state
        result.put({"x_m": st.x_m, "y_m": st.y_m, "speed_mps": st.speed_mps, "late": late})
    finally:
        inputs.put(None)
        bus.shutdown()


class _CarProcess:
    """The car in a spawned process, its inputs fed to the daemon by a thread (CPU measured)."""

    def __init__(self, daemon: Any, channel: str, port: int, seed: int) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.daemon_ = daemon
        self._inputs = ctx.Queue()
        self._halt = ctx.Event()
        self._result = ctx.Queue()
        self._proc = ctx.Process(
            target=_car_process, name="bench-car",
            args=(channel, port, seed, (self._inputs, self._halt, self._result)),
        )  # fmt: skip
        self._feeder = threading.Thread(target=self._feed, name="bench-inputs", daemon=True)
        self.cpu_s = 0.0
        self.late_steps = 0
        self.error: BaseException | None = None
        self.state: Any = None

    def _feed(self) -> None:
        cpu0 = time.thread_time()
        while (item := self._inputs.get()) is not None:
            self.daemon_.submit_input(*item)
        self.cpu_s = time.thread_time() - cpu0

    def start(self) -> None:
        self._proc.start()
        self._feeder.start()

    def stop(self) -> None:
        self._halt.set()

    def join(self, timeout_s: float) -> None:
        try:
            got = self._result.get(timeout=timeout_s)
        except Exception as e:  # queue.Empty: the car process died
            self.error = RuntimeError(f"no result from the car process: {e}")
            got = None
        self._proc.join(timeout_s)
        self._feeder.join(timeout_s)
        if got is not None:
            self.late_steps = got["late"]
            self.state = got


def _run(args: argparse.Namespace) -> int:
    import can

    from drive.bench.loop_vehicle import BusVehicle, bench_config
    from drive.daemon import LATE_TOLERANCE_NS, Daemon
    from drive.sim.vehicle import SimulatedVehicle

    if not 0 < args.duration < math.inf:
        raise ValueError("--duration: must be a finite number > 0")
    if args.horizon < 1:
        raise ValueError("--horizon: must be >= 1")
    in_process = args.car == "thread"
    channel = f"amdrive-bench-loop-{os.getpid()}" if in_process else "239.74.163.7"
    udp_port = _free_port()
    probe = SimulatedVehicle(seed=args.seed)  # the car's calibration (same seed, same biases)
    zenoh: dict[str, Any] = {"enabled": False, "external_pose": True}
    if args.zenoh_port >= 0:
        port = args.zenoh_port or _free_port()
        zenoh = {"enabled": True, "external_pose": True, "listen": [f"tcp/127.0.0.1:{port}"]}
    bus = {"interface": "virtual" if in_process else "udp_multicast", "channel": channel}
    cfg = bench_config(
        probe, bus=bus, zenoh=zenoh, planner={"horizon_steps": args.horizon, "dt_s": 0.1}
    )
    daemon = Daemon(cfg, planner_mode="process", record_ticks=True)
    if not in_process and daemon.link_config is not None:
        # the daemon's CanLink opens udp_multicast on its BusConfig port
        daemon.link_config = daemon.link_config.model_copy(update={"udp_port": udp_port})
    car_bus = can.Bus(interface="virtual", channel=channel) if in_process else None
    load_before = os.getloadavg()
    runner: _Car | _CarProcess
    planner_cpu: list[float] = []
    rt = False
    if args.rt_priority:
        from drive.realtime import enter_realtime

        rt = enter_realtime(args.rt_priority)
        if not rt:
            print(f"warning: SCHED_FIFO {args.rt_priority} refused: running without it")
    try:
        daemon.start()
        if in_process and car_bus is not None:
            # the car's clock starts now (the planner process took its time to start)
            start_ns = time.monotonic_ns()
            car = SimulatedVehicle(
                seed=args.seed, y_m=0.5, driver=_driver(),
                start_ns=start_ns,
            )  # fmt: skip
            runner = _Car(daemon, BusVehicle(car_bus, car), start_ns)
        else:
            runner = _CarProcess(daemon, channel, udp_port, args.seed)
        runner.start()
        cpu0, wall0 = time.process_time(), time.monotonic()
        planner0 = _proc_cpu_s(daemon.planner_pid)

        def stop() -> None:
            # the planner process's CPU is read while it still runs
            planner_cpu.append(_proc_cpu_s(daemon.planner_pid) or 0.0)
            daemon.request_stop()

        stopper = threading.Timer(args.duration, stop)
        stopper.start()
        daemon.run()
        wall_s = time.monotonic() - wall0
        runner.stop()
        runner.join(10.0)
        cpu_s = time.process_time() - cpu0
    finally:
        daemon.close()
        if car_bus is not None:
            car_bus.shutdown()
    planner_cpu_s = None
    if planner0 is not None and planner_cpu and planner_cpu[0]:
        planner_cpu_s = planner_cpu[0] - planner0
    if runner.error is not None:
        raise RuntimeError(f"the simulated car failed: {runner.error}") from runner.error
    load_after = os.getloadavg()
    result = _summarise(
        daemon,
        runner,
        cpu_s=cpu_s,
        wall_s=wall_s,
        late_ns=LATE_TOLERANCE_NS,
        planner_cpu_s=planner_cpu_s,
    )
    result.update(
        {
            "config": {"duration_s": args.duration, "horizon_steps": args.horizon,
                       "plan_rate_hz": cfg.control.plan_rate_hz,
                       "command_rate_hz": cfg.control.command_rate_hz,
                       "zenoh": bool(zenoh["enabled"]), "seed": args.seed,
                       "car": args.car, "bus": bus["interface"],
                       "rt_priority": args.rt_priority if rt else 0},
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpus": os.cpu_count(), "loadavg_before": load_before,
                        "loadavg_after": load_after},
        }
    )  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "loop.json"
    from sysid.files import write_atomic

    write_atomic(path, json.dumps(result, indent=2) + "\n")
    _print(result)
    print(f"wrote {path}")
    return 0


def _summarise(
    daemon: Any,
    runner: _Car | _CarProcess,
    *,
    cpu_s: float,
    wall_s: float,
    late_ns: int,
    planner_cpu_s: float | None,
) -> dict[str, Any]:
    ticks = daemon.ticks
    sent = np.array([t.sent_ns for t in ticks], dtype=np.int64)
    due = np.array([t.due_ns for t in ticks], dtype=np.int64)
    period_ns = round(1e9 / daemon.cfg.control.command_rate_hz)
    jitter = np.abs(np.diff(sent) - period_ns)
    lag = sent - due
    late = lag > late_ns
    # late because of the planner: the step before ran into this round's due time, and its
    # planner work (taking a result, submitting, an inline solve) took more than 0.5 ms
    planner_late = np.array(
        [
            t.prev_step_end_ns is not None
            and t.prev_step_end_ns > t.due_ns
            and t.planner_ns > 500_000
            for t in ticks
        ]
    )
    busy = np.array([t.planner_busy for t in ticks])
    latency = [
        (t.sent_wall_s - t.sensor_bus_ts_s) * 1e9
        for t in ticks
        if t.sensor_bus_ts_s is not None and t.state != "FAULT"
    ]
    states: dict[str, int] = {}
    for t in ticks:
        states[t.state] = states.get(t.state, 0) + 1
    solve = np.asarray([s for s in daemon.solve_times_s if np.isfinite(s)], dtype=float)
    daemon_cpu_s = cpu_s - runner.cpu_s
    c = daemon.counters
    worst = int(np.argmax(jitter)) + 1 if jitter.size else 0
    return {
        "command_rounds": len(ticks),
        "worst_period": {
            "at_s": float((sent[worst] - sent[0]) / 1e9) if jitter.size else None,
            "period_ms": float((sent[worst] - sent[worst - 1]) / 1e6) if jitter.size else None,
            "state": ticks[worst].state if ticks else None,
        },
        "jitter": _stats_ms(jitter),
        # the first second holds start-up transients (first inputs, first solve), disengaged
        "jitter_after_first_s": _stats_ms(jitter[(sent[1:] - sent[0]) > 1_000_000_000]),
        "jitter_while_solving": _stats_ms(jitter[busy[1:]]),
        "jitter_while_idle": _stats_ms(jitter[~busy[1:]]),
        "lag": _stats_ms(lag),
        "late": {
            "tolerance_ms": late_ns / 1e6,
            "late_rounds": int(late.sum()),
            "late_because_of_planner_work": int((late & planner_late).sum()),
            "late_while_planner_solving": int((late & busy).sum()),
            "skipped_rounds": c.skipped_ticks,
        },
        "sensor_to_command_latency": _stats_ms(latency),
        "cpu": {
            "daemon_percent_of_one_core": 100.0 * daemon_cpu_s / wall_s,
            "daemon_cpu_s": daemon_cpu_s,
            "car_thread_cpu_s": runner.cpu_s,
            "planner_process_percent_of_one_core": (
                None if planner_cpu_s is None else 100.0 * planner_cpu_s / wall_s
            ),
            "wall_s": wall_s,
        },
        "planner": {
            "solves": len(daemon.solve_times_s),
            "solve_time": _stats_ms(solve * 1e9),
            "accepted": c.plans_accepted,
            "failures": c.planner_failures,
            "overruns": c.planner_overruns,
        },
        "gate_states": states,
        "drive": {
            "x_m": _get(runner.state, "x_m"),
            "y_m": _get(runner.state, "y_m"),
            "speed_mps": _get(runner.state, "speed_mps"),
            "car_late_steps": runner.late_steps,
        },
        "counters": {
            "rx_frames": c.rx_frames,
            "rx_rejected": c.rx_rejected,
            "tx_frames": c.tx_frames,
            "tx_failed": c.tx_failed,
            "zenoh_unavailable": c.zenoh_unavailable,
        },
    }


def _get(state: Any, name: str) -> float | None:
    if state is None:
        return None
    value = state[name] if isinstance(state, dict) else getattr(state, name)
    return float(value)


def _print(r: dict[str, Any]) -> None:
    def row(name: str, s: dict[str, float]) -> str:
        if not s.get("n"):
            return f"{name:<34} (none)"
        return (
            f"{name:<34} p50 {s['p50_ms']:7.3f}  p99 {s['p99_ms']:7.3f}  max {s['max_ms']:7.3f} ms"
            f"  (n={s['n']})"
        )

    m = r["machine"]
    print(f"amdrive bench loop: {r['config']['duration_s']} s, N = {r['config']['horizon_steps']}"
          f", load before/after {m['loadavg_before'][0]:.2f}/{m['loadavg_after'][0]:.2f}"
          f" on {m['cpus']} CPUs")  # fmt: skip
    print(row("command-period jitter", r["jitter"]))
    print(row("  after the first second", r["jitter_after_first_s"]))
    print(row("  while the planner solves", r["jitter_while_solving"]))
    print(row("  while the planner is idle", r["jitter_while_idle"]))
    w = r["worst_period"]
    if w["at_s"] is not None:
        print(f"  worst period {w['period_ms']:.3f} ms at {w['at_s']:.2f} s ({w['state']})")
    print(row("command lag after due time", r["lag"]))
    print(row("sensor frame -> command latency", r["sensor_to_command_latency"]))
    print(row("planner solve time", r["planner"]["solve_time"]))
    late = r["late"]
    print(f"late rounds (> {late['tolerance_ms']} ms): {late['late_rounds']} of "
          f"{r['command_rounds']}; because of planner work in the loop: "
          f"{late['late_because_of_planner_work']}; while the planner process solved: "
          f"{late['late_while_planner_solving']}; skipped: {late['skipped_rounds']}")  # fmt: skip
    cpu = r["cpu"]
    planner_cpu = cpu["planner_process_percent_of_one_core"]
    print(f"CPU: daemon {cpu['daemon_percent_of_one_core']:.1f} % of one core"
          f" (car thread excluded); planner process "
          f"{'n/a' if planner_cpu is None else f'{planner_cpu:.1f} %'}")  # fmt: skip
    print(
        f"gate states (rounds): {r['gate_states']}; plans {r['planner']['accepted']}, "
        f"failures {r['planner']['failures']}, overruns {r['planner']['overruns']}"
    )
