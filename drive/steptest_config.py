"""``[steptest]``: the velocity steps of ``amdrive steptest`` (a section of the daemon config).

Part of :class:`drive.config.DriveConfig` (``None`` when the file has no ``[steptest]``; only
``amdrive steptest`` reads it, ``amdrive run`` ignores it). Validated with the rest of the
config, so a bad value names its path (``steptest.hold_s: must be > 0``), and
``AMDRIVE__STEPTEST__HOLD_S=8`` overrides it like any other field.

The sequence, timed from the driver's ENGAGE: ``speeds_mps[0]`` for ``lead_in_s + hold_s``
(the car reaches the first speed and settles), then each further speed for ``hold_s``, then
``v_c = 0`` to a standstill. Every consecutive pair is one step for ``amdrive-sysid fit``.

Only pydantic here: :mod:`drive.config` imports this module.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

_Speed = Annotated[float, Field(ge=0.0, le=60.0, allow_inf_nan=False)]


class StepTestConfig(BaseModel):
    """``[steptest]``: speeds, hold and settling, guards and timeouts."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    # guard: every speed must be at most this, and a measured speed above it aborts the test
    max_speed_mps: float = Field(20.0, gt=0.0, le=60.0, allow_inf_nan=False)
    # the commanded speeds, in order; consecutive speeds differ (each pair is a step)
    speeds_mps: tuple[_Speed, ...] = Field((5.0, 10.0, 15.0, 10.0, 5.0), min_length=2)
    # each speed is commanded this long (the step's window for the fit)
    hold_s: float = Field(12.0, gt=0.0, le=600.0, allow_inf_nan=False)
    # the first speed is held this much longer (from ENGAGE: reaching it and settling)
    lead_in_s: float = Field(5.0, ge=0.0, le=600.0, allow_inf_nan=False)
    # a step has settled once the speed stays within this of the command to the hold's end
    settle_tolerance_mps: float = Field(0.5, gt=0.0, le=10.0, allow_inf_nan=False)
    # the driver must press ENGAGE within this long after the start
    engage_timeout_s: float = Field(120.0, gt=0.0, allow_inf_nan=False)
    # after the sequence or an abort, the stop to a standstill may take this long
    stop_timeout_s: float = Field(30.0, gt=0.0, allow_inf_nan=False)

    @field_validator("speeds_mps")
    @classmethod
    def _check_speeds(cls, v: tuple[float, ...], info: ValidationInfo) -> tuple[float, ...]:
        for k in range(1, len(v)):
            if v[k] == v[k - 1]:
                raise ValueError(f"entries {k - 1} and {k} are equal ({v[k]} m/s): not a step")
        guard = info.data.get("max_speed_mps")  # absent when it failed its own check
        if guard is not None and v and max(v) > guard:
            raise ValueError(f"{max(v)} m/s is above max_speed_mps ({guard} m/s)")
        return v

    @property
    def schedule(self) -> tuple[tuple[float, float], ...]:
        """``(t_s after ENGAGE, v_c)`` of every change of the command after the first speed,
        the final ``v_c = 0`` included."""
        steps = [(self.lead_in_s + k * self.hold_s, v) for k, v in enumerate(self.speeds_mps)]
        return (*steps[1:], (self.duration_s, 0.0))

    @property
    def duration_s(self) -> float:
        """From ENGAGE to the end of the last hold."""
        return self.lead_in_s + len(self.speeds_mps) * self.hold_s
