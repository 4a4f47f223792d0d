"""``python -m tests.vcan_guest {prepare,run}``: see the package docstring."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from .errors import VcanGuestError
from .guest import DEFAULT_CPUS, DEFAULT_TIMEOUT_S, run_pytest
from .kernel import default_cache_dir, prepare


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tests.vcan_guest", description=__doc__)
    parser.add_argument("--cache", type=Path, default=None, help="cache folder")
    sub = parser.add_subparsers(dest="command", required=True)
    prep = sub.add_parser("prepare", help="fetch the kernel and build the initramfs (cached)")
    prep.add_argument("--package", help="versioned kernel package (default: linux-image-amd64's)")
    run = sub.add_parser("run", help="run pytest in the guest; exit with its status")
    run.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="SECONDS")
    run.add_argument(
        "--cpus", type=int, default=DEFAULT_CPUS, help="guest vCPUs (default %(default)s)"
    )
    run.add_argument("--json", type=Path, help="also write the timings here (JSON)")
    run.add_argument("pytest_args", nargs=argparse.REMAINDER, help="arguments for pytest")
    args = parser.parse_args(argv)
    cache = args.cache or default_cache_dir()
    try:
        if args.command == "prepare":
            kernel = prepare(cache, package=args.package)
            print(f"prepared {kernel.package} in {kernel.folder}")
            return 0
        pytest_args = args.pytest_args
        if pytest_args[:1] == ["--"]:
            pytest_args = pytest_args[1:]
        result = run_pytest(
            pytest_args, kernel=prepare(cache), timeout_s=args.timeout, cpus=args.cpus
        )
    except VcanGuestError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    sys.stdout.write(result.output)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        timings = {
            "pytest_args": pytest_args,
            "exit_code": result.exit_code,
            "boot_s": round(result.boot_s, 2),
            "total_s": round(result.total_s, 2),
            "load_average_1min": round(os.getloadavg()[0], 2),
            "cpus": os.cpu_count(),
            "guest_cpus": args.cpus,
        }
        args.json.write_text(json.dumps(timings, indent=2) + "\n")
    print(
        f"vcan guest: ready after {result.boot_s:.1f} s, {result.total_s:.1f} s in all; "
        f"pytest exited {result.exit_code}; junit: {result.junit_xml}",
        file=sys.stderr,
    )
    return result.exit_code


if __name__ == "__main__":
    sys.exit(main())
