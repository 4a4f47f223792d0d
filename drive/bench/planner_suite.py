"""The planner benchmark suite: AM vs joint SCP vs IPOPT on a fixed, seeded set of scenes.

For every scenario a closed-loop receding-horizon run of AM (warm-started) produces the
sequence of problem instances (ego state, goal, predicted obstacles at every tick; the plant
between ticks is the planner's own model driven by the first input of a good plan, and after a
failed solve the daemon's fallback: the last good plan shifted, then a controlled stop). Every
solver then solves *the same instances* twice: **cold** (each tick from the scene's cold guess,
a straight line at the current speed except on the curved road, see ``Scenario.cold_guess``) and
**warm** (each tick from its own previous plan shifted by one tick). Costs are compared on
identical problems; IPOPT solves the exact NLP and is the reference for the cost gap.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from planner import (
    EgoState,
    Goal,
    MpcPlanner,
    Plan,
    PlannerConfig,
    RoadEdge,
    constant_velocity_obstacle,
)
from planner.models import rollout
from planner.mpc import shift_inputs, warm_guess
from planner.problem import AnyObstacle
from planner.reference import ReferenceSolver

LANE_WIDTH_M = 3.5
SEED = 20240611


@dataclass(frozen=True)
class Vehicle:
    """Another vehicle moving at constant velocity along a straight line."""

    x_m: float
    y_m: float
    theta_rad: float
    speed_mps: float

    def at(self, t_s: float) -> tuple[float, float]:
        return (
            self.x_m + self.speed_mps * t_s * math.cos(self.theta_rad),
            self.y_m + self.speed_mps * t_s * math.sin(self.theta_rad),
        )


@dataclass(frozen=True)
class Scenario:
    """A scene: ego start, desired speed and lane, other vehicles, road edges."""

    name: str
    ego: EgoState
    speed_des_mps: float
    lane_y_m: float
    vehicles: tuple[Vehicle, ...] = ()
    edges: tuple[RoadEdge, ...] = ()
    curve_radius_m: float | None = None  # lane centre is a left curve of this radius
    # cold start of every solver on this scene (``solver.cold_guess``): the straight roads use
    # the brief's straight line at the current speed; the curved road the arc through the goal
    # (on the lane centre), since a straight line leaves the road within the horizon
    cold_guess: Literal["straight", "goal_arc"] = "straight"

    def config(self, base: PlannerConfig) -> PlannerConfig:
        """``base`` with this scene's cold guess, no second cold start, always warm, no deadline.

        The MPC's retries of a failed cold start from the braking guess
        (``solver.cold_retry_braking``) and of a failed warm start from the cold guess
        (``solver.warm_retry_cold``) and its extra guesses are off: every solver, IPOPT
        too, gets the one guess, so the benchmark compares solvers, not numbers of attempts.
        The SCPs' head-on guesses (``solver.head_on_guesses``) stay on: they are the SCP's
        answer, on its own state, to a saddle it cannot leave (IPOPT's second-order steps
        leave it), and their solves count in the tick's time and iterations.
        The MPC's check that the car is still on the previous plan (``solver.warm_start_max_*``)
        is off as well: warm mode warm-starts every tick from the previous plan, as
        :func:`run_ipopt` does (the suite's closed loop leaves its plans in the controlled
        stop). The deadline is off: the benchmark measures whole solves (the closed-loop bench
        measures the deadline).
        """
        solver = base.solver.model_copy(
            update={
                "cold_guess": self.cold_guess,
                "cold_retry_braking": False,
                "warm_retry_cold": False,
                "extra_guesses": (),
                "deadline_s": None,
                "warm_start_max_speed_error_mps": math.inf,
                "warm_start_max_position_error_m": math.inf,
            }
        )
        return base.model_copy(update={"solver": solver})

    def goal(self, ego: EgoState, horizon_s: float) -> Goal:
        """Terminal goal: the lane centre one horizon ahead at the desired speed."""
        ahead = self.speed_des_mps * horizon_s
        if self.curve_radius_m is None:
            return Goal(x_m=ego.x_m + ahead, y_m=self.lane_y_m, theta_rad=0.0)
        r = self.curve_radius_m
        # arc around (0, r): angle of the ego's projection, then advance by ahead / r
        phi = math.atan2(ego.x_m, r - ego.y_m) + ahead / r
        return Goal(x_m=r * math.sin(phi), y_m=r - r * math.cos(phi), theta_rad=phi)

    def obstacles(self, t_s: float, config: PlannerConfig) -> list[AnyObstacle]:
        out: list[AnyObstacle] = []
        for veh in self.vehicles:
            x, y = veh.at(t_s)
            out.append(
                constant_velocity_obstacle(
                    x,
                    y,
                    veh.theta_rad,
                    veh.speed_mps,
                    n_steps=config.horizon_steps,
                    dt_s=config.dt_s,
                )
            )
        out.extend(self.edges)
        return out


def _straight_edges(length_m: float) -> tuple[RoadEdge, ...]:
    xs = [-20.0, length_m]
    right = RoadEdge(x_m=xs, y_m=[-LANE_WIDTH_M / 2] * 2, road_side="left")
    left = RoadEdge(x_m=xs, y_m=[1.5 * LANE_WIDTH_M] * 2, road_side="right")
    return right, left


def _curved_edges(radius_m: float, arc_m: float) -> tuple[RoadEdge, ...]:
    phi = np.linspace(-20.0 / radius_m, arc_m / radius_m, 200)
    out = []
    sides: tuple[tuple[float, Literal["left", "right"]], ...] = (
        (-LANE_WIDTH_M / 2, "left"),
        (1.5 * LANE_WIDTH_M, "right"),
    )
    for offset, side in sides:
        r = radius_m - offset
        out.append(RoadEdge(x_m=r * np.sin(phi), y_m=radius_m - r * np.cos(phi), road_side=side))
    return tuple(out)


def scenarios() -> list[Scenario]:
    """The fixed suite (positions jittered by a seeded generator so it is not hand-tuned).

    Gaps to slower lead vehicles leave room to brake: with the paper's acceleration bound on
    ``(v_c,i - v_{i-1})/Δt`` and a first-order actuator (τ = 0.45 s) the body decelerates by at
    most about 1.3 m/s² over a step, so closer leads make the problem infeasible for every
    solver unless it changes lanes.
    """
    rng = np.random.default_rng(SEED)

    def j(scale: float = 1.0) -> float:
        return float(rng.uniform(-scale, scale))

    lane2 = LANE_WIDTH_M
    return [
        Scenario("straight_0", EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=10), 15.0, 0.0),
        Scenario(
            "straight_1",
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=13),
            15.0,
            0.0,
            vehicles=(Vehicle(40 + j(2), 0.0, 0.0, 10.0 + j()),),
        ),
        Scenario(
            "straight_3",
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=13),
            15.0,
            0.0,
            vehicles=(
                Vehicle(35 + j(2), 0.0, 0.0, 11.0 + j()),
                Vehicle(-8 + j(2), lane2, 0.0, 16.0 + j()),
                Vehicle(45 + j(2), lane2, 0.0, 13.0 + j()),
            ),
            edges=_straight_edges(400),
        ),
        Scenario(
            "lane_change_slow",
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=12),
            14.0,
            lane2,
            vehicles=(Vehicle(35 + j(2), 0.0, 0.0, 7.0 + j()),),
            edges=_straight_edges(400),
        ),
        Scenario(
            "overtake_oncoming",
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=11),
            14.0,
            0.0,
            vehicles=(
                Vehicle(35 + j(2), 0.0, 0.0, 6.0 + j()),
                Vehicle(150 + j(5), lane2, math.pi, 10.0 + j()),
            ),
            edges=_straight_edges(400),
        ),
        Scenario(
            "curved_edges",
            EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=10),
            12.0,
            0.0,
            edges=_curved_edges(80.0, 260.0),
            curve_radius_m=80.0,
            cold_guess="goal_arc",
        ),
    ]


@dataclass
class Instance:
    """One tick's problem."""

    ego: EgoState
    goal: Goal
    obstacles: list[AnyObstacle]
    stamp_s: float


