"""Bus load on a real kernel CAN stack: a foreign flood paced above 100 % of 500 kbit/s on
``vcan0`` while the vehicle's frames arrive; the kernel's acceptance filter keeps every one.

The flood is can-utils' ``cangen`` (C, so it keeps its rate inside the emulated guest where a
Python sender could not), one foreign ID in bursts paced for more than the frame rate which
fills 500 kbit/s together with the DBC traffic (:func:`drive.bench.busload_flood.plan_flood`);
vcan has no bitrate, so the rate it reaches is read from the interface's own ``tx_packets``
counter: the claim is made for that measured load, and only for a heavy one (``MIN_LOAD``).
The vehicle's frames (IMU, its own rolling counter and checksum) come from a python-can sender
and are received by amdrive's own path: :class:`drive.bus.CanLink` with the kernel filters of
:func:`drive.bus.can_filters` feeding a :class:`can_dbc.monitor.ReceptionMonitor`, whose
counter check would see any frame missed.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import can
import pytest

from can_dbc.codec import Codec
from can_dbc.monitor import ReceptionMonitor
from drive.bench.busload_flood import plan_flood
from drive.bench.process_harness import wait_until
from drive.bus import BusConfig, CanLink, can_filters, frame_message

pytestmark = pytest.mark.vcan

FOREIGN_ID = 0x5A5  # not in the vehicle DBC
VEHICLE_FRAMES = 400
IMU = {"YAW_RATE": 0.05, "ACCEL_LON": 0.5, "ACCEL_LAT": -0.2}


BURST = 32  # frames per cangen burst: fewer sleeps, so the rate holds in the emulated guest
#: bursts paced for this many times the 100 % rate: cangen's sleeps only ever come late (in the
#: TCG guest ~1.8 ms each: paced at 1.25x it reached 3 623 of the 3 650 frames/s needed)
PACE = 2.0
#: the smallest measured flood, as a fraction of the 100 % rate, the test's claim is made for
MIN_LOAD = 0.5


def _tx_packets(channel: str) -> int:
    return int(Path(f"/sys/class/net/{channel}/statistics/tx_packets").read_text())


def test_kernel_filter_keeps_every_vehicle_frame_under_a_foreign_flood(vcan_channel: str) -> None:
    cangen = shutil.which("cangen")
    if cangen is None:
        pytest.fail("cangen (can-utils) is needed for the flood: apt-get install can-utils")
    plan, _ = plan_flood(load=1.0)
    gap_ms = 1000.0 * BURST / (PACE * plan.frames_per_s)
    codec = Codec.default()
    monitor = ReceptionMonitor(codec)
    received: list[int] = []

    def on_frame(msg: can.Message) -> None:
        decoded = monitor.update(msg, time.monotonic_ns())
        received.append(-1 if decoded is None else int(decoded.counter or 0))

    cfg = BusConfig(interface="socketcan", channel=vcan_channel, recv_timeout_s=0.05)
    link = CanLink(cfg, [on_frame], filters=can_filters(monitor.frame_ids))
    sender = can.Bus(interface="socketcan", channel=vcan_channel)
    flood = None
    try:
        link.start()
        assert link.wait_connected(10.0)
        # bursts of BURST frames every gap_ms, fixed foreign ID, 8 random bytes; -p polls on
        # a full queue instead of dropping
        flood = subprocess.Popen(
            [cangen, vcan_channel, "-g", f"{gap_ms:.3f}", "-c", str(BURST),
             "-I", f"{FOREIGN_ID:X}", "-L", "8", "-D", "r", "-p", "10"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )  # fmt: skip
        time.sleep(0.5)  # the flood is running before the first vehicle frame
        assert flood.poll() is None, flood.stderr.read() if flood.stderr else ""
        t0, tx0 = time.monotonic(), _tx_packets(vcan_channel)
        for _ in range(VEHICLE_FRAMES):
            sender.send(frame_message(codec.encode("IMU", IMU)))
            time.sleep(0.002)
        wait_until(lambda: len(received) >= VEHICLE_FRAMES, 30.0, poll_s=0.05)
        elapsed_s = time.monotonic() - t0
        foreign_fps = (_tx_packets(vcan_channel) - tx0 - VEHICLE_FRAMES) / elapsed_s
    finally:
        if flood is not None:
            flood.terminate()
            flood.wait(10.0)
        link.stop()
        sender.shutdown()
    print(
        f"flood {foreign_fps:.0f} frames/s of {plan.frames_per_s:.0f} for 100 % of 500 kbit/s "
        f"(gap {gap_ms:.3f} ms); vehicle frames {len(received)} of {VEHICLE_FRAMES} in "
        f"{elapsed_s:.1f} s"
    )
    # the flood was real: the claim is for the load measured on the interface, whatever this
    # machine let cangen reach (TCG guests measured 76-99 % of the 100 % rate), and it holds
    # only for a heavy flood: at least half of a saturated 500 kbit/s bus, ~25x the vehicle
    # frames' rate here
    load = foreign_fps / plan.frames_per_s
    print(f"foreign load {100.0 * load:.0f} % of 500 kbit/s")
    assert load >= MIN_LOAD, (foreign_fps, plan.frames_per_s)
    # every vehicle frame arrived, in order, none decoded badly, none foreign let through
    assert len(received) == VEHICLE_FRAMES
    assert received == [i % 16 for i in range(VEHICLE_FRAMES)]
    errors = monitor.errors
    assert errors.frames == VEHICLE_FRAMES
    assert errors.bad_counter == errors.bad_checksum == errors.unknown_id == 0
