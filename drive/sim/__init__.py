"""The simulated vehicle's pure parts: plant, sensors, drive-by-wire kit, traffic, perception,
scenarios and metrics.

Nothing here does I/O or reads a clock: every function takes the time it needs (``now_ns`` or
``t_s``) and a seed, so a run is reproducible and can go faster than real time. The ECU
emulator that puts these quantities on the bus (frames through the CAN codec) and the
``amdrive sim`` / ``amdrive bench scenarios`` commands build on these modules.

Modules: ``plant`` (vehicle physics), ``sensors`` (sensor models, frame schedule), ``dbw``
(the drive-by-wire kit's state machine), ``vehicle`` (the three together, as the bus sees the
car), ``traffic`` (scripted vehicles), ``perception`` (range and occlusion, object lists),
``scenarios`` (the bench's four scenarios), ``world`` (a scenario's whole world and its
ground-truth log), ``metrics`` (run metrics from logged series), ``geometry`` (circles, paths).

The exception: ``ecu`` (with ``ecu_frames``, ``ecu_perception``, ``ecu_config``) is the ECU
emulator that does the I/O -- the simulated car on a python-can bus and its Zenoh inputs for
the daemon, stepped in lock-step or run in real time by ``amdrive sim``.

Errors: :class:`drive.sim.errors.SimError` is the base of every error raised here; invalid
parameters raise :class:`drive.sim.errors.SimConfigError` (also a ``ValueError``) or pydantic's
``ValidationError``.
"""
