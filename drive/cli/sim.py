"""``amdrive sim [--config FILE]``: the simulated vehicle as its own process.

Puts the ECU emulator (:mod:`drive.sim.ecu`) of one scenario on the configured bus (``vcan0``
via ``socketcan``, ``udp_multicast``, or ``virtual``) in real time, and publishes the
perception objects and the route goal over Zenoh to the daemon (loopback endpoints, multicast
scouting off; ``zenoh.enabled = false`` turns it off). Config: :mod:`drive.sim.ecu_config`;
without one it runs ``sudden-braking`` on a ``virtual`` bus.

SIGUSR1: the safety driver presses ENGAGE (for 0.2 s), as a bench operator would -- a new
press, which the daemon's gate and the DBW kit both need to engage (after a restart too).
With ``engage = "when_ready"`` the driver presses by itself when the daemon's
``safety/state`` says ``ready`` (a press would engage: a fresh plan, no fault, no override),
however long the daemon takes to start, and again a second later if it did not take; a
driver model (``[world.driver_model]``) drives the car until then and lifts off the pedals
first, in calm traffic only (:class:`drive.sim.driver.EngagePress`, as the bench's driver).

SIGUSR2: the simulator's Zenoh peer goes away (its session closed, nothing published), and at
the next SIGUSR2 comes back (a new session, connecting to the daemon again) while the car and
its frames run on (:class:`drive.sim.zenoh_link.ZenohLink`; the exit line's ``zenoh`` holds the
``outages`` with their monotonic stamps and the messages ``withheld`` meanwhile).

SIGTERM or SIGINT: a clean stop, exit status 0, with the counters printed as one JSON line on
stdout, with the ground truth a fault bench needs from the car's side, on the monotonic clock
(``CLOCK_MONOTONIC``, the same in every process of the machine): ``dbw_transitions`` (each DBW
kit mode change: ``mono_ns``, ``from``, ``to``, ``reason``), ``standstill`` (each time the car
came to a standstill, true speed at most the kit's ``standstill_speed_mps``: ``mono_ns``,
``x_m``), ``engage_presses`` (``mono_ns`` of each ENGAGE press), the run's ``min_gap_m``
(surface to surface, ``Infinity`` without traffic) and ``collision``, and the car's ``final``
``t_s``, ``x_m``, ``y_m``, ``heading_rad`` and ``speed_mps``. A bad
config exits with status 2 naming the field; a bus that cannot be opened, 1.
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

#: a press with ``engage = "when_ready"`` that did not take is repeated after this long
ENGAGE_RETRY_NS = 1_000_000_000


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "sim",
        help="run the simulated vehicle (ECU emulator, traffic, perception) in real time",
        description="The simulated vehicle of one scenario on the configured bus, in real "
        "time: its CAN frames, and its perception objects and route goal over Zenoh, for an "
        "'amdrive run' on the same bus (the bus and the Zenoh endpoints must match).",
        epilog="signals: SIGUSR1 presses ENGAGE (0.2 s, as a safety driver would); SIGUSR2 "
        "takes the simulator's Zenoh peer away, and the next SIGUSR2 brings it back; SIGTERM "
        "or SIGINT stop it cleanly (exit 0) with its counters as one JSON line on stdout.",
    )
    parser.add_argument("--config", type=Path, help="sim config TOML (default: the defaults)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import time

    from drive.bus import open_bus
    from drive.sim.dbw import FaultCode
    from drive.sim.driver import EngagePress
    from drive.sim.ecu import EcuEmulator
    from drive.sim.ecu_config import load_sim_config
    from drive.sim.ecu_perception import InputMessage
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

    press = threading.Event()

    def _press(signum: int, _frame: Any) -> None:
        press.set()

    previous = {s: signal.signal(s, _stop) for s in (signal.SIGTERM, signal.SIGINT)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, _press)
    previous[signal.SIGUSR2] = signal.signal(signal.SIGUSR2, signal.SIG_IGN)  # until zenoh opens
    bus = open_bus(cfg.bus)
    try:
        with contextlib.ExitStack() as stack:
            publish = None
            link = None
            if cfg.zenoh.enabled:
                from drive.sim.zenoh_link import ZenohLink
                from drive.telemetry import open_session

                zlink = link = ZenohLink(
                    cfg.zenoh,
                    cfg.vehicle_id,
                    open_session,
                    watch_safety_state=cfg.engage == "when_ready",
                )
                stack.callback(zlink.close)
                signal.signal(signal.SIGUSR2, lambda _s, _f: zlink.toggle())

                def publish(message: InputMessage) -> None:
                    zlink.publish(message)

            # The world's clock starts now, when everything is open (no catch-up burst).
            start_ns = time.monotonic_ns()
            world_params = cfg.world
            if cfg.engage == "when_ready":  # the press waits for the daemon, not a clock
                world_params = world_params.model_copy(update={"engage_at_s": None})
            world = SimWorld(scenario, world_params, start_ns=start_ns)
            ecu = EcuEmulator(
                bus,
                world,
                monitor=cfg.monitor,
                perception=cfg.perception,
                driver=DriverScript(cfg.driver) if cfg.driver is not None else None,
                engage_on_request=cfg.engage_on_request,
            )
            ecu.install_filters()  # the kernel's filters on socketcan; else the kit's own
            for fault in cfg.faults:
                ecu.schedule_fault(fault.t_s, FaultCode[fault.code])
            until = None if cfg.duration_s is None else start_ns + round(cfg.duration_s * 1e9)
            truth = _GroundTruth(ecu)
            print(
                f"amdrive sim: {scenario.name} (seed {scenario.seed}) on "
                f"{cfg.bus.interface}:{cfg.bus.channel}",
                file=sys.stderr,
                flush=True,
            )

            ready_press = None
            if link is not None and cfg.engage == "when_ready":
                # the safety driver (and its driver model, if it drives) presses ENGAGE when
                # the daemon's safety/state says ready, and again if it did not take
                ready_press = EngagePress(
                    world.driver_model,
                    retry_ns=ENGAGE_RETRY_NS,
                    world_ns=lambda t_s: start_ns + round(t_s * 1e9),
                )
            gate_ready = link.gate_ready if link is not None else (lambda: False)

            def on_tick(now_ns: int) -> None:
                pressed = press.is_set()
                if ready_press is not None:
                    pressed |= ready_press.due(now_ns, world.t_s(now_ns), gate_ready)
                if pressed:
                    press.clear()
                    truth.presses.append(now_ns)
                    ecu.press_engage(now_ns)
                truth.update(now_ns)

            rate = ecu.run(
                stop, publish=publish, tick_hz=cfg.tick_hz, until_ns=until, on_tick=on_tick
            )
        counters = ecu.counters()
        counters.update(truth.as_json())
        counters["rate"] = {
            "ticks": rate.ticks,
            "late": rate.late,
            "skipped": rate.skipped,
            "max_lag_ms": rate.max_lag_s * 1e3,
        }
        if link is not None:
            counters["zenoh"] = link.as_json()
        print(json.dumps(counters, sort_keys=True), flush=True)
    finally:
        bus.shutdown()
        for s, handler in previous.items():
            signal.signal(s, handler)
    return 0


class _GroundTruth:
    """The car's side of a fault: DBW mode changes, standstills, ENGAGE presses (mono ns)."""

    def __init__(self, ecu: Any) -> None:
        self.ecu = ecu
        self.presses: list[int] = []
        self.standstill: list[dict[str, float]] = []
        self._threshold_mps = ecu.world.vehicle.dbw.params.standstill_speed_mps
        self._still: bool | None = None

    def update(self, now_ns: int) -> None:
        state = self.ecu.world.vehicle.state
        still = bool(state.speed_mps <= self._threshold_mps)  # a numpy bool is never `False`
        if still and self._still is False:
            self.standstill.append({"mono_ns": now_ns, "x_m": state.x_m})
        self._still = still

    def as_json(self) -> dict[str, Any]:
        from drive.sim.metrics import gap_series_m, min_gap

        world = self.ecu.world
        a = world.log.arrays()
        gap = min_gap(
            a["t_s"],
            gap_series_m(
                a["ego"][:, :3], world.scenario.ego_footprint, a["traffic"],
                [v.footprint for v in world.scenario.traffic],
            ),
        )  # fmt: skip
        return {
            "dbw_transitions": [
                {"mono_ns": t.now_ns, "from": t.from_mode, "to": t.to_mode, "reason": t.reason}
                for t in self.ecu.world.vehicle.dbw.transitions
            ],
            "standstill": self.standstill,
            "engage_presses": self.presses,
            "min_gap_m": gap.min_gap_m,
            "collision": gap.collision,
            "final": {
                name: float(getattr(world.vehicle.state, name))
                for name in ("t_s", "x_m", "y_m", "heading_rad", "speed_mps")
            },
        }
