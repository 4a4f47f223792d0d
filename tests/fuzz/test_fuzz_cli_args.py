"""Fuzz the arguments of every ``amdrive`` and ``amdrive-sysid`` subcommand with values that
must be refused: each exits with status 2 and one ``error:`` line before doing any work."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import pytest
from fuzz_helpers import assert_clean_failure, fuzz_settings, run_cli
from hypothesis import given
from hypothesis import strategies as st

import drive.cli
import sysid.cli

DBC = Path(__file__).resolve().parents[1] / "data" / "sysid_vehicle.dbc"


def _leaves(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> dict[str, argparse.ArgumentParser]:
    """Every runnable subcommand (``"bench planner"``) and its parser."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        return {" ".join(prefix): parser}
    out = {}
    for name, sub in subs[0].choices.items():
        out |= _leaves(sub, (*prefix, name))
    return out


AMDRIVE = _leaves(drive.cli.build_parser())
SYSID = _leaves(sysid.cli.build_parser())


def test_every_subcommand_is_covered_here() -> None:
    # a new subcommand must get its bad values below (the registry is drive.cli._SUBCOMMANDS)
    covered = {cmd for cmd, _ in BAD_ARGS} | {cmd for cmd, _ in SYSID_BAD_ARGS}
    known = set(AMDRIVE) | {f"sysid {c}" for c in SYSID}
    assert known <= covered, sorted(known - covered)


_NOT_NUMBERS = ["abc", "", "1,5", "0x10", "1e"]
_NOT_FINITE = ["nan", "inf", "NaN", "1e999"]
_NON_POSITIVE = ["0", "-1", "-1e-9", "-1e300"]

# (subcommand, option) -> values that must be refused with exit 2 (valid ones would start work)
BAD_ARGS: list[tuple[str, list[str]]] = [
    ("run", ["--duration", *_NOT_NUMBERS, *_NOT_FINITE[:3], *_NON_POSITIVE]),
    ("run", ["--planner", "thread", "", "PROCESS"]),
    ("run", ["--config", "/nonexistent/car.toml", "/dev/zero", "/", "/etc/passwd"]),
    ("sim", ["--config", "/nonexistent/sim.toml", "/dev/zero", "/etc/passwd"]),
    ("steptest", ["--config", "/nonexistent/steptest.toml", "/dev/zero", "/etc/passwd"]),
    ("bench planner", ["--ticks", *_NOT_NUMBERS, "1.5", "nan", "1", "0", "-5"]),
    ("bench can", ["--frames", *_NOT_NUMBERS, "nan", "0", "-1"]),
    ("bench can", ["--repeats", "0", "-3", "1.0"]),
    ("bench can", ["--bitrate", "0", "-500000", "inf"]),
    ("bench sysid", ["--out", "/etc/passwd"]),
    ("bench tick", ["--ticks", *_NOT_NUMBERS, "199", "0", "-1"]),
    ("bench tick", ["--round-trips", "9", "0", "nan"]),
    ("bench loop", ["--duration", *_NOT_NUMBERS, "nan", "inf", *_NON_POSITIVE]),
    ("bench loop", ["--horizon", "0", "-1", "2.5", "nan"]),
    ("bench loop", ["--car", "fork", ""]),
    ("bench scenarios", ["--scenario", "nope", "", "ALL"]),
    ("bench scenarios", ["--actuator", "second-order", "", "All"]),
    ("bench scenarios", ["--seeds", "0", "-1", "1.5", "nan"]),
    ("bench scenarios", ["--duration", "nan", "inf", *_NON_POSITIVE]),
    ("bench scenarios", ["--latency", "nan", "inf", "-1", "-1e-9"]),
    ("bench scenarios", ["--tau-from", "guess"]),
    ("bench faults", ["--group", "nope", "", "SENSOR"]),
    ("bench faults", ["--out", "/etc/passwd", "/etc/passwd/x", "/dev/null/x/y"]),
    ("bench scenarios", ["--out", "/etc/passwd", "/dev/null/x"]),
    ("telemetry echo", ["--count", "0", "-1", "nan", "abc"]),
    ("telemetry record", ["--count", "0", "-1", "nan"]),
    ("telemetry record", ["--flush-interval", "0", "-1", "nan", "inf", "abc"]),
    ("telemetry serve", ["--port", "0", "-1", "65536", "abc", "1.5"]),
    ("telemetry serve", ["--count", "0", "-1", "nan"]),
    ("telemetry schemas", ["--out", "/etc/passwd"]),
    ("config check", ["file", "/nonexistent.toml", "/dev/zero", "/", "/etc/passwd"]),
    ("config show", ["file", "/nonexistent.toml", "/dev/zero", "/etc/passwd"]),
]
# required positional arguments (a bad option alone must not be masked by a missing one)
_POSITIONAL = {"telemetry echo": ["amdrive/x/**"], "telemetry record": ["/tmp/never.mcap"]}

