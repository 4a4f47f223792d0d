"""τ of the simulated car, identified the way it is on the real one: a step test and sysid.

The planner's actuator model is the response of the car's body velocity to the commanded
velocity ``v_c``: the daemon's speed controller closed around the plant (pedal lags, dead
times, drag). :func:`identify_on_sim` measures exactly that:

1. a **step test** through the same lock-step stack as the scenarios (daemon, ``virtual`` bus,
   ECU emulator, simulated clock) on an empty straight road, with the daemon's planner
   replaced by :class:`StepPlanner`: a straight-ahead plan whose ``v_c`` follows
   :data:`STEP_SCHEDULE` (steps up and down between 6 and 20 m/s, each held
   :data:`STEP_HOLD_S`);
2. its frame log (candump, every frame) goes to ``amdrive-sysid``'s pipeline
   (:func:`sysid.identify.identify`: ``AMD_CONTROL_STATUS.SPEED_SETPOINT`` as the command, the
   mean wheel speed as the response), which fits τ per step, summarises the planner's τ and fits
   τ(v) with radial basis functions.

The ``tau-v`` model's RBF convention differs between the two packages: sysid's basis is
``exp(-½((v - c)/w)²)``, the planner's ``exp(-((v - c)/w)²)``; the same curve in the
planner's convention has width ``w·√2`` (converted here).

:func:`fixed_identification` is the documented fallback without a step test.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from drive.bench.scenarios import START_NS, ActuatorIdentification
from sysid.errors import OutputError
from sysid.files import write_atomic

#: The step test: a staircase of 1 m/s steps up from 8 to 16 m/s (the scenarios' speeds) and
#: back down, each held :data:`STEP_HOLD_S`. Small steps because that is the regime the MPC
#: commands: its bound ``a_min <= (v_c,i - v_{i-1})/dt <= a_max`` keeps ``v_c`` within 0.4-0.6
#: m/s of the body velocity, so the speed controller is never asked for a 4-6 m/s step. Large
#: steps saturate the throttle (``safety.max_throttle_pct``: about 1.8 m/s^2 on this car) and
#: measure that acceleration limit as a slow τ (1.9 s where the small-signal τ is 0.9 s), which
#: the linear first-order model cannot represent anyway. Holds of 5 s are > 5 τ of the loop.
STEP_HOLD_S = 5.0
STEP_START_MPS = 8.0
STEP_SPEEDS_MPS: tuple[float, ...] = (
    *(STEP_START_MPS + k for k in range(1, 9)),
    *(16.0 - k for k in range(1, 9)),
)
#: the step test's lead-in before the first step (engagement, settling)
STEP_LEAD_IN_S = 4.0
STEP_SCHEDULE: tuple[tuple[float, float], ...] = tuple(
    (STEP_LEAD_IN_S + k * STEP_HOLD_S, v) for k, v in enumerate(STEP_SPEEDS_MPS)
)

#: τ without a step test: the ``[planner.actuator]`` default of ``deploy/actuator.toml``
FIXED_TAU_S = 0.45

#: what the step test's result depends on besides its schedule: the stack's source, the
#: vehicle's CAN database and the deployment defaults (a change to any re-runs the test)
_STEP_TEST_SOURCES: tuple[tuple[str, str], ...] = (
    ("can_dbc", "*.py"),
    ("can_dbc", "*.dbc"),
    ("drive", "*.py"),
    ("planner", "*.py"),
    ("sysid", "*.py"),
    ("deploy", "*.toml"),
)
#: the libraries whose versions are part of the step test's inputs (its numbers and its frames)
_STEP_TEST_LIBRARIES = ("numpy", "scipy", "osqp", "python-can", "cantools", "pydantic")


def fixed_identification() -> ActuatorIdentification:
    """τ = :data:`FIXED_TAU_S` (``deploy/actuator.toml``), not identified on the simulated
    car; ``tau-v`` then has a flat curve (every weight 0, offset τ)."""
    return ActuatorIdentification(
        tau_s=FIXED_TAU_S,
        tau_v={
            "speed_centres_mps": [5.0, 12.5, 20.0],
            "tau_weights_s": [0.0, 0.0, 0.0],
            "rbf_width_mps": 5.0,
            "tau_offset_s": FIXED_TAU_S,
        },
        source="fixed: deploy/actuator.toml default, not identified on the simulated car",
    )


def commanded_speed_mps(
    t_s: float,
    schedule: Sequence[tuple[float, float]] | None = None,
    start_mps: float = STEP_START_MPS,
) -> float:
    """The step test's ``v_c`` at ``t_s`` after the start (``schedule``: ``(t_s, v)`` steps,
    default :data:`STEP_SCHEDULE`; ``start_mps`` before the first)."""
    v = start_mps
    for t0, speed in STEP_SCHEDULE if schedule is None else schedule:
        if t_s >= t0:
            v = speed
    return v


class StepPlanner:
    """A planner for the step test: straight ahead from the current pose, ``v_c`` by the
    schedule, the body velocity predicted by the first-order model with :data:`FIXED_TAU_S`
    (the speed controller follows ``v_c``; the predicted ``v`` only shapes its feed-forward).

    ``schedule`` is ``(t_s, v_c)`` steps after ``origin_ns`` (``None``: the first request's
    stamp; default :data:`STEP_SCHEDULE`), ``start_mps`` the ``v_c`` before the first step.
    """

    def __init__(
        self,
        section: Mapping[str, Any],
        *,
        schedule: Sequence[tuple[float, float]] | None = None,
        start_mps: float = STEP_START_MPS,
        origin_ns: int | None = START_NS,
    ) -> None:
        n = int(section.get("horizon_steps", 50))
        self.n = n
        self.dt_s = float(section.get("dt_s", 0.1))
        self.schedule = tuple(STEP_SCHEDULE if schedule is None else schedule)
        self.start_mps = float(start_mps)
        self.origin_ns = origin_ns

    def plan(self, request: Any) -> Any:
        from planner import Plan

        n, dt = self.n, self.dt_s
        ego = request.ego
        if self.origin_ns is None:
            self.origin_ns = int(request.stamp_ns)
        t0_s = (request.stamp_ns - self.origin_ns) / 1e9
        t = np.arange(n + 1, dtype=np.float64) * dt
        v_cmd = np.array(
            [
                commanded_speed_mps(t0_s + (k + 1) * dt, self.schedule, self.start_mps)
                for k in range(n)
            ]
        )
        m = math.exp(-dt / FIXED_TAU_S)
        v = np.empty(n + 1)
        v[0] = ego["v_mps"]
        for k in range(n):
            v[k + 1] = m * v[k] + (1.0 - m) * v_cmd[k]
        s = np.concatenate([[0.0], np.cumsum(v[1:] * dt)])
        th = float(ego["theta_rad"])
        zeros = np.zeros(n + 1)
        return Plan(
            t_s=t,
            x_m=ego["x_m"] + s * math.cos(th),
            y_m=ego["y_m"] + s * math.sin(th),
            theta_rad=np.full(n + 1, th),
            theta_dot_radps=zeros,
            v_mps=v,
            theta_ddot_radps2=np.zeros(n),
            v_cmd_mps=v_cmd,
            status="solved",
            iterations_angular=0,
            iterations_velocity=0,
            solve_time_s=0.0,
            max_violation_m=0.0,
            max_bound_violation=0.0,
            solver="step-test",
        )


def make_step_planner(section: Mapping[str, Any]) -> StepPlanner:
    """The daemon's planner factory of the step test (``drive.bench.actuator_id:...``)."""
    return StepPlanner(section)