#: the daemon's fallback (``drive.config`` safety defaults): follow the last good plan shifted
#: in time for at most this long, then a controlled stop at ``STOP_DECEL_MPS2``, steering held
FALLBACK_HORIZON_S = 1.0
STOP_DECEL_MPS2 = 3.0


@dataclass
class ClosedLoopStats:
    """How the simulated car was driven: by fresh plans, the fallback or the controlled stop."""

    planned: int = 0
    fallback: int = 0
    stopping: int = 0


def closed_loop(
    scenario: Scenario,
    config: PlannerConfig,
    ticks: int,
    stats: ClosedLoopStats | None = None,
) -> list[Instance]:
    """Run AM warm in closed loop and record every tick's problem.

    The car executes a plan only when it is ``ok``; otherwise it does what the daemon does
    (:mod:`drive.safety`): it follows the last good plan shifted by its age for at most
    ``FALLBACK_HORIZON_S``, then brakes at ``STOP_DECEL_MPS2`` with the steering (curvature)
    held (the brake is the DBW kit's, not the planner's actuator model).
    """
    planner = MpcPlanner(config, "am")
    stats = ClosedLoopStats() if stats is None else stats
    dt = config.dt_s
    horizon_s = config.horizon_steps * dt
    ego = scenario.ego
    out = []
    good: Plan | None = None
    good_stamp = 0.0
    for tick in range(ticks):
        t = tick * dt
        goal = scenario.goal(ego, horizon_s)
        obstacles = scenario.obstacles(t, config)
        out.append(Instance(ego, goal, obstacles, t))
        plan = planner.plan(ego, goal, obstacles, stamp_s=t)
        if plan.ok:
            good, good_stamp = plan, t
        age = t - good_stamp
        if good is not None and age < FALLBACK_HORIZON_S - 1e-9:
            stats.planned += plan.ok
            stats.fallback += not plan.ok
            theta_ddot, v_cmd = shift_inputs(good, age, dt)
            traj = rollout(ego.as_tuple(), theta_ddot[:1], v_cmd[:1], planner.actuator, dt)
            ego = EgoState(
                x_m=float(traj.x_m[1]),
                y_m=float(traj.y_m[1]),
                theta_rad=float(traj.theta_rad[1]),
                theta_dot_radps=float(traj.theta_dot_radps[1]),
                v_mps=max(float(traj.v_mps[1]), 0.0),
            )
        else:
            stats.stopping += 1
            v_next = max(ego.v_mps - STOP_DECEL_MPS2 * dt, 0.0)
            v_mid = 0.5 * (ego.v_mps + v_next)
            curvature = ego.theta_dot_radps / ego.v_mps if ego.v_mps > 0.1 else 0.0
            theta = ego.theta_rad + curvature * v_mid * dt
            ego = EgoState(
                x_m=ego.x_m + v_mid * dt * math.cos(theta),
                y_m=ego.y_m + v_mid * dt * math.sin(theta),
                theta_rad=theta,
                theta_dot_radps=curvature * v_next,
                v_mps=v_next,
            )
    return out


