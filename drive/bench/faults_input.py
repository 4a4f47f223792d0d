"""The ``input`` group of the fault campaign: bad input through the real entry points.

A fixed, representative set of bad inputs, each fed to the entry point a user would feed it
to, with the outcome the tools promise:

- **config**: bad daemon config files and ``AMDRIVE__`` overrides through ``amdrive config
  check`` (the validation ``amdrive run`` does at start-up) -> ``clear error, exit 2``: one
  ``error: ...`` line on stderr, no traceback;
- **sysid**: truncated, binary, unsorted, NaN, wrong-column, empty inputs through
  ``amdrive-sysid fit`` -> ``clear error, exit 2`` and no file left in ``--out``;
- **zenoh**: hostile goal/obstacles/pose payloads through the daemon's input validation
  (:meth:`drive.daemon.Daemon.submit_input`, the path the Zenoh subscription takes) ->
  ``rejected and counted``: the reason's counter went up by one, the message was not used, and a
  good message after it is still accepted.

Each row holds the error message in ``detail`` and the counters read in ``counters``. The CLI
rows run ``main([...])`` in this process with stderr captured; ``quick=False`` adds a run of
the console entry point in a subprocess (``python -c 'from drive.cli import main'``).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from drive.bench.fault_types import FaultOutcome

GROUP = "input"
EXIT_BAD_INPUT = 2
_SUBPROCESS_TIMEOUT_S = 120.0


def run_input_faults(out_dir: Path, *, quick: bool) -> list[FaultOutcome]:
    """Run every bad input of the group; the files it needs go under ``out_dir/input``."""
    work = out_dir / "input"
    work.mkdir(parents=True, exist_ok=True)
    rows = [*_config_rows(work / "config"), *_sysid_rows(work / "sysid")]
    rows += _zenoh_rows()
    if not quick:
        rows.append(_subprocess_row(work / "config"))
    return rows


# ---------------------------------------------------------------------------- the CLI rows
@contextlib.contextmanager
def _environment(extra: Mapping[str, str]) -> Iterator[None]:
    saved = {k: os.environ.get(k) for k in extra}
    os.environ.update(extra)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _call(main: Callable[[list[str]], int], argv: list[str]) -> tuple[int, str]:
    """``main(argv)`` with stdout and stderr captured: (exit status, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as e:  # argparse
            status = e.code if isinstance(e.code, int) else 1
    return status, err.getvalue()


def _clear_error_row(
    fault: str, status: int, err: str, elapsed_s: float, *, leftovers: Sequence[str] = ()
) -> FaultOutcome:
    """``clear error, exit 2``: the status, one ``error:`` line, no traceback, no output."""
    # ours: "error: ..."; argparse's: its usage, then "amdrive-sysid fit: error: ..."
    errors = [ln for ln in err.splitlines() if ln.startswith("error: ") or ": error: " in ln]
    traceback = "Traceback" in err
    passed = status == EXIT_BAD_INPUT and len(errors) == 1 and not traceback and not leftovers
    seen = f"exit {status}" + (
        ", one error line" if len(errors) == 1 else f", {len(errors)} errors"
    )
    if traceback:
        seen += ", TRACEBACK"
    if leftovers:
        seen += f", {len(leftovers)} file(s) left in --out"
    return FaultOutcome(
        group=GROUP,
        fault=fault,
        expected=f"clear error, exit {EXIT_BAD_INPUT}",
        seen=seen,
        passed=passed,
        counters={
            "exit_status": status,
            "error_lines": len(errors),
            "traceback": traceback,
            "files_left": len(leftovers),
            "elapsed_s": round(elapsed_s, 3),
        },
        detail=(errors[0] if errors else (err.strip().splitlines() or [""])[-1])[:300],
    )


def _config_cases(folder: Path) -> list[tuple[str, list[str], dict[str, str]]]:
    """(fault, argv of ``amdrive``, environment) of each bad config."""
    folder.mkdir(parents=True, exist_ok=True)
    files: dict[str, bytes] = {
        "not-toml": b"[vehicle\nid = bench\n",
        "binary": bytes(range(256)) * 4,
        "deep": b"a = " + b"[" * 10_000 + b"]" * 10_000 + b"\n",
        "range": b"[control]\ncommand_rate_hz = -1.0\n",
        "unknown": b"[safety]\nmax_throttle_pct = 50\nmax_trottle_pct = 90\n",
        "nan": b"[vehicle]\nwheelbase_m = nan\n",
        "planner": b"[planner]\nhorizon_steps = 0\n",
        "include": b'include = ["missing-actuator.toml"]\n',
        "empty": b"",
    }
    for name, content in files.items():
        (folder / f"{name}.toml").write_bytes(content)

    def check(name: str) -> list[str]:
        return ["config", "check", str(folder / f"{name}.toml")]

    return [
        ("config: not TOML (unclosed table header)", check("not-toml"), {}),
        ("config: binary file", check("binary"), {}),
        ("config: arrays nested 10000 deep", check("deep"), {}),
        ("config: value out of range (command_rate_hz = -1)", check("range"), {}),
        ("config: misspelt field", check("unknown"), {}),
        ("config: NaN value", check("nan"), {}),
        ("config: invalid [planner] section", check("planner"), {}),
        ("config: include of a missing file", check("include"), {}),
        ("config: file does not exist", ["config", "check", str(folder / "nope.toml")], {}),
        ("config: endless file (/dev/zero)", ["config", "check", "/dev/zero"], {}),
        (
            "config: AMDRIVE__ override out of range",
            check("empty"),
            {"AMDRIVE__SAFETY__MAX_BRAKE_PCT": "250"},
        ),
        (
            "config: AMDRIVE__ override of no field",
            check("empty"),
            {"AMDRIVE__SAFETY__MAX_BRAKES_PCT": "50"},
        ),
    ]


def _config_rows(folder: Path) -> list[FaultOutcome]:
    from drive.cli import main

    rows = []
    for fault, argv, env in _config_cases(folder):
        t0 = time.perf_counter()
        with _environment(env):
            status, err = _call(main, argv)
        rows.append(_clear_error_row(fault, status, err, time.perf_counter() - t0))
    return rows


def _sysid_cases(folder: Path) -> list[tuple[str, Path, list[str]]]:
    """(fault, input file, extra arguments) of each bad sysid input."""
    from sysid.synth import Plant, simulate, write_can_log

    folder.mkdir(parents=True, exist_ok=True)
    log = simulate([1.0, 3.0], 3.0, Plant(tau_of_step=lambda a, b: 0.4), seed=5)
    good = folder / "good.blf"
    write_can_log(good, log, _sysid_dbc())
    blf = good.read_bytes()
    table = "".join(
        f"{0.02 * k:.2f},{1.0 if k < 100 else 3.0},{1.0 if k < 110 else 3.0}\n" for k in range(400)
    )
    lines = table.splitlines(keepends=True)
    inputs: dict[str, bytes] = {
        "truncated.blf": blf[:200],
        "binary.log": bytes((i * 97 + 13) % 256 for i in range(50_000)),
        "unsorted.csv": "".join([*lines[200:], *lines[:200]]).encode(),
        "nan.csv": table.replace("3.0,3.0", "nan,3.0", 1).encode(),
        "two-columns.csv": "".join(f"{0.02 * k:.2f},1.0\n" for k in range(400)).encode(),
        "empty.csv": b"",
        "huge-field.csv": b"0,1,1\n0.1,1," + b"9" * 200_000 + b"\n",
        "absurd-speed.csv": table.replace(",3.0", ",3e300").encode(),
        "flat.csv": "".join(f"{0.02 * k:.2f},1.0,1.0\n" for k in range(400)).encode(),
    }
    for name, content in inputs.items():
        (folder / name).write_bytes(content)
    return [
        ("sysid: truncated .blf", folder / "truncated.blf", []),
        ("sysid: binary .log", folder / "binary.log", []),
        ("sysid: unsorted timestamps", folder / "unsorted.csv", []),
        ("sysid: NaN in a table", folder / "nan.csv", []),
        ("sysid: table without a response column", folder / "two-columns.csv", []),
        ("sysid: empty file", folder / "empty.csv", []),
        ("sysid: field over the csv limit", folder / "huge-field.csv", []),
        ("sysid: speeds of 3e300 m/s", folder / "absurd-speed.csv", []),
        ("sysid: command never steps", folder / "flat.csv", []),
        ("sysid: NaN --min-step", folder / "nan.csv", ["--min-step", "nan"]),
    ]


def _sysid_dbc() -> Path:
    from sysid.readers import default_dbc_path

    return default_dbc_path()


def _sysid_rows(folder: Path) -> list[FaultOutcome]:
    from sysid.cli import main

    rows = []
    for k, (fault, path, extra) in enumerate(_sysid_cases(folder)):
        out = folder / f"out-{k:02d}"
        argv = ["fit", str(path), "--dbc", str(_sysid_dbc()), "--out", str(out), "-q", *extra]
        t0 = time.perf_counter()
        status, err = _call(main, argv)
        left = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        rows.append(_clear_error_row(fault, status, err, time.perf_counter() - t0, leftovers=left))
    return rows


def _subprocess_row(folder: Path) -> FaultOutcome:
    """The console entry point end to end: a fresh interpreter, a bad config, a timeout."""
    path = folder / "deep.toml"
    code = "import sys; from drive.cli import main; sys.exit(main(sys.argv[1:]))"
    root = Path(__file__).resolve().parents[2]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")]),
    }
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code, "config", "check", str(path)],
            capture_output=True,
            text=True,
            timeout=_SUBPROCESS_TIMEOUT_S,
            env=env,
            check=False,
        )
        status, err = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired:
        status, err = -1, f"error: no exit within {_SUBPROCESS_TIMEOUT_S:g} s (HANG)"
    return _clear_error_row(
        "config: nested 10000 deep, amdrive in a subprocess", status, err, time.perf_counter() - t0
    )


