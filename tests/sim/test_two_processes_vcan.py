"""Issue 5: the simulator and the daemon as two processes on SocketCAN ``vcan0``, in real time.

``amdrive sim`` (the car, its DBW kit, a lead vehicle at 15 m/s, perception over Zenoh) and
``amdrive run`` (the daemon, its planner in a process of its own) both on the ``vcan_channel``
fixture's interface, as on a bench with a real kernel CAN stack; a third socket records the
bus. The safety driver presses ENGAGE (SIGUSR1 to the simulator) until the daemon and the kit
are engaged; then the car drives for a few seconds of its own time; SIGTERM stops both.
Checked: engaged and moving, no collision (the simulator's ground truth), every frame on the
bus decodes with the DBC with good checksums, the kit rejected no command frame, both exit 0.

Inside the qemu guest (TCG, no KVM) Python runs many times slower than on the host: waits are
bounded generously; what is asserted is behaviour, never timing. There the test is an expected
failure, for reasons measured, not guessed: with one emulated CPU (run 2026-12-14) the
daemon's planner process did not start within its 60 s start timeout; with two
(``python -m tests.vcan_guest run --cpus 2``, multi-threaded TCG, run 2026-12-21) everything
starts, but the simulator's 1 kHz world runs at ~6 % of real time (its input messages were
72 s old at one moment and 238 s old 176 s later: the world advanced ~10 s) and the daemon
rightly rejects them as stale, so it never has a goal to engage on (80 presses). On a host
with vcan (or a KVM guest) it must pass.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import can
import pytest

from can_dbc.codec import Codec
from can_dbc.monitor import ReceptionMonitor
from drive.bench.faults_process import daemon_config, sim_config
from drive.bench.process_harness import BusObserver, Child, free_port, toml_text, wait_until

ENGAGED = 1.0


@pytest.mark.vcan
@pytest.mark.xfail(
    os.environ.get("AMDRIVE_VCAN_IN_GUEST") == "1",
    reason="TCG guest: the simulated world runs at ~6 % of real time (2 vCPUs; with 1 the "
    "planner process does not start within 60 s), the daemon rejects its stale inputs",
    strict=False,
)
def test_simulator_and_daemon_as_two_processes_on_vcan_drive_without_collision(
    tmp_path: Path, vcan_channel: str
) -> None:
    bus_table = {"interface": "socketcan", "channel": vcan_channel}
    daemon_zenoh, sim_zenoh = free_port(), free_port()
    # the guest has no /dev/shm: Zenoh's shared-memory transport off (loopback TCP is enough)
    zenoh_file = tmp_path / "zenoh.json5"
    zenoh_file.write_text("{transport: {shared_memory: {enabled: false}}}\n")
    sim_cfg = sim_config(bus_table, daemon_zenoh=daemon_zenoh, sim_zenoh=sim_zenoh)
    sim_cfg["zenoh"]["config_file"] = str(zenoh_file)
    sim_toml = tmp_path / "sim.toml"
    sim_toml.write_text(toml_text(sim_cfg))
    log_path = tmp_path / "daemon" / "frames.log"
    daemon_cfg = daemon_config(
        bus_table, zenoh_port=daemon_zenoh, log_path=log_path, flush_s=1.0,
        max_bytes=64 * 1024 * 1024,
    )  # fmt: skip
    daemon_cfg["zenoh"]["config_file"] = str(zenoh_file)
    daemon_toml = tmp_path / "daemon.toml"
    daemon_toml.write_text(toml_text(daemon_cfg))
    bus = can.Bus(interface="socketcan", channel=vcan_channel)
    observer = BusObserver(bus)
    children: list[Child] = []
    try:
        sim = Child.amdrive("sim", tmp_path, "sim", "--config", str(sim_toml))
        children.append(sim)
        daemon = Child.amdrive("daemon", tmp_path, "run", "--config", str(daemon_toml))
        children.append(daemon)
        started = daemon.started_ns
        up = wait_until(
            lambda: (
                (
                    observer.value("AMD_HEARTBEAT", "SYSTEM_STATE", started) is not None
                    and observer.value("DBW_STATUS", "DBW_ENABLED", started) is not None
                )
                or not (sim.alive() and daemon.alive())
            ),
            300.0,
            poll_s=0.2,
        )
        assert up and sim.alive() and daemon.alive(), (
            sim.stderr()[-2000:],
            daemon.stderr()[-2000:],
        )
        presses = 0
        engaged_ns = None
        deadline = time.monotonic() + 240.0
        while engaged_ns is None and time.monotonic() < deadline:
            assert sim.alive() and daemon.alive(), daemon.stderr()[-3000:]
            pressed = sim.signal(signal.SIGUSR1)
            presses += 1

            def engaged(since: int = pressed) -> bool:
                return (
                    observer.value("AMD_HEARTBEAT", "SYSTEM_STATE", since) == ENGAGED
                    and observer.value("DBW_STATUS", "DBW_ENABLED", since) == 1.0
                )

            if wait_until(engaged, 3.0, poll_s=0.05):
                engaged_ns = time.monotonic_ns()
        assert engaged_ns is not None, (presses, daemon.stderr()[-3000:])
        # drive: a few seconds of the simulated car's own frames (its clock, not ours)
        first = len(observer.snapshot())
        assert wait_until(
            lambda: sum(s.frame_id == 0x0B1 for s in observer.snapshot()[first:]) >= 300,
            120.0,
            poll_s=0.2,
        )
        speed_kph = observer.value("WHEEL_SPEEDS_FRONT", "WHEEL_SPEED_FL")
        still_engaged = observer.value("AMD_HEARTBEAT", "SYSTEM_STATE") == ENGAGED
        daemon_status = daemon.stop(60.0)
        sim_status = sim.stop(60.0)
    finally:
        for child in reversed(children):
            child.stop()
        observer.close()
        bus.shutdown()
    truth = sim.last_json()
    summary = daemon.exit_summary()
    print("presses", presses, "speed km/h", speed_kph, "still engaged", still_engaged)
    print(
        "sim:", {k: truth[k] for k in ("dbw_transitions", "min_gap_m", "rate")} if truth else None
    )
    print("daemon:", summary)
    assert daemon_status == 0 and sim_status == 0, daemon.stderr()[-2000:]
    assert truth is not None and summary is not None
    assert truth["collision"] is False and truth["min_gap_m"] > 0.0
    assert speed_kph is not None and speed_kph > 5.0  # the car moves under amdrive's control
    assert any(t["to"] == "ENABLED" for t in truth["dbw_transitions"])
    # the kit took every command frame: good checksums and counters on a real CAN stack
    assert truth["rejected"] == dict.fromkeys(truth["rejected"], 0)
    # every frame on the bus decodes with the DBC (checksum, length); counters checked per ID
    codec = Codec.default()
    monitor = ReceptionMonitor(codec)
    for seen in observer.snapshot():
        monitor.update(
            can.Message(arbitration_id=seen.frame_id, data=seen.data, is_extended_id=False),
            seen.mono_ns,
        )
    errors = monitor.errors
    assert errors.frames > 1000
    assert errors.bad_checksum == errors.wrong_dlc == errors.decode_error == errors.unknown_id == 0
    assert errors.bad_counter == 0, errors
    assert summary["monitor"]["bad_checksum"] == 0