@dataclass
class Run:
    """One solver on one scenario in one mode."""

    plans: list[Plan] = field(default_factory=list)
    #: per tick the guess the solve started from (``None``: the scene's cold guess) and the
    #: previous command it assumed: what IPOPT is given for the same-guess comparison
    guesses: list[tuple[tuple[Any, Any] | None, float | None]] = field(default_factory=list)

    def times_ms(self) -> list[float]:
        return [p.solve_time_s * 1e3 for p in self.plans]


def run_mpc(
    solver: str, config: PlannerConfig, instances: Sequence[Instance], *, warm: bool
) -> Run:
    planner = MpcPlanner(config, "am" if solver == "am" else "joint")
    run = Run()
    for inst in instances:
        start = planner.warm_guess(inst.ego, inst.stamp_s) if warm else None
        run.guesses.append((None, None) if start is None else start)
        run.plans.append(
            planner.plan(inst.ego, inst.goal, inst.obstacles, stamp_s=inst.stamp_s, warm_start=warm)
        )
    return run


def run_ipopt(
    ref: ReferenceSolver, planner: MpcPlanner, instances: Sequence[Instance], *, warm: bool
) -> Run:
    """IPOPT in closed chain: warm mode starts each tick from its own previous plan shifted
    and re-aligned as :meth:`MpcPlanner.warm_guess` does for AM and the joint SCP, and from its
    previous multipliers shifted alike."""
    run = Run()
    prev: Plan | None = None
    prev_stamp = 0.0
    dt = planner.config.dt_s
    for inst in instances:
        guess = None
        v_prev = None
        shift = None
        if warm and prev is not None:
            elapsed = inst.stamp_s - prev_stamp
            start = warm_guess(planner.config, prev, prev_stamp, inst.ego, inst.stamp_s)
            if start is not None:
                guess, v_prev = start
                shift = round(elapsed / dt)
        scene = planner.scene(inst.ego, inst.goal, inst.obstacles, v_prev)
        plan = ref.solve(scene, guess, shift_steps=shift)
        run.plans.append(plan)
        run.guesses.append((guess, v_prev))
        if plan.ok or prev is None:
            prev, prev_stamp = plan, inst.stamp_s
    return run


