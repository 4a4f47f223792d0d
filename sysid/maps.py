"""Throttle and brake calibration maps fitted from logged drives.

The speed controller's feed-forward turns a wanted acceleration into a pedal through
``[control.throttle_map]`` and ``[control.brake_map]``: pedal % on a grid of speed and
acceleration (the brake map's accelerations are decelerations, positive). This fits both from
CAN logs of the car being driven (by amdrive or ``amdrive steptest``), in the way of Autoware's
``accel_brake_map_calibrator``: samples of pedal, speed and acceleration, each map a
least-squares surface through them.

Samples (:func:`steady_samples`)
    Every signal is held at its latest value on a 10 Hz grid. A sample counts when one pedal
    has been held (within ``pedal_tol_pct``) for ``hold_s`` with its enable flag on and the kit
    enabled without a driver override (``DBW_ENABLED``, ``OVERRIDE_*``) all that while, the
    other pedal released, and the car moving (``min_speed_mps``): the pedal's dead time and lag have
    passed, so the acceleration is the pedal's (``hold_s`` 1.0 s is the simulated car's
    throttle dead time 0.1 s plus three lags of 0.3 s; a car's own from a pedal step). The
    speed is the mean of the wheel speeds; the acceleration the IMU's longitudinal one, or the
    wheel speed differentiated (``accel_from="wheels"``, a Savitzky-Golay derivative over
    0.5 s). Pitch is not removed: on a grade of ``g`` % the IMU reads ``0.098 g`` m/s^2 more
    (or less) than the car's acceleration, and the differentiated wheel speed has no gravity
    term but more noise; fit on level ground.

Fit (:func:`fit_map`)
    The pedal between grid nodes is bilinear (how the daemon reads the map), so the node
    values enter every sample linearly; they are found by bounded linear least squares
    (``scipy.optimize.lsq_linear``) in a form that makes each speed's row non-decreasing in
    acceleration (the daemon requires it): the first node and non-negative increments, all
    within 0..100 %. Rows of ``smoothing`` weight ask for no change of slope along both axes
    (the grids' spacing counted): they decide the nodes without data (a linear continuation of
    their neighbours, monotone by construction) and barely move the others. Each node's
    coverage is the number of samples that weigh on it by at least 0.25 (bilinearly) and
    their RMS pedal residual; a node with fewer than ``min_samples`` is marked filled. Samples
    beyond the grid (light throttle while the car slows, a speed above its last row) are left
    out and counted: moved onto the edge nodes they would pull them off.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from scipy import optimize, signal

from sysid.errors import SignalError
from sysid.readers import DEFAULT_RESPONSE, FloatArray, Signal, unit_factor

BoolArray = NDArray[np.bool_]

#: the daemon's default grids (``drive.config``: ``control.throttle_map``, ``brake_map``)
THROTTLE_SPEEDS_MPS = (0.0, 5.0, 10.0, 20.0, 30.0)
THROTTLE_ACCELS_MPS2 = (0.0, 0.5, 1.0, 2.0, 3.0, 4.0)
BRAKE_SPEEDS_MPS = (0.0, 5.0, 10.0, 20.0, 30.0)
BRAKE_DECELS_MPS2 = (0.0, 1.0, 2.0, 4.0, 6.0, 8.0)

#: the signals of the amdrive contract (``can_dbc/amdrive_vehicle.dbc``)
DEFAULT_THROTTLE = "THROTTLE_CMD.THROTTLE_PEDAL_CMD"
DEFAULT_THROTTLE_ENABLE = "THROTTLE_CMD.THROTTLE_ENABLE"
DEFAULT_BRAKE = "BRAKE_CMD.BRAKE_PEDAL_CMD"
DEFAULT_BRAKE_ENABLE = "BRAKE_CMD.BRAKE_ENABLE"
DEFAULT_ACCEL = "IMU.ACCEL_LON"
DEFAULT_KIT_ENABLED = "DBW_STATUS.DBW_ENABLED"
DEFAULT_OVERRIDES = ("DBW_STATUS.OVERRIDE_THROTTLE", "DBW_STATUS.OVERRIDE_BRAKE")
#: units of an acceleration signal taken as m/s^2 (a DBC's spelling varies)
_ACCEL_UNITS = ("m/s^2", "m/s2", "m/s²", "m/s/s")

#: the sample grid: correlated 100 Hz frames thinned to what the pedal's lag can change
SAMPLE_PERIOD_S = 0.1
#: the window of the wheel-speed derivative (Savitzky-Golay, quadratic)
_DERIVATIVE_WINDOW_S = 0.5


@dataclass(frozen=True)
class SampleConfig:
    """Which samples are steady enough to count (see the module)."""

    hold_s: float = 1.0
    pedal_tol_pct: float = 0.5
    min_speed_mps: float = 0.5
    accel_from: Literal["imu", "wheels"] = "imu"


@dataclass(frozen=True)
class Samples:
    """Steady samples of one pedal: pedal %, speed, acceleration (the brake's: deceleration)."""

    pedal_pct: FloatArray
    speed_mps: FloatArray
    accel_mps2: FloatArray

    def __len__(self) -> int:
        return int(self.pedal_pct.size)


@dataclass(frozen=True)
class MapSignals:
    """The ``MESSAGE.SIGNAL`` names a map is fitted from (an enable of ``None``: always on)."""

    throttle: str = DEFAULT_THROTTLE
    throttle_enable: str | None = DEFAULT_THROTTLE_ENABLE
    brake: str = DEFAULT_BRAKE
    brake_enable: str | None = DEFAULT_BRAKE_ENABLE
    speed: tuple[str, ...] = DEFAULT_RESPONSE
    accel: str = DEFAULT_ACCEL
    #: the kit's own state: enabled (``None``: no such signal), and its driver overrides
    kit_enabled: str | None = DEFAULT_KIT_ENABLED
    overrides: tuple[str, ...] = DEFAULT_OVERRIDES

    def names(self, accel_from: str) -> list[str]:
        out = [self.throttle, self.brake, *self.speed, *self.overrides]
        out += [
            s for s in (self.throttle_enable, self.brake_enable, self.kit_enabled) if s is not None
        ]
        if accel_from == "imu":
            out.append(self.accel)
        return list(dict.fromkeys(out))


@dataclass(frozen=True)
class FittedMap:
    """A fitted map and how well the data covers it."""

    speeds_mps: tuple[float, ...]
    accels_mps2: tuple[float, ...]
    pedal_pct: FloatArray  # (speeds, accels)
    samples: FloatArray  # per node: samples weighing on it by at least 0.25
    residual_pct: FloatArray  # per node: their RMS pedal residual (nan without samples)
    covered: BoolArray  # per node: at least min_samples
    n_samples: int  # the samples fitted
    outside: int  # samples beyond the grid (left out)

    def predict(self, speed_mps: FloatArray, accel_mps2: FloatArray) -> FloatArray:
        """The pedal the map gives (bilinear, clamped to the grid: as the daemon reads it)."""
        w = _bilinear(self.speeds_mps, self.accels_mps2, speed_mps, accel_mps2)
        return np.asarray(w @ self.pedal_pct.ravel())

    def to_dict(self) -> dict[str, Any]:
        return {
            "speeds_mps": list(self.speeds_mps),
            "accels_mps2": list(self.accels_mps2),
            "pedal_pct": self.pedal_pct.tolist(),
            "samples": self.samples.astype(int).tolist(),
            "residual_pct": [[_finite_or_none(v) for v in row] for row in self.residual_pct],
            "covered": self.covered.tolist(),
            "n_samples": self.n_samples,
            "samples_beyond_grid": self.outside,
        }


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _held(t_s: FloatArray, sig: Signal) -> FloatArray:
    """``sig``'s latest value at each ``t_s`` (NaN before its first frame)."""
    idx = np.searchsorted(sig.t_s, t_s, side="right") - 1
    out = np.full(t_s.size, np.nan)
    ok = idx >= 0
    out[ok] = sig.value[idx[ok]]
    return out


def _held_for(value: FloatArray, tol: float, steps: int) -> BoolArray:
    """Where ``value`` has stayed within ``tol`` of itself for the last ``steps`` samples."""
    n = value.size
    ok = np.zeros(n, dtype=bool)
    if n <= steps:
        return ok
    # a value not yet received (NaN) is never held
    windows = np.lib.stride_tricks.sliding_window_view(np.nan_to_num(value, nan=np.inf), steps + 1)
    with np.errstate(invalid="ignore"):
        spread = windows.max(axis=1) - windows.min(axis=1)
    ok[steps:] = spread <= tol
    return ok


def steady_samples(
    signals: Mapping[str, Signal],
    names: MapSignals,
    config: SampleConfig = SampleConfig(),
) -> tuple[Samples, Samples, list[str]]:
    """The steady samples of the throttle and of the brake (see the module), and the
    warnings about the signals' units.

    Raises
    ------
    SignalError
        A signal's unit is not one the maps can take (a pedal not in %, an acceleration not in
        m/s^2, speeds in different units).
    """
    warnings: list[str] = []
    speeds = [signals[s] for s in names.speed]
    if len({s.unit for s in speeds}) != 1:
        raise SignalError(f"speed signals have different units {sorted({s.unit for s in speeds})}")
    factor, unit_warning = unit_factor(speeds[0].unit, speeds[0].name)
    warnings += [unit_warning] if unit_warning else []
    if config.accel_from == "imu":
        unit = signals[names.accel].unit
        if unit.replace(" ", "") not in _ACCEL_UNITS:
            raise SignalError(f"{names.accel}: unit {unit!r} is not an acceleration in m/s^2")
    for name in (names.throttle, names.brake):
        if signals[name].unit not in ("%", ""):
            raise SignalError(f"{name}: unit {signals[name].unit!r}: a pedal in % is needed")
    empty = Samples(np.zeros(0), np.zeros(0), np.zeros(0))
    present = [s for s in signals.values() if s.t_s.size]
    if len(present) < len(signals):
        return empty, empty, warnings  # a signal never came: no time with all of them
    start = max(float(s.t_s[0]) for s in present)
    end = min(float(s.t_s[-1]) for s in present)
    if not end - start > max(config.hold_s, _DERIVATIVE_WINDOW_S):
        return empty, empty, warnings  # shorter than a hold: nothing steady
    t = np.arange(start, end, SAMPLE_PERIOD_S)
    speed = np.mean([_held(t, s) for s in speeds], axis=0) * factor
    if config.accel_from == "imu":
        accel = _held(t, signals[names.accel])
    else:
        fine = np.arange(start, end, 0.01)
        v_fine = np.mean([_held(fine, s) for s in speeds], axis=0) * factor
        window = round(_DERIVATIVE_WINDOW_S / 0.01) | 1
        deriv = signal.savgol_filter(v_fine, window, 2, deriv=1, delta=0.01)
        accel = np.interp(t, fine, deriv)
    steps = max(round(config.hold_s / SAMPLE_PERIOD_S), 1)

    def held_on(flag: str | None, on: bool = True) -> BoolArray:
        """Where ``flag`` has been ``on`` (``None``: always) for the whole hold."""
        if flag is None:
            return np.ones(t.size, dtype=bool)
        state = (_held(t, signals[flag]) > 0.5) == on
        return _held_for(state.astype(float), 0.0, steps) & state

    # the kit passing the commands, with no driver override, for the whole hold
    kit = held_on(names.kit_enabled)
    for override in names.overrides:
        kit &= held_on(override, on=False)

    def pedal(name: str, enable: str | None) -> tuple[FloatArray, BoolArray]:
        value = _held(t, signals[name])
        return value, kit & held_on(enable) & _held_for(value, config.pedal_tol_pct, steps)

    throttle, throttle_ok = pedal(names.throttle, names.throttle_enable)
    brake, brake_ok = pedal(names.brake, names.brake_enable)
    tol = config.pedal_tol_pct
    throttle_on = np.nan_to_num(throttle) > tol
    brake_on = np.nan_to_num(brake) > tol
    moving = speed > config.min_speed_mps
    finite = np.isfinite(speed) & np.isfinite(accel)
    # a released pedal counts as released whether or not its enable is on
    thr = throttle_ok & throttle_on & ~brake_on & moving & finite
    brk = brake_ok & brake_on & ~throttle_on & moving & finite
    return (
        Samples(throttle[thr], speed[thr], accel[thr]),
        Samples(brake[brk], speed[brk], -accel[brk]),
        warnings,
    )


def _bilinear(xs: Sequence[float], ys: Sequence[float], x: FloatArray, y: FloatArray) -> FloatArray:
    """``(samples, len(xs) * len(ys))``: each sample's bilinear weights on the grid's nodes
    (row-major, ``x`` the row), clamped to the grid's edges."""
    gx, gy = np.asarray(xs, float), np.asarray(ys, float)
    x = np.clip(np.asarray(x, float), gx[0], gx[-1])
    y = np.clip(np.asarray(y, float), gy[0], gy[-1])
    i = np.clip(np.searchsorted(gx, x, side="right") - 1, 0, gx.size - 2)
    j = np.clip(np.searchsorted(gy, y, side="right") - 1, 0, gy.size - 2)
    fx = (x - gx[i]) / (gx[i + 1] - gx[i])
    fy = (y - gy[j]) / (gy[j + 1] - gy[j])
    w = np.zeros((x.size, gx.size * gy.size))
    rows = np.arange(x.size)
    for di, wx in ((0, 1.0 - fx), (1, fx)):
        for dj, wy in ((0, 1.0 - fy), (1, fy)):
            np.add.at(w, (rows, (i + di) * gy.size + j + dj), wx * wy)
    return w


def _second_differences(xs: Sequence[float], ys: Sequence[float]) -> FloatArray:
    """Rows of the change of slope ``(P[k+1] - P[k]) / h[k] - (P[k] - P[k-1]) / h[k-1]`` at
    every inner node along both axes of the grid (in pedal % per axis unit, times the axis's
    mean spacing): zero where ``P`` is linear, whatever the spacing."""
    nx, ny = len(xs), len(ys)
    rows = []

    def row(nodes: tuple[int, int, int], axis: Sequence[float], k: int) -> FloatArray:
        h0, h1 = axis[k] - axis[k - 1], axis[k + 1] - axis[k]
        scale = (axis[-1] - axis[0]) / (len(axis) - 1)
        r = np.zeros(nx * ny)
        r[list(nodes)] = (scale / h0, -scale / h0 - scale / h1, scale / h1)
        return r

    for i in range(nx):
        for j in range(1, ny - 1):
            rows.append(row((i * ny + j - 1, i * ny + j, i * ny + j + 1), ys, j))
    for j in range(ny):
        for i in range(1, nx - 1):
            rows.append(row(((i - 1) * ny + j, i * ny + j, (i + 1) * ny + j), xs, i))
    return np.array(rows).reshape(-1, nx * ny)


def fit_map(
    samples: Samples,
    speeds_mps: Sequence[float],
    accels_mps2: Sequence[float],
    *,
    smoothing: float = 1.0,
    min_samples: int = 10,
) -> FittedMap:
    """The map through ``samples`` on the grid (see the module).

    Raises
    ------
    SignalError
        No samples: nothing to fit.
    """
    if not len(samples):
        raise SignalError("no steady samples of this pedal to fit its map from")
    # a sample beyond the grid says nothing of its edge nodes (clamped, it would pull them)
    inside = (
        (samples.speed_mps >= speeds_mps[0])
        & (samples.speed_mps <= speeds_mps[-1])
        & (samples.accel_mps2 >= accels_mps2[0])
        & (samples.accel_mps2 <= accels_mps2[-1])
    )
    outside = int((~inside).sum())
    samples = Samples(
        samples.pedal_pct[inside], samples.speed_mps[inside], samples.accel_mps2[inside]
    )
    if not len(samples):
        raise SignalError(f"all {outside} steady samples of this pedal lie beyond its map's grid")
    nx, ny = len(speeds_mps), len(accels_mps2)
    w = _bilinear(speeds_mps, accels_mps2, samples.speed_mps, samples.accel_mps2)
    # P = T theta: per speed the first node and the increments along acceleration
    t_map = np.zeros((nx * ny, nx * ny))
    for i in range(nx):
        for j in range(ny):
            t_map[i * ny + j, i * ny : i * ny + j + 1] = 1.0
    smooth = smoothing * _second_differences(speeds_mps, accels_mps2)
    a = np.vstack((w @ t_map, smooth @ t_map))
    b = np.concatenate((samples.pedal_pct, np.zeros(smooth.shape[0])))
    res = optimize.lsq_linear(a, b, bounds=(0.0, 100.0), method="bvls")
    pedal = np.minimum(t_map @ res.x, 100.0).reshape(nx, ny)
    residual = w @ pedal.ravel() - samples.pedal_pct
    near = w >= 0.25
    count = near.sum(axis=0).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt((near * residual[:, None] ** 2).sum(axis=0) / count)
    return FittedMap(
        tuple(float(v) for v in speeds_mps),
        tuple(float(v) for v in accels_mps2),
        pedal,
        count.reshape(nx, ny),
        np.where(count > 0, rms, np.nan).reshape(nx, ny),
        (count >= min_samples).reshape(nx, ny),
        len(samples),
        outside,
    )


def maps_toml(throttle: FittedMap | None, brake: FittedMap | None, header: Sequence[str]) -> str:
    """The ``[control.throttle_map]`` and ``[control.brake_map]`` sections, each row commented
    with its nodes' sample counts (``*``: filled, without enough data)."""
    lines = [f"# {h}" for h in header]
    for name, fitted in (("throttle_map", throttle), ("brake_map", brake)):
        if fitted is None:
            lines.append(f"# [control.{name}]: no steady samples of this pedal in the logs")
            continue
        filled = int((~fitted.covered).sum())
        lines += [
            f"# {name}: {fitted.n_samples} steady samples; per row the samples near each node, "
            f"* filled ({filled} of {fitted.covered.size} nodes)",
            f"[control.{name}]",
            f"speeds_mps = {_toml_list(fitted.speeds_mps)}",
            f"accels_mps2 = {_toml_list(fitted.accels_mps2)}",
            "pedal_pct = [",
        ]
        for row, counts, covered in zip(
            fitted.pedal_pct, fitted.samples, fitted.covered, strict=True
        ):
            note = " ".join(
                f"{int(c)}{'' if ok else '*'}" for c, ok in zip(counts, covered, strict=True)
            )
            lines.append(f"    {_toml_list(np.round(row, 2).tolist())},  # {note}")
        lines.append("]")
    return "\n".join(lines) + "\n"


def _toml_list(values: Sequence[float]) -> str:
    return "[" + ", ".join(f"{float(v):.6g}" for v in values) + "]"