# ---------------------------------------------------------------------------- the Zenoh rows
_WALL0_NS = 1_700_000_000_000_000_000


def _goal(**fields: Any) -> bytes:
    doc = {"stamp_ns": _WALL0_NS, "x_m": 40.0, "y_m": 0.0, "theta_rad": 0.0} | fields
    return json.dumps(doc).encode()


def _zenoh_cases() -> list[tuple[str, str, bytes, str]]:
    """(fault, topic, payload, expected rejection reason)."""
    obstacle = {"id": "car", "radius_m": 1.0, "trajectory": [{"t_s": 0.0, "x_m": 9.0, "y_m": 0.0}]}
    huge = json.dumps(
        {"stamp_ns": _WALL0_NS, "obstacles": [obstacle | {"id": "x" * 5_000_000}]}
    ).encode()
    return [
        ("zenoh: not JSON", "input/goal", b"\x00\xffgarbage{", "malformed"),
        ("zenoh: JSON nested 100000 deep", "input/obstacles", b"[" * 100_000, "malformed"),
        (
            "zenoh: duplicate key",
            "input/goal",
            b'{"stamp_ns": %d, "x_m": 1, "x_m": 90, "y_m": 0, "theta_rad": 0}' % _WALL0_NS,
            "malformed",
        ),
        ("zenoh: 5 MB payload", "input/obstacles", huge, "malformed"),
        ("zenoh: NaN literal", "input/goal", _goal(x_m=None).replace(b"null", b"NaN"), "invalid"),
        (
            "zenoh: 5000-digit number",
            "input/goal",
            _goal().replace(b"40.0", b"9" * 5000),
            "malformed",
        ),
        ("zenoh: number as a string", "input/goal", _goal(x_m="40.0"), "invalid"),
        ("zenoh: coordinate 1e7 m", "input/pose", _goal(x_m=1e7), "invalid"),
        ("zenoh: unknown field", "input/goal", _goal(speed=3), "malformed"),
        ("zenoh: stale by 10 s", "input/goal", _goal(stamp_ns=_WALL0_NS - 10**10), "stale"),
        (
            "zenoh: 1 h in the future",
            "input/goal",
            _goal(stamp_ns=_WALL0_NS + 3600 * 10**9),
            "future",
        ),
        ("zenoh: stamp 10^30 ns", "input/goal", _goal(stamp_ns=10**30), "future"),
    ]