def run_ipopt_from(
    ref: ReferenceSolver, planner: MpcPlanner, instances: Sequence[Instance], run: Run
) -> Run:
    """IPOPT on every tick from the very guess another solver's run started from (primal only:
    that guess is not IPOPT's own chain, so it has no multipliers for it)."""
    out = Run()
    for inst, (guess, v_prev) in zip(instances, run.guesses, strict=True):
        scene = planner.scene(inst.ego, inst.goal, inst.obstacles, v_prev)
        out.plans.append(ref.solve(scene, guess))
        out.guesses.append((guess, v_prev))
    return out


def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def _mode_stats(plans: Sequence[Plan]) -> dict[str, Any]:
    """Times, iterations, where the time went, statuses and violations of some plans."""
    times = [p.solve_time_s * 1e3 for p in plans]
    qp = [p.qp_time_s * 1e3 for p in plans]
    build = [p.build_time_s * 1e3 for p in plans]
    return {
        "p50_ms": _pct(times, 50),
        "p99_ms": _pct(times, 99),
        "mean_ms": float(np.mean(times)),
        "max_ms": float(np.max(times)),
        "iterations_mean": float(np.mean([p.iterations for p in plans])),
        "qp_solves_mean": float(np.mean([p.qp_solves for p in plans])),
        # where the time goes: in the QP solver, building the condensed QPs, the rest
        "qp_solve_ms_mean": float(np.mean(qp)),
        "qp_build_ms_mean": float(np.mean(build)),
        "python_ms_mean": float(np.mean(times) - np.mean(qp) - np.mean(build)),
        "solves": len(plans),
        "ok": sum(p.ok for p in plans),
        "statuses": _counts(p.status for p in plans),
        "max_violation_m": max(p.max_violation_m for p in plans),
        "max_violation_ok_m": max((p.max_violation_m for p in plans if p.ok), default=0.0),
    }


def summarize(
    runs: dict[str, dict[str, list[Run]]], same_guess: dict[str, list[Run]]
) -> dict[str, Any]:
    """Per-solver statistics over all scenarios.

    ``same_guess[solver]``: per scene, IPOPT from every guess that solver's warm run started
    from (the gap of the solver's method, without the drift of its own warm chain).
    """
    out: dict[str, Any] = {}
    ref_warm = [p for r in runs["ipopt"]["warm"] for p in r.plans]
    ref_cold = [p for r in runs["ipopt"]["cold"] for p in r.plans]
    for solver, modes in runs.items():
        entry: dict[str, Any] = {}
        all_plans: list[Plan] = []
        for mode in ("cold", "warm"):
            plans = [p for r in modes[mode] for p in r.plans]
            all_plans += plans
            entry[mode] = _mode_stats(plans)
            ref = ref_warm if mode == "warm" else ref_cold
            entry[mode].update(_gap(plans, ref))
        entry["iterations_mean"] = float(np.mean([p.iterations for p in all_plans]))
        entry["iterations_mean_warm"] = entry["warm"]["iterations_mean"]
        entry["iterations_mean_cold"] = entry["cold"]["iterations_mean"]
        entry["cost_gap_pct"] = entry["warm"]["cost_gap_pct"]
        if solver in same_guess:
            warm = [p for r in modes["warm"] for p in r.plans]
            ref_same = [p for r in same_guess[solver] for p in r.plans]
            entry["cost_gap_same_guess_pct"] = _gap(warm, ref_same)["cost_gap_pct"]
        else:
            entry["cost_gap_same_guess_pct"] = 0.0
        # over every returned plan, failed ones included (a daemon would not execute those)
        entry["max_violation_m"] = max(p.max_violation_m for p in all_plans)
        entry["max_violation_ok_m"] = max(
            (p.max_violation_m for p in all_plans if p.ok), default=0.0
        )
        entry["max_bound_violation"] = max(p.max_bound_violation for p in all_plans)
        out[solver] = entry
    return out


