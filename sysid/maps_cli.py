"""``amdrive-sysid maps``: the throttle and brake maps fitted from logged drives.

See :mod:`sysid.maps` for the samples and the fit.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tomllib
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sysid.errors import SignalError, SysidInputError


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from sysid.cli import CHECKSUM_SCHEMES
    from sysid.maps import (
        DEFAULT_ACCEL,
        DEFAULT_BRAKE,
        DEFAULT_BRAKE_ENABLE,
        DEFAULT_KIT_ENABLED,
        DEFAULT_OVERRIDES,
        DEFAULT_THROTTLE,
        DEFAULT_THROTTLE_ENABLE,
    )

    p = sub.add_parser(
        "maps",
        help="fit the throttle and brake maps (pedal over speed and acceleration) to drives",
        description=(
            "Fit [control.throttle_map] and [control.brake_map] (pedal % over speed and\n"
            "wanted acceleration, the speed controller's feed-forward) to CAN logs of the car\n"
            "being driven, and write DIR/maps.toml (the two sections, for the daemon config's\n"
            "include) and DIR/maps.json (every node's samples and residual). A sample counts\n"
            "where one pedal was held for --hold seconds with its enable on, the other\n"
            "released and the car moving; nodes without data are filled by a linear\n"
            "continuation of their neighbours, non-decreasing in acceleration, and marked *.\n"
            "Pitch is not removed: fit on level ground (1 % grade = 0.1 m/s^2)."
        ),
        epilog=(
            "examples:\n"
            "  amdrive-sysid maps runs/*.log --out calib\n"
            "  amdrive-sysid maps drive.log --grid deploy/car.toml --accel-from wheels\n"
            "exit status: 0 fitted; 2 bad input (no pedal signal, no steady sample: the\n"
            "message says which); 1 any other failure"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("logs", nargs="+", type=Path, metavar="LOG", help="CAN log (python-can)")
    p.add_argument("--out", type=Path, default=Path("sysid-maps"), help="output folder")
    p.add_argument("--dbc", type=Path, help="DBC file (default: can_dbc/amdrive_vehicle.dbc)")
    p.add_argument(
        "--grid",
        type=Path,
        metavar="CONFIG",
        help="take the maps' speed and acceleration grids from this daemon config's "
        "[control.throttle_map] and [control.brake_map] (default: the daemon's defaults)",
    )
    p.add_argument("--hold", type=float, default=1.0, help="seconds a pedal is held before a "
                   "sample counts (its dead time and 3 lags; default 1.0)")  # fmt: skip
    p.add_argument(
        "--accel-from",
        choices=("imu", "wheels"),
        default="imu",
        help="the acceleration: the IMU's (default) or the wheel speed differentiated",
    )
    p.add_argument("--min-samples", type=int, default=10,
                   help="samples a node needs to count as covered (default 10, 1 s)")  # fmt: skip
    p.add_argument("--throttle", default=DEFAULT_THROTTLE, metavar="MSG.SIGNAL")
    p.add_argument("--throttle-enable", default=DEFAULT_THROTTLE_ENABLE, metavar="MSG.SIGNAL",
                   help="'' when the pedal signal is always in effect")  # fmt: skip
    p.add_argument("--brake", default=DEFAULT_BRAKE, metavar="MSG.SIGNAL")
    p.add_argument("--brake-enable", default=DEFAULT_BRAKE_ENABLE, metavar="MSG.SIGNAL")
    p.add_argument(
        "--speed",
        metavar="MSG.SIGNAL[,...]",
        help="wheel speed signals, averaged (default: the four wheel speeds)",
    )
    p.add_argument("--accel", default=DEFAULT_ACCEL, metavar="MSG.SIGNAL")
    p.add_argument("--kit-enabled", default=DEFAULT_KIT_ENABLED, metavar="MSG.SIGNAL",
                   help="the kit's enabled flag ('' when the log has none)")  # fmt: skip
    p.add_argument("--overrides", default=",".join(DEFAULT_OVERRIDES), metavar="MSG.SIGNAL[,...]",
                   help="the kit's driver-override flags ('' when the log has none)")  # fmt: skip
    p.add_argument("--no-integrity-check", dest="check_integrity", action="store_false",
                   help="do not check counters and checksums")  # fmt: skip
    p.add_argument("--checksum", choices=CHECKSUM_SCHEMES, default="crc8_j1850",
                   help="the CHECKSUM signals' scheme (default crc8_j1850; toyota)")  # fmt: skip
    p.set_defaults(func=run)


def _grids(path: Path | None) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
    from sysid.maps import (
        BRAKE_DECELS_MPS2,
        BRAKE_SPEEDS_MPS,
        THROTTLE_ACCELS_MPS2,
        THROTTLE_SPEEDS_MPS,
    )

    grids: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
        "throttle_map": (THROTTLE_SPEEDS_MPS, THROTTLE_ACCELS_MPS2),
        "brake_map": (BRAKE_SPEEDS_MPS, BRAKE_DECELS_MPS2),
    }
    if path is None:
        return grids
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SysidInputError(f"--grid {path}: {e}") from e
    for name in grids:
        section = doc.get("control", {}).get(name)
        if section is None:
            continue  # the daemon's default grid for this map
        try:
            speeds = tuple(float(v) for v in section["speeds_mps"])
            accels = tuple(float(v) for v in section["accels_mps2"])
        except (KeyError, TypeError, ValueError) as e:
            raise SysidInputError(f"--grid {path}: [control.{name}] needs speeds_mps and "
                                  f"accels_mps2 lists of numbers ({e})") from e  # fmt: skip
        for axis, values in (("speeds_mps", speeds), ("accels_mps2", accels)):
            if len(values) < 2 or any(b <= a for a, b in itertools.pairwise(values)):
                raise SysidInputError(
                    f"--grid {path}: [control.{name}] {axis} must be 2 or more increasing values"
                )
        grids[name] = (speeds, accels)
    return grids


def run(args: argparse.Namespace) -> int:
    from sysid.canlog import read_signals
    from sysid.files import write_atomic
    from sysid.maps import MapSignals, SampleConfig, Samples, fit_map, maps_toml, steady_samples
    from sysid.readers import DEFAULT_RESPONSE

    if not 0 < args.hold < 60 or args.min_samples < 1:
        raise SysidInputError("--hold must be > 0 s and < 60 s, --min-samples >= 1")
    grids = _grids(args.grid)
    names = MapSignals(
        throttle=args.throttle,
        throttle_enable=args.throttle_enable or None,
        brake=args.brake,
        brake_enable=args.brake_enable or None,
        speed=tuple(s for s in args.speed.split(",") if s) if args.speed else DEFAULT_RESPONSE,
        accel=args.accel,
        kit_enabled=args.kit_enabled or None,
        overrides=tuple(o for o in args.overrides.split(",") if o),
    )
    config = SampleConfig(hold_s=args.hold, accel_from=args.accel_from)
    parts: list[tuple[Samples, Samples]] = []
    warnings: list[str] = []
    used: list[Path] = []  # the logs that gave samples
    for log in args.logs:
        signals, w = read_signals(
            log, names.names(args.accel_from), dbc=args.dbc,
            check_integrity=args.check_integrity, checksum=args.checksum, progress=False,
        )  # fmt: skip
        throttle_part, brake_part, units = steady_samples(signals, names, config)
        warnings += w + units
        parts.append((throttle_part, brake_part))
        if len(throttle_part) or len(brake_part):
            used.append(log)

    def joined(k: int) -> Samples:
        import numpy as np

        return Samples(*(np.concatenate([getattr(p[k], f) for p in parts]) for f in
                         ("pedal_pct", "speed_mps", "accel_mps2")))  # fmt: skip

    throttle, brake = joined(0), joined(1)
    if not len(throttle) and not len(brake):
        raise SignalError(
            f"no steady pedal sample in {len(args.logs)} log(s): no pedal was held for "
            f"{args.hold:g} s with its enable on while the car moved (hold pedal levels at "
            "several speeds, e.g. with amdrive steptest)"
        )
    fitted: dict[str, Any] = {}
    for name, samples in (("throttle_map", throttle), ("brake_map", brake)):
        fitted[name] = (
            fit_map(samples, *grids[name], min_samples=args.min_samples) if len(samples) else None
        )
    header = [
        "Written by amdrive-sysid maps at " + datetime.now(UTC).isoformat(timespec="seconds"),
        f"from the steady pedal holds of {len(used)} of {len(args.logs)} log(s):",
        *(f"  {log}" for log in used[:20]),
        *([f"  ... and {len(used) - 20} more (maps.json: sources)"] if len(used) > 20 else []),
        f"acceleration from the {args.accel_from}; a pedal held {args.hold:g} s counts",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(
        args.out / "maps.toml", maps_toml(fitted["throttle_map"], fitted["brake_map"], header)
    )
    doc: dict[str, Any] = {
        "tool": "amdrive-sysid maps",
        "sources": [str(p) for p in used],
        "logs_without_samples": [str(p) for p in args.logs if p not in used],
        "accel_from": args.accel_from,
        "hold_s": args.hold,
        "warnings": warnings,
        **{k: (None if v is None else v.to_dict()) for k, v in fitted.items()},
    }
    write_atomic(args.out / "maps.json", json.dumps(doc, indent=2) + "\n")
    for text in warnings:
        print(f"warning: {text}", file=sys.stderr)
    for name, f in fitted.items():
        if f is None:
            print(f"{name}: no steady samples (not written)")
            continue
        beyond = f", {f.outside} beyond the grid left out" if f.outside else ""
        print(
            f"{name}: {f.n_samples} samples{beyond}, {int(f.covered.sum())} of {f.covered.size} "
            f"nodes covered, pedal residual RMS {_rms(f):.2f} % -> {args.out / 'maps.toml'}"
        )
    return 0


def _rms(f: Any) -> float:
    import numpy as np

    r = f.residual_pct[f.covered]
    return float(np.sqrt(np.mean(r**2))) if r.size else float("nan")
