"""Problem definition: defaults, the actuator section, and bad input naming its field."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from numpy.testing import assert_allclose
from pydantic import ValidationError

from planner import (
    EgoState,
    FirstOrderActuator,
    Goal,
    MpcPlanner,
    Obstacle,
    PlannerConfig,
    PlannerInputError,
    RoadEdge,
    StaticCircles,
    TauOfSpeedActuator,
    constant_velocity_obstacle,
    road_edge_from_circle_row,
)


def test_defaults_are_the_papers() -> None:
    cfg = PlannerConfig()
    assert cfg.horizon_steps == 50
    assert cfg.dt_s == 0.1
    assert (cfg.limits.speed_max_mps, cfg.limits.accel_min_mps2, cfg.limits.accel_max_mps2) == (
        25.0,
        -6.0,
        4.0,
    )
    assert len(cfg.ego.circle_offsets_m) == 3
    assert isinstance(cfg.actuator.build(), FirstOrderActuator)


def test_actuator_section_of_the_contract_toml() -> None:
    doc = tomllib.loads(
        """
        [planner]
        horizon_steps = 40
        [planner.actuator]
        model = "tau-v"
        speed_centres_mps = [0.0, 10.0]
        tau_weights_s = [0.4, 0.6]
        rbf_width_mps = 2.0
        tau_offset_s = 0.05
        """
    )
    cfg = PlannerConfig.model_validate(doc["planner"])
    model = cfg.actuator.build()
    assert isinstance(model, TauOfSpeedActuator)
    assert cfg.horizon_steps == 40
    first = PlannerConfig.model_validate({"actuator": {"model": "first-order", "tau_s": 0.45}})
    assert first.actuator.build() == FirstOrderActuator(tau_s=0.45)


def test_config_is_frozen() -> None:
    cfg = PlannerConfig()
    with pytest.raises(ValidationError):
        cfg.horizon_steps = 10  # type: ignore[misc]


@pytest.mark.parametrize("value", [0, -5])
def test_horizon_must_be_positive(value: int) -> None:
    with pytest.raises(ValidationError, match="horizon_steps"):
        PlannerConfig(horizon_steps=value)


def test_negative_tau_names_the_field() -> None:
    with pytest.raises(ValidationError, match=r"actuator\.tau_s|tau_s"):
        PlannerConfig.model_validate({"actuator": {"tau_s": -0.2}})


def test_tau_v_without_weights_names_the_field() -> None:
    with pytest.raises(ValidationError, match="tau_weights_s"):
        PlannerConfig.model_validate({"actuator": {"model": "tau-v", "speed_centres_mps": [1.0]}})


def test_unknown_key_is_rejected() -> None:
    with pytest.raises(ValidationError, match="horizon"):
        PlannerConfig.model_validate({"horizon": 50})


@pytest.mark.parametrize("field", ["x_m", "y_m", "theta_rad", "theta_dot_radps", "v_mps"])
def test_nan_state_names_the_field(field: str) -> None:
    values = {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0, "theta_dot_radps": 0.0, "v_mps": 1.0}
    values[field] = float("nan")
    with pytest.raises(ValidationError, match=field):
        EgoState(**values)


def test_negative_speed_and_nan_goal_are_rejected() -> None:
    with pytest.raises(ValidationError, match="v_mps"):
        EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=-1.0)
    with pytest.raises(ValidationError, match="y_m"):
        Goal(x_m=0.0, y_m=float("inf"))


def test_inconsistent_obstacle_arrays_name_the_field() -> None:
    with pytest.raises(ValidationError, match="y_m: has 3 samples, x_m has 4"):
        Obstacle(x_m=[0, 1, 2, 3], y_m=[0, 0, 0], theta_rad=[0, 0, 0, 0], radius_m=1.0)
    with pytest.raises(ValidationError, match="centre_y_m"):
        StaticCircles(centre_x_m=[0.0, 1.0], centre_y_m=[0.0], radius_m=1.0)
    with pytest.raises(ValidationError, match="x_m"):
        Obstacle(x_m=[0, float("nan")], y_m=[0, 0], theta_rad=[0, 0], radius_m=1.0)
    with pytest.raises(ValidationError, match="radius_m"):
        Obstacle(x_m=[0], y_m=[0], theta_rad=[0], radius_m=-1.0)


def test_obstacle_not_covering_the_horizon_names_it() -> None:
    planner = MpcPlanner(PlannerConfig(horizon_steps=10))
    short = constant_velocity_obstacle(10, 0, 0, 1.0, n_steps=5, dt_s=0.1)
    with pytest.raises(PlannerInputError, match=r"obstacles\[0\]\.x_m: has 6 samples.*11"):
        planner.plan(
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=5), Goal(x_m=5, y_m=0), [short], stamp_s=0.0
        )


def test_constant_velocity_prediction() -> None:
    obs = constant_velocity_obstacle(1.0, 2.0, np.pi / 2, 4.0, n_steps=10, dt_s=0.1)
    np.testing.assert_allclose(obs.x_m, 1.0, atol=1e-12)
    np.testing.assert_allclose(obs.y_m, 2.0 + 0.4 * np.arange(11))
    centres = obs.centres(11)
    assert centres.shape == (11, 3, 2)
    np.testing.assert_allclose(centres[0, :, 1], 2.0 + np.array([-1.0, 1.0, 3.0]), atol=1e-12)


def test_road_edge_normals_point_to_the_road() -> None:
    right = RoadEdge(x_m=[0.0, 10.0, 20.0], y_m=[-1.75, -1.75, -1.0], road_side="left")
    start, end, normal = right.segments()
    assert start.shape == end.shape == normal.shape == (2, 2)
    assert_allclose(normal[0], [0.0, 1.0], atol=1e-12)  # up, towards the road
    assert_allclose(np.hypot(normal[:, 0], normal[:, 1]), 1.0)
    left = RoadEdge(x_m=[0.0, 10.0], y_m=[5.25, 5.25], road_side="right")
    assert_allclose(left.segments()[2][0], [0.0, -1.0], atol=1e-12)


def test_road_edge_needs_two_distinct_points() -> None:
    with pytest.raises(ValidationError, match="y_m"):
        RoadEdge(x_m=[0.0], y_m=[0.0], road_side="left")
    with pytest.raises(ValidationError, match="differ"):
        RoadEdge(x_m=[0.0, 0.0], y_m=[1.0, 1.0], road_side="left")
    with pytest.raises(ValidationError, match="road_side"):
        RoadEdge(x_m=[0.0, 1.0], y_m=[0.0, 0.0], road_side="up")


def test_a_row_of_edge_circles_stands_for_the_edge_they_touch() -> None:
    # circles of radius 2 centred 2 m right of the edge y = -1.75, the road on their left
    edge = road_edge_from_circle_row(
        10.0, -3.75, 0.0, (0.0, 2.0, 4.0), radius_m=2.0, road_side="left"
    )
    assert_allclose(edge.x_m, [10.0, 12.0, 14.0])
    assert_allclose(edge.y_m, -1.75)
    assert_allclose(edge.segments()[2][0], [0.0, 1.0], atol=1e-12)
    # a row heading the other way with the road on its right is the same edge
    back = road_edge_from_circle_row(
        14.0, -3.75, np.pi, (0.0, 2.0, 4.0), radius_m=2.0, road_side="right"
    )
    assert_allclose(sorted(back.x_m), [10.0, 12.0, 14.0])
    assert_allclose(back.y_m, -1.75, atol=1e-12)
    single = road_edge_from_circle_row(0.0, -3.75, 0.0, (0.0,), radius_m=2.0, road_side="left")
    assert_allclose(single.y_m, -1.75)
    assert single.x_m[1] - single.x_m[0] == pytest.approx(2.0)
