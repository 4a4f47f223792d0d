"""Nothing lost: frame-log rotation, retention, restarts and kills; telemetry drops counted.

The kill test writes frames from a child process at a steady rate, SIGKILLs it and counts what
the log kept: every frame before the last flush, in order (the bound is in frames, not in a
timing assertion).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import can
import pytest

from can_dbc.codec import Codec
from drive.bench.busload_flood import FOREIGN_IDS, plan_flood
from drive.bench.process_harness import (
    counter_losses,
    missing,
    period_jitter,
    read_log,
    toml_text,
)
from drive.config import load_config
from drive.framelog import FrameLog, FrameLogConfig, log_files, rotated_files
from drive.messages import SafetyEventMsg
from drive.telemetry import TelemetryPublisher

ROOT = Path(__file__).resolve().parents[2]


def _frames(n: int, start: int = 0) -> list[can.Message]:
    """IMU frames with rolling counters; the yaw rate numbers them (distinct payloads)."""
    codec = Codec.default()
    out = []
    for i in range(start, start + n):
        frame = codec.encode_with_counter(
            "IMU", {"YAW_RATE": (i % 5000) * 0.01, "ACCEL_LON": 0.0, "ACCEL_LAT": 0.0}, i % 16
        )
        out.append(
            can.Message(
                timestamp=1000.0 + i * 0.001,
                arbitration_id=frame.frame_id,
                data=frame.data,
                is_extended_id=False,
                channel="vcan0",
            )
        )
    return out


def _log(path: Path, frames: list[can.Message], **config: Any) -> FrameLog:
    log = FrameLog(FrameLogConfig.model_validate({"path": path, **config}))
    for msg in frames:
        log.on_message_received(msg)
    log.stop()
    return log


def test_rotated_files_concatenate_to_the_full_sequence_in_order(tmp_path: Path) -> None:
    path = tmp_path / "frames.log"
    sent = _frames(3000)
    _log(path, sent, max_bytes=16_000)
    assert len(rotated_files(path)) >= 5
    back = read_log(path)
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in sent]
    assert counter_losses(back) == {"IMU": 0}


def test_a_restart_keeps_the_previous_log_and_continues_the_sequence(tmp_path: Path) -> None:
    path = tmp_path / "frames.log"
    first, second, third = _frames(1000), _frames(1000, 1000), _frames(500, 2000)
    _log(path, first, max_bytes=16_000)
    n_rotated = len(rotated_files(path))
    # a new process on the same path (systemd's restart): nothing truncated
    _log(path, second, max_bytes=16_000)
    _log(path, third, max_bytes=0)
    assert len(rotated_files(path)) > n_rotated + 1
    back = read_log(path)
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in first + second + third]


def test_a_campaign_judges_the_log_of_its_own_run_not_an_earlier_ones(tmp_path: Path) -> None:
    # an earlier campaign in the same folder left its daemon's log (rotated away by the next
    # start): the campaign's daemon starts on a fresh log, so its counts are its own
    from drive.bench.faults_process import fresh_log

    path = tmp_path / "daemon1" / "frames.log"
    path.parent.mkdir()
    _log(path, _frames(1000), max_bytes=16_000)
    (tmp_path / "daemon1" / "other.txt").write_text("kept")
    fresh_log(path)
    assert log_files(path) == []
    assert (tmp_path / "daemon1" / "other.txt").exists()
    _log(path, _frames(500, 1000), max_bytes=16_000)
    assert len(read_log(path)) == 500


def test_keep_deletes_only_the_oldest_rotated_files_never_the_current(tmp_path: Path) -> None:
    path = tmp_path / "frames.log"
    sent = _frames(4000)
    log = _log(path, sent, max_bytes=8_000, keep=3)
    files = log_files(path)
    assert len(rotated_files(path)) == 3 and files[-1] == path and log.deleted > 0
    back = read_log(path)
    # what is left is the newest part of the sequence, whole and in order
    assert [bytes(m.data) for m in back] == [bytes(m.data) for m in sent[-len(back) :]]
    assert counter_losses(back) == {"IMU": 0}
    # a file of someone else in the folder is never touched
    other = tmp_path / "frames_notes.txt"
    other.write_text("keep me")
    _log(path, _frames(2000), max_bytes=8_000, keep=1)
    assert other.read_text() == "keep me" and len(rotated_files(path)) == 1


def test_the_daemon_config_carries_flush_interval_and_retention(tmp_path: Path) -> None:
    cfg_path = tmp_path / "d.toml"
    cfg_path.write_text(
        toml_text({"logging": {"frame_log_path": str(tmp_path / "f.log"), "frame_log_format":
                               "log", "frame_log_flush_s": 0.25, "rotation_keep": 4}})
    )  # fmt: skip
    cfg = load_config(cfg_path, env={})
    from drive.daemon import Daemon

    daemon = Daemon(cfg, publisher=None)
    assert daemon._frame_log_config is not None
    assert daemon._frame_log_config.flush_interval_s == 0.25
    assert daemon._frame_log_config.keep == 4
    bad = tmp_path / "bad.toml"
    bad.write_text("[logging]\nframe_log_flush_s = 0\n")
    with pytest.raises(ValueError, match=r"logging\.frame_log_flush_s"):
        load_config(bad, env={})


_WRITER = """
import sys, time
sys.path.insert(0, {root!r})
import can
from drive.framelog import FrameLog, FrameLogConfig
log = FrameLog(FrameLogConfig(path={path!r}, max_bytes=0, flush_interval_s={flush}))
i = 0
while True:
    data = i.to_bytes(4, "little") + bytes(4)
    log.on_message_received(can.Message(timestamp=time.time(), arbitration_id=0x0B1, data=data,
                                        is_extended_id=False))
    i += 1
    if i % 100 == 0:
        print(i, flush=True)
    time.sleep(0.001)
