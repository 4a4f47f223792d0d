"""Step-response identification of the actuator time constant tau from logged drives.

Modules, in pipeline order:

- :mod:`sysid.readers`  common types and checks, input format detection
- :mod:`sysid.canlog`   CAN logs (python-can readers + a DBC, counters and checksums checked)
- :mod:`sysid.tables`   CSV/TSV tables and shared-data folders
- :mod:`sysid.steps`    segmentation into step windows, rejections with their reason
- :mod:`sysid.models`   first-order, FOPDT and SOPDT step responses and Jacobians
- :mod:`sysid.fit`      per-step fits, intervals, NRMSE, AICc, quality gate
- :mod:`sysid.summary`  pooled tau (accel, decel, all) and the model the data supports
- :mod:`sysid.tau_v`    tau against speed with cross-validated Gaussian RBFs
- :mod:`sysid.identify` the pipeline (read, segment, fit, quality gate, summary)
- :mod:`sysid.report`   ``fit.json``, ``actuator.toml``, figures, atomic writes
- :mod:`sysid.cli`      ``amdrive-sysid fit`` / ``bench``; :mod:`sysid.bench`, :mod:`sysid.synth`

Errors: :mod:`sysid.errors` (base :class:`~sysid.errors.SysidError`). ``sysid`` never imports
``drive``.
"""
