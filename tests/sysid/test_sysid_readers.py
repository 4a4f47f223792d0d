"""Readers: CAN logs of every python-can format through a DBC, tables, the shared layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from sysid.errors import LogReadError, SignalError, TimestampError
from sysid.readers import read_can_log
from sysid.synth import Plant, SynthLog, simulate, write_can_log
from sysid.tables import TableSpec, read_shared_layout, read_table


@pytest.fixture(scope="module")
def synth() -> SynthLog:
    return simulate([2.0, 6.0, 3.0], 5.0, Plant(tau_s=0.5, dead_time_s=0.1), seed=1)


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf", ".csv", ".trc"])
def test_can_log_round_trip_through_the_fixture_dbc(
    tmp_path: Path, dbc_path: Path, synth: SynthLog, suffix: str
) -> None:
    path = tmp_path / f"drive{suffix}"
    write_can_log(path, synth, dbc_path)
    log = read_can_log(path, dbc=dbc_path, progress=False)
    assert log.warnings == ()
    # .trc keeps timestamps to 1e-4 s; .asc and .blf count from the first frame
    atol = 1e-4 if suffix == ".trc" else 1e-6
    t0 = min(synth.cmd_t_s[0], synth.wheel_t_s[0]) if suffix in (".asc", ".blf") else 0.0
    np.testing.assert_allclose(log.command.t_s, synth.cmd_t_s - t0, atol=atol)
    np.testing.assert_allclose(log.command.value, synth.cmd_mps, atol=1e-9)
    np.testing.assert_allclose(log.response.t_s, synth.wheel_t_s - t0, atol=atol)
    np.testing.assert_allclose(log.response.value, synth.wheels_kmh.mean(axis=1) / 3.6, atol=1e-9)


def test_single_response_signal_and_unit_conversion(
    tmp_path: Path, dbc_path: Path, synth: SynthLog
) -> None:
    path = tmp_path / "drive.log"
    write_can_log(path, synth, dbc_path)
    log = read_can_log(path, dbc=dbc_path, response=["WHEEL_SPEEDS.WHEEL_SPEED_RL"], progress=False)
    np.testing.assert_allclose(log.response.value, synth.wheels_kmh[:, 2] / 3.6, atol=1e-9)


def _write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


CMD = "111#F401000000000000"  # SPEED_SETPOINT 5.00 m/s
WHEELS = "0B0#E803000000000000"  # WHEEL_SPEED_FL 10.00 km/h


def test_unknown_message_and_signal_name_what_exists(tmp_path: Path, dbc_path: Path) -> None:
    path = _write_lines(tmp_path / "a.log", [f"(0.0) can0 {CMD}"])
    with pytest.raises(SignalError, match=r"unknown message 'NOPE'.*AMD_CONTROL_STATUS"):
        read_can_log(path, dbc=dbc_path, command="NOPE.X")
    with pytest.raises(SignalError, match=r"unknown signal 'SPEED'.*SPEED_SETPOINT"):
        read_can_log(path, dbc=dbc_path, command="AMD_CONTROL_STATUS.SPEED")
    with pytest.raises(SignalError, match=r"expected MESSAGE\.SIGNAL"):
        read_can_log(path, dbc=dbc_path, command="SPEED_SETPOINT")


def test_missing_message_in_the_log(tmp_path: Path, dbc_path: Path) -> None:
    path = _write_lines(tmp_path / "a.log", [f"(0.0) can0 {CMD}", f"(0.1) can0 {CMD}"])
    with pytest.raises(SignalError, match=r"no frame of WHEEL_SPEEDS \(0x0B0\)"):
        read_can_log(path, dbc=dbc_path)


def test_unsorted_and_duplicated_timestamps(tmp_path: Path, dbc_path: Path) -> None:
    lines = [f"(0.00) can0 {CMD}", f"(0.01) can0 {WHEELS}", f"(0.02) can0 {CMD}"]
    unsorted = _write_lines(tmp_path / "u.log", [*lines, f"(0.005) can0 {WHEELS}"])
    with pytest.raises(TimestampError, match="not sorted"):
        read_can_log(unsorted, dbc=dbc_path)
    dup = _write_lines(tmp_path / "d.log", [*lines, f"(0.01) can0 {WHEELS}"])
    with pytest.raises(TimestampError, match="duplicated timestamp"):
        read_can_log(dup, dbc=dbc_path)


def test_unreadable_lines_fail_or_are_counted(tmp_path: Path, dbc_path: Path) -> None:
    lines = [f"({0.01 * i:.2f}) can0 {CMD if i % 2 else WHEELS}" for i in range(10)]
    lines[3] = "(0.03) can0 111#ZZ"
    lines[6] = "garbage"
    path = _write_lines(tmp_path / "bad.log", lines)
    with pytest.raises(LogReadError, match=r"2 unreadable line\(s\) \(first: line 4"):
        read_can_log(path, dbc=dbc_path)
    log = read_can_log(path, dbc=dbc_path, skip_bad_lines=True)
    assert any("skipped 2 unreadable line(s)" in w for w in log.warnings)
    assert log.command.t_s.size + log.response.t_s.size == 8


def test_frames_that_do_not_decode_are_a_warning(tmp_path: Path, dbc_path: Path) -> None:
    lines = [f"({0.01 * i:.2f}) can0 {CMD if i % 2 else WHEELS}" for i in range(10)]
    lines[4] = "(0.04) can0 0B0#E803"  # 2 bytes of an 8-byte message
    log = read_can_log(_write_lines(tmp_path / "short.log", lines), dbc=dbc_path)
    assert any("1 frame(s)" in w and "did not decode" in w for w in log.warnings)


def test_missing_files(tmp_path: Path, dbc_path: Path) -> None:
    with pytest.raises(LogReadError, match="no such file"):
        read_can_log(tmp_path / "none.log", dbc=dbc_path)
    with pytest.raises(LogReadError, match=r"DBC .* not found"):
        read_can_log(tmp_path / "none.log", dbc=tmp_path / "none.dbc")


def test_table_with_named_columns_and_units(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    path.write_text("t_ms,cmd,wheel\n0,0,0\n10,36,0\n20,36,3.6\n")
    spec = TableSpec(
        time_col="t_ms",
        command_col="cmd",
        response_cols=("wheel",),
        time_unit="ms",
        command_unit="km/h",
        response_unit="km/h",
    )
    log = read_table(path, spec)
    np.testing.assert_allclose(log.command.t_s, [0.0, 0.01, 0.02])
    np.testing.assert_allclose(log.command.value, [0.0, 10.0, 10.0])
    np.testing.assert_allclose(log.response.value, [0.0, 0.0, 1.0])


def test_table_without_header_by_index_tsv(tmp_path: Path) -> None:
    path = tmp_path / "run.tsv"
    path.write_text("1.0\t9\t0.5\t2.0\t4.0\n2.0\t9\t0.5\t4.0\t6.0\n")
    log = read_table(path, TableSpec(time_col=0, command_col=2, response_cols=(3, 4)))
    np.testing.assert_allclose(log.command.value, [0.5, 0.5])
    np.testing.assert_allclose(log.response.value, [3.0, 5.0])


def test_table_errors(tmp_path: Path) -> None:
    path = tmp_path / "run.csv"
    path.write_text("t,u,y\n0,0,0\n1,x,0\n2,1,1\n")
    with pytest.raises(LogReadError, match=r"1 unreadable line\(s\) \(first: line 3"):
        read_table(path)
    assert read_table(path, skip_bad_lines=True).command.t_s.size == 2
    with pytest.raises(SignalError, match=r"no response column 'v' \(columns: t, u, y\)"):
        read_table(path, TableSpec(response_cols=("v",)), skip_bad_lines=True)
    with pytest.raises(SignalError, match="unit 'km/hr' is not a known speed unit"):
        read_table(path, TableSpec(command_unit="km/hr"), skip_bad_lines=True)
    path.write_text("0,0,0\n1,0,0\n1,1,1\n")
    with pytest.raises(TimestampError, match="duplicated"):
        read_table(path)


def test_shared_layout_with_one_input_per_interval(tmp_path: Path) -> None:
    (tmp_path / "time.csv").write_text("0\n0.025\n0.05\n")
    (tmp_path / "input.csv").write_text("0,0.4\n0,0.4\n")
    (tmp_path / "trajectory.csv").write_text("0,0,0,0\n0,0,0,0.1\n0,0,0,0.2\n")
    log = read_shared_layout(tmp_path)
    np.testing.assert_allclose(log.command.t_s, [0.0, 0.025])
    np.testing.assert_allclose(log.response.value, [0.0, 0.1, 0.2])
    (tmp_path / "input.csv").write_text("0,0.4\n")
    with pytest.raises(LogReadError, match="row counts do not match"):
        read_shared_layout(tmp_path)


def test_default_vehicle_dbc_and_default_signals(tmp_path: Path, synth: SynthLog) -> None:
    """The contract: the vehicle DBC has the default command and the four wheel speeds."""
    from sysid.readers import default_dbc_path

    dbc = default_dbc_path()
    if not dbc.is_file():
        pytest.skip(f"{dbc} is not on this branch yet (the can stream writes it)")
    path = tmp_path / "drive.log"
    write_can_log(path, synth, dbc)
    log = read_can_log(path, progress=False)  # default DBC, default signals
    np.testing.assert_allclose(log.command.value, synth.cmd_mps, atol=0.006)
    np.testing.assert_allclose(
        log.response.value, synth.wheels_kmh.mean(axis=1) / 3.6, atol=0.01 / 3.6
    )
