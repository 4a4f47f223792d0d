"""The ``amdrive`` command line.

One module per subcommand (as cantools does it); each exposes ``add_subparser(subparsers)``
which registers its arguments and sets ``func`` to a callable ``(args) -> int``. Importing a
subcommand module must stay cheap: heavy imports (solvers, buses) happen inside ``func``.

Any exception escaping a subcommand becomes ``error: <message>`` on stderr and a non-zero
exit status; the traceback is printed only with ``--debug``. Invalid input (a pydantic
``ValidationError`` or any ``ValueError``) exits with status 2, everything else with 1.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import select
import sys
import traceback
from collections.abc import Sequence
from pathlib import Path

# group -> list of (module, ...). A group of None means a top-level subcommand.
_SUBCOMMANDS: dict[str | None, list[str]] = {
    None: ["drive.cli.run", "drive.cli.sim", "drive.cli.steptest"],
    "bench": [
        "drive.cli.bench_planner",
        "drive.cli.bench_can",
        "drive.cli.bench_sysid",
        "drive.cli.bench_tick",
        "drive.cli.bench_loop",
        "drive.cli.bench_scenarios",
        "drive.cli.bench_faults",
    ],
    "telemetry": ["drive.cli.telemetry"],
    "config": ["drive.cli.config_cmd"],
}

_GROUP_HELP = {
    "bench": "benchmarks that print numbers and write JSON",
    "telemetry": "watch, record and serve (Foxglove) the Zenoh telemetry",
    "config": "validate and show the daemon config",
}

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    """Build the ``amdrive`` argument parser with every registered subcommand."""
    parser = argparse.ArgumentParser(
        prog="amdrive",
        description="amdrive: AM-MPC vehicle interface over CAN (planner, daemon, bench).",
    )
    parser.add_argument("--debug", action="store_true", help="print tracebacks on errors")
    top = parser.add_subparsers(dest="command", metavar="COMMAND")
    top.required = True
    for module_name in _SUBCOMMANDS[None]:
        importlib.import_module(module_name).add_subparser(top)
    for group, modules in _SUBCOMMANDS.items():
        if group is None:
            continue
        group_parser = top.add_parser(group, help=_GROUP_HELP.get(group, ""))
        sub = group_parser.add_subparsers(dest="subcommand", metavar="SUBCOMMAND")
        sub.required = True
        for module_name in modules:
            importlib.import_module(module_name).add_subparser(sub)
    return parser


def _is_bad_input(exc: BaseException) -> bool:
    from pydantic import ValidationError

    return isinstance(exc, ValidationError | ValueError | FileNotFoundError)


#: where a native library's message names its own source (``... at /root/.cargo/.../x.rs:447.``)
_NATIVE_SOURCE = re.compile(r"\s+at \S+\.rs:\d+\.?$")


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a quoted name may hold a newline); the exception's
    type when it has no message (``MemoryError``). A pydantic ``ValidationError`` is said as
    ``field: problem`` per error, without pydantic's types and links; a native library's
    source location is left out."""
    from pydantic import ValidationError

    from drive.config import format_validation_errors

    if isinstance(exc, ValidationError):
        text = "; ".join(format_validation_errors(exc))
    else:
        text = str(exc)
    return _NATIVE_SOURCE.sub("", " ".join(text.split())) or type(exc).__name__


def _stdout_closed() -> bool:
    """Whether stdout is a pipe whose reader has gone (``poll`` reports an error on it)."""
    try:
        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        return any(events & select.POLLERR for _, events in poller.poll(0))
    except (OSError, ValueError, AttributeError):  # no file descriptor (captured), no poll
        return False


def check_out_dir(args: argparse.Namespace) -> None:
    """Refuse an ``--out`` that cannot be a folder before the work starts, not after it: a
    result is never computed only to be lost."""
    out = getattr(args, "out", None)
    if not isinstance(out, Path):
        return
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: exists and is not a folder")
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ValueError(f"--out {out}: {above} is not a folder")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``amdrive`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_out_dir(args)
        status = int(args.func(args))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError as exc:
        if not _stdout_closed():
            # another pipe broke (a child process, a socket): an error like any other
            if args.debug:
                traceback.print_exc()
            print(f"error: {one_line(exc)}", file=sys.stderr)
            return EXIT_FAILURE
        # the reader of our output went away (``amdrive config show | head``): not an error;
        # stdout is pointed at /dev/null so that the interpreter's final flush does not fail
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_OK
    except Exception as exc:  # the top-level handler: never a bare traceback
        if args.debug:
            traceback.print_exc()
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT if _is_bad_input(exc) else EXIT_FAILURE
    return status


if __name__ == "__main__":
    sys.exit(main())
