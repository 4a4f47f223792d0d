"""The telemetry in Foxglove's well-known schemas: the scene builder, the MCAP recording and the
WebSocket bridge, each decoded the way Foxglove decodes it (protobuf from the schema the file
or the server carries)."""

from __future__ import annotations

import asyncio
import base64
import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from drive_zenoh_helpers import free_port, publishing_peer
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from drive import cli
from drive.foxglove_scene import SceneBuilder
from drive.messages import (
    GoalMsg,
    Obstacle,
    ObstaclesMsg,
    PlanMsg,
    PredictedPoint,
    StateMsg,
    key,
)

FOOTPRINT = ((-1.0, 1.0, 3.0), 1.1)


def decoder(name: str, descriptor_set: bytes) -> Any:
    """The protobuf class of ``name`` from a serialized ``FileDescriptorSet``."""
    files = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
    pool = descriptor_pool.DescriptorPool()
    for f in files.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode(message: Any) -> Any:
    """A scene message as Foxglove reads it: encoded, then decoded by its own schema."""
    schema = message.get_schema()
    assert schema.encoding == "protobuf"
    return decoder(schema.name, schema.data).FromString(message.encode())


def state(stamp_ns: int, x: float = 10.0, y: float = 2.0, theta: float = 0.5) -> StateMsg:
    return StateMsg(
        stamp_ns=stamp_ns, x_m=x, y_m=y, theta_rad=theta, pose_source="odometry",
        pose_age_s=0.0, speed_mps=5.0, speed_age_s=0.0, yaw_rate_radps=0.0,
        yaw_rate_age_s=0.0, yaw_rate_bias_radps=0.0, accel_lon_mps2=0.0,
        steer_wheel_angle_rad=0.0, steer_age_s=0.0,
    )  # fmt: skip


def plan(stamp_ns: int, status: str = "solved") -> PlanMsg:
    xs = [float(i) for i in range(5)]
    return PlanMsg(
        stamp_ns=stamp_ns, plan_stamp_ns=stamp_ns, status=status, t_s=xs, x_m=xs,
        y_m=[0.5 * x for x in xs], theta_rad=[0.0] * 5, v_mps=[5.0] * 5, v_cmd_mps=[5.0] * 5,
    )  # fmt: skip


def obstacles(stamp_ns: int) -> ObstaclesMsg:
    lead = Obstacle(
        id="lead",
        radius_m=1.2,
        circle_offsets_m=[0.0, 2.0],
        trajectory=[
            PredictedPoint(t_s=0.0, x_m=30.0, y_m=0.0, theta_rad=math.pi / 2),
            PredictedPoint(t_s=1.0, x_m=30.0, y_m=10.0, theta_rad=math.pi / 2),
        ],
    )
    edge = Obstacle(
        id="edge-right",
        radius_m=0.5,
        circle_offsets_m=[0.0, 2.0, 4.0],
        trajectory=[PredictedPoint(t_s=0.0, x_m=0.0, y_m=-2.0)],
        road_side="left",
    )
    return ObstaclesMsg(stamp_ns=stamp_ns, obstacles=[lead, edge])


def test_the_state_places_the_car_and_its_footprint() -> None:
    out = SceneBuilder(*FOOTPRINT).convert(
        key("t1", "state"), state(1_500_000_001).model_dump_json().encode()
    )
    assert [m.topic for m in out] == ["/t1/tf", "/t1/scene/ego"]
    tf = decode(out[0].message)
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "t1/base_link")
    assert (tf.translation.x, tf.translation.y) == (10.0, 2.0)
    assert 2.0 * math.atan2(tf.rotation.z, tf.rotation.w) == pytest.approx(0.5)
    assert (tf.timestamp.seconds, tf.timestamp.nanos) == (1, 500_000_001)
    ego = decode(out[1].message)
    assert [d.type for d in ego.deletions] == [1]  # ALL: the update replaces the topic's
    (entity,) = ego.entities
    assert entity.frame_id == "t1/base_link" and entity.frame_locked
    assert [c.pose.position.x for c in entity.cylinders] == [-1.0, 1.0, 3.0]
    assert {c.size.x for c in entity.cylinders} == {2.2}
    assert all(m.stamp_ns == 1_500_000_001 for m in out)


