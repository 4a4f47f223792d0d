"""Frame logs: python-can readers, size rotation, and can-utils / cantools interop."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest
from pydantic import ValidationError

from can_dbc.codec import Codec, default_dbc_path
from drive.errors import FrameLogError
from drive.framelog import FrameLog, FrameLogConfig


def _frames(codec: Codec, n: int) -> list[can.Message]:
    t0 = time.time()
    messages = []
    for i in range(n):
        frame = codec.encode("IMU", {"YAW_RATE": i * 0.01, "ACCEL_LON": 0.5, "ACCEL_LAT": -0.25})
        messages.append(
            can.Message(
                timestamp=t0 + i * 0.01,
                arbitration_id=frame.frame_id,
                data=frame.data,
                is_extended_id=False,
                channel="vcan0",
            )
        )
    return messages


def _write(path: Path, rx: list[can.Message], tx: list[can.Message], **config: object) -> FrameLog:
    log = FrameLog(FrameLogConfig.model_validate({"path": path, **config}))
    for received, sent in zip(rx, tx, strict=True):
        log.on_message_received(received)
        log.log_sent(sent)
    log.stop()
    return log


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_round_trip_through_python_can_readers(tmp_path: Path, suffix: str) -> None:
    codec = Codec.default()
    rx = _frames(codec, 50)
    command = codec.encode("BRAKE_CMD", {"BRAKE_PEDAL_CMD": 12.5, "BRAKE_ENABLE": 1})
    tx = [
        can.Message(
            timestamp=m.timestamp + 0.001,
            arbitration_id=command.frame_id,
            data=command.data,
            is_extended_id=False,
        )
        for m in rx
    ]
    path = tmp_path / f"drive{suffix}"
    log = _write(path, rx, tx, max_bytes=0)
    assert log.frames == 100
    back = list(can.LogReader(path))
    assert len(back) == 100
    # .asc stores times relative to a start whose header date has only milliseconds.
    shift = back[0].timestamp - rx[0].timestamp if suffix == ".asc" else 0.0
    for original, read in zip(
        [m for pair in zip(rx, tx, strict=True) for m in pair], back, strict=True
    ):
        assert read.arbitration_id == original.arbitration_id
        assert bytes(read.data) == bytes(original.data)
        assert not read.is_extended_id
        assert read.timestamp - shift == pytest.approx(original.timestamp, abs=1e-5)
    assert [m.is_rx for m in back[:2]] == [True, False]  # .log keeps direction too (R/T)
    # What was logged decodes and verifies.
    for read in back[::2]:
        assert codec.decode(read.arbitration_id, read.data).message == "IMU"
    assert all(m.is_rx for m in rx)  # log_sent() did not touch the caller's message


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_rotates_by_size_and_loses_nothing(tmp_path: Path, suffix: str) -> None:
    codec = Codec.default()
    rx = _frames(codec, 3000)
    _write(tmp_path / f"drive{suffix}", rx, rx, max_bytes=20_000)
    files = sorted(tmp_path.iterdir())
    assert len(files) > 2, files
    frames = [m for f in files for m in can.LogReader(f)]
    assert len(frames) == 6000
    # Every frame is there exactly twice (rx and tx); their yaw rates make them distinct.
    assert sorted(bytes(m.data) for m in frames) == sorted([bytes(m.data) for m in rx] * 2)


def test_flushes_while_running_and_stops_once(tmp_path: Path) -> None:
    path = tmp_path / "live.log"
    log = FrameLog(FrameLogConfig(path=path, flush_interval_s=1e-9))
    for message in _frames(Codec.default(), 3):
        log.on_message_received(message)
    log.on_message_received(_frames(Codec.default(), 1)[0])  # flushes the lines before it
    assert len(path.read_text().splitlines()) >= 3
    log.stop()
    log.stop()
    log.on_message_received(_frames(Codec.default(), 1)[0])  # after stop: ignored
    assert len(path.read_text().splitlines()) == 4


def test_bad_paths(tmp_path: Path) -> None:
    with pytest.raises(ValidationError, match="unsupported log format"):
        FrameLogConfig(path=tmp_path / "drive.mf4")
    (tmp_path / "file").write_text("")
    with pytest.raises(FrameLogError):
        FrameLog(FrameLogConfig(path=tmp_path / "file" / "drive.log"))


def _log_file(tmp_path: Path) -> tuple[Path, list[can.Message]]:
    rx = _frames(Codec.default(), 20)
    path = tmp_path / "drive.log"
    _write(path, rx, rx, max_bytes=0)
    return path, rx


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils (log2asc) not installed")
def test_log_converts_with_log2asc(tmp_path: Path) -> None:
    path, rx = _log_file(tmp_path)
    out = tmp_path / "converted.asc"
    subprocess.run(["log2asc", "-I", str(path), "-O", str(out), "vcan0"], check=True, timeout=30)
    lines = [line for line in out.read_text().splitlines() if " B1 " in line]
    assert len(lines) == 40
    assert sum(" Tx " in line for line in lines) == 20
    # And python-can reads what can-utils wrote.
    back = list(can.ASCReader(out))
    assert [bytes(m.data) for m in back[::2]] == [bytes(m.data) for m in rx]


def test_log_decodes_with_cantools(tmp_path: Path) -> None:
    path, _ = _log_file(tmp_path)
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "-s", str(default_dbc_path())],
        input=path.read_text(),
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    decoded = [line for line in result.stdout.splitlines() if ":: IMU(" in line]
    assert len(decoded) == 40
    assert "YAW_RATE: 0.19 deg/s" in decoded[-1] and "COUNTER: 3" in decoded[-1]