def step_test_log(out_dir: Path, *, progress: Callable[[float, float], None] | None = None) -> Path:
    """Run the step test through the stack; return its frame log (candump).
    ``progress(done_s, total_s)`` is called with the simulated time, about once a second."""
    from drive.bench.scenarios import run_lockstep
    from drive.sim.scenarios import build_scenario

    duration = STEP_SCHEDULE[-1][0] + STEP_HOLD_S
    base = build_scenario(
        "sudden-braking",
        overrides={
            "duration_s": duration,
            "ego_speed_mps": STEP_START_MPS,
            "goal_distance_m": 2000.0,
        },
    )
    scenario = base.model_copy(update={"name": "step-test", "traffic": (), "speed_step": None})
    run = run_lockstep(
        scenario,
        {"model": "first-order", "tau_s": FIXED_TAU_S},
        out_dir=out_dir,
        stem="step-test",
        latency_s=0.0,
        planner_factory="drive.bench.actuator_id:make_step_planner",
        on_step=None if progress is None else _every_second(progress, duration),
        # sysid's input, stamped from the test's start: float seconds near 0 keep every
        # microsecond the log holds (near 1.8e9 s they are 0.24 us apart)
        log_epoch_ns=0,
    )
    return run.log_path


def _every_second(
    progress: Callable[[float, float], None], total_s: float
) -> Callable[[Any, Any, int], None]:
    """A lock-step ``on_step`` hook calling ``progress`` at each whole simulated second."""
    state = {"next_s": 1}

    def on_step(_daemon: Any, _ecu: Any, now_ns: int) -> None:
        done_s = (now_ns - START_NS) / 1e9
        if done_s >= state["next_s"]:
            state["next_s"] = int(done_s) + 1
            progress(min(done_s, total_s), total_s)

    return on_step


def default_cache_dir() -> Path:
    """Where identifications are kept across campaigns: ``$AMDRIVE_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/amdrive``, else ``~/.cache/amdrive``."""
    if os.environ.get("AMDRIVE_CACHE_DIR"):
        return Path(os.environ["AMDRIVE_CACHE_DIR"])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "amdrive"