def test_the_plan_is_a_line_coloured_by_its_status() -> None:
    builder = SceneBuilder(*FOOTPRINT)
    good = decode(builder.convert(key("t1", "plan"), plan(7).model_dump_json().encode())[0].message)
    (line,) = good.entities[0].lines
    assert good.entities[0].lifetime.seconds == 1  # gone a second after the plans stop
    assert [(p.x, p.y) for p in line.points] == [(x, 0.5 * x) for x in range(5)]
    assert line.color.g > line.color.r
    failed = builder.convert(key("t1", "plan"), plan(7, "infeasible").model_dump_json().encode())
    assert decode(failed[0].message).entities[0].lines[0].color.r > line.color.r


def test_obstacles_have_their_circles_and_predicted_paths_and_road_edges_a_line() -> None:
    out = SceneBuilder(*FOOTPRINT).convert(
        key("t1", "input/obstacles"), obstacles(9).model_dump_json().encode()
    )
    assert [m.topic for m in out] == ["/t1/scene/obstacles"]
    entities = {e.id: e for e in decode(out[0].message).entities}
    lead, edge = entities["lead"], entities["edge-right"]
    # circles along the obstacle's heading (north), 1.2 m radius
    centres = [(c.pose.position.x, c.pose.position.y) for c in lead.cylinders]
    assert centres == [pytest.approx((30.0, 0.0)), pytest.approx((30.0, 2.0))]
    assert lead.cylinders[0].size.x == pytest.approx(2.4)
    assert [(p.x, p.y) for p in lead.lines[0].points] == [(30.0, 0.0), (30.0, 10.0)]
    assert [(p.x, p.y) for p in edge.lines[0].points] == [(0.0, -2.0), (2.0, -2.0), (4.0, -2.0)]


def test_the_scene_calls_a_plan_usable_as_the_planner_does() -> None:
    from drive import foxglove_scene
    from planner.plan import USABLE_STATUSES

    assert foxglove_scene._USABLE == USABLE_STATUSES


def test_the_goal_is_an_arrow() -> None:
    goal = GoalMsg(stamp_ns=3, x_m=50.0, y_m=1.0, theta_rad=0.0)
    out = SceneBuilder(*FOOTPRINT).convert(key("t1", "input/goal"), goal.model_dump_json().encode())
    (arrow,) = decode(out[0].message).entities[0].arrows
    assert (arrow.pose.position.x, arrow.pose.position.y) == (50.0, 1.0)


@pytest.mark.parametrize(
    ("key_expr", "payload"),
    [
        (key("t1", "state"), b"not json"),
        (key("t1", "plan"), b'{"stamp_ns": -1}'),
        (key("t1", "safety/event"), b"{}"),  # a topic without a scene
        ("elsewhere/state", state(1).model_dump_json().encode()),  # not amdrive's
    ],
)
def test_a_message_that_does_not_validate_has_no_scene(key_expr: str, payload: bytes) -> None:
    assert SceneBuilder(*FOOTPRINT).convert(key_expr, payload) == []


def test_a_state_without_a_pose_places_nothing() -> None:
    msg = state(1).model_copy(update={"x_m": None})
    payload = msg.model_dump_json().encode()
    assert SceneBuilder(*FOOTPRINT).convert(key("t1", "state"), payload) == []


@pytest.fixture
def publishing() -> Iterator[str]:
    """A peer publishing the state, the plan, the obstacles and the goal of vehicle t1 at
    20 Hz, each stamped with its count from 1; yields its endpoint."""
    topics = ("state", "plan", "input/obstacles", "input/goal")

    def payloads(i: int) -> list[bytes]:
        goal = GoalMsg(stamp_ns=i + 1, x_m=50.0, y_m=1.0, theta_rad=0.0)
        msgs = (state(i + 1), plan(i + 1), obstacles(i + 1), goal)
        return [m.model_dump_json().encode() for m in msgs]

    with publishing_peer([key("t1", t) for t in topics], payloads, 0.05) as at:
        yield at


