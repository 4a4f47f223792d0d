"""``amdrive config check|show``: a bad value exits 2 naming the field."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from drive import cli

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_check_example_config(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config", "check", str(DEPLOY / "car.toml")]) == 0
    assert "ok (vehicle car1, bus socketcan:can0)" in capsys.readouterr().out


def test_bad_value_exits_2_naming_the_field(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\ncommand_rate_hz = 0\n")
    assert cli.main(["config", "check", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "control.command_rate_hz: must be > 0" in err
    assert "Traceback" not in err


def test_environment_override_shows_in_the_effective_config(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("AMDRIVE__CONTROL__COMMAND_RATE_HZ", "20")
    assert cli.main(["config", "show"]) == 0
    shown = json.loads(capsys.readouterr().out)
    assert shown["control"]["command_rate_hz"] == 20.0
    assert shown["zenoh"]["listen"] == ["tcp/127.0.0.1:7447"]


def test_missing_file_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["config", "check", "/nonexistent/car.toml"]) == 2
    assert "no such config file" in capsys.readouterr().err


def test_a_reader_that_goes_away_is_not_an_error() -> None:
    # ``amdrive config show | head -1``: the pipe closes before the output is written
    import subprocess
    import sys

    amdrive = Path(sys.executable).with_name("amdrive")
    proc = subprocess.Popen(
        [str(amdrive), "config", "show", str(DEPLOY / "car.toml")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=60) == 0, err
    assert err == ""


def test_a_broken_pipe_that_is_not_our_output_is_an_error(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from drive.cli import config_cmd

    def broken(_args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe")  # a child process's pipe, say

    monkeypatch.setattr(config_cmd, "_load", broken)
    assert cli.main(["config", "show", str(DEPLOY / "car.toml")]) == 1
    assert capsys.readouterr().err.startswith("error: ")
