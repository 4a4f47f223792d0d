"""Fuzz the daemon config (``drive.config``): files, includes and ``AMDRIVE__`` overrides, in
process and through ``amdrive config check``. Every input loads or raises a one-line
:class:`ConfigError` naming its source; the CLI exits 0 or 2, never with a traceback."""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path
from typing import Any

import pytest
from fuzz_helpers import assert_clean_failure, fuzz_settings, run_cli
from hypothesis import given
from hypothesis import strategies as st

from drive.cli import main
from drive.config import DriveConfig, load_config
from drive.errors import ConfigError

SECTIONS = {name: f.annotation for name, f in DriveConfig.model_fields.items()}
FIELDS = {
    name: sorted(ann.model_fields) if hasattr(ann, "model_fields") else ["actuator", "dt_s"]
    for name, ann in SECTIONS.items()
}


def toml_value(value: Any) -> str:
    """``value`` as a TOML value (inline tables for dicts)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # TOML basic strings share JSON's escapes
    if isinstance(value, datetime.datetime):
        return value.isoformat()
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(v)}" for k, v in value.items()) + "}"


_SCALARS = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0, -1, 1e-300, 1e300, 0.0, -0.0]),
    st.text(max_size=16),
    st.datetimes(min_value=datetime.datetime(1970, 1, 1)),
)
_VALUES = st.recursive(
    _SCALARS,
    lambda c: st.one_of(
        st.lists(c, max_size=4), st.dictionaries(st.text(min_size=1, max_size=6), c, max_size=3)
    ),
    max_leaves=8,
)


@st.composite
def config_docs(draw: st.DrawFn) -> str:
    """A TOML document of known sections and fields (and a few unknown ones), hostile values."""
    lines = []
    for section in draw(st.lists(st.sampled_from([*SECTIONS, "nope"]), max_size=3, unique=True)):
        lines.append(f"[{section}]")
        names = FIELDS.get(section, ["x"])
        for name in draw(st.lists(st.sampled_from([*names, "bogus"]), max_size=4, unique=True)):
            lines.append(f"{name} = {toml_value(draw(_VALUES))}")
    return "\n".join(lines) + "\n"


def _load_or_config_error(path: Path, env: dict[str, str] | None = None) -> None:
    try:
        load_config(path, env=env or {})
    except ConfigError as e:
        assert "\n" not in str(e)


@fuzz_settings(150)
@given(st.binary(max_size=400))
def test_random_bytes_as_a_config_file(
    tmp_path_factory: pytest.TempPathFactory, data: bytes
) -> None:
    path = tmp_path_factory.mktemp("cfg") / "car.toml"
    path.write_bytes(data)
    _load_or_config_error(path)


@fuzz_settings(300)
@given(config_docs())
def test_hostile_values_in_known_fields(tmp_path_factory: pytest.TempPathFactory, doc: str) -> None:
    path = tmp_path_factory.mktemp("cfg") / "car.toml"
    path.write_text(doc)
    _load_or_config_error(path)


_ENV_PART = st.one_of(
    st.sampled_from([*SECTIONS, *{f for fs in FIELDS.values() for f in fs}, "", "x"]),
    st.text(alphabet="abcXYZ_1", max_size=6),
)


@fuzz_settings(300)
@given(
    st.dictionaries(
        st.lists(_ENV_PART, min_size=1, max_size=4).map(lambda p: "AMDRIVE__" + "__".join(p)),
        st.one_of(st.text(max_size=30), _VALUES.map(toml_value)),
        max_size=4,
    )
)
def test_hostile_environment_overrides(
    tmp_path_factory: pytest.TempPathFactory, env: dict[str, str]
) -> None:
    path = tmp_path_factory.mktemp("cfg") / "car.toml"
    path.write_text("")
    _load_or_config_error(path, env)


@fuzz_settings(60)
@given(config_docs())
def test_config_check_exits_0_or_2_with_one_line(
    tmp_path_factory: pytest.TempPathFactory, doc: str
) -> None:
    path = tmp_path_factory.mktemp("cfg") / "car.toml"
    path.write_text(doc)
    status, _, err = run_cli(main, ["config", "check", str(path)])
    if status != 0:
        assert_clean_failure(status, err)
        assert err.startswith("error: ") and err.count("\n") == 1


# ------------------------------------------------------------------ regressions (defects found)
@pytest.mark.parametrize(
    ("content", "message"),
    [
        # UnicodeDecodeError without the file's name
        (bytes(range(256)), "not UTF-8"),
        (b'[vehicle]\nid = "\xe9"\n', "not UTF-8"),
        # RecursionError (exit 1, "maximum recursion depth exceeded")
        (b"a = " + b"[" * 10_000 + b"]" * 10_000, "nested too deeply"),
        (b"[" + b".".join([b"a"] * 2000) + b"]\n", "nested too deeply"),
        # ValueError of int_max_str_digits without the file's name
        (b"[bus]\nbitrate = " + b"9" * 5000, "4300 digits"),
    ],
    ids=["binary", "latin-1", "deep-array", "deep-tables", "5000-digit-int"],
)
def test_unreadable_files_name_the_file(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "car.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as exc:
        load_config(path, env={})
    assert str(exc.value).startswith(str(path))


def test_an_included_file_cannot_include(tmp_path: Path) -> None:
    # was "include: unknown field" (for a cycle too): now says what is wrong
    (tmp_path / "a.toml").write_text('include = ["b.toml"]\n')
    (tmp_path / "b.toml").write_text('include = ["a.toml"]\n')
    (tmp_path / "car.toml").write_text('include = ["a.toml"]\n')
    with pytest.raises(ConfigError, match="an included file cannot include others"):
        load_config(tmp_path / "car.toml", env={})


def test_an_override_of_several_toml_lines_is_one_string(tmp_path: Path) -> None:
    # "1\n[x]\nv=2" was read as 1 (the rest silently dropped)
    env = {"AMDRIVE__VEHICLE__WHEELBASE_M": "3\n[x]\nv = 2"}
    with pytest.raises(ConfigError, match=r"vehicle\.wheelbase_m"):
        load_config(None, env=env)
    assert load_config(None, env={"AMDRIVE__VEHICLE__WHEELBASE_M": "3"}).vehicle.wheelbase_m == 3


def test_an_override_given_twice_in_two_cases_is_an_error() -> None:
    # the later of the sorted names silently won
    env = {"AMDRIVE__VEHICLE__WHEELBASE_M": "2", "amdrive__vehicle__wheelbase_m": "3"}
    with pytest.raises(ConfigError, match="names ignore case"):
        load_config(None, env=env)


def test_deeply_nested_override_value_is_a_string(tmp_path: Path) -> None:
    # RecursionError from tomllib escaped for "[[[[..."
    with pytest.raises(ConfigError, match=r"vehicle\.wheelbase_m"):
        load_config(None, env={"AMDRIVE__VEHICLE__WHEELBASE_M": "[" * 5000})


def test_config_check_validates_the_planner_section(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # `config check` said "ok" for a [planner] the daemon then refused at start-up
    path = tmp_path / "car.toml"
    path.write_text("[planner]\nhorizon_steps = -1\n")
    assert main(["config", "check", str(path)]) == 2
    assert "planner.horizon_steps" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["config", "check", "/dev/zero"],
        ["sim", "--config", "/dev/zero"],
        ["steptest", "--sim", "--config", "/dev/zero"],
    ],
)
def test_an_endless_config_file_is_refused(argv: list[str]) -> None:
    # read whole: /dev/zero (or a runaway file) filled the memory until the process was killed
    status, _, err = run_cli(main, argv)
    assert_clean_failure(status, err)
    assert "larger than" in err


@pytest.mark.parametrize(
    "content",
    [b"a = " + b"[" * 10_000 + b"]" * 10_000, b"seed = " + b"9" * 5000],
    ids=["deep-array", "5000-digit-int"],
)
@pytest.mark.parametrize("command", ["sim", "steptest"])
def test_sim_and_steptest_configs_unreadable_toml(
    tmp_path: Path, content: bytes, command: str
) -> None:
    # RecursionError (exit 1) and ValueError (no file named) escaped both loaders
    path = tmp_path / "x.toml"
    path.write_bytes(content)
    argv = [command, "--config", str(path)] + (["--sim"] if command == "steptest" else [])
    status, _, err = run_cli(main, argv)
    assert_clean_failure(status, err)
    assert str(path) in err


_DAEMON_SECTIONS = {
    "bus": {
        "interface": st.sampled_from(
            ["socketcan", "virtual", "udp_multicast", "pcan", "", "VIRTUAL"]
        ),
        "channel": st.sampled_from(["vcan0", "can0", "", "amdrive-sim"]),
        "bitrate": st.sampled_from([500_000, 0, -1, 1_000_000, 9_000_000]),
        "udp_port": st.sampled_from([43113, 0, 65536, 1]),
        "dbc": st.sampled_from(
            [
                str(Path(__file__).parents[2] / "can_dbc" / "amdrive_vehicle.dbc"),
                "/etc/passwd",
                "/nonexistent.dbc",
                str(Path(__file__).parents[1] / "data" / "sysid_vehicle.dbc"),
            ]
        ),
    },
    "logging": {
        "frame_log_path": st.sampled_from(
            ["f.blf", "f.log", "f.asc", "f.csv", "f.LOG", "f", "d/f.trc"]
        ),
        "frame_log_format": st.sampled_from(["blf", "asc", "log", "csv", "trc", "mf4", "BLF"]),
        "level": st.sampled_from(["INFO", "debug"]),
    },
}


@st.composite
def daemon_configs(draw: st.DrawFn) -> str:
    """A config of plausible and nearly plausible [bus] and [logging] values."""
    lines = []
    for section, fields in _DAEMON_SECTIONS.items():
        lines.append(f"[{section}]")
        for name in draw(
            st.lists(st.sampled_from(sorted(fields)), max_size=len(fields), unique=True)
        ):
            lines.append(f"{name} = {toml_value(draw(fields[name]))}")
    return "\n".join(lines) + "\n"


@fuzz_settings(80)
@given(daemon_configs())
def test_config_check_accepts_exactly_what_the_daemon_accepts(
    tmp_path_factory: pytest.TempPathFactory, doc: str
) -> None:
    from drive.daemon import Daemon

    folder = tmp_path_factory.mktemp("cfg")
    path = folder / "car.toml"
    path.write_text(doc.replace('frame_log_path = "', f'frame_log_path = "{folder}/'))
    status, _, err = run_cli(main, ["config", "check", str(path)])
    try:
        Daemon(load_config(path, env={}), planner_mode="inline").close()
    except ConfigError as e:
        assert status == 2, f"config check said ok, the daemon refused: {e}"
        return
    assert status == 0, f"the daemon accepts what config check refused: {err}"
