"""``amdrive telemetry echo|record|schemas``: watch, record and describe the Zenoh telemetry.

``echo`` and ``record`` join as a Zenoh *client* of the daemon: they connect to the daemon's
``listen`` endpoints from the config (loopback by default) or to ``--connect`` endpoints (the
car from a laptop), and never listen themselves. ``record`` writes MCAP with JSON messages and
their JSON schemas (``jsonschema`` encoding), which Foxglove and PlotJuggler open; a message's
``log_time`` is when the recorder got it, its ``publish_time`` the message's own ``stamp_ns``.

Both stop at ``--count``, ``--duration`` or a signal: SIGINT (Ctrl-C), SIGTERM (systemd, docker
stop, ``timeout``) and SIGHUP (a closed terminal) end the recording with a complete MCAP file
(summary and footer written) and exit status 0. ``record`` closes a chunk and hands it to the
OS every ``--flush-interval`` seconds, so a SIGKILL of the recorder loses at most that
interval's messages, and the file read up to its last chunk holds the rest (the OS writes it
to the disk in its own time: no ``fsync``).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

_POLL_S = 0.005


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", type=Path, help="daemon config TOML (its [zenoh] section)")
    common.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable; "
        "default: the config's zenoh.listen)",
    )
    common.add_argument("--count", type=int, help="stop after this many messages")
    common.add_argument("--duration", type=float, help="stop after this many seconds")

    echo = subparsers.add_parser(
        "echo", parents=[common], help="print messages of a key expression as JSON lines"
    )
    echo.add_argument("keyexpr", help="key expression, e.g. 'amdrive/bench/**'")
    echo.set_defaults(func=_echo)

    record = subparsers.add_parser(
        "record", parents=[common], help="record messages to an MCAP file (JSON + schemas)"
    )
    record.add_argument("file", type=Path, help="output .mcap file")
    record.add_argument(
        "--keyexpr", default="amdrive/**", help="key expression (default: amdrive/**)"
    )
    record.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="close a chunk and write it out every S seconds (default 1.0): what a SIGKILL "
        "of the recorder can lose",
    )
    record.set_defaults(func=_record)

    schemas = subparsers.add_parser("schemas", help="write the JSON schemas of every message")
    schemas.add_argument("--out", type=Path, default=Path("deploy/schemas"), help="folder")
    schemas.set_defaults(func=_schemas)


def _client_config(args: argparse.Namespace) -> Any:
    from drive.config import ZenohConfig, load_config
    from drive.telemetry import zenoh_config

    cfg = load_config(args.config).zenoh if args.config else load_config(None).zenoh
    connect = tuple(args.connect) if args.connect else cfg.listen
    client = ZenohConfig(
        mode="client",
        listen=(),
        connect=connect,
        multicast_scouting=False,
        config_file=cfg.config_file,
    )
    return zenoh_config(client)


#: the signals that end ``echo`` and ``record`` cleanly
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT, SIGTERM or SIGHUP while inside (the previous handlers are put
    back after). A flag, not an exception: a signal never interrupts the writing of a file."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop  # signal handlers can only be set in the main thread
        return
    before = {sig: signal.signal(sig, lambda _s, _f: stop.set()) for sig in _STOP_SIGNALS}
    try:
        yield stop
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _check_args(args: argparse.Namespace) -> None:
    if args.count is not None and args.count < 1:
        raise ValueError("--count must be >= 1")
    flush_s = getattr(args, "flush_interval", 1.0)
    if not 0 < flush_s < float("inf"):
        raise ValueError(f"--flush-interval must be a finite number > 0, got {flush_s}")


def _drain(
    args: argparse.Namespace,
    keyexpr: str,
    handle: Any,
    *,
    stop: threading.Event,
    every: tuple[float, Callable[[], None]] | None = None,
) -> int:
    """Subscribe and call ``handle(sample)`` until --count, --duration or ``stop`` (set by
    the caller's :func:`_stop_on_signals`); ``every = (period_s, call)`` calls ``call`` each
    period. The caller has checked ``args`` (:func:`_check_args`)."""
    import zenoh

    from drive.errors import TelemetryError

    conf = _client_config(args)
    try:
        session = zenoh.open(conf)
    except Exception as e:
        raise TelemetryError(f"cannot connect to zenoh: {e}") from e
    n = 0
    deadline = None if args.duration is None else time.monotonic() + args.duration
    due = None if every is None else time.monotonic() + every[0]
    with session:
        sub = session.declare_subscriber(keyexpr, zenoh.handlers.RingChannel(1024))
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                if every is not None and due is not None and time.monotonic() >= due:
                    every[1]()
                    due = time.monotonic() + every[0]
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(_POLL_S)
                    continue
                handle(sample)
                n += 1
                if args.count is not None and n >= args.count:
                    break
        finally:
            sub.undeclare()
    return n


def _echo(args: argparse.Namespace) -> int:
    def handle(sample: Any) -> None:
        payload = sample.payload.to_bytes()
        try:
            text = json.dumps(json.loads(payload), separators=(",", ":"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            text = json.dumps({"raw": payload.hex()})
        print(f"{sample.key_expr} {text}", flush=True)

    _check_args(args)
    with _stop_on_signals() as stop:
        _drain(args, args.keyexpr, handle, stop=stop)
    return 0


def _stamp_ns(payload: bytes, default_ns: int) -> int:
    """The message's own ``stamp_ns`` (when it was made: MCAP's ``publish_time``), else
    ``default_ns`` (a message without one, or not JSON)."""
    try:
        stamp = json.loads(payload).get("stamp_ns")
    except (UnicodeDecodeError, json.JSONDecodeError, AttributeError, RecursionError):
        return default_ns
    if isinstance(stamp, int) and not isinstance(stamp, bool) and 0 <= stamp < 2**64:
        return stamp
    return default_ns


class McapJsonWriter:
    """MCAP with one channel per key, JSON messages, the topic's JSON schema when known."""

    def __init__(self, stream: BinaryIO) -> None:
        from mcap.writer import Writer

        self._writer = Writer(stream)
        self._writer.start(profile="", library="amdrive")
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.messages = 0

    def write(self, key_expr: str, payload: bytes, log_time_ns: int) -> None:
        """Add one message on the channel of its key."""
        channel = self._channels.get(key_expr)
        if channel is None:
            channel = self._writer.register_channel(
                topic=key_expr, message_encoding="json", schema_id=self._schema_for(key_expr)
            )
            self._channels[key_expr] = channel
        self._writer.add_message(
            channel,
            log_time=log_time_ns,
            data=payload,
            publish_time=_stamp_ns(payload, log_time_ns),
            sequence=self.messages,
        )
        self.messages += 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (mcap's ``flush``)."""
        self._writer.flush()

    def finish(self) -> None:
        """Write the summary; the file is complete after this."""
        self._writer.finish()

    def _schema_for(self, key_expr: str) -> int:
        from drive.messages import json_schema, schema_name, topic_of

        topic = topic_of(key_expr)
        if topic is None:
            return 0  # schemaless JSON
        if topic not in self._schemas:
            self._schemas[topic] = self._writer.register_schema(
                name=schema_name(topic),
                encoding="jsonschema",
                data=json.dumps(json_schema(topic)).encode(),
            )
        return self._schemas[topic]


def _record(args: argparse.Namespace) -> int:
    _check_args(args)  # before the file is opened: a usage error leaves an old recording be
    args.file.parent.mkdir(parents=True, exist_ok=True)
    # the signals are caught from before the file is opened until after it is complete
    with _stop_on_signals() as stop, args.file.open("wb") as stream:
        writer = McapJsonWriter(stream)
        try:
            _drain(
                args,
                args.keyexpr,
                lambda s: writer.write(str(s.key_expr), s.payload.to_bytes(), time.time_ns()),
                every=(args.flush_interval, writer.flush),
                stop=stop,
            )
        finally:
            writer.finish()  # a complete file even after a signal or an error
    print(f"{writer.messages} messages -> {args.file}", file=sys.stderr)
    return 0


def _schemas(args: argparse.Namespace) -> int:
    from drive.messages import write_schemas

    for path in write_schemas(args.out):
        print(path)
    return 0
