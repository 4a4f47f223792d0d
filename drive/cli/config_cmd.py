"""``amdrive config check|show FILE``: validate a daemon config, print the effective values.

Both read the file the daemon would read (includes and ``AMDRIVE__`` environment overrides
applied) and validate it as ``amdrive run`` does, the ``[planner]`` section included. An invalid
config exits with status 2 and ``error: <file>: <field.path>: <reason>``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    check = subparsers.add_parser("check", help="validate a daemon config TOML")
    check.add_argument("file", type=Path, help="config TOML")
    check.set_defaults(func=_check)
    show = subparsers.add_parser("show", help="print the effective config as JSON")
    show.add_argument("file", type=Path, nargs="?", help="config TOML (default: the defaults)")
    show.set_defaults(func=_show)


def _load(file: Path | None) -> Any:
    from drive.config import load_config
    from drive.daemon_support import vehicle_contract
    from drive.planner_adapter import planner_config

    cfg = load_config(file)
    # the daemon validates [planner] with the planner's own model and binds its mapping to
    # bus.dbc: so does the check
    planner_config(cfg.planner, source=str(file or "defaults"))
    vehicle_contract(cfg)
    return cfg


def _check(args: argparse.Namespace) -> int:
    cfg = _load(args.file)
    print(f"{args.file}: ok (vehicle {cfg.vehicle_id}, bus {cfg.bus.interface}:{cfg.bus.channel})")
    return 0


def _show(args: argparse.Namespace) -> int:
    cfg = _load(args.file)
    print(json.dumps(cfg.model_dump(mode="json"), indent=2, sort_keys=True))
    return 0