def test_the_recording_carries_the_scene_in_foxglove_schemas(
    publishing: str, tmp_path: Path
) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "rec.mcap"
    status = cli.main(["telemetry", "record", str(out), "--connect", publishing,
                       "--count", "40", "--duration", "20"])  # fmt: skip
    assert status == 0
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    expected = {"/t1/tf": "foxglove.FrameTransform", "/t1/scene/ego": "foxglove.SceneUpdate",
                "/t1/scene/plan": "foxglove.SceneUpdate",
                "/t1/scene/obstacles": "foxglove.SceneUpdate"}  # fmt: skip
    for topic, name in expected.items():
        channel = topics[topic]
        schema = summary.schemas[channel.schema_id]
        assert (channel.message_encoding, schema.encoding, schema.name) == (
            "protobuf", "protobuf", name,
        )  # fmt: skip
    decoded = 0
    for schema, channel, message in messages:
        if channel.topic == "/t1/scene/plan":
            update = decoder(schema.name, schema.data).FromString(message.data)
            stamp = update.entities[0].timestamp
            # publish_time is the amdrive message's stamp, the entity stamped alike
            assert message.publish_time == stamp.seconds * 10**9 + stamp.nanos
            assert len(update.entities[0].lines[0].points) == 5
            decoded += 1
    assert decoded > 0
    # the JSON channels are recorded as before, beside the scene
    assert topics["amdrive/t1/plan"].message_encoding == "json"


def test_a_recording_without_the_scene_has_the_json_only(publishing: str, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "rec.mcap"
    status = cli.main(["telemetry", "record", str(out), "--connect", publishing, "--no-scene",
                       "--count", "8", "--duration", "20"])  # fmt: skip
    assert status == 0
    with out.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert {c.message_encoding for c in summary.channels.values()} == {"json"}


async def _watch(url: str, topics: set[str], timeout_s: float) -> dict[str, Any]:
    """A Foxglove WebSocket client: subscribe to ``topics`` once advertised, return for each
    its advertisement and the first message's (log time, payload)."""
    import websockets

    channels: dict[int, dict[str, Any]] = {}
    subscribed: dict[int, str] = {}
    got: dict[str, Any] = {}
    # offered as the Foxglove app offers them (the SDK's and the older protocol's name)
    offered = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
    async with websockets.connect(url, subprotocols=offered) as ws:  # type: ignore[arg-type]
        assert ws.subprotocol in offered
        async with asyncio.timeout(timeout_s):
            while len(got) < len(topics):
                frame = await ws.recv()
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    unknown = msg["op"] == "status" and "Unknown channel ID" in msg["message"]
                    if unknown:
                        # a subscription sent while the server was still setting up the new
                        # connection's channels: sent again
                        channel_id = int(msg["message"].rsplit(":", 1)[1])
                        sub = next(k for k, v in subscribed.items() if v == channel_id)
                        again = {"id": sub, "channelId": channel_id}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [again]}))
                    if msg["op"] != "advertise":
                        continue
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                        if ch["topic"] in topics and ch["id"] not in subscribed.values():
                            sub = len(subscribed) + 1
                            subscribed[sub] = ch["id"]
                            new.append({"id": sub, "channelId": ch["id"]})
                    if new:
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    continue
                opcode, sub, log_time = struct.unpack_from("<BIQ", frame)
                if opcode != 1 or sub not in subscribed:
                    continue
                ch = channels[subscribed[sub]]
                got.setdefault(ch["topic"], (ch, log_time, bytes(frame[13:])))
    return got


