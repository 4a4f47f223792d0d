"""deploy/: the example car config, the Zenoh config and ACL, the CAN script, the unit."""

from __future__ import annotations

import configparser
import json
import shutil
import subprocess
from pathlib import Path

import pytest

import planner
from drive.config import load_config
from drive.messages import INPUT_TOPICS, OUTPUT_TOPICS, key

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


def test_example_car_config_is_valid_and_includes_the_actuator() -> None:
    cfg = load_config(DEPLOY / "car.toml", env={})
    assert cfg.vehicle_id == "car1"
    assert cfg.bus.interface == "socketcan" and cfg.bus.channel == "can0"
    assert cfg.planner["actuator"] == {"model": "first-order", "tau_s": 0.45}
    assert cfg.zenoh.listen == ("tls/0.0.0.0:7447",)
    assert cfg.zenoh.config_file == "/etc/amdrive/zenoh-car.json5"


def test_example_planner_section_is_valid_for_the_planner() -> None:
    planner_config = getattr(planner, "PlannerConfig", None)
    if planner_config is None:
        pytest.skip("planner.PlannerConfig is not in this tree (planner stream)")
    cfg = load_config(DEPLOY / "car.toml", env={})
    planner_config.model_validate(cfg.planner)


def _zenoh_json(path: str) -> object:
    import zenoh

    conf = zenoh.Config.from_file(str(DEPLOY / "zenoh-car.json5"))
    return json.loads(conf.get_json(path))


def test_zenoh_car_config_has_mtls_and_deny_by_default() -> None:
    assert _zenoh_json("transport/link/tls/enable_mtls") is True
    assert _zenoh_json("access_control/enabled") is True
    assert _zenoh_json("access_control/default_permission") == "deny"
    assert _zenoh_json("scouting/multicast/enabled") is False


def test_acl_rules_list_exactly_the_keys_of_the_vehicle() -> None:
    vid = load_config(DEPLOY / "car.toml", env={}).vehicle_id
    rules = {r["id"]: r for r in _zenoh_json("access_control/rules")}  # type: ignore[attr-defined]
    outputs = {key(vid, t) for t in OUTPUT_TOPICS}
    inputs = {key(vid, t) for t in INPUT_TOPICS}
    assert set(rules["telemetry-out"]["key_exprs"]) == outputs
    assert set(rules["telemetry-subscribe"]["key_exprs"]) == outputs | {f"amdrive/{vid}/**"}
    assert set(rules["inputs-in"]["key_exprs"]) == inputs
    assert set(rules["inputs-subscribe"]["key_exprs"]) == inputs
    policies = _zenoh_json("access_control/policies")
    used = {r for p in policies for r in p["rules"]}  # type: ignore[attr-defined]
    assert used == set(rules)


def _can_setup(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(DEPLOY / "can-setup.sh"), *args],
        capture_output=True, text=True, check=False, timeout=30,
    )  # fmt: skip


def test_can_setup_script_commands() -> None:
    assert subprocess.run(["bash", "-n", str(DEPLOY / "can-setup.sh")], check=False).returncode == 0
    real = _can_setup("can0", "250000", "--dry-run")
    assert real.returncode == 0
    assert real.stdout.splitlines() == [
        "ip link set can0 type can bitrate 250000 restart-ms 100",
        "ip link set can0 txqueuelen 1000",
        "ip link set can0 up",
    ]
    virtual = _can_setup("vcan0", "--virtual", "--dry-run")
    assert virtual.stdout.splitlines() == [
        "modprobe vcan",
        "ip link add dev vcan0 type vcan",
        "ip link set vcan0 up",
    ]


@pytest.mark.parametrize("args", [(), ("can0", "fast"), ("can0", "5000000"), ("bad name",)])
def test_can_setup_script_rejects_bad_arguments(args: tuple[str, ...]) -> None:
    assert _can_setup(*args, "--dry-run").returncode == 2


def test_systemd_unit() -> None:
    unit = configparser.ConfigParser(strict=True, interpolation=None)
    unit.optionxform = str  # type: ignore[assignment,method-assign]
    unit.read(DEPLOY / "amdrive.service")
    service = unit["Service"]
    assert service["Type"] == "notify"
    assert service["WatchdogSec"] == "1s"
    assert service["Restart"] == "on-failure"
    assert service["RestartPreventExitStatus"] == "2"
    assert "amdrive run --config" in service["ExecStart"]
    # the planner's compiled kernels are cached where the service user may write
    assert service["CacheDirectory"] == "amdrive"
    assert "NUMBA_CACHE_DIR=/var/cache/amdrive/" in service["Environment"]
    assert unit["Install"]["WantedBy"] == "multi-user.target"
    analyze = shutil.which("systemd-analyze")
    if analyze is not None:
        # verify the syntax where systemd is installed (paths need not exist)
        out = subprocess.run([analyze, "verify", str(DEPLOY / "amdrive.service")],
                             capture_output=True, text=True, check=False)  # fmt: skip
        problems = [
            line for line in out.stderr.splitlines()
            if line.strip() and "is not executable: No such file" not in line
        ]  # fmt: skip
        assert problems == [], out.stderr
