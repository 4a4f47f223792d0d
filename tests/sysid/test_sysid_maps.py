"""``amdrive-sysid maps`` against a known truth: a drive of the simulated car, whose pedal-to-force
model is known, logged as the daemon's CAN frames and fitted back into its pedal maps."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from sysid import cli
from sysid.maps import (
    BRAKE_DECELS_MPS2,
    BRAKE_SPEEDS_MPS,
    THROTTLE_ACCELS_MPS2,
    THROTTLE_SPEEDS_MPS,
    SampleConfig,
    Samples,
    fit_map,
)

#: the acceleration error the fitted maps may have over their covered nodes
MAX_RMSE_MPS2 = 0.15
DT_S = 0.02


def _plant() -> object:
    from drive.sim.plant import PlantParams, VehiclePlant

    return VehiclePlant(PlantParams(substep_s=0.005))


def true_accel(throttle_pct: float, brake_pct: float, speed_mps: float) -> float:
    """The simulated car's steady acceleration on a level road (its plant's force balance)."""
    from drive.sim.plant import PlantParams

    lon = PlantParams().longitudinal
    force = throttle_pct / 100.0 * lon.drive_force_available_n(speed_mps)
    force -= brake_pct / 100.0 * lon.max_brake_force_n
    force -= lon.drag_force_n(speed_mps) + lon.rolling_force_n()
    return force / lon.mass_kg


REPO = Path(__file__).resolve().parents[2]
#: a DBC of wheel speeds and a speed command only (no pedals)
SPEEDS_ONLY_DBC = REPO / "tests" / "data" / "sysid_vehicle.dbc"


def drive_log(
    path: Path, seconds: float, seed: int = 0, kit_off: tuple[float, float] | None = None
) -> None:
    """A drive of pedal holds (throttle 2.5-4 s, brake 1.5-2.5 s, random levels, the speed kept
    within 2..30 m/s) logged as amdrive's frames at 50 Hz (candump); ``kit_off``: the span in
    which the kit reports itself disabled (the driver has the car; the commands do nothing)."""
    import can

    from can_dbc.codec import Codec, load_database
    from drive.sim.plant import PlantCommand

    codec = Codec(load_database(REPO / "can_dbc" / "amdrive_vehicle.dbc"))
    rng = np.random.default_rng(seed)
    plant = _plant()
    t = 0.0
    hold_end = 0.0
    throttle = brake = 0.0
    with can.CanutilsLogWriter(str(path), channel="vcan0") as writer:
        while t < seconds:
            state = plant.state  # type: ignore[attr-defined]
            if t >= hold_end:
                v = state.speed_mps
                if (v < 8.0 or rng.random() < 0.6) and v < 28.0:
                    throttle, brake = float(rng.uniform(8.0, 100.0)), 0.0
                    hold_end = t + float(rng.uniform(2.5, 4.0))
                else:
                    throttle, brake = 0.0, float(rng.uniform(5.0, 55.0))
                    hold_end = t + float(rng.uniform(1.5, 2.5))
            enabled = kit_off is None or not kit_off[0] <= t < kit_off[1]
            applied = PlantCommand(  # while the kit is off the driver coasts
                throttle_pct=throttle if enabled else 0.0, brake_pct=brake if enabled else 0.0
            )
            state = plant.step(applied, DT_S)  # type: ignore[attr-defined]
            t += DT_S
            kmh = [w * 3.6 for w in state.wheel_speeds_mps]
            frames = [
                ("THROTTLE_CMD", {"THROTTLE_PEDAL_CMD": throttle, "THROTTLE_ENABLE": 1}),
                ("BRAKE_CMD", {"BRAKE_PEDAL_CMD": brake, "BRAKE_ENABLE": 1}),
                ("WHEEL_SPEEDS_FRONT", {"WHEEL_SPEED_FL": kmh[0], "WHEEL_SPEED_FR": kmh[1]}),
                ("WHEEL_SPEEDS_REAR", {"WHEEL_SPEED_RL": kmh[2], "WHEEL_SPEED_RR": kmh[3]}),
                ("IMU", {"YAW_RATE": 0.0, "ACCEL_LON": state.accel_lon_mps2, "ACCEL_LAT": 0.0}),
                ("DBW_STATUS", {"DBW_ENABLED": int(enabled), "OVERRIDE_BRAKE": 0,
                                "OVERRIDE_THROTTLE": 0, "OVERRIDE_STEER": 0, "CMD_TIMEOUT": 0,
                                "FAULT_CODE": 0}),
            ]  # fmt: skip
            for name, values in frames:
                frame = codec.encode(name, values)
                writer.on_message_received(
                    can.Message(timestamp=1.0e9 + t, arbitration_id=frame.frame_id,
                                data=frame.data, is_extended_id=False)
                )  # fmt: skip


@pytest.fixture(scope="module")
def drive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("maps") / "drive.log"
    drive_log(path, 400.0)
    return path


def _node_rmse(doc: dict, name: str, brake: bool) -> tuple[float, int]:
    m = doc[name]
    err = []
    for i, v in enumerate(m["speeds_mps"]):
        for j, a in enumerate(m["accels_mps2"]):
            if not m["covered"][i][j]:
                continue
            pedal = m["pedal_pct"][i][j]
            got = -true_accel(0.0, pedal, v) if brake else true_accel(pedal, 0.0, v)
            err.append(got - a)
    return float(np.sqrt(np.mean(np.square(err)))), len(err)


@pytest.mark.parametrize("accel_from", ["imu", "wheels"])
def test_the_fitted_maps_give_the_simulated_cars_true_acceleration(
    drive: Path, tmp_path: Path, accel_from: str, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    status = cli.main(["maps", str(drive), "--out", str(out), "--accel-from", accel_from])
    assert status == 0, capsys.readouterr().err
    doc = json.loads((out / "maps.json").read_text())
    for name, brake in (("throttle_map", False), ("brake_map", True)):
        rmse, nodes = _node_rmse(doc, name, brake)
        assert nodes >= 8, name  # the drive covers most of the cells it can reach
        assert rmse <= MAX_RMSE_MPS2, f"{name}: {rmse:.3f} m/s^2 over {nodes} nodes"
    # maps.toml is the daemon's sections: it loads, and the daemon's config takes it
    from drive.config import ControlConfig

    text = (out / "maps.toml").read_text()
    ControlConfig(**tomllib.loads(text)["control"])
    assert "*" in text  # nodes the car cannot reach (4 m/s^2 at 30 m/s) are marked filled


def test_the_grids_are_the_daemons() -> None:
    from drive.config import ControlConfig

    c = ControlConfig()
    assert (c.throttle_map.speeds_mps, c.throttle_map.accels_mps2) == (
        THROTTLE_SPEEDS_MPS,
        THROTTLE_ACCELS_MPS2,
    )
    assert (c.brake_map.speeds_mps, c.brake_map.accels_mps2) == (
        BRAKE_SPEEDS_MPS,
        BRAKE_DECELS_MPS2,
    )


def test_a_node_without_data_continues_its_neighbours_and_stays_monotone() -> None:
    # samples of pedal = 10 + 20 a only below 2 m/s^2 at every speed
    rng = np.random.default_rng(0)
    v = rng.uniform(0.0, 30.0, 2000)
    a = rng.uniform(0.0, 2.0, 2000)
    fitted = fit_map(Samples(10.0 + 20.0 * a, v, a), THROTTLE_SPEEDS_MPS, THROTTLE_ACCELS_MPS2)
    assert np.all(np.diff(fitted.pedal_pct, axis=1) >= -1e-9)
    assert not fitted.covered[:, -1].any() and fitted.covered[:, :3].all()
    # the linear continuation: 4 m/s^2 gives 90 %
    assert fitted.pedal_pct[:, -1] == pytest.approx(np.full(5, 90.0), abs=1.0)
    assert fitted.predict(np.array([12.0]), np.array([1.5]))[0] == pytest.approx(40.0, abs=0.2)


def test_a_log_without_pedal_signals_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "x.log"
    log.write_text("(1.0) vcan0 0B0#0000000000000000\n")
    status = cli.main(
        ["maps", str(log), "--dbc", str(SPEEDS_ONLY_DBC), "--out", str(tmp_path / "o")]
    )
    assert status == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown message 'THROTTLE_CMD'")


def test_a_drive_without_a_held_pedal_has_no_samples(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "short.log"
    drive_log(log, 0.8)  # shorter than a hold: nothing steady
    status = cli.main(["maps", str(log), "--out", str(tmp_path / "o")])
    assert status == 2
    assert "no steady pedal sample" in capsys.readouterr().err


def test_samples_beyond_the_grid_do_not_pull_its_edge_nodes() -> None:
    # light throttle while the car slows (accelerations below the grid's 0) and speeds above
    # its last row: left out, not clamped onto the edge nodes
    rng = np.random.default_rng(1)
    v = rng.uniform(0.0, 40.0, 4000)
    a = rng.uniform(-1.0, 2.0, 4000)
    fitted = fit_map(Samples(10.0 + 20.0 * a, v, a), THROTTLE_SPEEDS_MPS, THROTTLE_ACCELS_MPS2)
    assert fitted.pedal_pct[:, 0] == pytest.approx(np.full(5, 10.0), abs=0.5)
    assert fitted.outside == int(((a < 0) | (v > 30.0)).sum())


def test_a_pedal_the_kit_did_not_pass_is_no_sample(tmp_path: Path) -> None:
    from sysid.canlog import read_signals
    from sysid.maps import MapSignals, steady_samples

    names = MapSignals()
    counts = []
    for kit_off in (None, (0.0, 60.0)):
        log = tmp_path / f"kit-{kit_off is None}.log"
        drive_log(log, 60.0, kit_off=kit_off)
        signals, _ = read_signals(log, names.names("imu"), progress=False)
        throttle, brake, _ = steady_samples(signals, names)
        counts.append(len(throttle) + len(brake))
    assert counts[0] > 100 and counts[1] == 0


def test_sample_config_defaults_cover_the_simulated_cars_pedal_lag() -> None:
    from drive.sim.plant import PlantParams

    lon = PlantParams().longitudinal
    settle = max(
        lon.throttle_dead_time_s + 3 * lon.throttle_tau_s,
        lon.brake_dead_time_s + 3 * lon.brake_tau_s,
    )
    assert SampleConfig().hold_s >= settle - 1e-9
    assert math.isclose(true_accel(0.0, 0.0, 0.0), -lon.rolling_force_n() / lon.mass_kg)