def test_serve_bridges_the_telemetry_to_a_foxglove_websocket(publishing: str) -> None:
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "drive.cli", "telemetry", "serve", "--connect", publishing,
         "--port", str(port), "--duration", "60"],
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        lines: list[str] = []
        reader = threading.Thread(target=lambda: lines.extend(proc.stderr), daemon=True)
        reader.start()
        # the server is up once it says where (a bound on waiting, not a timing assertion)
        for _ in range(600):
            if any(f"ws://127.0.0.1:{port}" in line for line in lines) or proc.poll() is not None:
                break
            time.sleep(0.05)
        assert any(f"ws://127.0.0.1:{port}" in line for line in lines), lines
        got = asyncio.run(
            _watch(f"ws://127.0.0.1:{port}", {"/t1/scene/plan", "amdrive/t1/state"}, 30.0)
        )
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        reader.join(timeout=10)
    assert proc.returncode == 0, lines
    assert any("messages served" in line for line in lines)
    ch, log_time, payload = got["/t1/scene/plan"]
    assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
        "protobuf", "foxglove.SceneUpdate", "protobuf",
    )  # fmt: skip
    update = decoder(ch["schemaName"], base64.b64decode(ch["schema"])).FromString(payload)
    stamp = update.entities[0].timestamp
    assert log_time == stamp.seconds * 10**9 + stamp.nanos  # the message's own stamp
    assert len(update.entities[0].lines[0].points) == 5
    ch, log_time, payload = got["amdrive/t1/state"]
    assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == (
        "json", "amdrive.StateMsg", "jsonschema",
    )  # fmt: skip
    assert json.loads(ch["schema"])["title"] == "StateMsg"
    assert StateMsg.model_validate_json(payload).stamp_ns == log_time


def test_serve_on_a_port_in_use_is_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        status = cli.main(["telemetry", "serve", "--port", str(port), "--duration", "1"])
    assert status == 1
    err = capsys.readouterr().err.splitlines()
    assert err[-1].startswith("error: cannot serve on 127.0.0.1:"), err
    assert not any("Traceback" in line for line in err)


def test_the_recording_carries_the_bus_frames_with_their_own_stamps(
    publishing: str, tmp_path: Path
) -> None:
    import can
    from mcap.reader import make_reader

    from drive.messages import CanFrameMsg

    port = free_port()
    config = tmp_path / "car.toml"
    config.write_text(
        f'[bus]\ninterface = "udp_multicast"\nchannel = "239.74.0.77"\nudp_port = {port}\n'
    )
    try:
        sender = can.Bus(interface="udp_multicast", channel="239.74.0.77", port=port)
    except (can.CanError, OSError) as e:
        pytest.skip(f"udp_multicast unavailable here: {e}")
    stop = threading.Event()

    def send() -> None:
        k = 0
        while not stop.is_set():
            sender.send(can.Message(arbitration_id=0x123, data=bytes([k % 256, 1, 2])))
            k += 1
            stop.wait(0.01)

    thread = threading.Thread(target=send)
    thread.start()
    out = tmp_path / "rec.mcap"
    try:
        status = cli.main(["telemetry", "record", str(out), "--config", str(config), "--connect",
                           publishing, "--can", "--count", "40", "--duration", "20"])  # fmt: skip
    finally:
        stop.set()
        thread.join()
        sender.shutdown()
    assert status == 0
    with out.open("rb") as f:
        reader = make_reader(f)
        frames = [
            (msg, CanFrameMsg.model_validate_json(msg.data))
            for _, channel, msg in reader.iter_messages()
            if channel.topic == "can/239.74.0.77"
        ]
        summary = reader.get_summary()
    assert summary is not None
    assert frames  # 40 telemetry messages take 0.5 s: the sender's 100 Hz frames beside them
    assert {f.id for _, f in frames} == {0x123} and frames[0][1].data[2:] == "0102"
    assert all(m.publish_time == f.stamp_ns for m, f in frames)  # the bus's stamp
    schema = next(s for s in summary.schemas.values() if s.name == "amdrive.CanFrameMsg")
    assert schema.encoding == "jsonschema"


def test_record_can_on_a_virtual_bus_is_refused_and_an_old_recording_kept(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "old.mcap"
    out.write_bytes(b"an earlier recording")
    status = cli.main(["telemetry", "record", str(out), "--can", "--connect", "tcp/127.0.0.1:1",
                       "--duration", "1"])  # fmt: skip
    assert status == 1
    assert "--can: bus.interface is virtual" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier recording"
