"""The identification pipeline: read inputs, segment, fit, summarise, render the outputs."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from sysid.canlog import read_can_log
from sysid.errors import NoUsableStepsError
from sysid.fit import FitConfig, StepFit, fit_steps, quality_problem
from sysid.readers import DEFAULT_COMMAND, DEFAULT_RESPONSE, Format, StepLog, detect_format
from sysid.steps import SegmentConfig, StepWindow, find_steps
from sysid.summary import summarise
from sysid.tables import TableSpec, read_shared_layout, read_table
from sysid.tau_v import TauVFit, fit_tau_v


@dataclass(frozen=True)
class CanSpec:
    """How to decode CAN logs: the DBC (``None``: the vehicle DBC), the signals, and whether
    counters and checksums are checked (see :mod:`sysid.canlog`)."""

    dbc: Path | None = None
    command: str = DEFAULT_COMMAND
    response: tuple[str, ...] = DEFAULT_RESPONSE
    check_integrity: bool = True
    #: the checksum scheme (can_dbc.checksum.CHECKSUMS)
    checksum: str = "crc8_j1850"


def read_inputs(
    paths: Sequence[Path],
    *,
    fmt: Format = "auto",
    can_spec: CanSpec | None = None,
    table: TableSpec | None = None,
    skip_bad_lines: bool = False,
    progress: bool = True,
) -> list[StepLog]:
    """Read every input with the reader its format needs."""
    can_spec = can_spec or CanSpec()
    table = table or TableSpec()
    logs = []
    for path in paths:
        kind = detect_format(path) if fmt == "auto" else fmt
        if kind == "can":
            logs.append(
                read_can_log(
                    path,
                    dbc=can_spec.dbc,
                    command=can_spec.command,
                    response=can_spec.response,
                    skip_bad_lines=skip_bad_lines,
                    check_integrity=can_spec.check_integrity,
                    checksum=can_spec.checksum,
                    progress=progress,
                )
            )
        elif kind == "table":
            logs.append(read_table(path, table, skip_bad_lines=skip_bad_lines))
        else:
            logs.append(read_shared_layout(path))
    return logs


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`: windows (usable or not), fits, summary, tau(v), warnings."""

    sources: tuple[str, ...]
    windows: tuple[StepWindow, ...]
    fits: tuple[StepFit, ...]
    summary: dict[str, Any]
    tau_v: TauVFit
    warnings: tuple[str, ...]

    @property
    def rejected(self) -> tuple[StepWindow, ...]:
        """Windows rejected by segmentation or by the quality gate of their fit."""
        return tuple(w for w in self.windows if not w.usable)


def _reason_kind(reason: str | None) -> str:
    text = reason or "no model fitted"
    return text.split("(")[0].split(":")[0].strip()


def identify(
    logs: Sequence[StepLog],
    segment: SegmentConfig | None = None,
    fit: FitConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Identification:
    """Segment every log, fit every usable step, summarise and fit tau(v).

    Raises
    ------
    NoUsableStepsError
        No window of any log could be fitted; the message counts the rejection reasons.
    """
    segment = segment or SegmentConfig()
    fit = fit or FitConfig()
    warnings = [w for log in logs for w in log.warnings]
    per_log = [find_steps(log, segment) for log in logs]
    windows = [w for ws in per_log for w in ws]
    flat = [Path(log.source).name for log, ws in zip(logs, per_log, strict=True) if not ws]
    if flat and len(flat) < len(logs):
        warnings.append(
            f"{len(flat)} of {len(logs)} input(s) have no command step: "
            + ", ".join(flat[:8])
            + (", ..." if len(flat) > 8 else "")
        )
    usable = [w for w in windows if w.usable]
    all_fits = fit_steps(
        usable,
        fit,
        progress=None if progress is None else (lambda i: progress(i, len(usable))),
    )
    # A fitted step that fails the quality gate becomes a rejected window with its reason.
    fits = []
    by_key = {(w.source, w.index): k for k, w in enumerate(windows)}
    for f in all_fits:
        problem = quality_problem(f, fit)
        if problem is None:
            fits.append(f)
        else:
            k = by_key[(f.window.source, f.window.index)]
            windows[k] = replace(windows[k], usable=False, reason=problem)
    kinds = Counter(_reason_kind(w.reason) for w in windows if not w.usable)
    rejected_text = ", ".join(f"{n} {k}" for k, n in kinds.most_common())
    if not fits:
        if not windows:
            raise NoUsableStepsError(
                f"no command step in {len(logs)} input(s): the command never changes "
                f"({', '.join(log.source for log in logs)})"
            )
        first = next((w for w in windows if not w.usable), None)
        detail = (
            f"; first: {Path(first.source).name} step at {first.t_step_s:.3f} s: {first.reason}"
            if first is not None
            else ""
        )
        raise NoUsableStepsError(
            f"no usable step in {len(logs)} input(s): {len(windows)} window(s), "
            f"rejected: {rejected_text or 'none'}" + detail
        )
    if kinds:
        warnings.append(
            f"{sum(kinds.values())} of {len(windows)} step window(s) rejected: {rejected_text} "
            "(reasons per window in fit.json 'rejected')"
        )
    summary = summarise(fits)
    tau_v = fit_tau_v(fits)
    return Identification(
        tuple(log.source for log in logs),
        tuple(windows),
        tuple(fits),
        summary,
        tau_v,
        tuple(warnings),
    )
