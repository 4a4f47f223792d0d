"""drive.daemon with the planner in its own process, and ``amdrive run`` as a process.

The planner-process tests pace the simulated clock to the wall clock (the solves take real
time); the ``amdrive run`` tests start the daemon as the systemd unit would and stop it with
SIGTERM.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from drive_daemon_helpers import GOOD_PLANS, Bench

from can_dbc.codec import Codec
from drive.daemon import NEUTRAL_ROUNDS

ROOT = Path(__file__).resolve().parents[2]
_MAIN = "import sys; from drive.cli import main; sys.exit(main())"


def test_planner_overrun_in_process_mode_never_delays_a_command_then_stops() -> None:
    with Bench(planner_mode="process", planner_factory="drive_daemon_helpers:hanging_planner") as b:
        pid = b.daemon.planner_pid
        tr = b.run(8.0, real_time=True)
        d = b.daemon
        counters = d.counters
    assert pid is not None and pid != os.getpid()
    # a solve that never returns: every later plan tick is an overrun, handled as a failure
    assert counters.planner_overruns >= 20
    assert counters.plans_accepted == GOOD_PLANS
    # (a slow solve on a loaded machine may overrun once too: a short fallback, then ENGAGED
    # again; the fallback that ends in the stop is the last one before it)
    hang_s = GOOD_PLANS / 10.0
    stop = tr.first("STOPPING")
    assert stop is not None
    fallback = tr.entered_last("FALLBACK", before_s=stop)
    assert fallback is not None and hang_s - 0.2 <= fallback <= hang_s + 0.5
    assert 0.95 <= stop - fallback <= 1.05
    assert "planner_timeout" in d.core.gate.faults
    # the command frames went on at 50 Hz throughout: 8 s = 400 ticks
    assert counters.command_ticks == 400 and counters.skipped_ticks == 0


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
{extra}
"""
    )
    return cfg


def _amdrive(*args: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-c", _MAIN, *args], cwd=ROOT, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def test_amdrive_run_stops_on_sigterm_with_neutral_frames_and_a_readable_log(
    tmp_path: Path,
) -> None:
    proc = _amdrive("run", "--config", str(_config(tmp_path)))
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
    ("extra", "field"),
    [
        ("[control]\ncommand_rate_hz = 0\n", "control.command_rate_hz"),
        ("[planner]\nhorizon_steps = 0\n", "planner.horizon_steps"),
        ("[safety]\nmax_brake_pct = 120\n", "safety.max_brake_pct"),
    ],
)
def test_amdrive_run_with_a_bad_config_exits_2_naming_the_field(
    tmp_path: Path, extra: str, field: str
) -> None:
    proc = _amdrive("run", "--config", str(_config(tmp_path, extra)))
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2
    assert err.startswith("error: ") and field in err and "Traceback" not in err
