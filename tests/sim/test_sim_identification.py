"""The bench's identification of tau on the simulated car: a step test through the stack and
sysid's fit, kept by the content of its inputs and reused across output folders."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from drive.bench import actuator_id
from drive.bench.actuator_id import identify_on_sim, step_test_key

#: a short staircase (lead-in, then four 1 m/s steps up and down): enough steps for a fit
SHORT_SCHEDULE = tuple(
    (actuator_id.STEP_LEAD_IN_S + k * actuator_id.STEP_HOLD_S, v)
    for k, v in enumerate((9.0, 10.0, 9.0, 8.0))
)


def test_the_identification_is_kept_and_reused_for_the_same_inputs(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setattr(actuator_id, "STEP_SCHEDULE", SHORT_SCHEDULE)
    cache = tmp_path / "cache"
    seen: list[tuple[float, float]] = []
    first = identify_on_sim(
        tmp_path / "a",
        log=lambda _m: None,
        cache_dir=cache,
        progress=lambda done, total: seen.append((done, total)),
    )
    assert math.isfinite(first.tau_s) and first.tau_s > 0
    total = SHORT_SCHEDULE[-1][0] + actuator_id.STEP_HOLD_S
    assert seen and all(t == total for _, t in seen) and seen[-1][0] >= total - 1.0
    kept = list(cache.glob("identification-*.json"))
    assert len(kept) == 1 and json.loads(kept[0].read_text())["key"] == step_test_key()

    def no_step_test(*args: object, **kwargs: object) -> Path:
        raise AssertionError("the step test ran again for the same inputs")

    monkeypatch.setattr(actuator_id, "step_test_log", no_step_test)
    messages: list[str] = []
    again = identify_on_sim(tmp_path / "b", log=messages.append, cache_dir=cache)
    assert again == first
    assert any(str(kept[0]) in m and "reusing" in m for m in messages)
    # the campaign's own record of the tau it used
    assert json.loads((tmp_path / "b" / "identification.json").read_text())["tau_s"] == first.tau_s

    # other inputs are another key: the kept result is not theirs
    monkeypatch.setattr(actuator_id, "STEP_SCHEDULE", SHORT_SCHEDULE[:-1])
    with pytest.raises(AssertionError, match="ran again"):
        identify_on_sim(tmp_path / "c", log=lambda _m: None, cache_dir=cache)


@pytest.mark.parametrize(
    "text",
    [
        '{"key": "KEY", "tau_s": ',
        "[]",
        "null",
        '{"key": "KEY", "tau_s": NaN, "tau_v": {}, "source": "x"}',
        '{"key": "KEY", "tau_s": -0.5, "tau_v": {}, "source": "x"}',
        '{"key": "KEY", "tau_s": 0.5, "tau_v": [], "source": "x"}',
    ],
    ids=["cut", "list", "null", "nan", "negative", "tau-v-list"],
)
def test_an_unreadable_kept_identification_is_identified_again(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, text: str
) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    key = step_test_key()
    (cache / f"identification-{key[:24]}.json").write_text(text.replace("KEY", key))
    ran: list[Path] = []

    def step_test(out_dir: Path, **kwargs: object) -> Path:
        ran.append(out_dir)
        raise RuntimeError("stop here")

    monkeypatch.setattr(actuator_id, "step_test_log", step_test)
    with pytest.raises(RuntimeError, match="stop here"):
        identify_on_sim(tmp_path / "a", log=lambda _m: None, cache_dir=cache)
    assert ran == [tmp_path / "a"]


def test_the_key_follows_the_schedule(monkeypatch: pytest.MonkeyPatch) -> None:
    key = step_test_key()
    assert step_test_key() == key and len(key) == 64
    monkeypatch.setattr(actuator_id, "STEP_SCHEDULE", SHORT_SCHEDULE)
    assert step_test_key() != key


def test_the_cache_folder_follows_the_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("AMDRIVE_CACHE_DIR", str(tmp_path / "x"))
    assert actuator_id.default_cache_dir() == tmp_path / "x"
    monkeypatch.delenv("AMDRIVE_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert actuator_id.default_cache_dir() == tmp_path / "xdg" / "amdrive"