def _counts(items: Any) -> dict[str, int]:
    counts: dict[str, int] = {}
    for item in items:
        counts[item] = counts.get(item, 0) + 1
    return counts


def _gap(plans: Sequence[Plan], ref: Sequence[Plan]) -> dict[str, float]:
    """Cost gap vs IPOPT on the instances both solved: aggregate and per-instance median."""
    pairs = [(p.cost, r.cost) for p, r in zip(plans, ref, strict=True) if p.ok and r.ok]
    if not pairs:
        return {"cost_gap_pct": float("nan"), "cost_gap_median_pct": float("nan"), "compared": 0}
    cost = np.array(pairs)
    aggregate = 100.0 * (cost[:, 0].sum() - cost[:, 1].sum()) / max(cost[:, 1].sum(), 1e-9)
    per = 100.0 * (cost[:, 0] - cost[:, 1]) / np.maximum(np.abs(cost[:, 1]), 1e-6)
    return {
        "cost_gap_pct": float(aggregate),
        "cost_gap_median_pct": float(np.median(per)),
        "compared": len(pairs),
    }


def run_suite(
    *,
    ticks: int = 50,
    names: Sequence[str] | None = None,
    log: Callable[[str], None] = print,
    config: PlannerConfig | None = None,
) -> dict[str, Any]:
    """Run the whole suite; returns the JSON document."""
    config = PlannerConfig() if config is None else config
    suite = [s for s in scenarios() if names is None or s.name in names]
    runs: dict[str, dict[str, list[Run]]] = {
        s: {"cold": [], "warm": []} for s in ("am", "joint", "ipopt")
    }
    same_guess: dict[str, list[Run]] = {"am": [], "joint": []}
    problems = []
    refs: dict[str, ReferenceSolver] = {}
    t0 = time.perf_counter()
    for scenario in suite:
        scene_config = scenario.config(config)
        if scenario.cold_guess not in refs:  # the NLPs it builds are reused across scenes
            refs[scenario.cold_guess] = ReferenceSolver(scene_config)
        ref = refs[scenario.cold_guess]
        scene_maker = MpcPlanner(scene_config, "am")
        driven = ClosedLoopStats()
        instances = closed_loop(scenario, scene_config, ticks, driven)
        per_problem: dict[str, Any] = {
            "name": scenario.name,
            "ticks": ticks,
            "cold_guess": scenario.cold_guess,
            "closed_loop": dataclasses.asdict(driven),
        }
        for solver in ("am", "joint", "ipopt"):
            per_problem[solver] = {}
            for mode in ("cold", "warm"):
                warm = mode == "warm"
                if solver == "ipopt":
                    run = run_ipopt(ref, scene_maker, instances, warm=warm)
                else:
                    run = run_mpc(solver, scene_config, instances, warm=warm)
                runs[solver][mode].append(run)
                times = run.times_ms()
                per_problem[solver][mode] = {
                    "p50_ms": _pct(times, 50),
                    "p99_ms": _pct(times, 99),
                    "iterations_mean": float(np.mean([p.iterations for p in run.plans])),
                    "qp_solves_mean": float(np.mean([p.qp_solves for p in run.plans])),
                    "cost_total": float(sum(p.cost for p in run.plans)),
                    "ok": sum(p.ok for p in run.plans),
                    "max_violation_m": max(p.max_violation_m for p in run.plans),
                }
        for solver in ("am", "joint"):
            # the gap per scene (the aggregate is the overtake's), and from the same guesses
            for mode in ("cold", "warm"):
                ref_plans = runs["ipopt"][mode][-1].plans
                per_problem[solver][mode].update(_gap(runs[solver][mode][-1].plans, ref_plans))
            same = run_ipopt_from(ref, scene_maker, instances, runs[solver]["warm"][-1])
            same_guess[solver].append(same)
            gap = _gap(runs[solver]["warm"][-1].plans, same.plans)["cost_gap_pct"]
            per_problem[solver]["warm"]["cost_gap_same_guess_pct"] = gap
        problems.append(per_problem)
        log(f"  {scenario.name}: done ({time.perf_counter() - t0:.0f} s)")
    return {
        "config": {
            "horizon_steps": config.horizon_steps,
            "dt_s": config.dt_s,
            "ticks_per_problem": ticks,
            "actuator": config.actuator.model_dump(),
            "solver": config.solver.model_dump(),
            "threads": 1,
        },
        "solvers": summarize(runs, same_guess),
        "problems": problems,
        "wall_time_s": time.perf_counter() - t0,
    }