"""


@pytest.mark.parametrize("flush_s", [0.2, 60.0])
def test_sigkill_loses_only_what_came_after_the_last_flush(tmp_path: Path, flush_s: float) -> None:
    path = tmp_path / "killed.log"
    code = _WRITER.format(root=str(ROOT), path=str(path), flush=flush_s)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        written = 0
        while written < 1500:  # about 1.5 s of frames at 1 kHz
            line = proc.stdout.readline()
            assert line, "the writer died"
            written = int(line)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    kept = read_log(path)
    numbers = [int.from_bytes(bytes(m.data)[:4], "little") for m in kept]
    # everything kept is the sequence from 0 without a hole (a torn last line is not a frame)
    assert numbers == list(range(len(numbers)))
    lost = written - len(numbers)
    print(f"flush {flush_s} s: {written}+ written, {len(numbers)} kept, >= {lost} lost")
    # the bound: at most one 8 KiB file buffer (about 160 .log lines of 8-byte frames) --
    # flushing more often than the buffer fills is what makes the loss smaller
    line_bytes = len(path.read_text().splitlines()[0]) + 1
    assert 0 <= lost <= 8192 // line_bytes + 100  # + the frames written after the last print


def test_telemetry_drops_are_counted_also_at_and_after_close() -> None:
    class Stuck:
        def __init__(self) -> None:
            self.release = threading.Event()
            self.entered = threading.Event()
            self.puts = 0

        def declare_publisher(self, key_expr: str, **kw: Any) -> Any:
            return self

        def put(self, payload: bytes) -> None:
            self.entered.set()
            self.release.wait(10.0)
            self.puts += 1

        def undeclare(self) -> None:
            pass

    link = Stuck()
    pub = TelemetryPublisher(link, "car1", queue_size=4)
    msg = SafetyEventMsg(stamp_ns=1, kind="fault", state_from="ENGAGED", state_to="ENGAGED",
                         reason="x", detail="")  # fmt: skip
    pub.publish("safety/event", msg)
    assert link.entered.wait(5.0)
    for _ in range(9):
        pub.publish("safety/event", msg)
    # one is stuck in put, four queued, the rest dropped oldest-first
    assert pub.stats().dropped == 5 and pub.stats().queued == 4
    assert not pub.close(timeout_s=0.1)  # the link is still stuck: the queue is given up
    pub.publish("safety/event", msg)  # after close
    link.release.set()
    stats = pub.stats()
    assert stats.dropped == 5 + 4 + 1 and stats.queued == 0
    # offered = published + dropped + (the one the stuck put held)
    assert stats.published + stats.dropped + 1 == 11


def test_flood_fills_the_bus_and_avoids_every_dbc_id() -> None:
    plan, pool = plan_flood(bitrate=500_000, load=1.0, seed=1)
    codec = Codec.default()
    known = {s.frame_id for s in codec.specs}
    assert all(m.arbitration_id in FOREIGN_IDS and m.arbitration_id not in known for m in pool)
    assert plan.total_load == pytest.approx(1.0)
    assert 3000 < plan.frames_per_s < 4500  # 8-byte frames of about 114 bits, at 500 kbit/s
    with pytest.raises(ValueError, match="load"):
        plan_flood(load=1.5)
    with pytest.raises(ValueError, match="already fills"):
        plan_flood(bitrate=50_000)


def test_the_flood_process_sends_at_the_planned_rate() -> None:
    # a virtual bus cannot cross processes: run the flood loop here for a short while
    from drive.bench.busload_flood import Flood

    plan, pool = plan_flood(load=1.0)
    with can.Bus(interface="virtual", channel=f"flood-{os.getpid()}") as tx, can.Bus(
        interface="virtual", channel=f"flood-{os.getpid()}"
    ) as rx:  # fmt: skip
        stats = Flood(tx, plan, pool).run(threading.Event(), duration_s=0.3)
        received = 0
        while rx.recv(timeout=0.0) is not None:
            received += 1
    assert stats.sent == received > 0 and stats.errors == 0
    # paced on the absolute schedule: what was due by the end was sent
    assert abs(stats.sent - plan.frames_per_s * stats.elapsed_s) <= plan.frames_per_s * 0.01 + 5


def test_log_checks_find_what_is_missing() -> None:
    frames = _frames(40)
    assert counter_losses(frames) == {"IMU": 0}
    holed = frames[:10] + frames[13:]
    assert counter_losses(holed) == {"IMU": 3}
    pairs = [(m.arbitration_id, bytes(m.data)) for m in frames]
    assert missing(pairs, pairs[:-2]) == 2 and missing(pairs, pairs) == 0
    grid = [i * 0.02 for i in range(100)]
    grid[50] += 0.005  # one send 5 ms late
    del grid[70]  # one tick skipped
    j = period_jitter(grid, 0.02)
    assert j["skipped"] == 1.0
    assert j["lateness_ms_max"] == pytest.approx(5.0, abs=0.1)
    assert j["lateness_ms_p50"] == pytest.approx(0.0, abs=0.1)
