"""The ``amdrive-sysid`` command line: ``fit`` logs into tau, ``maps`` into the pedal maps
(:mod:`sysid.maps_cli`), ``bench`` the identification.

Any error becomes ``error: <message>`` on stderr and a non-zero exit status (2 for bad input,
a :class:`ValueError` such as :class:`~sysid.errors.SysidInputError`, or a missing file; 1
otherwise); the traceback is printed only with ``--debug``. Warnings about partial problems go
to stderr as ``warning: <message>``.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from sysid.identify import Identification

#: the checksum schemes of can_dbc.checksum.CHECKSUMS (listed here: the parser stays cheap)
CHECKSUM_SCHEMES = ("crc8_j1850", "toyota")

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2


def _number(*, minimum: float, inclusive: bool) -> Callable[[str], float]:
    """An argparse type: a finite float above ``minimum`` (NaN and inf are no setting)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        ok = value >= minimum if inclusive else value > minimum
        if not math.isfinite(value) or not ok:
            bound = f"{'>=' if inclusive else '>'} {minimum:g}"
            raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number {bound}")
        return value

    return parse


_POS = _number(minimum=0.0, inclusive=False)
_NONNEG = _number(minimum=0.0, inclusive=True)


def _add_fit(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "fit",
        help="fit tau (first-order, FOPDT, SOPDT) to the command steps of logs",
        description=(
            "Find the command's steps in LOGs, fit first-order, first-order plus dead time\n"
            "and second-order plus dead time models to each, and write fit.json,\n"
            "actuator.toml (the planner's [planner.actuator] section) and PNG figures\n"
            "into --out. A CAN log is read with the amdrive DBC by default: command\n"
            "AMD_CONTROL_STATUS.SPEED_SETPOINT, response the mean wheel speed (what\n"
            "`amdrive steptest` logs).\n"
            "\n"
            "What each model's tau is:\n"
            "  first-order    y = y0 + K du (1 - exp(-t/tau)): the time to 63 % of the step,\n"
            "                 any delay included (tau1; the planner's tau_s, which has no\n"
            "                 dead time)\n"
            "  FOPDT          the same after the dead time: the lag alone\n"
            "  second-order   2 zeta / wn, its mean time constant (the sum of the two time\n"
            "                 constants when overdamped): the first-order tau with the same\n"
            "                 first moment, after the dead time\n"
            "Every parameter is given +- its standard error (and a 95 % interval in\n"
            "fit.json); the pooled tau is the median of the steps with its distribution-free\n"
            "95 % interval, and a step far from the others is flagged as an outlier."
        ),
        epilog=(
            "examples:\n"
            "  amdrive-sysid fit runs/st1/steptest.log --out runs/st1/sysid\n"
            "  amdrive-sysid fit drive.blf --dbc car.dbc --command CMD.SPEED --response "
            "ESP.V_FL,ESP.V_FR\n"
            "  amdrive-sysid fit run.csv --time-col t --command-col v_cmd --response-col v "
            "--units km/h\n"
            "exit status: 0 fitted; 2 bad input, no usable step included (the message says\n"
            "why); 1 any other failure"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "logs",
        nargs="+",
        type=Path,
        metavar="LOG",
        help="CAN log (.log .asc .blf .trc .csv, optionally .gz), CSV/TSV table, or a folder "
        "with time.csv/input.csv/trajectory.csv",
    )
    p.add_argument(
        "--out", type=Path, default=Path("sysid-out"), metavar="DIR",
        help="output folder (default: sysid-out)",
    )  # fmt: skip
    p.add_argument(
        "--format",
        choices=["auto", "can", "table", "shared"],
        default="auto",
        help="input format (auto: by suffix and content)",
    )
    can = p.add_argument_group("CAN logs")
    can.add_argument("--dbc", type=Path, help="DBC file (default: can_dbc/amdrive_vehicle.dbc)")
    can.add_argument("--command", default=None, metavar="MSG.SIGNAL", help="commanded speed signal")
    can.add_argument(
        "--response",
        action="append",
        metavar="MSG.SIGNAL",
        help="measured speed signal; repeat (or comma-separate) to average several, also of "
        "different messages; default the mean of WHEEL_SPEEDS_FRONT.WHEEL_SPEED_FL/FR and "
        "WHEEL_SPEEDS_REAR.WHEEL_SPEED_RL/RR",
    )
    can.add_argument(
        "--no-integrity-check",
        dest="check_integrity",
        action="store_false",
        help="do not check COUNTER/CHECKSUM signals (for a DBC whose counters or checksums "
        "are not the amdrive contract's CRC-8 SAE J1850 scheme); by default frames with a bad "
        "checksum are dropped and counted, counter jumps counted",
    )
    can.add_argument(
        "--checksum",
        choices=CHECKSUM_SCHEMES,
        default="crc8_j1850",
        help="the CHECKSUM signals' scheme: the amdrive contract's CRC-8 SAE J1850 (default) or "
        "Toyota's byte sum",
    )
    tab = p.add_argument_group("CSV/TSV tables (columns by name or 0-based index)")
    tab.add_argument("--time-col", default="0", help="time column (default 0)")
    tab.add_argument("--command-col", default="1", help="command column (default 1)")
    tab.add_argument(
        "--response-col",
        action="append",
        help="response column; repeat to average several (default 2)",
    )
    tab.add_argument("--delimiter", help="field delimiter (default: sniffed; tab for .tsv)")
    head = tab.add_mutually_exclusive_group()
    head.add_argument(
        "--header", dest="header", action="store_true", default=None,
        help="the first row names the columns (default: detected)",
    )  # fmt: skip
    head.add_argument(
        "--no-header", dest="header", action="store_false", help="the first row is data"
    )
    tab.add_argument(
        "--units",
        default="m/s",
        help="speed unit of command and response: m/s (default), km/h, mph, ...",
    )
    tab.add_argument("--command-units", help="speed unit of the command (overrides --units)")
    tab.add_argument("--response-units", help="speed unit of the response (overrides --units)")
    tab.add_argument("--time-units", default="s", choices=["s", "ms", "us", "ns"])
    seg = p.add_argument_group("segmentation and fit")
    seg.add_argument(
        "--min-step", type=_POS, default=0.05, help="smallest step [m/s] (default 0.05)"
    )
    seg.add_argument(
        "--min-window", type=_POS, default=1.0, help="shortest step window [s] (default 1)"
    )
    seg.add_argument(
        "--max-gap",
        type=_POS,
        help="longest gap in a window [s] (default: 10x the median sample interval)",
    )
    seg.add_argument(
        "--settle-tol",
        type=_NONNEG,
        default=0.1,
        help="reject a step whose response still drifts by more than this fraction of the "
        "step before it (default 0.1)",
    )
    seg.add_argument(
        "--command-deadband",
        type=_NONNEG,
        default=0.0,
        help="command changes within this band [m/s] do not start a new step (default 0)",
    )
    seg.add_argument(
        "--max-dead-time", type=_NONNEG, default=1.0, help="longest dead time [s] (default 1)"
    )
    out = p.add_argument_group("outputs")
    out.add_argument(
        "--actuator-model",
        choices=["auto", "first-order", "tau-v"],
        default="auto",
        help="model written to actuator.toml (auto: tau-v only when it cross-validates better)",
    )
    out.add_argument(
        "--max-plots",
        type=int,
        default=20,
        help="step figures written at most (default 20; 0: none)",
    )
    p.add_argument(
        "--skip-bad-lines", action="store_true", help="warn about unreadable lines, not fail"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no table")
    p.set_defaults(func=_run_fit)


def _split(values: Sequence[str] | None) -> tuple[str, ...]:
    return tuple(v.strip() for item in values or () for v in item.split(",") if v.strip())


def _run_fit(args: argparse.Namespace) -> int:
    from sysid.fit import FitConfig
    from sysid.identify import CanSpec, identify, read_inputs
    from sysid.readers import DEFAULT_COMMAND, DEFAULT_RESPONSE
    from sysid.report import actuator_toml, fit_json, step_png, tau_v_png, write_outputs
    from sysid.steps import SegmentConfig
    from sysid.tables import TableSpec

    if args.max_plots < 0:
        raise ValueError("--max-plots must be >= 0")
    table = TableSpec(
        time_col=args.time_col,
        command_col=args.command_col,
        response_cols=_split(args.response_col) or (2,),
        delimiter=args.delimiter,
        header=args.header,
        time_unit=args.time_units,
        command_unit=args.command_units or args.units,
        response_unit=args.response_units or args.units,
    )
    can_spec = CanSpec(
        dbc=args.dbc,
        command=args.command or DEFAULT_COMMAND,
        response=_split(args.response) or DEFAULT_RESPONSE,
        check_integrity=args.check_integrity,
        checksum=args.checksum,
    )
    logs = read_inputs(
        args.logs,
        fmt=args.format,
        can_spec=can_spec,
        table=table,
        skip_bad_lines=args.skip_bad_lines,
        progress=not args.quiet,
    )
    segment = SegmentConfig(
        min_step_mps=args.min_step,
        min_window_s=args.min_window,
        max_gap_s=args.max_gap,
        settle_tol=args.settle_tol,
        command_deadband_mps=args.command_deadband,
    )
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(desc="fitting steps", unit=" steps", disable=None, leave=False)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.total = total
            bar.n = done
            bar.refresh()

    try:
        ident = identify(
            logs, segment, FitConfig(max_dead_time_s=args.max_dead_time), progress=progress
        )
    finally:
        if bar is not None:
            bar.close()
    warnings = list(ident.warnings)
    files: dict[str, bytes] = {}
    used = tuple(dict.fromkeys(f.window.source for f in ident.fits))  # inputs with a fitted step
    toml, model = actuator_toml(ident.summary, ident.tau_v, args.actuator_model, sources=used)
    if len(ident.fits) > args.max_plots:
        warnings.append(
            f"figures written for {args.max_plots} of {len(ident.fits)} steps (--max-plots)"
        )
    for k, f in enumerate(ident.fits[: args.max_plots]):
        files[f"step_{k:03d}.png"] = step_png(f)
    files["tau_v.png"] = tau_v_png(ident.tau_v, ident.summary)
    files["actuator.toml"] = toml
    files["fit.json"] = fit_json(
        ident.fits,
        ident.rejected,
        ident.summary,
        ident.tau_v,
        sources=ident.sources,
        warnings=warnings,
    )
    write_outputs(args.out, files)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    if not args.quiet:
        _print_table(ident, model, args.out)
    return EXIT_OK


def _print_table(ident: Identification, model: str, out: Path) -> None:
    """Every fitted step with the chosen model's parameters +- their standard errors, and the
    pooled result with its interval and the steps flagged as outliers."""
    s = ident.summary
    planner = s["planner"]
    flagged = {o["step"]: o for o in planner.get("outlier_steps", [])}
    print(
        f"{'step':>4} {'source':<20} {'t [s]':>8} {'from':>6} {'to':>6} {'dir':<5} "
        f"{'gain':>13} {'tau1 [s]':>15} {'tau [s]':>15} {'dead [s]':>15} {'fit %':>6} chosen"
    )
    for k, f in enumerate(ident.fits):
        w, c = f.window, f.models[f.chosen or "fopdt"]
        fo = f.models["first_order"]
        mark = "  outlier" if k in flagged else ""
        print(
            f"{k:>4} {Path(w.source).name[:20]:<20} {w.t_step_s:>8.2f} {w.command_from:>6.2f} "
            f"{w.command_to:>6.2f} {w.direction:<5} {_pm(c.gain, c.se['gain'], 13)} "
            f"{_pm(fo.tau_s, fo.se['tau_s'], 15)} {_pm(c.tau_s, c.se['tau_s'], 15)} "
            f"{_pm(c.dead_time_s, c.se['dead_time_s'], 15) if 'dead_time_s' in c.se else '-':>15} "
            f"{c.fit_pct:>6.1f} "
            f"{f.chosen}{mark}"
        )
    low, high = planner.get("tau_ci_s") or (math.nan, math.nan)
    print(
        f"model {s['model']}: tau {s['tau_s']:.3f} s (accel {_fmt(s['tau_accel_s'])}, decel "
        f"{_fmt(s['tau_decel_s'])}), dead time {_fmt(s['dead_time_s'])} s; planner "
        f"{model} tau {planner['tau_s']:.3f} s, the median of "
        f"{s['by_model']['first_order']['tau_all']['n']} steps "
        f"({low:.3f} .. {high:.3f} s, {100 * planner['tau_ci_coverage']:.1f} % interval) "
        f"-> {out / 'actuator.toml'}"
    )
    for k, o in flagged.items():
        print(
            f"outlier: step {k} ({Path(o['source']).name} at {o['t_step_s']:.2f} s): first-order "
            f"tau {o['tau_s']:.3f} s, {o['sigmas_from_median']:.0f} sigma from the median "
            "(kept in the median; left out of by_model's weighted_mean)"
        )


def _pm(value: float, se: float, width: int) -> str:
    """``value +- se`` right-aligned in ``width``."""
    text = f"{value:.3f} +- {se:.3f}" if math.isfinite(se) else f"{value:.3f}"
    return f"{text:>{width}}"


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options (shared by ``amdrive-sysid bench`` and ``amdrive bench sysid``)."""
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.add_argument("--quick", action="store_true", help="small batches (a smoke run)")
    parser.add_argument("--data", type=Path, help="shared data folder (default ../shared/data)")
    parser.set_defaults(func=run_bench_command)


def run_bench_command(args: argparse.Namespace) -> int:
    """Run :func:`sysid.bench.run_bench` with the options of :func:`add_bench_arguments`."""
    from sysid.bench import run_bench

    return run_bench(args.out, quick=args.quick, data_dir=args.data)


def _add_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    add_bench_arguments(
        sub.add_parser(
            "bench",
            help="accuracy, CI coverage, model choice, real data and speed of the identification",
        )
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``amdrive-sysid`` argument parser."""
    parser = argparse.ArgumentParser(
        prog="amdrive-sysid",
        description="Step-response identification of the actuator time constant tau, and the "
        "pedal maps from logged drives.",
    )
    parser.add_argument("--debug", action="store_true", help="print tracebacks on errors")
    sub = parser.add_subparsers(dest="command_name", metavar="COMMAND")
    sub.required = True
    _add_fit(sub)
    from sysid import maps_cli

    maps_cli.add_subparser(sub)
    _add_bench(sub)
    return parser


class _WarningLines(logging.Handler):
    """python-can's readers log what they skip (``TRCReader: Failed to parse message ''``);
    Python's last-resort handler printed the bare text. This prints ``warning: can: ...``, one
    line like the tool's own warnings, to whatever ``sys.stderr`` is at the time."""

    def emit(self, record: logging.LogRecord) -> None:
        text = " ".join(record.getMessage().split())
        print(f"warning: {record.name}: {text[:300]}", file=sys.stderr)


def _route_library_warnings() -> None:
    logger = logging.getLogger("can")
    if not any(isinstance(h, _WarningLines) for h in logger.handlers):
        handler = _WarningLines(logging.WARNING)
        logger.addHandler(handler)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``amdrive-sysid`` console script."""
    args = build_parser().parse_args(argv)
    _route_library_warnings()
    try:
        if args.out.exists() and not args.out.is_dir():
            # said before the work, not after it (an hour-long log takes a while to fit)
            raise ValueError(f"--out {args.out}: exists and is not a folder")
        return int(args.func(args))
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # the top-level handler: never a bare traceback
        if args.debug:
            traceback.print_exc()
        # one line (a quoted name may hold a newline); the type when there is no message
        print(f"error: {' '.join(str(exc).split()) or type(exc).__name__}", file=sys.stderr)
        return EXIT_BAD_INPUT if isinstance(exc, ValueError | FileNotFoundError) else EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
