"""A second sender of amdrive's command frames is a fault: another node commands the car.

On every interface the daemon gets no frame of its own back (``udp_multicast``'s loopback echo
is dropped by the link), so a received frame with one of its transmit IDs came from another
node: the gate's fault ``command_id_seen`` latches (a controlled stop if engaged), for the rest
of the process's life, counted and with the frame in the frame log.
"""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from drive_daemon_helpers import Bench
from drive_foreign_sender import bus_section, check_a_foreign_sender_is_caught, throttle_frame

from drive.safety_types import SystemState
from drive.sim.vehicle import DriverEvent, DriverScript


def test_an_engaged_car_stops_within_one_command_period_of_a_foreign_command_frame() -> None:
    presses = [1.0, 8.0]  # the second press, after the stop, must be refused
    events = [DriverEvent(t_s=t, engage_button=True) for t in presses]
    events += [DriverEvent(t_s=t + 0.2) for t in presses]
    with Bench(driver=DriverScript(events)) as bench:
        other = can.Bus(interface="virtual", channel=bench.daemon_bus.channel_id)
        try:
            bench.run(4.0)
            gate = bench.daemon.core.gate
            assert gate.state is SystemState.ENGAGED
            assert bench.daemon.counters.foreign_command_frames == 0
            other.send(throttle_frame())
            sent_s = bench.now_ns / 1e9
            trace = bench.run(12.0)
        finally:
            other.shutdown()
        stopped = trace.first("STOPPING", after_s=sent_s)
        assert stopped is not None and stopped - sent_s <= 0.02 + 1e-9  # one command period
        assert "command_id_seen" in gate.faults
        assert "THROTTLE_CMD (0x100#" in str(bench.daemon.core.foreign_sender)
        assert trace.first("ENGAGED", after_s=stopped) is None  # the press at 8 s is refused
        assert bench.daemon.counters.foreign_command_frames == 1
        assert bench.daemon.can_stats().foreign_command_frames == 1


@pytest.mark.parametrize("interface", ["virtual", "udp_multicast"])
def test_a_foreign_sender_is_caught_and_the_daemons_own_frames_are_not(
    interface: str, tmp_path: Path
) -> None:
    check_a_foreign_sender_is_caught(bus_section(interface), tmp_path / "frames.log")
