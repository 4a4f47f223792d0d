"""``amdrive telemetry echo|record|serve|schemas``: watch, record, serve, describe the telemetry.

``echo``, ``record`` and ``serve`` join as a Zenoh *client* of the daemon: they connect to the
daemon's ``listen`` endpoints from the config (loopback by default) or to ``--connect``
endpoints (the car from a laptop), and never listen on Zenoh themselves. ``record`` writes
MCAP with JSON messages and their JSON schemas (``jsonschema`` encoding), which Foxglove and
PlotJuggler open, and beside them the scene of the car in Foxglove's well-known schemas
(:mod:`drive.foxglove_scene`: the pose as a frame transform, the footprint, the plan, the
obstacles with their predicted paths, the road edges and the goal, for the 3D panel); a
message's ``log_time`` is when the recorder got it, its ``publish_time`` the message's own
``stamp_ns``. ``serve`` logs the same channels to a Foxglove WebSocket server (the
``foxglove-sdk`` package's) for live viewing.

All three stop at ``--count``, ``--duration`` or a signal: SIGINT (Ctrl-C), SIGTERM (systemd, docker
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
from typing import TYPE_CHECKING, Any, BinaryIO

if TYPE_CHECKING:
    from drive.config import DriveConfig
    from drive.foxglove_scene import SceneBuilder, SceneMessage

_POLL_S = 0.005


def add_subparser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--config",
        type=Path,
        help="daemon config TOML (its [zenoh] section; for the scene, the footprint of "
        "[planner.ego])",
    )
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
        "record",
        parents=[common],
        help="record messages to an MCAP file (JSON + schemas, the Foxglove scene)",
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
    record.add_argument(
        "--can",
        action="store_true",
        help="record the frames of the config's [bus] too (channel can/<channel>; the bus "
        "must be one other processes can read: socketcan, udp_multicast)",
    )
    record.add_argument(
        "--no-scene",
        action="store_true",
        help="record the JSON messages only, without their Foxglove scene channels",
    )
    record.set_defaults(func=_record)

    serve = subparsers.add_parser(
        "serve",
        parents=[common],
        help="serve the telemetry to Foxglove on a WebSocket (JSON channels + the 3D scene)",
        description="Bridge the daemon's Zenoh telemetry to a Foxglove WebSocket server: every "
        "key on a JSON channel with its schema, and the scene of the car (the /V/tf, "
        "/V/scene/... channels of Foxglove's well-known schemas). Open Foxglove, 'Open "
        "connection', Foxglove WebSocket, ws://HOST:PORT. Stops on SIGINT, SIGTERM or SIGHUP.",
    )
    serve.add_argument(
        "--keyexpr", default="amdrive/**", help="key expression (default: amdrive/**)"
    )
    serve.add_argument(
        "--host", default="127.0.0.1", help="address to listen on (default: 127.0.0.1)"
    )
    serve.add_argument("--port", type=int, default=8765, help="TCP port (default: 8765)")
    serve.set_defaults(func=_serve)

    schemas = subparsers.add_parser("schemas", help="write the JSON schemas of every message")
    schemas.add_argument("--out", type=Path, default=Path("deploy/schemas"), help="folder")
    schemas.set_defaults(func=_schemas)


def _daemon_config(args: argparse.Namespace) -> DriveConfig:
    """The daemon config of ``--config`` (the defaults without it), read once per command:
    its Zenoh endpoints, and for the scene and ``--can`` its car and bus."""
    from drive.config import load_config

    return load_config(args.config)


def _client_config(daemon: DriveConfig, connect_to: list[str] | None) -> Any:
    from drive.config import ZenohConfig
    from drive.telemetry import zenoh_config

    cfg = daemon.zenoh
    connect = tuple(connect_to) if connect_to else cfg.listen
    client = ZenohConfig(
        mode="client",
        listen=(),
        connect=connect,
        multicast_scouting=False,
        config_file=cfg.config_file,
    )
    return zenoh_config(client)


#: the signals that end ``echo``, ``record`` and ``serve`` cleanly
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
    daemon: DriveConfig,
    keyexpr: str,
    handle: Any,
    *,
    stop: threading.Event,
    every: tuple[float, Callable[[], None]] | None = None,
    poll: Callable[[], int] | None = None,
) -> int:
    """Subscribe and call ``handle(sample)`` until --count, --duration or ``stop`` (set by
    the caller's :func:`_stop_on_signals`); ``every = (period_s, call)`` calls ``call`` each
    period; ``poll()`` is called every pass and returns how much it took (a CAN bus drained:
    not counted by --count). The caller has checked ``args`` (:func:`_check_args`) and read
    ``daemon``, the config whose Zenoh endpoints it joins (:func:`_daemon_config`)."""
    import zenoh

    from drive.errors import TelemetryError

    conf = _client_config(daemon, args.connect)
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
                polled = poll() if poll is not None else 0
                sample = sub.try_recv()
                if sample is None:
                    if not polled:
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
    daemon = _daemon_config(args)
    with _stop_on_signals() as stop:
        _drain(args, daemon, args.keyexpr, handle, stop=stop)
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


class McapWriter:
    """MCAP with one channel per key, JSON messages, the topic's JSON schema when known; with
    a ``scene`` builder also the Foxglove scene of each message (:mod:`drive.foxglove_scene`:
    protobuf channels of Foxglove's well-known schemas)."""

    def __init__(self, stream: BinaryIO, scene: SceneBuilder | None = None) -> None:
        from mcap.writer import Writer

        self._writer = Writer(stream)
        self._writer.start(profile="", library="amdrive")
        self._scene = scene
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.messages = 0
        self.scene_messages = 0
        self.can_frames = 0

    def write(self, key_expr: str, payload: bytes, log_time_ns: int) -> None:
        """Add one message on the channel of its key, and its scene messages."""
        channel = self._channels.get(key_expr)
        if channel is None:
            channel = self._writer.register_channel(
                topic=key_expr, message_encoding="json", schema_id=self._schema_for(key_expr)
            )
            self._channels[key_expr] = channel
        self._add(channel, payload, log_time_ns, _stamp_ns(payload, log_time_ns))
        if self._scene is not None:
            for item in self._scene.convert(key_expr, payload):
                self._add(self._scene_channel(item), item.message.encode(), log_time_ns,
                          item.stamp_ns)  # fmt: skip
                self.scene_messages += 1

    def write_can(self, topic: str, msg: Any, log_time_ns: int) -> None:
        """Add one CAN frame (a :class:`can.Message`) on ``topic``, stamped by the bus."""
        from drive.messages import CanFrameMsg

        channel = self._channels.get(topic)
        if channel is None:
            schema = self._writer.register_schema(
                name="amdrive.CanFrameMsg",
                encoding="jsonschema",
                data=json.dumps(CanFrameMsg.model_json_schema(mode="serialization")).encode(),
            )
            channel = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema
            )
            self._channels[topic] = channel
        stamp_ns = max(round(float(msg.timestamp) * 1e9), 0)
        frame = CanFrameMsg(
            stamp_ns=stamp_ns,
            id=msg.arbitration_id,
            extended=bool(msg.is_extended_id),
            dlc=msg.dlc,
            data=bytes(msg.data).hex(),
            error_frame=bool(msg.is_error_frame),
        )
        self._add(channel, frame.model_dump_json().encode(), log_time_ns, stamp_ns)
        self.can_frames += 1

    def _add(self, channel: int, data: bytes, log_time_ns: int, publish_ns: int) -> None:
        self._writer.add_message(
            channel, log_time=log_time_ns, data=data, publish_time=publish_ns,
            sequence=self.messages,
        )  # fmt: skip
        self.messages += 1

    def _scene_channel(self, item: SceneMessage) -> int:
        channel = self._channels.get(item.topic)
        if channel is None:
            schema = item.message.get_schema()
            if schema.name not in self._schemas:
                self._schemas[schema.name] = self._writer.register_schema(
                    name=schema.name, encoding=schema.encoding, data=schema.data
                )
            channel = self._writer.register_channel(
                topic=item.topic, message_encoding="protobuf",
                schema_id=self._schemas[schema.name],
            )  # fmt: skip
            self._channels[item.topic] = channel
        return channel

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


def _scene_builder(cfg: DriveConfig, path: Path | None) -> SceneBuilder:
    """The scene of the car of ``cfg``, read from ``path`` (its footprint: ``[planner.ego]``)."""
    from drive.foxglove_scene import SceneBuilder
    from drive.planner_adapter import planner_config

    ego = planner_config(cfg.planner, source=str(path or "defaults")).ego
    if path is None:
        print(
            "note: the scene draws the default footprint ([planner.ego]); --config gives the car's",
            file=sys.stderr,
        )
    return SceneBuilder(ego.circle_offsets_m, ego.circle_radius_m)


def _can_bus(cfg: DriveConfig) -> tuple[Any, str]:
    """The config's ``[bus]`` opened to listen (every frame), and the recording's topic."""
    from drive.bus import open_bus
    from drive.daemon_support import link_config
    from drive.errors import TelemetryError

    if cfg.bus.interface == "virtual":
        # python-can's virtual bus lives in one process: another process's frames never reach it
        raise TelemetryError(
            "--can: bus.interface is virtual, which no other process can listen to; "
            "record the daemon's frames from socketcan or udp_multicast"
        )
    return open_bus(link_config(cfg)), f"can/{cfg.bus.channel}"


#: frames taken from the bus per pass of the recorder's loop: on a saturated bus the loop
#: still flushes, sees signals and the telemetry between passes
_CAN_FRAMES_PER_PASS = 500


def _record(args: argparse.Namespace) -> int:
    _check_args(args)  # before the file is opened: a usage error leaves an old recording be
    daemon = _daemon_config(args)
    scene = None if args.no_scene else _scene_builder(daemon, args.config)
    # the bus too is opened before the file: a bus that cannot be opened leaves an old
    # recording be
    bus, topic = _can_bus(daemon) if args.can else (None, "")
    try:
        args.file.parent.mkdir(parents=True, exist_ok=True)
    except OSError:
        if bus is not None:
            bus.shutdown()
        raise
    # the signals are caught from before the file is opened until after it is complete
    with _stop_on_signals() as stop, args.file.open("wb") as stream:
        writer = McapWriter(stream, scene)

        def drain_can() -> int:
            n = 0
            while (
                bus is not None
                and n < _CAN_FRAMES_PER_PASS
                and (msg := bus.recv(timeout=0.0)) is not None
            ):
                writer.write_can(topic, msg, time.time_ns())
                n += 1
            return n

        try:
            _drain(
                args,
                daemon,
                args.keyexpr,
                lambda s: writer.write(str(s.key_expr), s.payload.to_bytes(), time.time_ns()),
                every=(args.flush_interval, writer.flush),
                stop=stop,
                poll=drain_can if bus is not None else None,
            )
        finally:
            if bus is not None:
                bus.shutdown()
            writer.finish()  # a complete file even after a signal or an error
    parts = [f"{writer.scene_messages} of them the scene's"] if writer.scene_messages else []
    parts += [f"{writer.can_frames} CAN frames"] if writer.can_frames else []
    scene_note = f" ({', '.join(parts)})" if parts else ""
    print(f"{writer.messages} messages -> {args.file}{scene_note}", file=sys.stderr)
    return 0


class FoxgloveBridge:
    """The Foxglove WebSocket side of ``serve``: a JSON channel per key (with its schema when
    known) and the scene channels, created as their first message comes."""

    def __init__(self, server_context: Any, scene: SceneBuilder) -> None:
        self._context = server_context
        self._scene = scene
        self._channels: dict[str, Any] = {}
        self.messages = 0

    def log(self, key_expr: str, payload: bytes, log_time_ns: int) -> None:
        """Log one amdrive message and its scene messages to the connected clients."""
        channel = self._channels.get(key_expr)
        if channel is None:
            channel = self._channels[key_expr] = self._json_channel(key_expr)
        channel.log(payload, log_time=_stamp_ns(payload, log_time_ns))
        for item in self._scene.convert(key_expr, payload):
            scene_channel = self._channels.get(item.topic)
            if scene_channel is None:
                scene_channel = self._channels[item.topic] = self._typed_channel(item)
            scene_channel.log(item.message, log_time=item.stamp_ns)
        self.messages += 1

    def _json_channel(self, key_expr: str) -> Any:
        import foxglove

        from drive.messages import json_schema, schema_name, topic_of

        topic = topic_of(key_expr)
        schema = (
            None
            if topic is None
            else foxglove.Schema(
                name=schema_name(topic),
                encoding="jsonschema",
                data=json.dumps(json_schema(topic)).encode(),
            )
        )
        # a key that is not one of ours may carry anything: served as bytes as they came
        encoding = "json" if schema is not None else "application/octet-stream"
        return foxglove.Channel(
            key_expr, message_encoding=encoding, schema=schema, context=self._context
        )

    def _typed_channel(self, item: SceneMessage) -> Any:
        from foxglove import channels

        kind = getattr(channels, f"{type(item.message).__name__}Channel")
        return kind(item.topic, context=self._context)


def _serve(args: argparse.Namespace) -> int:
    import foxglove

    from drive.errors import TelemetryError

    _check_args(args)
    if not 0 < args.port < 65536:
        raise ValueError(f"--port must be 1..65535, got {args.port}")
    daemon = _daemon_config(args)
    scene = _scene_builder(daemon, args.config)
    context = foxglove.Context()
    # the signals are caught from before the server starts until after it has stopped
    with _stop_on_signals() as stop:
        try:
            server = foxglove.start_server(
                name="amdrive", host=args.host, port=args.port, context=context
            )
        except Exception as e:  # the SDK's own error type: the port taken, a bad address
            raise TelemetryError(f"cannot serve on {args.host}:{args.port}: {e}") from e
        bridge = FoxgloveBridge(context, scene)
        print(f"serving Foxglove on ws://{args.host}:{server.port}", file=sys.stderr, flush=True)
        try:
            _drain(
                args,
                daemon,
                args.keyexpr,
                lambda s: bridge.log(str(s.key_expr), s.payload.to_bytes(), time.time_ns()),
                stop=stop,
            )
        finally:
            server.stop()
    print(f"{bridge.messages} messages served", file=sys.stderr)
    return 0


def _schemas(args: argparse.Namespace) -> int:
    from drive.messages import write_schemas

    for path in write_schemas(args.out):
        print(path)
    return 0
