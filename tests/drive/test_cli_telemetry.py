"""``amdrive telemetry echo|record|schemas`` against a publisher on loopback."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from drive_zenoh_helpers import free_port, publishing_peer

from drive import cli
from drive.messages import SafetyEventMsg, key, schema_files


@pytest.fixture
def publishing() -> Iterator[str]:
    """A peer publishing safety events of vehicle t1 (and raw bytes elsewhere) at 50 Hz;
    yields its endpoint."""

    def payloads(i: int) -> list[bytes]:
        msg = SafetyEventMsg(
            stamp_ns=i, kind="transition", state_from="A", state_to="B", reason="test", detail=""
        )
        return [msg.model_dump_json().encode(), b"\x00\x01"]

    with publishing_peer([key("t1", "safety/event"), "elsewhere/raw"], payloads, 0.02) as at:
        yield at


def test_echo_prints_json_lines(publishing: str, capsys: pytest.CaptureFixture[str]) -> None:
    status = cli.main(["telemetry", "echo", "amdrive/t1/**", "--connect", publishing,
                       "--count", "3", "--duration", "20"])  # fmt: skip
    assert status == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3
    key_expr, text = lines[0].split(" ", 1)
    assert key_expr == "amdrive/t1/safety/event"
    assert json.loads(text)["reason"] == "test"


def test_record_writes_mcap_with_schemas(publishing: str, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "rec.mcap"
    status = cli.main(["telemetry", "record", str(out), "--keyexpr", "**", "--connect",
                       publishing, "--count", "10", "--duration", "20"])  # fmt: skip
    assert status == 0
    with out.open("rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages())
        summary = reader.get_summary()
    assert len(messages) == 10
    assert summary is not None
    topics = {c.topic: c for c in summary.channels.values()}
    assert "amdrive/t1/safety/event" in topics
    channel = topics["amdrive/t1/safety/event"]
    schema = summary.schemas[channel.schema_id]
    assert schema.encoding == "jsonschema" and schema.name == "amdrive.SafetyEventMsg"
    assert json.loads(schema.data)["title"] == "SafetyEventMsg"
    if "elsewhere/raw" in topics:
        assert topics["elsewhere/raw"].schema_id == 0
    for _, ch, msg in messages:
        if ch.topic == "amdrive/t1/safety/event":
            event = SafetyEventMsg.model_validate_json(msg.data)
            assert event.reason == "test"
            assert msg.publish_time == event.stamp_ns  # when it was made, not when logged
        else:
            assert msg.publish_time == msg.log_time  # no stamp of its own


def test_schemas_command_writes_every_schema(tmp_path: Path) -> None:
    assert cli.main(["telemetry", "schemas", "--out", str(tmp_path)]) == 0
    assert {p.name for p in tmp_path.iterdir()} == set(schema_files())


def test_bad_count_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["telemetry", "echo", "x/**", "--count", "0"]) == 2
    assert "error: --count must be >= 1" in capsys.readouterr().err


def test_no_daemon_to_connect_to_is_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # nobody listens there
    assert cli.main(["telemetry", "echo", "x/**", "--connect", endpoint, "--count", "1"]) == 1
    err = capsys.readouterr().err
    assert "error: cannot connect to zenoh" in err
    assert ".rs:" not in err and ".cargo" not in err  # the library's own source is not ours


def test_a_bad_endpoint_names_the_option_not_the_validator(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert cli.main(["telemetry", "echo", "x/**", "--connect", "garbage", "--count", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: connect: 'garbage' is not a Zenoh endpoint")
    assert "pydantic" not in err and "type=" not in err and len(err.splitlines()) == 1


def _recorder(endpoint: str, out: Path) -> subprocess.Popen[bytes]:
    """``amdrive telemetry record`` as its own process, flushing a chunk every 0.2 s, once it
    has written its first chunk."""
    amdrive = Path(sys.executable).with_name("amdrive")
    proc = subprocess.Popen(
        [str(amdrive), "telemetry", "record", str(out), "--keyexpr", "**", "--connect",
         endpoint, "--flush-interval", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while _messages_so_far(out) < 20:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the recorder wrote no chunk"
        time.sleep(0.1)
    return proc


def _messages_so_far(path: Path) -> int:
    """The messages in the complete chunks of ``path``, read as a stream (no summary needed)."""
    from mcap.exceptions import EndOfFile, InvalidMagic
    from mcap.records import Message
    from mcap.stream_reader import StreamReader

    if not path.exists():
        return 0
    n = 0
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, emit_chunks=False).records:
                n += isinstance(record, Message)
        except (EndOfFile, InvalidMagic):
            pass
    return n


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_ends_the_recording_with_a_complete_file(
    publishing: str, tmp_path: Path, sig: signal.Signals
) -> None:
    from mcap.reader import make_reader

    out = tmp_path / "rec.mcap"
    proc = _recorder(publishing, out)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err.decode()
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = list(reader.iter_messages())
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(messages) >= 20
    assert f"{len(messages)} messages -> {out}" in err.decode()


def test_a_killed_recorder_loses_at_most_its_last_chunk(publishing: str, tmp_path: Path) -> None:
    out = tmp_path / "rec.mcap"
    proc = _recorder(publishing, out)
    before = _messages_so_far(out)
    deadline = time.monotonic() + 60
    while (flushed := _messages_so_far(out)) < before + 40:  # more chunks out, while it runs
        assert proc.poll() is None and time.monotonic() < deadline, "no further chunk written"
        time.sleep(0.1)
    proc.kill()
    proc.communicate(timeout=30)
    assert _messages_so_far(out) >= flushed  # what was written out survives the kill
