"""Synthetic step-response logs with a known truth, for the tests and the benchmark.

The plant is linear and time-invariant, so its response to a piecewise-constant command is the
exact superposition of delayed step responses; nothing is integrated numerically. The wheel
speeds carry independent Gaussian noise, are quantized to the DBC resolution (0.01 km/h), their
timestamps jitter, and frames are dropped at random — the defects of a real log.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sysid.models import unit_step_first_order, unit_step_second_order
from sysid.readers import FloatArray, Signal, StepLog

#: A DBC with the three messages sysid reads by default, laid out per the amdrive CAN contract
#: (CONTRACT.md: the wheel speeds in a front and a rear frame, COUNTER byte 6 low nibble,
#: CHECKSUM byte 7); the benchmark's logs use it so they do not depend on the vehicle DBC. The
#: same layout is ``tests/data/sysid_vehicle.dbc``.
SYNTH_DBC = """VERSION ""

NS_ :

BS_:

BU_: VEHICLE AMDRIVE

BO_ 176 WHEEL_SPEEDS_FRONT: 8 VEHICLE
 SG_ WHEEL_SPEED_FL : 0|16@1+ (0.01,0) [0|655.34] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_FR : 16|16@1+ (0.01,0) [0|655.34] "km/h" AMDRIVE
 SG_ COUNTER : 48|4@1+ (1,0) [0|15] "" AMDRIVE
 SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" AMDRIVE

BO_ 178 WHEEL_SPEEDS_REAR: 8 VEHICLE
 SG_ WHEEL_SPEED_RL : 0|16@1+ (0.01,0) [0|655.34] "km/h" AMDRIVE
 SG_ WHEEL_SPEED_RR : 16|16@1+ (0.01,0) [0|655.34] "km/h" AMDRIVE
 SG_ COUNTER : 48|4@1+ (1,0) [0|15] "" AMDRIVE
 SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" AMDRIVE

BO_ 273 AMD_CONTROL_STATUS: 8 AMDRIVE
 SG_ SPEED_SETPOINT : 0|16@1+ (0.01,0) [0|655.35] "m/s" VEHICLE
 SG_ ACCEL_SETPOINT : 16|16@1- (0.001,0) [-32.768|32.767] "m/s^2" VEHICLE
 SG_ YAW_RATE_SETPOINT : 32|16@1- (0.01,0) [-327.68|327.67] "deg/s" VEHICLE
 SG_ COUNTER : 48|4@1+ (1,0) [0|15] "" VEHICLE
 SG_ CHECKSUM : 56|8@1+ (1,0) [0|255] "" VEHICLE