SYSID_BAD_ARGS: list[tuple[str, list[str]]] = [
    ("sysid fit", ["--min-step", *_NOT_NUMBERS[:3], *_NOT_FINITE, *_NON_POSITIVE]),
    ("sysid fit", ["--min-window", *_NOT_FINITE, *_NON_POSITIVE]),
    ("sysid fit", ["--max-gap", *_NOT_FINITE, *_NON_POSITIVE]),
    ("sysid fit", ["--settle-tol", *_NOT_FINITE, "-1", "-1e-9"]),
    ("sysid fit", ["--command-deadband", *_NOT_FINITE, "-1"]),
    ("sysid fit", ["--max-dead-time", *_NOT_FINITE, "-1"]),
    ("sysid fit", ["--max-plots", "-1", "1.5", "nan"]),
    ("sysid fit", ["--time-units", "h", ""]),
    ("sysid fit", ["--units", "furlong", ""]),
    ("sysid fit", ["--delimiter", ",,", ""]),
    ("sysid fit", ["--format", "excel"]),
    ("sysid fit", ["--actuator-model", "second-order"]),
    ("sysid fit", ["--out", "/etc/passwd"]),
    ("sysid fit", ["--dbc", "/nonexistent.dbc", "/etc/passwd"]),
    ("sysid fit", ["--command", "NOPE", "NO.DOT.", ".", "AMD_CONTROL_STATUS.NOPE"]),
    ("sysid bench", ["--out", "/etc/passwd"]),
    ("sysid maps", ["--hold", *_NOT_NUMBERS[:3], *_NOT_FINITE, *_NON_POSITIVE, "60"]),
    ("sysid maps", ["--min-samples", "0", "-1", "1.5", "nan"]),
    ("sysid maps", ["--accel-from", "gps", ""]),
    ("sysid maps", ["--checksum", "xor", ""]),
    ("sysid maps", ["--out", "/etc/passwd"]),
]


def _cases(table: list[tuple[str, list[str]]]) -> list[tuple[str, str, str]]:
    return [(cmd, values[0], v) for cmd, values in table for v in values[1:]]


@pytest.fixture(scope="module")
def table_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("fit") / "steps.csv"
    path.write_text("".join(f"{0.02 * k:.2f},{1.0 if k < 100 else 3.0},1.0\n" for k in range(400)))
    return path


@pytest.mark.parametrize(("command", "option", "value"), _cases(BAD_ARGS))
def test_a_bad_amdrive_argument_exits_2(
    command: str, option: str, value: str, tmp_path: Path
) -> None:
    argv = command.split() + _POSITIONAL.get(command, [])
    argv += [value] if option == "file" else [f"{option}={value}"]
    if command.startswith("bench") and option != "--out":
        argv.append(f"--out={tmp_path / 'out'}")
    status, _, err = run_cli(drive.cli.main, argv)
    assert_clean_failure(status, err)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


@pytest.mark.parametrize(("command", "option", "value"), _cases(SYSID_BAD_ARGS))
def test_a_bad_sysid_argument_exits_2(
    command: str, option: str, value: str, table_log: Path, tmp_path: Path
) -> None:
    sub = command.split()[1]
    argv = [sub, f"{option}={value}"]
    if sub == "maps":
        argv += [str(table_log)]
    if sub == "fit":
        argv += [str(table_log), "-q"]
        if option == "--command":
            argv += [
                "--format",
                "can",
                "--dbc",
                str(Path(__file__).parents[1] / "data" / "sysid_vehicle.dbc"),
            ]
    if option != "--out":
        argv.append(f"--out={tmp_path / 'out'}")
    status, _, err = run_cli(sysid.cli.main, argv)
    assert_clean_failure(status, err)
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


_FLOAT_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.text(max_size=8),
    st.integers().map(str),
)


@fuzz_settings(200)
@given(
    option=st.sampled_from(
        [
            "--min-step",
            "--min-window",
            "--max-gap",
            "--settle-tol",
            "--command-deadband",
            "--max-dead-time",
        ]
    ),
    text=_FLOAT_TEXT,
)
def test_sysid_fit_numbers_are_finite_and_in_range(option: str, text: str) -> None:
    parser = sysid.cli.build_parser()
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    positive = option in ("--min-step", "--min-window", "--max-gap")
    valid = math.isfinite(value) and (value > 0 if positive else value >= 0)
    status, _, err = run_cli(
        lambda a: parser.parse_args(a) and 0, ["fit", "x.log", f"{option}={text}"]
    )
    if valid:
        assert status == 0
    else:
        assert_clean_failure(status, err)


@pytest.mark.parametrize("main", [drive.cli.main, sysid.cli.main], ids=["amdrive", "sysid"])
@pytest.mark.parametrize(
    ("exc", "line"),
    [(ValueError("a\nb"), "error: a b"), (MemoryError(), "error: MemoryError")],
    ids=["newline", "no-message"],
)
def test_the_handlers_print_one_line(
    monkeypatch: pytest.MonkeyPatch, main: object, exc: Exception, line: str
) -> None:
    # a message with a newline printed two lines; MemoryError printed "error: " and nothing
    def boom(_args: object) -> int:
        raise exc

    target = "drive.cli.config_cmd._check" if main is drive.cli.main else "sysid.cli._run_fit"
    monkeypatch.setattr(target, boom)
    argv = ["config", "check", "x.toml"] if main is drive.cli.main else ["fit", "x.csv"]
    status, _, err = run_cli(main, argv)  # type: ignore[arg-type]
    assert err == line + "\n"
    assert status in (1, 2)
