"""``amdrive sim`` as its own process: config errors, a clean SIGTERM, frames on a real bus.

The two-process tests start ``amdrive sim`` with ``sys.executable`` and read its frames in
this process on ``udp_multicast`` (and, marked ``vcan``, on SocketCAN inside the qemu guest).
Rates are measured and printed; the vcan test checks them against the DBC cycle times with a
tolerance wide enough for an emulated guest on a shared machine.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from can_dbc.codec import Codec
from can_dbc.mapping import default_mapping
from can_dbc.monitor import ReceptionMonitor
from drive.bus import frame_message
from drive.cli import main
from drive.sim.ecu_config import SimConfig, load_sim_config

ROOT = Path(__file__).resolve().parents[2]
_MAIN = "import sys; from drive.cli import main; sys.exit(main())"


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "sim.toml"
    path.write_text(text)
    return path


def _wait(predicate: Callable[[], bool], timeout_s: float = 20.0) -> bool:
    """Poll until ``predicate()`` (a bound on waiting, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ("seed = -1\n", "seed"),
        ('scenario = "motorway"\n', "scenario"),
        ('[bus]\ninterface = "pcan"\n', "bus.interface"),
        ("[world]\nperception_period_ms = 0\n", "world.perception_period_ms"),
        ("[[driver]]\nt_s = 1.0\nbrake_pedal_pct = 150.0\n", "driver.0.brake_pedal_pct"),
        ('[zenoh]\nlisten = ["127.0.0.1:7448"]\n', "zenoh.listen"),
        ("colour = 3\n", "colour"),
        ('engage = "soon"\n', "engage"),
        ('engage = "when_ready"\n[zenoh]\nenabled = false\n', "engage"),  # needs safety/state
        ('engage = "when_ready"\n[[driver]]\nt_s = 1.0\n', "engage"),  # presses by itself
    ],
)
def test_bad_config_exits_2_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, field: str
) -> None:
    assert main(["sim", "--config", str(_write(tmp_path, text))]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{field}:" in err, err


def test_bad_scenario_override_and_unreadable_files_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, "[overrides]\nlead_gap_m = -5.0\n")
    assert main(["sim", "--config", str(path)]) == 2
    assert "lead_gap_m" in capsys.readouterr().err
    assert main(["sim", "--config", str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err
    assert main(["sim", "--config", str(_write(tmp_path, "seed = [\n"))]) == 2
    assert "not TOML" in capsys.readouterr().err


def test_defaults_run_without_a_config() -> None:
    cfg = load_sim_config(None)
    assert cfg == SimConfig()
    assert cfg.bus.interface == "virtual"  # runs on any machine
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7448",) and not cfg.zenoh.multicast_scouting
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7447",)  # the daemon's default listen


def test_a_short_run_in_process_exits_0_with_counters(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _write(tmp_path, "duration_s = 0.3\n[zenoh]\nenabled = false\n")
    assert main(["sim", "--config", str(path)]) == 0
    counters = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # every 10 ms slot of the 0.3 s was sent, or skipped and counted (a loaded machine)
    slots = counters["tx_frames"]["IMU"] + counters["skipped_slots"]["IMU"]
    assert abs(slots - counters["world_time_s"] * 100) <= 2
    assert counters["tx_frames"]["IMU"] > 0 and 0.0 < counters["world_time_s"] <= 0.3
    assert counters["tx_errors"] == 0 and counters["rate"]["ticks"] > 0


class _Process:
    """``amdrive sim --config FILE`` in a child process, stopped with SIGTERM."""

    def __init__(self, config: Path) -> None:
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _MAIN, "sim", "--config", str(config)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )

    def stop(self) -> tuple[int, str, str]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            out, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
        return self.proc.returncode, out, err


class _Recorder:
    """Decodes every received vehicle frame with the DBC; keeps receive stamps and values."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.codec = Codec.default()
        self.mapping = default_mapping().bind(self.codec)
        self.monitor = ReceptionMonitor(self.codec)
        self.stamps: dict[str, list[float]] = {name: [] for name in self.monitor.messages}
        self.received = dict.fromkeys(self.monitor.messages, 0)
        self.values: dict[str, object] = {}
        self.enabled_seen = False
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            msg = self.bus.recv(0.05)
            if msg is None:
                if self._stop.is_set():
                    return  # stopped and drained
                continue
            decoded = self.monitor.update(msg, time.monotonic_ns())
            if decoded is None:
                continue
            self.stamps[decoded.message].append(msg.timestamp)
            self.received[decoded.message] += 1
            q = self.mapping.inputs_from(decoded)
            self.values.update(q)
            if q.get("dbw_enabled") is True:
                self.enabled_seen = True

    def count(self, name: str) -> int:
        return len(self.stamps[name])

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def periods_ms(self, stat: Callable[..., float] = np.mean) -> dict[str, float]:
        """Mean (or ``stat``) period of each message over what was received."""
        return {
            name: float(stat(np.diff(s)) * 1e3) if len(s) > 1 else float("nan")
            for name, s in self.stamps.items()
        }


def _commands(bus: can.BusABC, stop: threading.Event) -> None:
    """What a daemon sends: heartbeat asking to engage, idle commands, every 20 ms."""
    mapping = default_mapping().bind(Codec.default())
    quantities: dict[str, float | bool | int] = {
        "throttle_pct": 0.0,
        "throttle_enable": True,
        "brake_pct": 10.0,
        "brake_enable": True,
        "steer_wheel_angle_cmd_rad": 0.0,
        "steer_wheel_rate_limit_radps": 6.0,
        "steer_enable": True,
        "enable_request": True,
        "system_state": 1,
        "speed_setpoint_mps": 0.0,
        "accel_setpoint_mps2": 0.0,
        "yaw_rate_setpoint_radps": 0.0,
    }
    next_t = time.monotonic()
    while not stop.is_set():
        for frame in mapping.encode(quantities):
            bus.send(frame_message(frame))
        next_t += 0.02
        stop.wait(max(next_t - time.monotonic(), 0.0))


@pytest.fixture
def udp_group() -> Iterator[tuple[str, int]]:
    yield "239.74.163.2", 41000 + os.getpid() % 20000


def test_two_processes_on_udp_multicast(tmp_path: Path, udp_group: tuple[str, int]) -> None:
    group, port = udp_group
    zenoh_port, sim_zenoh_port = _free_port(), _free_port()
    config = _write(
        tmp_path,
        f"""
scenario = "sudden-braking"
[bus]
interface = "udp_multicast"
channel = "{group}"
udp_port = {port}
[zenoh]
listen = ["tcp/127.0.0.1:{sim_zenoh_port}"]
connect = ["tcp/127.0.0.1:{zenoh_port}"]
[world]
engage_at_s = 0.05
""",
    )
    try:
        bus = can.Bus(interface="udp_multicast", channel=group, port=port)
    except (OSError, can.CanError) as e:
        pytest.skip(f"udp_multicast unavailable here: {e}")
    from drive.config import ZenohConfig
    from drive.telemetry import open_session
    from drive.zenoh_inputs import InputStore, ZenohInputs

    store = InputStore(max_age_s=5.0)
    stop = threading.Event()
    with open_session(ZenohConfig(listen=(f"tcp/127.0.0.1:{zenoh_port}",))) as session:
        inputs = ZenohInputs(session, "bench", store)
        recorder = _Recorder(bus)
        sender = threading.Thread(target=_commands, args=(bus, stop), daemon=True)
        sim = _Process(config)
        try:
            assert _wait(lambda: all(recorder.count(n) >= 50 for n in recorder.stamps)), (
                recorder.periods_ms(),
                sim.proc.poll(),
            )
            sender.start()
            assert _wait(lambda: recorder.enabled_seen), recorder.values
            assert _wait(lambda: store.accepted["input/obstacles"] >= 3)
            assert _wait(lambda: store.accepted["input/goal"] >= 3)
        finally:
            stop.set()
            rc, out, err = sim.stop()
            recorder.close()
            inputs.close()
            bus.shutdown()
    assert rc == 0, err
    print("udp_multicast mean periods (ms, shared machine):", recorder.periods_ms())
    print("udp_multicast median periods (ms):", recorder.periods_ms(np.median))
    errors = recorder.monitor.errors
    assert errors.bad_checksum == errors.wrong_dlc == errors.decode_error == 0
    assert errors.good > 0
    counters = json.loads(out.strip().splitlines()[-1])
    assert counters["rejected"] == dict.fromkeys(counters["rejected"], 0)
    assert counters["rx_frames"] > 0 and counters["zenoh"]["published"] > 0
    assert sum(store.rejected["input/obstacles"].values()) == 0
    latest = store.latest("input/obstacles")
    assert latest is not None
    assert any(o.id == "vehicle-1" for o in latest.message.obstacles)  # type: ignore[attr-defined]


@pytest.mark.vcan
def test_amdrive_sim_on_vcan(tmp_path: Path, vcan_channel: str) -> None:
    config = _write(
        tmp_path,
        f"""
[bus]
interface = "socketcan"
channel = "{vcan_channel}"
[zenoh]
enabled = false
""",
    )
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    recorder = _Recorder(bus)
    sim = _Process(config)
    try:
        # Python starts slowly in an emulated guest: wait for the first frames, then record a
        # window of frames (how long it lasts is not what is tested)
        started = _wait(lambda: all(recorder.count(n) >= 2 for n in recorder.stamps), 240.0)
        for stamps in recorder.stamps.values():
            stamps.clear()
        counted = started and _wait(
            lambda: all(recorder.count(n) >= 100 for n in recorder.stamps), 20.0
        )
    finally:
        rc, out, err = sim.stop()
        recorder.close()
        bus.shutdown()
    assert started, (rc, out, err)
    assert rc == 0, err
    counters = json.loads(out.strip().splitlines()[-1])
    periods = recorder.periods_ms()
    print("sim counters:", counters)
    print("vcan mean periods (ms, kernel receive stamps):", periods)
    print("vcan median periods (ms):", recorder.periods_ms(np.median))
    errors = recorder.monitor.errors
    # every frame decoded with the DBC: good checksums, lengths and rolling counters, none lost
    assert errors.frames == errors.good > 0, errors
    assert recorder.received == counters["tx_frames"]
    codec = Codec.default()
    world_ms = counters["world_time_s"] * 1e3
    kept_up = counted and not any(counters["skipped_slots"].values())
    for name, period in periods.items():
        cycle = codec.spec(name).cycle_time_ms
        assert cycle is not None
        # every slot of the DBC cycle up to the end was sent, or skipped and counted (a
        # simulator too slow for real time, as in an emulated guest, skips late slots)
        slots = counters["tx_frames"][name] + counters["skipped_slots"][name]
        assert abs(slots - world_ms / cycle) <= 2, (name, slots, world_ms)
        if kept_up:
            # the absolute schedule keeps the mean rate on the bus
            assert abs(period - cycle) <= 0.1 * cycle, (name, period)


def test_the_example_config_validates() -> None:
    cfg = load_sim_config(ROOT / "deploy" / "sim-vcan.toml")
    assert cfg.bus.interface == "socketcan" and cfg.bus.channel == "vcan0"
    assert cfg.zenoh.connect == ("tcp/127.0.0.1:7447",)


def test_faults_in_the_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_sim_config(_write(tmp_path, '[[faults]]\nt_s = 2.0\ncode = "STEER"\n'))
    assert cfg.faults[0].code == "STEER"
    bad = _write(tmp_path, '[[faults]]\nt_s = 2.0\ncode = "FLAT_TYRE"\n')
    assert main(["sim", "--config", str(bad)]) == 2
    assert "faults.0.code:" in capsys.readouterr().err


def test_the_help_says_what_the_simulator_is_and_its_signals(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from drive.cli import main

    with pytest.raises(SystemExit) as done:
        main(["sim", "--help"])
    assert done.value.code == 0
    shown = " ".join(capsys.readouterr().out.split())
    assert "The simulated vehicle of one scenario" in shown
    assert "SIGUSR1 presses ENGAGE" in shown and "SIGUSR2" in shown and "SIGTERM" in shown


def test_the_exit_line_records_the_standstill_of_a_car_that_stops() -> None:
    """The simulated car's own speeds are numpy floats: the standstill is still recorded."""
    from types import SimpleNamespace

    from drive.cli.sim import _GroundTruth
    from drive.sim.driver import DriverModelParams
    from drive.sim.scenarios import build_scenario
    from drive.sim.world import SimWorld, WorldParams

    scenario = build_scenario("sudden-braking", seed=0, overrides={"brake_time_s": 1.0})
    params = WorldParams(engage_at_s=None, driver_model=DriverModelParams())
    world = SimWorld(scenario, params, start_ns=0)
    truth = _GroundTruth(SimpleNamespace(world=world))
    for k in range(1, 15_000):  # the driver stops behind the lead within 15 s
        world.advance(k * 1_000_000)
        truth.update(k * 1_000_000)
    record = truth.as_json()
    assert record["final"]["speed_mps"] <= 0.05
    assert len(record["standstill"]) >= 1, record["final"]
    assert record["standstill"][0]["x_m"] <= record["final"]["x_m"]
