"""The simulated vehicle's pure parts: plant, sensors, drive-by-wire kit, traffic, perception,
scenarios and metrics.

Nothing here does I/O or reads a clock: every function takes the time it needs (``now_ns`` or
``t_s``) and a seed, so a run is reproducible and can go faster than real time. The ECU
emulator that puts these quantities on the bus (frames through the CAN codec) and the
``amdrive sim`` / ``amdrive bench scenarios`` commands build on these modules.

Errors: :class:`drive.sim.errors.SimError` is the base of every error raised here; invalid
parameters raise :class:`drive.sim.errors.SimConfigError` (also a ``ValueError``) or pydantic's
``ValidationError``.
"""
