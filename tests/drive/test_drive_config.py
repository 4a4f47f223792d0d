"""drive.config: defaults, TOML files, includes, environment overrides and error paths."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from drive.config import DriveConfig, load_config, validate_config
from drive.errors import ConfigError, DriveError


def test_defaults_run_on_a_bench() -> None:
    cfg = load_config(None, env={})
    assert cfg.bus.interface == "virtual"
    assert cfg.control.plan_rate_hz == 10.0
    assert cfg.control.command_rate_hz == 50.0
    assert cfg.safety.fallback_horizon_s == 1.0
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:7447",)
    assert cfg.zenoh.multicast_scouting is False
    assert cfg.vehicle_id == "bench"


def test_config_is_frozen() -> None:
    cfg = DriveConfig()
    with pytest.raises(ValueError, match="frozen"):
        cfg.vehicle.wheelbase_m = 3.0  # type: ignore[misc]


def test_file_values_override_defaults(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text('[vehicle]\nid = "car1"\nwheelbase_m = 2.9\n[control]\nkp_per_s = 2.0\n')
    cfg = load_config(path, env={})
    assert cfg.vehicle.id == "car1"
    assert cfg.vehicle.wheelbase_m == 2.9
    assert cfg.control.kp_per_s == 2.0
    assert cfg.vehicle.steering_ratio == 15.0


def test_include_brings_in_the_actuator_section_and_the_file_wins(tmp_path: Path) -> None:
    (tmp_path / "actuator.toml").write_text(
        '[planner.actuator]\nmodel = "first-order"\ntau_s = 0.45\n'
    )
    path = tmp_path / "car.toml"
    path.write_text('include = ["actuator.toml"]\n[planner]\nhorizon_steps = 50\n')
    cfg = load_config(path, env={})
    assert cfg.planner["actuator"] == {"model": "first-order", "tau_s": 0.45}
    assert cfg.planner["horizon_steps"] == 50


def test_environment_overrides_file(tmp_path: Path) -> None:
    path = tmp_path / "car.toml"
    path.write_text("[control]\ncommand_rate_hz = 50\n")
    env = {
        "AMDRIVE__CONTROL__COMMAND_RATE_HZ": "20",
        "amdrive__zenoh__listen": '["tcp/127.0.0.1:9000"]',
        "AMDRIVE__VEHICLE__ID": "car7",
        "AMDRIVE__SAFETY__INPUT_TIMEOUTS_S__IMU": "0.2",
        "UNRELATED": "x",
    }
    cfg = load_config(path, env=env)
    assert cfg.control.command_rate_hz == 20.0
    assert cfg.zenoh.listen == ("tcp/127.0.0.1:9000",)
    assert cfg.vehicle.id == "car7"
    assert cfg.safety.input_timeouts_s["imu"] == 0.2
    assert cfg.safety.input_timeouts_s["wheel_speeds"] == 0.05


def test_bad_value_names_its_path() -> None:
    with pytest.raises(ConfigError, match=r"control\.command_rate_hz: must be > 0"):
        validate_config({"control": {"command_rate_hz": 0}})


def test_bad_environment_value_names_its_path_and_source() -> None:
    with pytest.raises(ConfigError, match=r"environment.*vehicle\.wheelbase_m"):
        load_config(None, env={"AMDRIVE__VEHICLE__WHEELBASE_M": "-1"})


def test_nan_is_rejected() -> None:
    with pytest.raises(ConfigError, match=r"safety\.stop_decel_mps2: must be a finite number"):
        load_config(None, env={"AMDRIVE__SAFETY__STOP_DECEL_MPS2": "nan"})


def test_unknown_field_is_rejected() -> None:
    with pytest.raises(ConfigError, match=r"control\.rate_hz: unknown field"):
        validate_config({"control": {"rate_hz": 5}})


def test_config_error_is_a_value_error_and_a_drive_error() -> None:
    with pytest.raises(ValueError):
        validate_config({"vehicle": {"id": "has space"}})
    assert issubclass(ConfigError, DriveError)


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such config file"):
        load_config(tmp_path / "missing.toml", env={})
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle\nid=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad, env={})


def test_calibration_map_shape_and_monotonicity() -> None:
    bad_shape = {"speeds_mps": [0, 10], "accels_mps2": [0, 1], "pedal_pct": [[0, 1]]}
    with pytest.raises(ConfigError, match=r"control\.throttle_map: pedal_pct must be 2 rows"):
        validate_config({"control": {"throttle_map": bad_shape}})
    decreasing = {"speeds_mps": [0, 10], "accels_mps2": [0, 1], "pedal_pct": [[5, 1], [0, 1]]}
    with pytest.raises(ConfigError, match="must not decrease"):
        validate_config({"control": {"brake_map": decreasing}})
    unsorted_axis = {"speeds_mps": [10, 0], "accels_mps2": [0, 1], "pedal_pct": [[0, 1], [0, 1]]}
    with pytest.raises(ConfigError, match="strictly increasing"):
        validate_config({"control": {"brake_map": unsorted_axis}})


def test_command_rate_below_plan_rate_is_rejected() -> None:
    with pytest.raises(ConfigError, match="command_rate_hz must be >= plan_rate_hz"):
        validate_config({"control": {"command_rate_hz": 5, "plan_rate_hz": 10}})


def test_bad_zenoh_endpoint() -> None:
    with pytest.raises(ConfigError, match=r"zenoh\.listen: .*not a Zenoh endpoint"):
        validate_config({"zenoh": {"listen": ["127.0.0.1:7447"]}})


def test_malformed_override_name() -> None:
    with pytest.raises(ConfigError, match="malformed override"):
        load_config(None, env={"AMDRIVE__CONTROL__": "1"})


def test_pass_through_section_errors_name_the_field() -> None:
    from pydantic import BaseModel, Field

    from drive.config import validate_section

    class Section(BaseModel):
        horizon_steps: int = Field(50, gt=0)

    cfg = validate_config({"planner": {"horizon_steps": 0}})
    with pytest.raises(ConfigError, match=r"planner\.horizon_steps: must be > 0 \(got 0\)"):
        validate_section(Section, cfg.planner, path="planner")
    assert validate_section(Section, {"horizon_steps": 3}, path="planner").horizon_steps == 3


def _car_planner(tmp_path: Path, toml: str) -> tuple[DriveConfig, Any]:
    """The config of a car.toml with ``toml`` in it, and the planner's config it gives."""
    from drive.planner_adapter import planner_config

    path = tmp_path / "car.toml"
    path.write_text(toml)
    cfg = load_config(path, env={})
    return cfg, planner_config(cfg.planner)


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("", "body"),  # no [planner] at all
        ("[planner]\nhorizon_steps = 50\n", "body"),  # a [planner] table without limits
        ("[planner.limits]\nspeed_max_mps = 20.0\n", "body"),  # limits without the bound
        ('[planner.limits]\naccel_bound = "command"\n', "command"),  # the paper's, if asked
    ],
)
def test_the_car_bounds_the_body_acceleration_unless_the_config_says_otherwise(
    tmp_path: Path, toml: str, expected: str
) -> None:
    from drive.planner_adapter import planner_config

    cfg, planner = _car_planner(tmp_path, toml)
    assert planner.limits.accel_bound == expected
    if "speed_max_mps" in toml:
        assert cfg.planner["limits"]["speed_max_mps"] == 20.0  # the file's limits kept
    # the planner library keeps the paper's bound as its own default
    assert planner_config({}).limits.accel_bound == "command"


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("", 0.35),  # the car's
        ('[planner.limits]\naccel_bound = "command"\n', 0.35),  # other limits: kept
        ("[planner.limits]\nheading_deviation_max_rad = 0.5\n", 0.5),  # the config's own
    ],
)
def test_the_car_keeps_its_heading_near_the_roads_unless_the_config_says_otherwise(
    tmp_path: Path, toml: str, expected: float
) -> None:
    from drive.planner_adapter import planner_config

    _, planner = _car_planner(tmp_path, toml)
    assert planner.limits.heading_deviation_max_rad == expected
    assert planner_config({}).limits.heading_deviation_max_rad is None  # the paper's: none


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("", 2.5),  # the car's: beyond the AEB's 2 m
        ("[planner.safety]\ndistance_margin_m = 3.0\n", 3.0),  # the config's own
        # the AEB off: nothing to keep out of
        ("[planner.safety]\ndistance_margin_m = 1.0\n[safety.aeb]\nenabled = false\n", 1.0),
    ],
)
def test_the_car_stops_behind_a_car_outside_the_aeb_margin(
    tmp_path: Path, toml: str, expected: float
) -> None:
    from drive.planner_adapter import planner_config

    _, planner = _car_planner(tmp_path, toml)
    assert planner.safety.distance_margin_m == expected
    assert planner_config({}).safety.distance_margin_m == 1.0  # the library's