def _rejection(topic: str, payload: bytes, now_wall_ns: int, cfg: Any) -> str:
    """The message of the rejection (the validation the store ran, run again to read it)."""
    from drive.zenoh_inputs import InputRejected, parse_input

    try:
        parse_input(topic, payload, now_wall_ns=now_wall_ns, max_age_s=cfg.zenoh.input_max_age_s)
    except InputRejected as e:
        return str(e)
    return "accepted"


def _zenoh_rows() -> list[FaultOutcome]:
    import can

    from drive.config import validate_config
    from drive.daemon import Daemon

    cfg = validate_config({"zenoh": {"enabled": False}}, source="faults_input")
    bus = can.Bus(interface="virtual", channel=f"faults-input-{os.getpid()}")
    now = {"ns": 0}
    daemon = Daemon(
        cfg,
        bus=bus,
        planner_mode="inline",
        clock_ns=lambda: now["ns"],
        wall_clock_ns=lambda: _WALL0_NS + now["ns"],
    )
    rows = []
    try:
        for fault, topic, payload, reason in _zenoh_cases():
            before = daemon.inputs.rejected[topic][reason]
            before_total = daemon.inputs.rejected_total
            latest = daemon.inputs.latest(topic)
            error = ""
            t0 = time.perf_counter()
            try:
                accepted = daemon.submit_input(topic, payload, now["ns"])
            except Exception as e:  # the defect this row looks for: never raised
                accepted, error = False, f"{type(e).__name__}: {e}"
            elapsed = time.perf_counter() - t0
            counted = daemon.inputs.rejected[topic][reason] - before
            counted_total = daemon.inputs.rejected_total - before_total
            unused = daemon.inputs.latest(topic) is latest
            message = error or _rejection(topic, payload, _WALL0_NS + now["ns"], cfg)
            now["ns"] += 1_000_000
            # the loop is unaffected: a good message right after is accepted
            good_after = daemon.submit_input(
                "input/goal", _goal(stamp_ns=_WALL0_NS + now["ns"]), now["ns"]
            )
            passed = not accepted and not error and counted == 1 and counted_total == 1 and unused
            passed = passed and good_after
            seen = (
                "raised " + error
                if error
                else ("accepted" if accepted else f"rejected, {reason} +{counted}")
            )
            if not good_after:
                seen += ", next good message refused"
            rows.append(
                FaultOutcome(
                    group=GROUP,
                    fault=fault,
                    expected=f"rejected and counted ({reason})",
                    seen=seen,
                    passed=passed,
                    counters={
                        f"rejected.{reason}": counted,
                        "inputs_rejected": counted_total,
                        "payload_bytes": len(payload),
                        "next_good_accepted": good_after,
                        "elapsed_s": round(elapsed, 4),
                    },
                    detail=message[:300],
                )
            )
    finally:
        daemon.close()
        bus.shutdown()
    return rows
