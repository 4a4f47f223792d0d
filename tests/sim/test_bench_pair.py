"""The README's two-process bench: ``amdrive run`` and ``amdrive sim`` with ``deploy/bench-*.toml``.

The commands are the README's (with the config paths absolute and a scratch working
directory, where the daemon writes its frame log): the daemon starts first, the simulated car
second; the car's safety driver presses ENGAGE when the daemon's ``safety/state`` says ready.
What is asserted is the ground truth of the simulator's exit line: the kit was enabled by
amdrive, the car came to a standstill behind the braking lead while it was enabled (by its
plans, or by the gate's emergency braking: how close it stopped is the bench's figure, not
this test's), nothing collided, and both processes stopped cleanly on SIGTERM.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import can
import pytest

from can_dbc.codec import Codec
from drive.config import load_config
from drive.sim.ecu_config import load_sim_config

ROOT = Path(__file__).resolve().parents[2]
RUN_TOML = ROOT / "deploy" / "bench-run.toml"
SIM_TOML = ROOT / "deploy" / "bench-sim.toml"
_MAIN = "import sys; from drive.cli import main; sys.exit(main())"
DBW_STATUS_ID, WHEEL_SPEEDS_FRONT_ID = 0x0E0, 0x0B0
#: a bound on waiting for the car to engage and stop behind the lead (it brakes at 12 s;
#: the car is stopped about 9 s later on an idle machine)
WAIT_S = 90.0
#: the car counts as stopped once every front wheel speed in the frame log read 0 this long
STOPPED_FOR_S = 1.0


def _port_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


class _Proc:
    def __init__(self, name: str, args: list[str], cwd: Path) -> None:
        self.out_path, self.err_path = cwd / f"{name}.out", cwd / f"{name}.err"
        self._out: IO[str] = self.out_path.open("w")
        self._err: IO[str] = self.err_path.open("w")
        env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _MAIN, *args], cwd=cwd, env=env, stdout=self._out,
            stderr=self._err, text=True,
        )  # fmt: skip

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            code = self.proc.wait(10.0)
        self._out.close()
        self._err.close()
        return code

    def stderr(self) -> str:
        return self.err_path.read_text()


@pytest.fixture
def pair(tmp_path: Path) -> Iterator[tuple[_Proc, _Proc]]:
    for port in (7447, 7448):
        assert _port_free(port), f"tcp/127.0.0.1:{port} is in use: the deploy configs need it"
    run = _Proc("run", ["run", "--config", str(RUN_TOML)], tmp_path)
    time.sleep(1.0)  # the README's order: the daemon first (either order works)
    sim = _Proc("sim", ["sim", "--config", str(SIM_TOML)], tmp_path)
    try:
        yield run, sim
    finally:
        for p in (run, sim):
            if p.proc.poll() is None:
                p.proc.kill()
                p.proc.wait(10.0)


def _stopped_after_driving_engaged(log_path: Path) -> bool:
    """Whether the daemon's frame log shows the kit enabled with the car moving, and later
    the front wheels at 0 km/h for :data:`STOPPED_FOR_S`."""
    if not log_path.exists():
        return False
    codec = Codec.default()
    enabled = drove = False
    still_since: float | None = None
    try:
        frames = list(can.LogReader(str(log_path)))
    except (ValueError, IndexError):  # a line being written
        return False
    for m in frames:
        if m.arbitration_id == DBW_STATUS_ID:
            enabled = bool(codec.decode(m.arbitration_id, m.data).signals["DBW_ENABLED"])
        elif m.arbitration_id == WHEEL_SPEEDS_FRONT_ID:
            sig = codec.decode(m.arbitration_id, m.data).signals
            speed = max(sig["WHEEL_SPEED_FL"], sig["WHEEL_SPEED_FR"])
            drove = drove or (enabled and speed > 10.0)
            if drove and speed == 0.0:
                still_since = m.timestamp if still_since is None else still_since
                if m.timestamp - still_since >= STOPPED_FOR_S:
                    return True
            else:
                still_since = None
    return False


def test_the_deploy_configs_name_the_same_bus_car_and_zenoh_link() -> None:
    run, sim = load_config(RUN_TOML), load_sim_config(SIM_TOML)
    assert (run.bus.interface, run.bus.channel, run.bus.udp_port) == (
        sim.bus.interface, sim.bus.channel, sim.bus.udp_port,
    )  # fmt: skip
    assert run.bus.interface == "udp_multicast"
    assert run.vehicle.id == sim.vehicle_id
    assert list(sim.zenoh.connect) == list(run.zenoh.listen)
    assert sim.engage == "when_ready"


def test_the_run_config_is_the_simulated_cars_calibration() -> None:
    """deploy/bench-run.toml holds the bench's calibration of the simulated car, rounded."""
    from drive.bench.faults_process import daemon_config

    bench: dict[str, Any] = daemon_config(
        {"interface": "udp_multicast", "channel": "239.74.0.1", "udp_port": 43113},
        zenoh_port=7447, log_path=Path("x.log"), flush_s=1.0, max_bytes=1 << 20,
    )  # fmt: skip
    deploy = tomllib.loads(RUN_TOML.read_text())

    def close(a: Any, b: Any, path: str) -> None:
        if isinstance(a, dict):
            for k, v in a.items():
                close(v, b[k], f"{path}.{k}")
        elif isinstance(a, list):
            assert len(a) == len(b), path
            for k, (x, y) in enumerate(zip(a, b, strict=True)):
                close(x, y, f"{path}[{k}]")
        elif isinstance(a, float):
            assert abs(a - b) <= 1e-3 + 1e-3 * abs(b), f"{path}: {a} vs the bench's {b}"
        else:
            assert a == b, path

    for section in ("vehicle", "control", "estimator"):
        keep = {k: v for k, v in deploy[section].items() if k != "id"}
        close(keep, bench[section], section)
    close(deploy["planner"], bench["planner"], "planner")


