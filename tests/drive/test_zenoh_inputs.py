"""drive.zenoh_inputs: validation of goal, obstacles and pose; the store; Zenoh loopback."""

from __future__ import annotations

import json
from typing import Any

import pytest
from drive_zenoh_helpers import free_port, peer, wait_for

from drive.messages import GoalMsg, ObstaclesMsg, key
from drive.zenoh_inputs import (
    MAX_PAYLOAD_BYTES,
    InputRejected,
    InputStore,
    ZenohInputs,
    parse_input,
)

NOW = 1_700_000_000_000_000_000


def goal(**kw: Any) -> bytes:
    data: dict[str, Any] = {"stamp_ns": NOW, "x_m": 10.0, "y_m": -3.0, "theta_rad": 0.5}
    data.update(kw)
    return json.dumps(data).encode()


def obstacles(trajectory: list[dict[str, float]], radius: float = 1.0) -> bytes:
    return json.dumps(
        {"stamp_ns": NOW, "obstacles": [{"id": "car", "radius_m": radius,
                                          "trajectory": trajectory}]}
    ).encode()  # fmt: skip


def parse(topic: str, payload: bytes) -> Any:
    return parse_input(topic, payload, now_wall_ns=NOW, max_age_s=0.5)


def test_valid_goal_and_obstacles() -> None:
    msg = parse("input/goal", goal())
    assert isinstance(msg, GoalMsg) and msg.x_m == 10.0
    obs = parse(
        "input/obstacles",
        obstacles([{"t_s": 0, "x_m": 1, "y_m": 2}, {"t_s": 1, "x_m": 2, "y_m": 2}]),
    )
    assert isinstance(obs, ObstaclesMsg) and obs.obstacles[0].trajectory[1].x_m == 2


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"not json", "malformed"),
        (b"[1, 2]", "malformed"),
        (goal(x_m=None).replace(b"null", b"NaN"), "invalid"),
        (goal(x_m=float("inf")), "invalid"),
        (goal(x_m=1e7), "invalid"),
        (goal(theta_rad=100.0), "invalid"),
        (goal(extra=1), "malformed"),
        (json.dumps({"stamp_ns": NOW, "x_m": 1.0}).encode(), "malformed"),
        (goal(stamp_ns=NOW - 600_000_000), "stale"),
        (goal(stamp_ns=NOW + 600_000_000), "future"),
        (goal(stamp_ns=-1), "invalid"),
    ],
)
def test_bad_goal_is_rejected_with_its_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(InputRejected) as exc:
        parse("input/goal", payload)
    assert exc.value.reason == reason
    assert isinstance(exc.value, ValueError)


@pytest.mark.parametrize(
    ("trajectory", "radius"),
    [
        ([{"t_s": 1, "x_m": 0, "y_m": 0}, {"t_s": 0.5, "x_m": 0, "y_m": 0}], 1.0),
        ([{"t_s": 0, "x_m": 0, "y_m": 0}], 0.0),
        ([{"t_s": 0, "x_m": 0, "y_m": 0}], 500.0),
        ([], 1.0),
    ],
)
def test_bad_obstacles_are_invalid(trajectory: list[dict[str, float]], radius: float) -> None:
    with pytest.raises(InputRejected) as exc:
        parse("input/obstacles", obstacles(trajectory, radius))
    assert exc.value.reason == "invalid"


def test_store_keeps_the_latest_with_its_monotonic_stamp_and_counts() -> None:
    wall, mono = [NOW], [5_000_000_000]
    store = InputStore(max_age_s=0.5, wall_clock_ns=lambda: wall[0], mono_clock_ns=lambda: mono[0])
    assert store.latest("input/goal") is None
    assert store.offer("input/goal", goal(stamp_ns=NOW - 100_000_000))  # 0.1 s old on arrival
    got = store.latest("input/goal")
    assert got is not None and got.stamp_mono_ns == 4_900_000_000
    assert got.age_s(5_200_000_000) == pytest.approx(0.3)
    assert not store.offer("input/goal", goal(x_m=float("nan")))
    assert not store.offer("input/goal", b"{")
    wall[0] += 10**9
    assert not store.offer("input/goal", goal())  # now 1 s old
    assert store.latest("input/goal") is got  # the rejected ones changed nothing
    stats = store.stats()
    assert stats.accepted["input/goal"] == 1
    assert stats.rejected["input/goal"] == {
        "malformed": 1, "invalid": 1, "stale": 1, "future": 0, "error": 0
    }  # fmt: skip