@pytest.mark.parametrize(
    "toml",
    [
        "[planner.safety]\ndistance_margin_m = 1.5\n",
        "[planner.safety]\ndistance_margin_m = 2.0\n",  # at the AEB's margin: no room to track
        "[safety.aeb]\nlongitudinal_margin_m = 3.0\n",  # the default margin is inside it now
    ],
)
def test_a_stop_gap_inside_the_aeb_margin_is_refused(tmp_path: Path, toml: str) -> None:
    path = tmp_path / "car.toml"
    path.write_text(toml)
    with pytest.raises(
        ConfigError, match=r"distance_margin_m .* not beyond safety\.aeb\.longitudinal"
    ):
        load_config(path, env={})


def test_configs_built_in_code_get_the_products_bound_too() -> None:
    from drive.planner_adapter import planner_config

    for cfg in (DriveConfig(), validate_config({}), validate_config({"bus": {"channel": "x"}})):
        assert planner_config(cfg.planner).limits.accel_bound == "body"


def test_a_bad_accel_bound_names_its_path() -> None:
    from drive.planner_adapter import planner_config

    cfg = validate_config({"planner": {"limits": {"accel_bound": "wheel"}}})
    with pytest.raises(ConfigError, match=r"planner\.limits\.accel_bound"):
        planner_config(cfg.planner)
    cfg = validate_config({"planner": {"limits": 3}})  # not a table: the planner rejects it
    with pytest.raises(ConfigError, match=r"planner\.limits"):
        planner_config(cfg.planner)


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("", True),  # the car keeps a following distance
        ("[planner.safety]\nresponse_time_s = 1.2\n", True),  # other keys, the rule stays on
        ("[planner.safety]\nfollowing = false\n", False),  # the paper's problem, if asked
    ],
)
def test_the_car_keeps_a_following_distance_unless_the_config_says_otherwise(
    tmp_path: Path, toml: str, expected: bool
) -> None:
    from drive.planner_adapter import planner_config

    _, planner = _car_planner(tmp_path, toml)
    assert planner.safety.following is expected
    assert planner_config({}).safety.following is False  # the library: the paper's problem


@pytest.mark.parametrize(
    ("toml", "expected"),
    [
        ("", "goal"),  # the car: along and across the goal's heading
        ("[planner.weights]\nterminal_y = 3.0\n", "goal"),  # other keys, the frame stays
        ('[planner.weights]\nterminal_frame = "world"\n', "world"),  # the paper's, if asked
    ],
)
def test_the_cars_terminal_weights_are_in_the_goals_frame_unless_the_config_says_otherwise(
    tmp_path: Path, toml: str, expected: str
) -> None:
    from drive.planner_adapter import planner_config

    _, planner = _car_planner(tmp_path, toml)
    assert planner.weights.terminal_frame == expected
    assert planner_config({}).weights.terminal_frame == "world"  # the library: the paper's
