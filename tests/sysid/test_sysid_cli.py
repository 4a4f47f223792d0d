"""``amdrive-sysid fit``: outputs on good input; every error path is a message and an exit code."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest

from can_dbc.checksum import frame_checksum
from sysid import cli
from sysid.synth import Plant, simulate, write_can_log

DBC = Path(__file__).resolve().parents[1] / "data" / "sysid_vehicle.dbc"


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    # tau grows with speed, so tau(v) has something to find: 6 steps up and down
    plant = Plant(tau_of_step=lambda a, b: 0.3 + 0.04 * (a + b), dead_time_s=0.05)
    log = simulate([1.0, 3.0, 1.5, 6.0, 2.0, 9.0, 4.0, 10.0], 5.0, plant, seed=11)
    path = tmp_path_factory.mktemp("logs") / "drive.log"
    write_can_log(path, log, DBC)
    return path


def _frame(frame_id: int, payload: str, counter: int = 0) -> str:
    """candump ``ID#DATA`` of a contract frame with its counter and CRC-8 checksum."""
    data = bytearray(bytes.fromhex(payload.ljust(12, "0")) + bytes(2))
    data[6] = counter
    data[7] = frame_checksum(frame_id, data, 7)
    return f"{frame_id:03X}#{data.hex().upper()}"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    status = cli.main(argv)
    out = capsys.readouterr()
    return status, out.out, out.err


