"""Readers: CAN logs of every python-can format through a DBC, tables, the shared layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from can_dbc.checksum import frame_checksum
from sysid.canlog import read_can_log
from sysid.errors import LogReadError, SignalError, TimestampError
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
    rl = "WHEEL_SPEEDS_REAR.WHEEL_SPEED_RL"
    log = read_can_log(path, dbc=dbc_path, response=[rl], progress=False)
    np.testing.assert_allclose(log.response.value, synth.wheels_kmh[:, 2] / 3.6, atol=1e-9)
    front = ["WHEEL_SPEEDS_FRONT.WHEEL_SPEED_FL", "WHEEL_SPEEDS_FRONT.WHEEL_SPEED_FR"]
    log = read_can_log(path, dbc=dbc_path, response=front, progress=False)
    np.testing.assert_allclose(log.response.value, synth.wheels_kmh[:, :2].mean(1) / 3.6, atol=1e-9)


def _write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def _frame(frame_id: int, payload: str, counter: int = 0, *, good: bool = True) -> str:
    """candump ``ID#DATA`` of a contract frame: 6 payload bytes, counter, CRC-8 (or a bad one)."""
    data = bytearray(bytes.fromhex(payload.ljust(12, "0")) + bytes(2))
    data[6] = counter & 0x0F
    data[7] = frame_checksum(frame_id, data, 7) ^ (0 if good else 0x5A)
    return f"{frame_id:03X}#{data.hex().upper()}"


def _kmh(*speeds: float) -> str:
    """Payload of a wheel speed frame: 16-bit little-endian speeds at 0.01 km/h (None: SNA)."""
    raw = [0xFFFF if s is None else round(s * 100) for s in speeds]
    return b"".join(r.to_bytes(2, "little") for r in raw).hex()


CMD = _frame(0x111, "F401")  # SPEED_SETPOINT 5.00 m/s
WHEELS = _frame(0x0B0, "E803")  # WHEEL_SPEED_FL 10.00 km/h
REAR = _frame(0x0B2, "E803")  # WHEEL_SPEED_RL 10.00 km/h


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
    with pytest.raises(SignalError, match=r"no frame of WHEEL_SPEEDS_FRONT \(0x0B0\)"):
        read_can_log(path, dbc=dbc_path)
    path = _write_lines(tmp_path / "b.log", [f"(0.0) can0 {CMD}", f"(0.1) can0 {WHEELS}"])
    with pytest.raises(SignalError, match=r"no frame of WHEEL_SPEEDS_REAR \(0x0B2\)"):
        read_can_log(path, dbc=dbc_path)


def test_unsorted_and_duplicated_timestamps(tmp_path: Path, dbc_path: Path) -> None:
    lines = [
        f"(0.00) can0 {CMD}",
        f"(0.01) can0 {WHEELS}",
        f"(0.01) can0 {REAR}",  # another message at the same instant is fine
        f"(0.02) can0 {CMD}",
    ]
    late_front = _frame(0x0B0, "E803", 1)
    late_rear = _frame(0x0B2, "E803", 1)
    unsorted = _write_lines(
        tmp_path / "u.log", [*lines, f"(0.005) can0 {late_front}", f"(0.03) can0 {late_rear}"]
    )
    with pytest.raises(TimestampError, match="WHEEL_SPEEDS_FRONT: timestamps are not sorted"):
        read_can_log(unsorted, dbc=dbc_path)
    dup = _write_lines(
        tmp_path / "d.log", [*lines, f"(0.01) can0 {late_front}", f"(0.03) can0 {late_rear}"]
    )
    with pytest.raises(TimestampError, match="duplicated timestamp"):
        read_can_log(dup, dbc=dbc_path)
    ok = _write_lines(
        tmp_path / "ok.log", [*lines, f"(0.03) can0 {late_front}", f"(0.03) can0 {late_rear}"]
    )
    np.testing.assert_allclose(read_can_log(ok, dbc=dbc_path).response.t_s, [0.01, 0.03])


def _mixed(n: int) -> list[str]:
    """CMD, FRONT, REAR, CMD, ... with consecutive counters per message."""
    out = []
    for i in range(n):
        frame_id, payload = ((0x111, "F401"), (0x0B0, "E803"), (0x0B2, "E803"))[i % 3]
        out.append(f"({0.01 * i:.2f}) can0 {_frame(frame_id, payload, i // 3)}")
    return out


