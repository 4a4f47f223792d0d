"""sysid.files.write_atomic: the one writer of sysid's outputs and drive's bench JSONs."""

from __future__ import annotations

import errno
import json
import os
import stat
from pathlib import Path

import pytest

from sysid.errors import OutputError
from sysid.files import write_atomic


def _leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


def test_writes_text_as_utf8_and_bytes_as_they_are(tmp_path: Path) -> None:
    target = tmp_path / "a.json"
    assert write_atomic(target, '{"tau_s": 0.45, "unit": "µs"}\n') == target
    assert json.loads((tmp_path / "a.json").read_text(encoding="utf-8"))["unit"] == "µs"
    write_atomic(tmp_path / "b.bin", b"\x00\xff")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\xff"
    assert _leftovers(tmp_path) == []


def test_a_crash_while_writing_keeps_the_previous_file_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "summary.json"
    write_atomic(target, '{"run": 1}\n')

    def disk_full(fd: int) -> None:  # the write reached the file, the disk refused the flush
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OutputError, match=r"summary\.json: cannot write: No space left"):
        write_atomic(target, '{"run": 2, "rows": [' + "0, " * 100_000 + "0]}\n")
    assert target.read_text() == '{"run": 1}\n'  # the old one, whole
    assert _leftovers(tmp_path) == []  # and no temporary file


def test_a_missing_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(OutputError, match=r"nowhere.*cannot write"):
        write_atomic(tmp_path / "nowhere" / "x.json", "{}")


def test_the_bench_writers_use_it() -> None:
    # every JSON/summary writer of drive's benches and the step test goes through write_atomic
    root = Path(__file__).resolve().parents[2]
    writers = [
        "drive/cli/bench_can.py", "drive/cli/bench_faults.py", "drive/cli/bench_loop.py",
        "drive/cli/bench_planner.py", "drive/cli/bench_scenarios.py", "drive/cli/bench_tick.py",
        "drive/cli/steptest.py", "drive/bench/faults_process.py", "drive/bench/actuator_id.py",
        "drive/messages.py", "sysid/report.py",
    ]  # fmt: skip
    for name in writers:
        text = (root / name).read_text()
        assert "write_atomic(" in text, name
        assert ".write_text(json" not in text and "os.replace(" not in text, name


@pytest.mark.parametrize(("umask", "mode"), [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_a_written_file_has_the_mode_the_umask_gives(tmp_path: Path, umask: int, mode: int) -> None:
    old = os.umask(umask)
    try:
        path = write_atomic(tmp_path / "actuator.toml", "tau_s = 0.2\n")
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == mode


def test_a_replaced_file_keeps_its_mode(tmp_path: Path) -> None:
    path = write_atomic(tmp_path / "fit.json", "{}\n")
    path.chmod(0o600)
    write_atomic(path, '{"tau_s": 0.2}\n')
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