def test_fit_writes_fit_json_actuator_toml_and_figures(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status, stdout, _ = _run(["fit", str(drive_log), "--dbc", str(DBC), "--out", str(out)], capsys)
    assert status == 0
    assert "planner first-order tau" in stdout or "planner tau-v tau" in stdout
    doc = json.loads((out / "fit.json").read_text())
    assert len(doc["steps"]) == 7
    step = doc["steps"][0]
    for key in ("t_start_s", "command_from", "command_to", "direction", "models", "chosen"):
        assert key in step
    assert set(step["models"]) == {"first_order", "fopdt", "second_order"}
    for model in step["models"].values():
        for key in ("tau_s", "dead_time_s", "gain", "ci95", "fit_pct", "aic"):
            assert key in model
        assert len(model["ci95"]["tau_s"]) == 2
    for key in ("tau_s", "tau_accel_s", "tau_decel_s"):
        assert doc["summary"][key] > 0
    assert doc["summary"]["n_accel"] == 4
    assert doc["summary"]["n_decel"] == 3
    assert doc["tau_v"]["usable"]
    section = tomllib.loads((out / "actuator.toml").read_text())["planner"]["actuator"]
    assert section["model"] in ("first-order", "tau-v")
    assert section["tau_s"] == pytest.approx(doc["summary"]["planner"]["tau_s"], rel=1e-5)
    assert sorted(p.name for p in out.glob("*.png")) == [
        *(f"step_{k:03d}.png" for k in range(7)),
        "tau_v.png",
    ]
    assert not list(out.glob(".*tmp"))


def test_tau_v_actuator_section_has_the_rbf_fields(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = ["fit", str(drive_log), "--dbc", str(DBC), "--out", str(out), "-q"]
    status, _, _ = _run([*argv, "--actuator-model", "tau-v", "--max-plots", "0"], capsys)
    assert status == 0
    section = tomllib.loads((out / "actuator.toml").read_text())["planner"]["actuator"]
    assert section["model"] == "tau-v"
    n = len(section["speed_centres_mps"])
    assert n == len(section["tau_weights_s"])
    assert section["rbf_width_mps"] > 0
    assert "tau_offset_s" in section
    assert [p.name for p in out.glob("*.png")] == ["tau_v.png"]


def test_fit_on_a_table_with_units(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = simulate([1.0, 4.0, 2.0], 6.0, Plant(tau_s=0.6), seed=3, jitter_s=0.0).step_log()
    rows = ["time;cmd_kmh;v_kmh"]
    cmd_at = log.command.value[
        (log.command.t_s.searchsorted(log.response.t_s, side="right") - 1).clip(0)
    ]
    for t, u, y in zip(log.response.t_s, cmd_at, log.response.value, strict=True):
        rows.append(f"{t:.4f};{u * 3.6:.4f};{y * 3.6:.4f}")
    path = tmp_path / "run.csv"
    path.write_text("\n".join(rows) + "\n")
    out = tmp_path / "out"
    argv = ["fit", str(path), "--command-col", "cmd_kmh", "--response-col", "v_kmh"]
    status, _, err = _run([*argv, "--units", "km/h", "--out", str(out), "-q"], capsys)
    assert status == 0, err
    doc = json.loads((out / "fit.json").read_text())
    assert doc["summary"]["planner"]["tau_s"] == pytest.approx(0.6, rel=0.05)


def _assert_clean_failure(
    status: int, err: str, code: int, message: str, out: Path | None = None
) -> None:
    assert status == code
    assert err.startswith("error: "), err
    assert message in err
    assert "Traceback" not in err
    if out is not None:
        assert not out.exists() or not any(out.iterdir())


def test_error_missing_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    status, _, err = _run(
        ["fit", str(tmp_path / "none.log"), "--dbc", str(DBC), "--out", str(out)], capsys
    )
    _assert_clean_failure(status, err, 2, "no such file", out)


def test_error_missing_dbc(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = ["fit", str(drive_log), "--dbc", str(tmp_path / "x.dbc"), "--out", str(out)]
    status, _, err = _run(argv, capsys)
    _assert_clean_failure(status, err, 2, "not found", out)


def test_error_unknown_signal(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    argv = ["fit", str(drive_log), "--dbc", str(DBC), "--out", str(out)]
    status, _, err = _run([*argv, "--response", "WHEEL_SPEEDS_FRONT.WHEEL_SPEED_XX"], capsys)
    _assert_clean_failure(status, err, 2, "unknown signal 'WHEEL_SPEED_XX'", out)


def test_error_unsorted_timestamps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "u.log"
    cmd0, cmd1 = _frame(0x111, "F401", 0), _frame(0x111, "F401", 1)
    path.write_text(
        f"(0.02) can0 {cmd0}\n(0.01) can0 {cmd1}\n"
        f"(0.03) can0 {_frame(0x0B0, 'E803')}\n(0.03) can0 {_frame(0x0B2, 'E803')}\n"
    )
    out = tmp_path / "out"
    status, _, err = _run(["fit", str(path), "--dbc", str(DBC), "--out", str(out)], capsys)
    _assert_clean_failure(status, err, 2, "timestamps are not sorted", out)


def test_error_unreadable_lines(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.csv"
    path.write_text("t,u,y\n0,0,0\noops\n")
    out = tmp_path / "out"
    status, _, err = _run(["fit", str(path), "--out", str(out)], capsys)
    _assert_clean_failure(status, err, 2, "1 unreadable line(s) (first: line 3", out)


def test_error_no_usable_steps(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "flat.csv"
    path.write_text("".join(f"{0.01 * i:.2f},1.0,1.0\n" for i in range(300)))
    out = tmp_path / "out"
    status, _, err = _run(["fit", str(path), "--out", str(out)], capsys)
    _assert_clean_failure(status, err, 2, "the command never changes", out)
    path.write_text("".join(f"{0.01 * i:.2f},{1.0 if i < 250 else 2.0},1.0\n" for i in range(300)))
    status, _, err = _run(["fit", str(path), "--out", str(out)], capsys)
    _assert_clean_failure(status, err, 2, "rejected: 1 window too short", out)


def test_error_unknown_format(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "run.xyz"
    path.write_text("x")
    status, _, err = _run(["fit", str(path)], capsys)
    _assert_clean_failure(status, err, 2, "unknown format '.xyz'")


def test_error_output_not_writable_keeps_earlier_outputs(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    argv = ["fit", str(drive_log), "--dbc", str(DBC), "-q", "--max-plots", "0"]
    status, _, err = _run([*argv, "--out", str(blocker / "out")], capsys)
    _assert_clean_failure(status, err, 1, "cannot create output folder")
    # A failing run leaves the outputs of an earlier run intact.
    out = tmp_path / "out"
    assert _run([*argv, "--out", str(out)], capsys)[0] == 0
    before = (out / "fit.json").read_bytes()
    bad = ["--out", str(out), "--response", "WHEEL_SPEEDS_FRONT.NOPE"]
    status, _, err = _run([*argv, *bad], capsys)
    assert status == 2
    assert (out / "fit.json").read_bytes() == before


def test_debug_prints_the_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(["--debug", "fit", str(tmp_path / "none.csv")], capsys)
    assert status == 2
    assert "Traceback" in err
    assert "error: " in err


def test_argument_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["fit"])
    assert exc.value.code == 2
    assert "LOG" in capsys.readouterr().err


def test_error_corrupt_binary_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "junk.blf"
    path.write_bytes(bytes(range(256)) * 8)
    status, _, err = _run(["fit", str(path), "--dbc", str(DBC)], capsys)
    _assert_clean_failure(status, err, 2, "junk.blf: cannot open as a CAN log")


def test_no_integrity_check_reads_a_log_of_another_checksum_scheme(
    tmp_path: Path, drive_log: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Every checksum byte replaced (as a DBC of another checksum scheme would have them).
    lines = []
    for line in drive_log.read_text().splitlines():
        stamp, channel, frame, *rest = line.split()
        lines.append(" ".join([stamp, channel, frame[:-2] + "00", *rest]))
    path = tmp_path / "foreign.log"
    path.write_text("\n".join(lines) + "\n")
    out = tmp_path / "out"
    argv = ["fit", str(path), "--dbc", str(DBC), "--out", str(out), "-q", "--max-plots", "0"]
    status, _, err = _run(argv, capsys)
    _assert_clean_failure(status, err, 2, "--no-integrity-check reads the log", out)
    status, _, err = _run([*argv, "--no-integrity-check"], capsys)
    assert status == 0, err
    assert len(json.loads((out / "fit.json").read_text())["steps"]) == 7