def test_unreadable_lines_fail_or_are_counted(tmp_path: Path, dbc_path: Path) -> None:
    lines = _mixed(12)
    lines[3] = "(0.03) can0 111#ZZ"
    lines[6] = "garbage"
    path = _write_lines(tmp_path / "bad.log", lines)
    with pytest.raises(LogReadError, match=r"2 unreadable line\(s\) \(first: line 4"):
        read_can_log(path, dbc=dbc_path)
    log = read_can_log(path, dbc=dbc_path, skip_bad_lines=True)
    assert any("skipped 2 unreadable line(s)" in w for w in log.warnings)
    # line 4 (a command) and line 7 (a command) are gone: 2 commands, 4 front+rear pairs
    assert (log.command.t_s.size, log.response.t_s.size) == (2, 4)


def test_frames_that_do_not_decode_are_a_warning(tmp_path: Path, dbc_path: Path) -> None:
    lines = _mixed(12)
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


def test_response_of_two_messages_holds_the_latest_value_of_each(
    tmp_path: Path, dbc_path: Path
) -> None:
    """Front and rear wheel speeds in two frames: each sample averages the latest of both,
    once both delivered; a lost frame, a stalled sender and SNA never produce a wrong mean."""
    cmd = [f"(0.0000) can0 {CMD}", f"(0.0500) can0 {_frame(0x111, 'F401', 1)}"]
    front = [  # (t, FL, FR, counter)
        (0.0100, 10, 12, 0),
        (0.0200, 20, 22, 1),  # superseded: the rear frame of this cycle is lost
        (0.0300, 30, 32, 2),
        (0.0405, 40, 42, 3),  # arrives after its rear frame
        (0.1000, 100, 102, 4),  # the front sender stalled for 60 ms
        (0.1100, None, 112, 5),  # FL not available
        (0.1200, 120, 122, 6),
    ]
    rear = [
        (0.0103, 14, 16, 0),
        (0.0303, 34, 36, 2),  # counter 1 lost
        (0.0403, 44, 46, 3),
        (0.0503, 54, 56, 4),  # stale by the time the next front frame comes
        (0.1003, 104, 106, 5),
        (0.1103, 114, 116, 6),
        (0.1203, 124, 126, 7),
    ]
    lines = [(t, f"({t:.4f}) can0 {_frame(0x0B0, _kmh(a, b), c)}") for t, a, b, c in front]
    lines += [(t, f"({t:.4f}) can0 {_frame(0x0B2, _kmh(a, b), c)}") for t, a, b, c in rear]
    body = [line for _, line in sorted(lines)]
    log = read_can_log(_write_lines(tmp_path / "two.log", [*cmd, *body]), dbc=dbc_path)
    np.testing.assert_allclose(log.response.t_s, [0.0103, 0.0303, 0.0405, 0.1003, 0.1203])
    np.testing.assert_allclose(log.response.value * 3.6, [13, 33, 43, 103, 123], atol=1e-9)
    assert log.response.name.startswith("mean(WHEEL_SPEEDS_FRONT.WHEEL_SPEED_FL")
    joined = "\n".join(log.warnings)
    assert "1 counter jump(s) (WHEEL_SPEEDS_REAR 1)" in joined
    assert "1 response sample(s) skipped: the latest frames" in joined  # 0.0503 with 0.1000
    assert "1 response sample(s) skipped while a response signal was 'not available'" in joined
    assert len(log.warnings) == 3


def _rewrite(src: Path, dst: Path, change: dict[int, str | None]) -> Path:
    """Copy a candump log; line ``i`` replaced by ``change[i]`` (None: removed)."""
    lines = src.read_text().splitlines()
    out = [change.get(i, line) for i, line in enumerate(lines)]
    return _write_lines(dst, [line for line in out if line is not None])


def _corrupt(line: str, byte: int, value: int) -> str:
    """The line with data byte ``byte`` set to ``value``, checksum left as it was."""
    stamp, channel, frame, *rest = line.split()
    frame_id, data = frame.split("#")
    raw = bytearray(bytes.fromhex(data))
    raw[byte] = value
    return " ".join([stamp, channel, f"{frame_id}#{raw.hex().upper()}", *rest])


