"""drive.daemon with the planner in its own process, and ``amdrive run`` as a process.

The planner-process tests pace the simulated clock to the wall clock (the solves take real
time); the ``amdrive run`` tests start the daemon as the systemd unit would and stop it with
SIGTERM.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from drive_daemon_helpers import GOOD_PLANS, Bench

from can_dbc.codec import Codec
from drive.daemon import NEUTRAL_ROUNDS
from drive.sim.vehicle import DriverEvent, DriverScript

ROOT = Path(__file__).resolve().parents[2]
_MAIN = "import sys; from drive.cli import main; sys.exit(main())"


def _presses(*at_s: float) -> DriverScript:
    """The driver presses ENGAGE at each time (for 0.2 s) until it engages."""
    events = []
    for t in at_s:
        events += [DriverEvent(t_s=t, engage_button=True), DriverEvent(t_s=t + 0.2)]
    return DriverScript(events)


def test_planner_overrun_in_process_mode_never_delays_a_command_then_stops() -> None:
    # on a loaded machine the first solves may come too late to engage: the driver presses again
    driver = _presses(1.0, 1.5, 2.0, 2.5, 3.0)
    with Bench(
        planner_mode="process", planner_factory="drive_daemon_helpers:hanging_planner",
        driver=driver,
    ) as b:  # fmt: skip
        pid = b.daemon.planner_pid
        tr = b.run(9.0, real_time=True)
        d = b.daemon
        counters = d.counters
    assert pid is not None and pid != os.getpid()
    # a solve that never returns: every later plan tick is an overrun, handled as a failure
    assert counters.planner_overruns >= 20
    assert GOOD_PLANS - 5 <= counters.plans_accepted <= GOOD_PLANS
    # (a slow solve on a loaded machine may overrun too: a short fallback, then ENGAGED again,
    # and the hang comes later than GOOD_PLANS / 10 s; the fallback that ends in the stop is the
    # last one before it)
    stop = tr.first("STOPPING")
    assert stop is not None
    fallback = tr.entered_last("FALLBACK", before_s=stop)
    assert fallback is not None and fallback >= GOOD_PLANS / 10.0 - 0.2
    assert 0.95 <= stop - fallback <= 1.05
    assert "planner_timeout" in d.core.gate.faults
    # the command frames went on at 50 Hz throughout: 9 s = 450 ticks
    assert counters.command_ticks == 450 and counters.skipped_ticks == 0


def test_a_dead_planner_process_is_restarted_while_the_loop_goes_on() -> None:
    with Bench(
        planner_mode="process", planner_factory="drive_daemon_helpers:dying_planner",
        driver=_presses(1.0, 1.5, 2.0),
    ) as b:  # fmt: skip
        pids: set[int] = set()

        def note_pid(bench: Bench) -> None:
            pid = bench.daemon.planner_pid
            if pid is not None:
                pids.add(pid)

        b.run(8.0, each_ms=note_pid, real_time=True)
        counters = b.daemon.counters
    assert counters.planner_deaths >= 1
    assert len(pids) >= 2  # a new process after the death
    # the restarted planner planned again (each instance solves GOOD_PLANS / 2 before dying)
    assert counters.plans_accepted > GOOD_PLANS // 2
    assert counters.command_ticks == 400 and counters.skipped_ticks == 0
    # while it was gone, every plan tick was a failure for the gate (fallback, or no engaging)
    assert counters.planner_failures > counters.planner_deaths


def _config(tmp_path: Path, extra: str = "") -> Path:
    cfg = tmp_path / "bench.toml"
    cfg.write_text(
        f"""
[bus]
interface = "virtual"
channel = "amdrive-run-{os.getpid()}"

[zenoh]
enabled = false

[logging]
frame_log_path = "{tmp_path / "frames.log"}"
frame_log_format = "log"
{extra}
"""
    )
    return cfg


def _amdrive(*args: str, env_extra: dict[str, str] | None = None) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT), **(env_extra or {}))
    return subprocess.Popen(
        [sys.executable, "-c", _MAIN, *args], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_amdrive_run_stops_on_sigterm_with_neutral_frames_and_a_readable_log(
    tmp_path: Path,
) -> None:
    # systemd's side of sd_notify: a datagram socket, a watchdog of 0.2 s
    notify_path = tmp_path / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.settimeout(0.0)
    proc = _amdrive(
        "run", "--config", str(_config(tmp_path)),
        env_extra={"NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": "200000"},
    )  # fmt: skip
    log = tmp_path / "frames.log"
    deadline = time.monotonic() + 90.0
    # the text log is flushed every second: content means the loop runs
    while time.monotonic() < deadline and not (log.exists() and log.stat().st_size > 0):
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.communicate()
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert "shutdown: disengaging" in err and "Traceback" not in err
    notes = []
    while True:
        try:
            notes.append(notify.recv(256).decode())
        except BlockingIOError:
            break
    notify.close()
    assert notes[0] == "READY=1" and notes[-1] == "STOPPING=1"
    assert notes.count("WATCHDOG=1") >= 5  # at least twice per 0.2 s while the loop ran
    codec = Codec.default()
    frames = list(can.LogReader(log))
    assert len(frames) > 50
    heartbeats = []
    for msg in frames:
        decoded = codec.decode(msg.arbitration_id, msg.data)  # checksums good
        if decoded.message == "AMD_HEARTBEAT":
            heartbeats.append(decoded.signals)
    # nothing was engaged (no car on the bus) and the last rounds are the shutdown's neutral ones
    assert all(h["ENABLE_REQUEST"] == 0 for h in heartbeats)
    tail = frames[-5 * NEUTRAL_ROUNDS :]
    for msg in tail:
        signals = codec.decode(msg.arbitration_id, msg.data).signals
        for name in ("THROTTLE_ENABLE", "BRAKE_ENABLE", "STEER_ENABLE", "ENABLE_REQUEST"):
            assert signals.get(name, 0) == 0
        if "SYSTEM_STATE" in signals:
            assert signals["SYSTEM_STATE"] == 0  # DISENGAGED


@pytest.mark.parametrize(
    ("extra", "env", "field"),
    [
        ("[control]\ncommand_rate_hz = 0\n", {}, "control.command_rate_hz"),
        ("[planner]\nhorizon_steps = 0\n", {}, "planner.horizon_steps"),
        ("[safety]\nmax_brake_pct = 120\n", {}, "safety.max_brake_pct"),
        ("", {"AMDRIVE__BUS__INTERFACE": "pcan-usb"}, "bus.interface"),
        ("", {"AMDRIVE__LOGGING__FRAME_LOG_FORMAT": "blf"}, "logging.frame_log_format"),
    ],
)
def test_amdrive_run_with_a_bad_config_exits_2_naming_the_field(
    tmp_path: Path, extra: str, env: dict[str, str], field: str
) -> None:
    proc = _amdrive("run", "--config", str(_config(tmp_path, extra)), env_extra=env)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert err.startswith("error: ") and field in err and "Traceback" not in err