def format_table(doc: dict[str, Any]) -> str:
    """A plain-text table of the per-solver summary."""
    head = (
        f"{'solver':<7}{'cold p50':>10}{'cold p99':>10}{'warm p50':>10}{'warm p99':>10}"
        f"{'it cold':>9}{'it warm':>9}{'QPs warm':>10}{'gap %':>8}{'same %':>8}"
        f"{'viol ok m':>11}{'viol all m':>12}{'ok':>9}"
    )
    lines = [head, "-" * len(head)]
    for name, s in doc["solvers"].items():
        ok = s["cold"]["ok"] + s["warm"]["ok"]
        total = s["cold"]["solves"] + s["warm"]["solves"]
        lines.append(
            f"{name:<7}{s['cold']['p50_ms']:>10.2f}{s['cold']['p99_ms']:>10.2f}"
            f"{s['warm']['p50_ms']:>10.2f}{s['warm']['p99_ms']:>10.2f}"
            f"{s['iterations_mean_cold']:>9.2f}{s['iterations_mean_warm']:>9.2f}"
            f"{s['warm']['qp_solves_mean']:>10.2f}"
            f"{s['cost_gap_pct']:>8.2f}{s['cost_gap_same_guess_pct']:>8.2f}"
            f"{s['max_violation_ok_m']:>11.4f}{s['max_violation_m']:>12.4f}"
            f"{f'{ok}/{total}':>9}"
        )
    lines.append(
        "times in ms (the whole tick); gap = warm cost vs IPOPT warm on the same instances,"
        " each from its own chain; same = vs IPOPT from the very guess the solver started from;"
        " viol = largest collision penetration of the solved plans (ok) and of every plan (all)"
    )
    lines.append("")
    lines.append(f"{'warm, ms a tick':<16}{'QP solve':>10}{'QP build':>10}{'rest':>10}")
    for name, s in doc["solvers"].items():
        w = s["warm"]
        lines.append(
            f"{name:<16}{w['qp_solve_ms_mean']:>10.2f}{w['qp_build_ms_mean']:>10.2f}"
            f"{w['python_ms_mean']:>10.2f}"
        )
    lines.append("means; rest = rollouts, step checks, guesses and scene (IPOPT: all in rest)")
    return "\n".join(lines)


def format_scenes(doc: dict[str, Any]) -> str:
    """Warm-started p50 (ms), plans solved and cost gaps vs IPOPT (%) per scene."""
    solvers = ("am", "joint", "ipopt")
    head = f"{'scene (warm)':<20}" + "".join(f"{s + ' p50':>11}{s + ' ok':>9}" for s in solvers)
    head += f"{'am gap %':>10}{'same %':>8}{'joint gap %':>13}{'same %':>8}"
    lines = [head, "-" * len(head)]
    for prob in doc["problems"]:
        row = f"{prob['name']:<20}"
        for s in solvers:
            warm = prob[s]["warm"]
            solved = f"{warm['ok']}/{prob['ticks']}"
            row += f"{warm['p50_ms']:>11.2f}{solved:>9}"
        am, joint = prob["am"]["warm"], prob["joint"]["warm"]
        row += f"{am['cost_gap_pct']:>10.1f}{am['cost_gap_same_guess_pct']:>8.1f}"
        row += f"{joint['cost_gap_pct']:>13.1f}{joint['cost_gap_same_guess_pct']:>8.1f}"
        lines.append(row)
    lines.append(
        "gap = summed cost vs IPOPT on the ticks both solved (each from its own chain);"
        " same = vs IPOPT from the same guesses"
    )
    return "\n".join(lines)


#: the scaling sweep: vehicles on the road and horizon lengths
SCALING_VEHICLES = (0, 1, 3, 10)
SCALING_HORIZONS = (25, 50, 100)