def test_inputs_arrive_over_zenoh_and_bad_ones_are_counted() -> None:
    import time

    port = free_port()
    with peer(port) as car, peer(free_port(), connect=port) as perception:
        store = InputStore(max_age_s=5.0)
        inputs = ZenohInputs(car, "car1", store)
        pub = perception.declare_publisher(key("car1", "input/goal"))
        try:

            def sent() -> bool:
                pub.put(goal(stamp_ns=time.time_ns()))
                pub.put(b"garbage")
                time.sleep(0.02)
                return store.latest("input/goal") is not None and (
                    store.rejected["input/goal"]["malformed"] > 0
                )

            assert wait_for(sent)
        finally:
            pub.undeclare()
            inputs.close()
    latest = store.latest("input/goal")
    assert latest is not None and isinstance(latest.message, GoalMsg)


@pytest.mark.parametrize("payload", [b"[" * 100_000, b'{"stamp_ns": ' * 100_000])
def test_deeply_nested_json_is_rejected_as_malformed_not_raised(payload: bytes) -> None:
    # a RecursionError out of json.loads once escaped and ended the Zenoh input thread
    store = InputStore(max_age_s=0.5, wall_clock_ns=lambda: NOW, mono_clock_ns=lambda: 5)
    assert store.offer("input/obstacles", payload) is False
    assert store.rejected["input/obstacles"]["malformed"] == 1


def test_an_older_message_never_replaces_a_newer_one() -> None:
    # a stuck publisher repeating an old list between the fresh ones once put the old data
    # back in place (found by the fault campaign's obstacle flood)
    store = InputStore(max_age_s=0.5, wall_clock_ns=lambda: NOW, mono_clock_ns=lambda: 10**10)
    assert store.offer("input/goal", goal(stamp_ns=NOW - 100_000_000, x_m=1.0))
    assert store.offer("input/goal", goal(stamp_ns=NOW - 50_000_000, x_m=2.0))
    assert not store.offer("input/goal", goal(stamp_ns=NOW - 100_000_000, x_m=1.0))
    assert store.offer("input/goal", goal(stamp_ns=NOW - 50_000_000, x_m=3.0))  # same stamp: ok
    got = store.latest("input/goal")
    assert got is not None and got.message.x_m == 3.0  # type: ignore[attr-defined]
    assert store.rejected["input/goal"]["stale"] == 1


def test_a_payload_over_the_size_limit_is_rejected_unparsed() -> None:
    # an 8 MB message took ~90 ms to parse (the GIL held: the control loop would wait)
    huge = b'{"stamp_ns": 1, "obstacles": [' + b" " * MAX_PAYLOAD_BYTES + b"]}"
    with pytest.raises(InputRejected, match="bytes, at most") as e:
        parse("input/obstacles", huge)
    assert e.value.reason == "malformed"


class _DefectiveStore(InputStore):
    """A real store with a defect: a goal at x_m 13 raises what validation never does."""

    def offer(self, topic: str, payload: bytes) -> bool:
        if topic == "input/goal" and json.loads(payload).get("x_m") == 13.0:
            raise RuntimeError("a defect in the input path")
        return super().offer(topic, payload)


def test_an_unexpected_exception_is_counted_and_the_input_thread_goes_on(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging
    import time

    port = free_port()
    store = _DefectiveStore(max_age_s=5.0)
    with peer(port) as car, peer(free_port(), connect=port) as perception:
        inputs = ZenohInputs(car, "car1", store)
        pub = perception.declare_publisher(key("car1", "input/goal"))
        try:
            with caplog.at_level(logging.ERROR, logger="drive.zenoh_inputs"):

                def failed_twice() -> bool:
                    pub.put(goal(stamp_ns=time.time_ns(), x_m=13.0))
                    time.sleep(0.02)
                    return inputs.errors >= 2

                assert wait_for(failed_twice)

                def good_after() -> bool:  # the same thread still takes the next messages
                    pub.put(goal(stamp_ns=time.time_ns(), x_m=7.0))
                    time.sleep(0.02)
                    return store.latest("input/goal") is not None

                assert wait_for(good_after)
            assert inputs._thread.is_alive()
        finally:
            pub.undeclare()
            inputs.close()
    assert store.rejected["input/goal"]["error"] == inputs.errors >= 2
    latest = store.latest("input/goal")
    assert latest is not None and latest.message.x_m == 7.0  # type: ignore[attr-defined]
    logged = [r for r in caplog.records if "unexpected RuntimeError" in r.getMessage()]
    assert len(logged) == 1 and logged[0].exc_info is not None  # rate-limited: once in 5 s
