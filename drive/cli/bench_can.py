"""``amdrive bench can``: decode+verify throughput, and the share of the bus amdrive's frames use.

Throughput: the vehicle's frames in their real mix (each message in proportion to its DBC
cycle rate, rolling counters and checksums as sent) go through the receive path on one core:

* ``codec_decode``: :meth:`can_dbc.codec.Codec.decode` (ID lookup, length, CRC-8, cantools);
* ``monitor_update``: :meth:`can_dbc.monitor.ReceptionMonitor.update` on :class:`can.Message`
  objects (the above plus counter, age and error bookkeeping): what the daemon runs per frame;
* ``monitor_and_si``: the same plus the conversion to SI quantities of the default mapping.

Bus share: the frames amdrive sends (from the DBC: every message whose sender is AMDRIVE, at its
GenMsgCycleTime), as a fraction of the bitrate: nominal (no stuff bits), with the stuff bits of
the actual frames, and with worst-case stuffing. The vehicle's frames and the total are given too.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "can", help="decode+verify throughput (frames/s, one core) and CAN bus load"
    )
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder")
    parser.add_argument("--frames", type=int, default=100_000, help="frames per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs; the median is kept")
    parser.add_argument("--bitrate", type=int, default=500_000, help="bus bitrate, bit/s")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import json
    import os
    import platform

    if args.frames <= 0 or args.repeats <= 0 or args.bitrate <= 0:
        raise ValueError("--frames, --repeats and --bitrate must be > 0")
    pinned, previous = None, None
    if hasattr(os, "sched_setaffinity"):
        previous = os.sched_getaffinity(0)
        pinned = min(previous)
        os.sched_setaffinity(0, {pinned})  # one core, as the target says
    try:
        result = {
            "benchmark": "can",
            "machine": {
                "python": platform.python_version(),
                "cpu_count": os.cpu_count(),
                "pinned_cpu": pinned,
                "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
                "note": "shared machine: timings are noisy, compare medians only",
            },
            "throughput": _throughput(args.frames, args.repeats),
            "bus_load": _bus_load(args.bitrate),
        }
    finally:
        if previous is not None:
            os.sched_setaffinity(0, previous)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "can.json"
    from sysid.files import write_atomic

    write_atomic(path, json.dumps(result, indent=2) + "\n")
    _print(result)
    print(f"wrote {path}")
    return 0


def _vehicle_frames(n: int) -> list[Any]:
    """``n`` received frames of the vehicle's messages in their cycle-rate mix."""
    import random

    import can

    from can_dbc.codec import Codec

    codec = Codec.default()
    rng = random.Random(1)
    specs = [s for s in codec.specs if "VEHICLE" in s.message.senders]
    weights = [1.0 / (s.cycle_time_ms or 1) for s in specs]
    frames: list[Any] = []
    for spec in rng.choices(specs, weights, k=n):
        values: dict[str, float] = {}
        for name in spec.payload_signals:
            signal = spec.message.get_signal_by_name(name)
            low, high = float(signal.minimum or 0), float(signal.maximum or 0)
            values[name] = round(rng.uniform(low, high) / signal.scale) * signal.scale
            values[name] = min(max(values[name], low), high)
        frame = codec.encode(spec.name, values)
        frames.append(
            can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False)
        )
    return frames


def _throughput(n: int, repeats: int) -> dict[str, Any]:
    import statistics
    import time

    from can_dbc.codec import Codec
    from can_dbc.mapping import default_mapping
    from can_dbc.monitor import ReceptionMonitor

    messages = _vehicle_frames(n)
    raw = [(m.arbitration_id, bytes(m.data)) for m in messages]
    codec = Codec.default()
    bound = default_mapping().bind(codec)

    def codec_decode() -> int:
        decode = codec.decode
        for frame_id, data in raw:
            decode(frame_id, data)
        return 0

    def monitor_update() -> int:
        monitor = ReceptionMonitor(codec)
        update = monitor.update
        for i, message in enumerate(messages):
            update(message, i * 1_000_000)
        return monitor.errors.bad

    def monitor_and_si() -> int:
        monitor = ReceptionMonitor(codec)
        update, to_si = monitor.update, bound.inputs_from
        for i, message in enumerate(messages):
            decoded = update(message, i * 1_000_000)
            if decoded is not None:
                to_si(decoded)
        return monitor.errors.bad

    out: dict[str, Any] = {"frames_per_run": n, "repeats": repeats}
    for name, run in (
        ("codec_decode", codec_decode),
        ("monitor_update", monitor_update),
        ("monitor_and_si", monitor_and_si),
    ):
        rates = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            bad = run()
            elapsed = time.perf_counter() - t0
            if bad:
                raise RuntimeError(f"{name}: {bad} good frames were rejected")
            rates.append(n / elapsed)
        out[name] = {
            "median_frames_per_s": statistics.median(rates),
            "min_frames_per_s": min(rates),
            "max_frames_per_s": max(rates),
        }
    out["target_frames_per_s"] = 20_000
    median = out["monitor_update"]["median_frames_per_s"]
    out["meets_target"] = median >= 20_000
    return out