def step_test_key() -> str:
    """The content hash of the step test's inputs: its schedule, the fallback τ it runs
    with, the interpreter's version and those of the libraries the stack computes with, and
    every file of :data:`_STEP_TEST_SOURCES` (name and bytes; a folder that is not there, as
    ``deploy/`` in an installed wheel, is named as missing). Equal keys give the same
    identification."""
    from importlib import metadata

    root = Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    versions: dict[str, str | None] = {}
    for dist in _STEP_TEST_LIBRARIES:
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    head = {
        "schedule": [list(step) for step in STEP_SCHEDULE],
        "start_mps": STEP_START_MPS,
        "fixed_tau_s": FIXED_TAU_S,
        "python": sys.version,
        "libraries": versions,
        "missing": sorted({f for f, _ in _STEP_TEST_SOURCES if not (root / f).is_dir()}),
    }
    digest.update(json.dumps(head, sort_keys=True).encode())
    for folder, pattern in _STEP_TEST_SOURCES:
        for path in sorted((root / folder).rglob(pattern)):
            digest.update(str(path.relative_to(root)).encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    return digest.hexdigest()


def _cached(path: Path, key: str) -> ActuatorIdentification | None:
    """The identification recorded in ``path`` for ``key``; ``None`` if absent, unreadable
    or of other inputs."""
    try:
        doc = json.loads(path.read_text())
        if not isinstance(doc, dict) or doc.get("key") != key:
            return None
        tau_s, tau_v = float(doc["tau_s"]), doc["tau_v"]
        if not (math.isfinite(tau_s) and tau_s > 0.0 and isinstance(tau_v, dict)):
            return None  # not a record this function wrote: identify again
        return ActuatorIdentification(tau_s=tau_s, tau_v=dict(tau_v), source=str(doc["source"]))
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError, RecursionError):
        return None


def identify_on_sim(
    out_dir: Path,
    *,
    log: Callable[[str], None] = lambda m: print(m, file=sys.stderr),
    cache_dir: Path | None = None,
    progress: Callable[[float, float], None] | None = None,
) -> ActuatorIdentification:
    """Step test on the simulated car and sysid's fit of τ and τ(v) (see the module docstring).

    The result is written to ``out_dir/identification.json`` and kept in ``cache_dir``
    (default :func:`default_cache_dir`) under :func:`step_test_key`: a later call with the
    same inputs, in any output folder, reuses it instead of running the test again.
    ``progress(done_s, total_s)`` follows the step test's simulated time.

    Raises
    ------
    sysid.errors.SysidError
        No usable step in the log (the message says why).
    """
    from sysid.identify import identify, read_inputs

    key = step_test_key()
    record = out_dir / "identification.json"
    kept = (cache_dir or default_cache_dir()) / f"identification-{key[:24]}.json"
    for path in (record, kept):
        hit = _cached(path, key)
        if hit is not None:
            log(f"reusing {path}: the same step test inputs (delete it to identify again)")
            if path != record:
                out_dir.mkdir(parents=True, exist_ok=True)
                write_atomic(record, path.read_bytes())
            return hit
    path = step_test_log(out_dir, progress=progress)
    ident = identify(read_inputs([path], progress=False))
    planner_part = ident.summary.get("planner", {})
    tau_s = float(planner_part["tau_s"])
    tv = ident.tau_v
    if tv.usable and len(tv.speed_centres_mps) > 0:
        tau_v: dict[str, Any] = {
            "speed_centres_mps": [float(c) for c in tv.speed_centres_mps],
            "tau_weights_s": [float(w) for w in tv.tau_weights_s],
            "rbf_width_mps": float(tv.rbf_width_mps),
            "tau_offset_s": float(tv.tau_offset_s),
        }
        curve = "tau(v) fitted"
    else:
        # cross-validation chose a constant (no centres), or no curve could be fitted: the
        # tau-v model is then flat, at the constant sysid chose, else at the planner's tau
        flat = float(tv.tau_offset_s) if tv.usable and math.isfinite(tv.tau_offset_s) else tau_s
        tau_v = dict(fixed_identification().tau_v)
        tau_v["tau_offset_s"] = flat
        curve = (
            f"tau(v): a constant {flat:.3f} s predicts held-out steps best (tau-v is flat)"
            if tv.usable
            else f"no tau(v) curve ({tv.reason}): tau-v flat at tau"
        )
    log(
        f"sysid on {path.name}: {len(ident.fits)} steps fitted, {len(ident.rejected)} rejected; "
        f"planner tau {tau_s:.3f} s; {curve}"
    )
    result = ActuatorIdentification(
        tau_s=tau_s,
        tau_v=tau_v,
        source=f"sysid fit of a simulated step test ({len(ident.fits)} steps, {path})",
    )
    doc = {
        "key": key,
        "schedule": [list(step) for step in STEP_SCHEDULE],
        "tau_s": tau_s,
        "tau_v": tau_v,
        "source": result.source,
        "summary": _jsonable(ident.summary),
    }
    text = json.dumps(doc, indent=2) + "\n"
    write_atomic(record, text)
    try:
        kept.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(kept, text)
    except (OSError, OutputError) as e:  # the result stands; only its reuse is lost
        log(f"warning: identification not kept for reuse: {e}")
    return result


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float | int | str | bool) or obj is None:
        return obj if not (isinstance(obj, float) and not math.isfinite(obj)) else None
    return str(obj)