def test_frames_with_a_bad_checksum_are_dropped_and_counter_jumps_counted(
    tmp_path: Path, dbc_path: Path
) -> None:
    # No frames lost in the simulation itself, so that each drop below costs one sample.
    synth = simulate([2.0, 6.0, 3.0], 5.0, Plant(tau_s=0.5), seed=2, drop_prob=0.0)
    clean = tmp_path / "clean.log"
    write_can_log(clean, synth, dbc_path)
    lines = clean.read_text().splitlines()
    ids = [line.split()[2].split("#")[0] for line in lines]
    front = [i for i, x in enumerate(ids) if x == "0B0"]
    rear = [i for i, x in enumerate(ids) if x == "0B2"]
    cmd = [i for i, x in enumerate(ids) if x == "111"]
    change: dict[int, str | None] = {}
    for i in (front[100], front[400], front[900]):
        change[i] = _corrupt(lines[i], 1, 0xEA)  # FL + 599 km/h: would stand out in any mean
    for i in (cmd[50], cmd[300]):
        change[i] = _corrupt(lines[i], 1, 0x40)  # SPEED_SETPOINT + 163.84 m/s
    for i in (rear[200], rear[600]):
        change[i] = None  # lost before the logger: the counter jumps
    path = _rewrite(clean, tmp_path / "corrupt.log", change)
    log = read_can_log(path, dbc=dbc_path, progress=False)
    assert log.warnings == (
        f"{path}: 5 frame(s) with a bad checksum dropped "
        "(AMD_CONTROL_STATUS 2, WHEEL_SPEEDS_FRONT 3)",
        f"{path}: 2 counter jump(s) (WHEEL_SPEEDS_REAR 2): frames lost before the logger, "
        "or a sender repeating itself",
    )
    # The command: every good frame, none of the corrupt ones.
    keep = np.ones(synth.cmd_t_s.size, bool)
    keep[[50, 300]] = False
    np.testing.assert_allclose(log.command.t_s, synth.cmd_t_s[keep], atol=1e-6)
    np.testing.assert_allclose(log.command.value, synth.cmd_mps[keep], atol=1e-9)
    # The response: every sample is the mean of the latest good front and rear frames, never
    # a corrupt value. A dropped front frame costs its sample and shifts the pairing (the
    # front frame with the rear one of the cycle before) until a lost rear frame (or the end)
    # puts it back in step, at no further cost.
    n = synth.wheel_t_s.size
    expected = np.setdiff1d(np.arange(n), [100, 400, 900])
    np.testing.assert_allclose(log.response.t_s, synth.wheel_t_s[expected], atol=1e-6)
    k = expected
    shift = ((k > 100) & (k <= 200)) | ((k > 400) & (k <= 600)) | (k > 900)
    kmh = synth.wheels_kmh
    rear = np.where(shift, k - 1, k)
    want = (kmh[k, 0] + kmh[k, 1] + kmh[rear, 2] + kmh[rear, 3]) / 4
    got = log.response.value * 3.6
    np.testing.assert_allclose(got, want, atol=1e-6)

    # Without the check the corrupt frames come through (as they would with any foreign DBC).
    raw = read_can_log(path, dbc=dbc_path, check_integrity=False, progress=False)
    assert raw.warnings == ()
    assert raw.command.t_s.size == synth.cmd_t_s.size
    assert raw.command.value.max() > 160 and log.command.value.max() < 20
    assert raw.response.value.max() * 3.6 > 140 and got.max() < 60


def test_a_foreign_checksum_scheme_needs_the_check_off(
    tmp_path: Path, dbc_path: Path, synth: SynthLog
) -> None:
    clean = tmp_path / "clean.log"
    write_can_log(clean, synth, dbc_path)
    lines = clean.read_text().splitlines()
    other = {i: _corrupt(line, 7, 0x00) for i, line in enumerate(lines)}  # a constant checksum
    path = _rewrite(clean, tmp_path / "foreign.log", other)
    with pytest.raises(SignalError, match=r"\d+ of \d+ frame\(s\) of .* --no-integrity-check"):
        read_can_log(path, dbc=dbc_path, progress=False)
    log = read_can_log(path, dbc=dbc_path, check_integrity=False, progress=False)
    np.testing.assert_allclose(log.response.value, synth.wheels_kmh.mean(axis=1) / 3.6, atol=1e-9)
    # A DBC whose checksum is not one whole byte cannot be checked: say so, and how to go on.
    odd = tmp_path / "odd.dbc"
    odd.write_text(dbc_path.read_text().replace("SG_ CHECKSUM : 56|8@1+", "SG_ CHECKSUM : 56|4@1+"))
    with pytest.raises(SignalError, match=r"cannot check counters/checksums.*checksum must be"):
        read_can_log(path, dbc=odd, progress=False)
    assert read_can_log(path, dbc=odd, check_integrity=False, progress=False).response.t_s.size