def _bus_load(bitrate: int) -> dict[str, Any]:
    from can_dbc.busload import frame_bits, stuffed_bits
    from can_dbc.codec import Codec
    from can_dbc.mapping import SYSTEM_STATES, default_mapping

    codec = Codec.default()
    # Typical command frames as the daemon sends them (engaged, moderate commands).
    typical = (
        default_mapping()
        .bind(codec)
        .encode(
            {
                "throttle_pct": 18.0,
                "throttle_enable": True,
                "brake_pct": 0.0,
                "brake_enable": True,
                "steer_wheel_angle_cmd_rad": 0.35,
                "steer_wheel_rate_limit_radps": 6.0,
                "steer_enable": True,
                "enable_request": True,
                "system_state": SYSTEM_STATES["ENGAGED"],
                "speed_setpoint_mps": 13.9,
                "accel_setpoint_mps2": 0.4,
                "yaw_rate_setpoint_radps": 0.05,
            }
        )
    )
    actual_stuff = {
        codec.decode(f.frame_id, f.data).message: stuffed_bits(f.frame_id, f.data) for f in typical
    }

    def load(sender: str) -> dict[str, Any]:
        messages: list[dict[str, Any]] = []
        totals = {"nominal": 0.0, "typical": 0.0, "worst_case": 0.0}
        for spec in codec.specs:
            if sender not in spec.message.senders or not spec.cycle_time_ms:
                continue
            rate_hz = 1000.0 / spec.cycle_time_ms
            nominal = frame_bits(spec.length, extended=spec.message.is_extended_frame)
            worst = frame_bits(
                spec.length, extended=spec.message.is_extended_frame, worst_case_stuffing=True
            )
            stuffed = nominal + actual_stuff.get(spec.name, (worst - nominal) / 2)
            totals["nominal"] += rate_hz * nominal
            totals["typical"] += rate_hz * stuffed
            totals["worst_case"] += rate_hz * worst
            messages.append(
                {
                    "message": spec.name,
                    "rate_hz": rate_hz,
                    "bits_nominal": nominal,
                    "bits_worst_case": worst,
                }
            )
        frames_per_s = sum(m["rate_hz"] for m in messages)
        return {
            "frames_per_s": frames_per_s,
            "bits_per_s": totals,
            "share": {k: v / bitrate for k, v in totals.items()},
            "messages": messages,
        }

    amdrive, vehicle = load("AMDRIVE"), load("VEHICLE")
    total = {
        k: (amdrive["bits_per_s"][k] + vehicle["bits_per_s"][k]) / bitrate
        for k in ("nominal", "worst_case")
    }
    return {
        "bitrate": bitrate,
        "amdrive": amdrive,
        "vehicle": vehicle,
        "total_share": total,
        "note": "typical: stuff bits of actual command frames; vehicle typical assumes half "
        "the worst case",
    }


def _print(result: dict[str, Any]) -> None:
    tp = result["throughput"]
    bl = result["bus_load"]
    print(f"decode+verify throughput, one core ({tp['frames_per_run']} frames x {tp['repeats']}):")
    for name in ("codec_decode", "monitor_update", "monitor_and_si"):
        r = tp[name]
        print(
            f"  {name:15s} median {r['median_frames_per_s']:>10,.0f} frames/s "
            f"(min {r['min_frames_per_s']:,.0f}, max {r['max_frames_per_s']:,.0f})"
        )
    print(f"  target 20,000 frames/s met: {tp['meets_target']}")
    amd = bl["amdrive"]
    share = amd["share"]
    print(
        f"bus load at {bl['bitrate']:,} bit/s of amdrive's {amd['frames_per_s']:.0f} frames/s: "
        f"nominal {share['nominal']:.2%}, typical {share['typical']:.2%}, "
        f"worst-case stuffing {share['worst_case']:.2%}"
    )
    total = bl["total_share"]
    print(
        f"  whole bus with the vehicle's frames: nominal {total['nominal']:.2%}, "
        f"worst case {total['worst_case']:.2%}"
    )
