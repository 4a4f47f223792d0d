"""``amdrive sim [--config FILE]``: the simulated vehicle as its own process.

Puts the ECU emulator (:mod:`drive.sim.ecu`) of one scenario on the configured bus (``vcan0``
via ``socketcan``, ``udp_multicast``, or ``virtual``) in real time, and publishes the
perception objects and the route goal over Zenoh to the daemon (loopback endpoints, multicast
scouting off; ``zenoh.enabled = false`` turns it off). Config: :mod:`drive.sim.ecu_config`;
without one it runs ``sudden-braking`` on a ``virtual`` bus.

SIGTERM or SIGINT: a clean stop, exit status 0, with the counters printed as one JSON line on
stdout. A bad config exits with status 2 naming the field; a bus that cannot be opened, 1.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import sys
import threading
from pathlib import Path
from typing import Any


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sim", help="run the simulated vehicle (ECU emulator, traffic, perception) in real time"
    )
    parser.add_argument("--config", type=Path, help="sim config TOML (default: the defaults)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import time

    from drive.bus import open_bus
    from drive.sim.dbw import FaultCode
    from drive.sim.ecu import EcuEmulator
    from drive.sim.ecu_config import load_sim_config
    from drive.sim.ecu_perception import InputMessage, ZenohInputPublisher
    from drive.sim.scenarios import build_scenario
    from drive.sim.vehicle import DriverScript
    from drive.sim.world import SimWorld

    cfg = load_sim_config(args.config)
    scenario = build_scenario(
        cfg.scenario, seed=cfg.seed, randomize=cfg.randomize, overrides=cfg.overrides
    )
    stop = threading.Event()

    def _stop(signum: int, _frame: Any) -> None:
        stop.set()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    bus = open_bus(cfg.bus)
    try:
        with contextlib.ExitStack() as stack:
            publish = None
            publisher = None
            if cfg.zenoh.enabled:
                from drive.telemetry import open_session

                session = stack.enter_context(open_session(cfg.zenoh))
                publisher = ZenohInputPublisher(session, cfg.vehicle_id)
                stack.callback(publisher.close)

                def publish(message: InputMessage) -> None:
                    publisher.publish(message)

            # The world's clock starts now, when everything is open (no catch-up burst).
            start_ns = time.monotonic_ns()
            world = SimWorld(scenario, cfg.world, start_ns=start_ns)
            ecu = EcuEmulator(
                bus,
                world,
                monitor=cfg.monitor,
                perception=cfg.perception,
                driver=DriverScript(cfg.driver) if cfg.driver is not None else None,
                engage_on_request=cfg.engage_on_request,
            )
            bus.set_filters(ecu.filters())
            for fault in cfg.faults:
                ecu.schedule_fault(fault.t_s, FaultCode[fault.code])
            until = None if cfg.duration_s is None else start_ns + round(cfg.duration_s * 1e9)
            print(
                f"amdrive sim: {scenario.name} (seed {scenario.seed}) on "
                f"{cfg.bus.interface}:{cfg.bus.channel}",
                file=sys.stderr,
                flush=True,
            )
            rate = ecu.run(stop, publish=publish, tick_hz=cfg.tick_hz, until_ns=until)
        counters = ecu.counters()
        counters["rate"] = {
            "ticks": rate.ticks,
            "late": rate.late,
            "skipped": rate.skipped,
            "max_lag_ms": rate.max_lag_s * 1e3,
        }
        if publisher is not None:
            counters["zenoh"] = {"published": publisher.published, "errors": publisher.errors}
        print(json.dumps(counters, sort_keys=True), flush=True)
    finally:
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0