def traffic_scenario(n_vehicles: int) -> Scenario:
    """A straight two-lane road with ``n_vehicles`` others (seeded), ahead and behind in both
    lanes, the ego in the right lane at 13 m/s wanting 15 m/s."""
    rng = np.random.default_rng(SEED + n_vehicles)
    vehicles = []
    for k in range(n_vehicles):
        lane = LANE_WIDTH_M * (k % 2)
        x = 25.0 + 18.0 * (k // 2) + float(rng.uniform(-3.0, 3.0)) - (30.0 if k % 2 else 0.0)
        speed = (10.0 if lane == 0.0 else 14.0) + float(rng.uniform(-1.5, 1.5))
        vehicles.append(Vehicle(x, lane, 0.0, speed))
    return Scenario(
        f"traffic_{n_vehicles}",
        EgoState(x_m=0, y_m=0, theta_rad=0, v_mps=13),
        15.0,
        0.0,
        vehicles=tuple(vehicles),
        edges=_straight_edges(600),
    )


def _fit(xs: Sequence[float], ys: Sequence[float]) -> dict[str, float]:
    """Least-squares line ``y = a + b x`` and the log-log slope (the growth exponent)."""
    x, y = np.asarray(xs, dtype=float), np.asarray(ys, dtype=float)
    b, a = np.polyfit(x, y, 1)
    positive = (x > 0) & (y > 0)
    exponent = (
        float(np.polyfit(np.log(x[positive]), np.log(y[positive]), 1)[0])
        if positive.sum() >= 2
        else float("nan")
    )
    return {"intercept_ms": float(a), "slope_ms": float(b), "loglog_exponent": exponent}


def run_scaling(
    *,
    ticks: int = 30,
    log: Callable[[str], None] = print,
    config: PlannerConfig | None = None,
    vehicles: Sequence[int] = SCALING_VEHICLES,
    horizons: Sequence[int] = SCALING_HORIZONS,
) -> dict[str, Any]:
    """Warm p50/p99 of AM and the joint SCP over vehicles x horizon lengths (the same
    instances for both: a closed loop of AM on each scene), with fitted growth."""
    base = PlannerConfig() if config is None else config
    rows = []
    t0 = time.perf_counter()
    for horizon in horizons:
        for n_vehicles in vehicles:
            scenario = traffic_scenario(n_vehicles)
            scene_config = scenario.config(base.model_copy(update={"horizon_steps": horizon}))
            instances = closed_loop(scenario, scene_config, ticks)
            row: dict[str, Any] = {"horizon_steps": horizon, "vehicles": n_vehicles}
            for solver in ("am", "joint"):
                run = run_mpc(solver, scene_config, instances, warm=True)
                plans = run.plans[1:]  # the first tick is a cold start
                row[solver] = {
                    "p50_ms": _pct([p.solve_time_s * 1e3 for p in plans], 50),
                    "p99_ms": _pct([p.solve_time_s * 1e3 for p in plans], 99),
                    "iterations_mean": float(np.mean([p.iterations for p in plans])),
                    "ok": sum(p.ok for p in plans),
                    "solves": len(plans),
                }
            rows.append(row)
            log(
                f"  N={horizon} vehicles={n_vehicles}: am {row['am']['p50_ms']:.2f} ms, "
                f"joint {row['joint']['p50_ms']:.2f} ms ({time.perf_counter() - t0:.0f} s)"
            )
    growth: dict[str, Any] = {}
    for solver in ("am", "joint"):
        # growth in the vehicles at the middle horizon, in N at the middle vehicle count
        mid_n, mid_k = horizons[len(horizons) // 2], vehicles[len(vehicles) // 2]
        at_n = [r for r in rows if r["horizon_steps"] == mid_n]
        at_k = [r for r in rows if r["vehicles"] == mid_k]
        growth[solver] = {
            "horizon_steps": mid_n,
            "vehicles": mid_k,
            "vs_vehicles": _fit([r["vehicles"] for r in at_n], [r[solver]["p50_ms"] for r in at_n]),
            "vs_horizon": _fit(
                [r["horizon_steps"] for r in at_k], [r[solver]["p50_ms"] for r in at_k]
            ),
        }
    return {"ticks": ticks, "rows": rows, "growth": growth}


def format_scaling(doc: dict[str, Any]) -> str:
    """The scaling table and the fitted growth."""
    head = f"{'N':>4}{'vehicles':>10}" + "".join(
        f"{s + ' p50':>12}{s + ' p99':>12}" for s in ("am", "joint")
    )
    lines = [head, "-" * len(head)]
    for r in doc["rows"]:
        line = f"{r['horizon_steps']:>4}{r['vehicles']:>10}"
        for s in ("am", "joint"):
            line += f"{r[s]['p50_ms']:>12.2f}{r[s]['p99_ms']:>12.2f}"
        lines.append(line)
    lines.append("warm solve times in ms (the whole tick)")
    for s, g in doc["growth"].items():
        v, n = g["vs_vehicles"], g["vs_horizon"]
        lines.append(
            f"{s}: p50 = {v['intercept_ms']:.2f} + {v['slope_ms']:.2f} ms per vehicle"
            f" (N = {g['horizon_steps']}, log-log exponent {v['loglog_exponent']:.2f});"
            f" vs N at {g['vehicles']} vehicles: log-log exponent"
            f" {n['loglog_exponent']:.2f} ({n['slope_ms']:.3f} ms per step)"
        )
    return "\n".join(lines)


def compare_qp_solvers(
    *, ticks: int = 20, names: Sequence[str] | None = None, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Every QP of AM's warm runs on the suite, solved by DAQP and by OSQP: time per layer
    and how far OSQP's answer is from DAQP's (the exact active-set optimum)."""
    import planner.am as am_module
    from planner.qp import solve_qp

    captured: list[tuple[str, Any]] = []
    build_angular, build_velocity = am_module.AngularLayer.build, am_module.VelocityLayer.build

    def keep(layer: str, build: Callable[..., Any]) -> Callable[..., Any]:
        def wrapped(self: Any, *args: Any, **kwargs: Any) -> Any:
            out = build(self, *args, **kwargs)
            captured.append((layer, out.qp))
            return out

        return wrapped

    config = PlannerConfig()
    am_module.AngularLayer.build = keep("angular", build_angular)  # type: ignore[method-assign]
    am_module.VelocityLayer.build = keep("velocity", build_velocity)  # type: ignore[method-assign]
    try:
        for scenario in (s for s in scenarios() if names is None or s.name in names):
            scene_config = scenario.config(config)
            instances = closed_loop(scenario, scene_config, ticks)
            run_mpc("am", scene_config, instances, warm=True)
    finally:
        am_module.AngularLayer.build = build_angular  # type: ignore[method-assign]
        am_module.VelocityLayer.build = build_velocity  # type: ignore[method-assign]
    daqp_settings = config.solver
    osqp_settings = config.solver.model_copy(update={"qp_solver": "osqp"})
    out: dict[str, Any] = {}
    for layer in ("angular", "velocity"):
        qps = [qp for name, qp in captured if name == layer]
        # cold: the warm active set belongs to the run that captured them, not to this one
        qps = [dataclasses.replace(qp, sense=None) for qp in qps]
        daqp = [solve_qp(qp, daqp_settings) for qp in qps]
        osqp = [solve_qp(qp, osqp_settings) for qp in qps]
        both = [(d, o) for d, o in zip(daqp, osqp, strict=True) if d.ok and o.ok]
        out[layer] = {
            "qps": len(qps),
            "rows_mean": float(np.mean([qp.m for qp in qps])) if qps else float("nan"),
            "daqp_ms_p50": _pct([r.solve_time_s * 1e3 for r in daqp], 50),
            "osqp_ms_p50": _pct([r.solve_time_s * 1e3 for r in osqp], 50),
            "daqp_solved": sum(r.ok for r in daqp),
            "osqp_solved": sum(r.ok for r in osqp),
            "max_abs_difference": max(
                (float(np.max(np.abs(d.x - o.x))) for d, o in both), default=float("nan")
            ),
            "objective_gap_max": max(
                (abs(o.objective - d.objective) / max(abs(d.objective), 1e-9) for d, o in both),
                default=float("nan"),
            ),
        }
        log(
            f"  {layer}: {len(qps)} QPs ({out[layer]['rows_mean']:.0f} rows), DAQP p50 "
            f"{out[layer]['daqp_ms_p50']:.3f} ms, OSQP p50 {out[layer]['osqp_ms_p50']:.3f} ms"
        )
    return out