@pytest.mark.slow
def test_the_pair_engages_stops_behind_the_braking_lead_and_exits_on_sigterm(
    pair: tuple[_Proc, _Proc], tmp_path: Path
) -> None:
    run, sim = pair
    log_path = tmp_path / "amdrive-bench-frames.log"
    started = time.monotonic()
    while not _stopped_after_driving_engaged(log_path):
        assert run.proc.poll() is None, run.stderr()[-2000:]
        assert sim.proc.poll() is None, sim.stderr()[-2000:]
        assert time.monotonic() - started < WAIT_S, run.stderr()[-3000:]
        time.sleep(1.0)
    assert "-> ENGAGED" in run.stderr()
    assert run.stop() == 0, run.stderr()[-2000:]  # the daemon first: it hands the car back
    assert sim.stop() == 0, sim.stderr()[-2000:]
    truth = json.loads(sim.out_path.read_text().strip().splitlines()[-1])
    enabled = [t["mono_ns"] for t in truth["dbw_transitions"] if t["to"] == "ENABLED"]
    disabled = [t["mono_ns"] for t in truth["dbw_transitions"] if t["to"] == "DISABLED"]
    assert enabled, truth["dbw_transitions"]
    assert truth["engage_presses"], truth
    # the standstill came while the kit was enabled: amdrive stopped the car, not the driver
    stops = [s["mono_ns"] for s in truth["standstill"] if s["mono_ns"] > enabled[0]]
    assert stops, (truth["standstill"], truth["final"])
    assert not [d for d in disabled if enabled[0] < d < stops[0]], truth["dbw_transitions"]
    assert truth["collision"] is False, truth["min_gap_m"]
    summary = next(
        json.loads(line.split("counters at exit: ", 1)[1])
        for line in run.stderr().splitlines()
        if "counters at exit: " in line
    )
    assert summary["counters"]["plans_accepted"] > 0
    assert summary["counters"]["foreign_command_frames"] == 0