BA_DEF_ BO_  "GenMsgCycleTime" INT 0 10000;
BA_DEF_DEF_  "GenMsgCycleTime" 0;
BA_ "GenMsgCycleTime" BO_ 176 10;
BA_ "GenMsgCycleTime" BO_ 178 10;
BA_ "GenMsgCycleTime" BO_ 273 20;
VAL_ 176 WHEEL_SPEED_FL 65535 "SNA" ;
VAL_ 176 WHEEL_SPEED_FR 65535 "SNA" ;
VAL_ 178 WHEEL_SPEED_RL 65535 "SNA" ;
VAL_ 178 WHEEL_SPEED_RR 65535 "SNA" ;
"""


@dataclass(frozen=True)
class Plant:
    """The true actuator: ``first-order``/``fopdt`` (tau, dead time) or ``second_order``.

    ``tau_of_step(from_mps, to_mps)`` optionally gives each step its own tau (e.g. the tau(v)
    the paper fits, or different acceleration and deceleration); it overrides ``tau_s``.
    """

    tau_s: float = 0.5
    dead_time_s: float = 0.0
    gain: float = 1.0
    wn_radps: float = 0.0
    zeta: float = 0.0
    tau_of_step: Callable[[float, float], float] | None = None

    @property
    def second_order(self) -> bool:
        """Whether the plant is the second-order one (``wn_radps`` set)."""
        return self.wn_radps > 0


@dataclass(frozen=True)
class SynthLog:
    """A synthetic log: command and four wheel speeds, and the truth of each step."""

    cmd_t_s: FloatArray
    cmd_mps: FloatArray
    wheel_t_s: FloatArray
    wheels_kmh: FloatArray  # (n, 4): FL, FR, RL, RR
    step_times_s: FloatArray
    step_tau_s: FloatArray

    def step_log(self, source: str = "synthetic") -> StepLog:
        """The log as the readers would return it (mean wheel speed in m/s)."""
        return StepLog(
            source,
            Signal("command", self.cmd_t_s, self.cmd_mps, "m/s"),
            Signal("response", self.wheel_t_s, self.wheels_kmh.mean(axis=1) / 3.6, "m/s"),
        )


def simulate(
    levels_mps: Sequence[float],
    hold_s: float | Sequence[float],
    plant: Plant,
    *,
    seed: int = 0,
    wheel_dt_s: float = 0.01,
    cmd_dt_s: float = 0.02,
    noise_mps: float = 0.05,
    quant_kmh: float = 0.01,
    jitter_s: float = 0.002,
    drop_prob: float = 0.02,
    lead_s: float = 2.0,
) -> SynthLog:
    """Simulate a command that holds ``levels_mps[0]`` for ``lead_s``, then steps through the rest.

    Parameters
    ----------
    levels_mps
        Command levels; the first is the initial (settled) speed.
    hold_s
        How long each later level is held (one value or one per step).
    plant
        The truth.
    seed
        Seed of the noise, jitter and drops.
    wheel_dt_s, cmd_dt_s
        Frame periods of the wheel speeds and the command.
    noise_mps
        Standard deviation of each wheel's noise.
    quant_kmh
        Wheel speed resolution.
    jitter_s
        Timestamps are off by up to this much (uniform), keeping their order.
    drop_prob
        Probability of losing each frame.
    lead_s
        Time at the first level before the first step.
    """
    rng = np.random.default_rng(seed)
    levels = np.asarray(levels_mps, float)
    holds = np.broadcast_to(np.asarray(hold_s, float), (levels.size - 1,))
    step_times = lead_s + np.concatenate(([0.0], np.cumsum(holds)[:-1]))
    t_end = lead_s + float(np.sum(holds))
    steps_du = np.diff(levels)
    taus = np.array(
        [
            plant.tau_of_step(float(a), float(b)) if plant.tau_of_step is not None else plant.tau_s
            for a, b in itertools.pairwise(levels)
        ]
    )

    def stamps(period: float) -> FloatArray:
        t = np.arange(0.0, t_end, period)
        keep = rng.random(t.size) >= drop_prob
        keep[0] = True
        t = t[keep]
        return t + rng.uniform(-jitter_s, jitter_s, t.size) if jitter_s > 0 else t

    t_cmd_true = np.arange(0.0, t_end, cmd_dt_s)
    # The command changes on its own frame grid: a step takes effect at the first command
    # frame at or after its nominal time, which is the time the truth is simulated from.
    k_first = np.searchsorted(t_cmd_true, step_times - 1e-12)
    # The logged command stamp is 1 ms after its grid time; the plant reacts from the stamp.
    step_times = t_cmd_true[np.minimum(k_first, t_cmd_true.size - 1)] + 0.001
    keep_c = rng.random(t_cmd_true.size) >= drop_prob
    keep_c[np.minimum(k_first, t_cmd_true.size - 1)] = True  # the step frames themselves
    keep_c[0] = True
    cmd_idx = np.flatnonzero(keep_c)
    cmd_t = t_cmd_true[cmd_idx] + 0.001
    level_idx = np.searchsorted(step_times, cmd_t, side="right")
    cmd_v = np.round(levels[level_idx] / 0.01) * 0.01

    def truth(t: FloatArray) -> FloatArray:
        y = np.full(t.shape, plant.gain * levels[0])
        for t_k, du, tau in zip(step_times, steps_du, taus, strict=True):
            tt = t - t_k - plant.dead_time_s
            if plant.second_order:
                y += plant.gain * du * unit_step_second_order(tt, plant.wn_radps, plant.zeta)
            else:
                y += plant.gain * du * unit_step_first_order(tt, tau)
        return y

    wheel_true_t = stamps(wheel_dt_s) + 0.005
    wheel_true_t = wheel_true_t[wheel_true_t > 0]
    # Jitter shifts the stamp, not the physics: the truth is at the nominal sample instant.
    nominal = np.round((wheel_true_t - 0.005) / wheel_dt_s) * wheel_dt_s + 0.005
    v = truth(nominal)
    wheels = v[:, None] + rng.normal(0.0, noise_mps, (v.size, 4))
    kmh = np.clip(wheels * 3.6, 0.0, None)
    if quant_kmh > 0:
        kmh = np.round(kmh / quant_kmh) * quant_kmh
    order = np.argsort(wheel_true_t, kind="stable")
    return SynthLog(
        cmd_t,
        cmd_v,
        wheel_true_t[order],
        kmh[order],
        step_times,
        taus,
    )


#: The wheel speed signals, FL, FR, RL, RR, in whichever messages a DBC has them.
WHEEL_SIGNALS = ("WHEEL_SPEED_FL", "WHEEL_SPEED_FR", "WHEEL_SPEED_RL", "WHEEL_SPEED_RR")


def write_can_log(
    path: str | os.PathLike[str], log: SynthLog, dbc_path: str | os.PathLike[str]
) -> int:
    """Write ``log`` as CAN frames (format by suffix, python-can's writers); frame count.

    The frames are packed by :class:`can_dbc.codec.Codec`: messages with the contract's
    ``COUNTER`` and ``CHECKSUM`` get a rolling counter (consecutive over the frames written: a
    dropped sample is lost before the sender, not on the bus) and a valid checksum. The wheel
    speeds go into whichever messages carry ``WHEEL_SPEED_FL`` .. ``_RR`` (one frame each per
    sample, all with the sample's timestamp), so any DBC with the contract's signals works.
    """
    import can

    from can_dbc.codec import Codec

    codec = Codec.from_file(Path(dbc_path))
    status = codec.spec("AMD_CONTROL_STATUS")
    wheel_specs = {}
    for spec in codec.specs:
        carried = [i for i, n in enumerate(WHEEL_SIGNALS) if n in spec.payload_signals]
        if carried:
            wheel_specs[spec.name] = carried
    if sorted(i for c in wheel_specs.values() for i in c) != [0, 1, 2, 3]:
        raise ValueError(f"{dbc_path}: not every one of {WHEEL_SIGNALS} is in exactly one message")

    def template(name: str) -> dict[str, float]:
        # every payload signal gets a value in its range (0 where allowed), so this works
        # with any DBC that has the contract's messages, not only the fixture
        spec = codec.spec(name)
        out = {}
        for signal_name in spec.payload_signals:
            sig = spec.message.get_signal_by_name(signal_name)
            lo = sig.minimum if sig.minimum is not None else 0.0
            hi = sig.maximum if sig.maximum is not None else 0.0
            out[signal_name] = min(max(0.0, lo), hi) if hi >= lo else 0.0
        return out

    def limit(name: str, signal: str) -> float:
        top = codec.spec(name).message.get_signal_by_name(signal).maximum
        return float(top) if top is not None else np.inf

    frames: list[tuple[float, int, bytes]] = []
    for name, carried in wheel_specs.items():
        spec = codec.spec(name)
        base = template(name)
        tops = [limit(name, WHEEL_SIGNALS[i]) for i in carried]
        for t, row in zip(log.wheel_t_s, log.wheels_kmh, strict=True):
            values = dict(base)
            for i, top in zip(carried, tops, strict=True):
                values[WHEEL_SIGNALS[i]] = min(float(row[i]), top)
            frames.append((float(t), spec.frame_id, codec.encode(name, values).data))
    base_s = template(status.name)
    for t, v in zip(log.cmd_t_s, log.cmd_mps, strict=True):
        values = dict(base_s)
        values["SPEED_SETPOINT"] = float(v)
        frames.append((float(t), status.frame_id, codec.encode(status.name, values).data))
    frames.sort(key=lambda f: f[0])  # stable: the messages of one sample keep their order
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with can.Logger(str(path)) as writer:
        for t, frame_id, data in frames:
            writer.on_message_received(
                can.Message(timestamp=t, arbitration_id=frame_id, is_extended_id=False, data=data)
            )
    return len(frames)
