"""A daemon on its own bus and a second sender of amdrive's command frames beside it (the
foreign-sender tests on ``virtual``, ``udp_multicast`` and, in the qemu guest, vcan)."""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path
from typing import Any

import can
from drive_zenoh_helpers import wait_for

from can_dbc.codec import Codec
from drive.config import validate_config
from drive.daemon import Daemon
from drive.safety_types import SystemState

THROTTLE = {"THROTTLE_PEDAL_CMD": 30.0, "THROTTLE_ENABLE": 1}


def throttle_frame(counter: int = 3) -> can.Message:
    """A well-formed THROTTLE_CMD (good counter and checksum), as another sender would send."""
    frame = Codec.default().encode_with_counter("THROTTLE_CMD", THROTTLE, counter)
    return can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False)


def bus_section(interface: str) -> dict[str, Any]:
    if interface == "udp_multicast":
        # a port no one on this machine holds now (python-can binds the group's port on every
        # address: another run's traffic on the same port would be ours)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("", 0))
            port = int(s.getsockname()[1])
        return {"interface": interface, "channel": "239.74.163.3", "udp_port": port}
    return {"interface": interface, "channel": f"amdrive-foreign-{os.getpid()}"}


def _other_bus(section: dict[str, Any]) -> can.BusABC:
    if section["interface"] == "udp_multicast":
        return can.Bus(
            interface="udp_multicast", channel=section["channel"], port=section["udp_port"]
        )
    return can.Bus(interface=section["interface"], channel=section["channel"])


def check_a_foreign_sender_is_caught(section: dict[str, Any], log_path: Path) -> None:
    """The daemon on its own CanLink of ``section``: its own frames never fault it; one
    command frame from another socket does, and the frame log holds that frame."""
    cfg = validate_config(
        {
            "bus": section,
            "zenoh": {"enabled": False},
            "logging": {"frame_log_path": str(log_path), "frame_log_format": "log"},
        }
    )
    daemon = Daemon(cfg, planner_mode="inline")
    status: list[int] = []
    thread = threading.Thread(target=lambda: status.append(daemon.run()), daemon=True)
    other = None
    try:
        other = _other_bus(section)
        thread.start()
        assert wait_for(lambda: daemon.counters.tx_frames > 200, 60.0), "the daemon never sent"
        # a second of its own frames (and on udp_multicast their loopback echoes): no fault
        time.sleep(1.0)
        assert daemon.counters.foreign_command_frames == 0
        assert "command_id_seen" not in daemon.core.gate.faults
        foreign = throttle_frame(counter=7)
        other.send(foreign)
        assert wait_for(lambda: "command_id_seen" in daemon.core.gate.faults, 5.0)
        assert daemon.counters.foreign_command_frames == 1
        assert daemon.core.gate.state is SystemState.FAULT
    finally:
        if other is not None:
            other.shutdown()
        daemon.request_stop()
        thread.join(timeout=30)
    assert status == [0]
    # the frame is in the log as received: "(stamp) channel 100#DATA"
    logged = [line for line in log_path.read_text().splitlines() if " 100#" in line]
    received = [line for line in logged if foreign.data.hex().upper() in line]
    assert len(received) == 1
