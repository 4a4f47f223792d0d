"""The bench's route planner and localization: the goal and pose messages of a run.

The obstacles come from the simulator (:class:`drive.sim.ecu.EcuEmulator`'s perception output:
perceived vehicles with a constant-velocity prediction, and the road edges as rows of static
circles). The bench adds what the car's route planner and localization publish, as the JSON
payloads of the daemon's Zenoh inputs (:mod:`drive.messages`), so that they go through
exactly the validation a message from the car's stack goes through
(:func:`drive.zenoh_inputs.parse_input`), only without the network:

- the goal (``input/goal``) is the route point ``desired_speed x horizon`` ahead of the ego's
  projection on the route: a receding goal whose distance asks for the scenario's desired
  speed at the ego's place on the route (the planner's terminal cost pulls the plan's end
  there, so the plan's speed settles at the desired one);
- the pose (``input/pose``) is the simulator's ground-truth pose (a localization without
  error).
"""

from __future__ import annotations

import json
import math

from drive.sim.scenarios import Scenario


class RouteInputs:
    """Builds the goal and pose payloads of one scenario run.

    Parameters
    ----------
    scenario
        The scenario (route and desired-speed schedule).
    horizon_s
        The planner's horizon (``horizon_steps · dt_s``).
    """

    def __init__(self, scenario: Scenario, horizon_s: float) -> None:
        if not (math.isfinite(horizon_s) and horizon_s > 0.0):
            raise ValueError(f"horizon_s: must be > 0, got {horizon_s}")
        self.scenario = scenario
        self.horizon_s = horizon_s
        self._route = scenario.route_path()

    def goal_payload(self, ego_x_m: float, ego_y_m: float, *, stamp_ns: int) -> bytes:
        """``input/goal``: the route point the desired speed reaches in one horizon."""
        s, _ = self._route.project(ego_x_m, ego_y_m)
        speed = self.scenario.desired_speed_mps(s)
        goal = self.scenario.goal_ahead(ego_x_m, ego_y_m, speed * self.horizon_s)
        return _dump(
            {
                "stamp_ns": stamp_ns,
                "x_m": goal.x_m,
                "y_m": goal.y_m,
                "theta_rad": math.remainder(goal.theta_rad, 2.0 * math.pi),
            }
        )

    @staticmethod
    def pose_payload(x_m: float, y_m: float, heading_rad: float, *, stamp_ns: int) -> bytes:
        """``input/pose``: the ego's pose."""
        return _dump({"stamp_ns": stamp_ns, "x_m": x_m, "y_m": y_m, "theta_rad": heading_rad})


def _dump(doc: dict[str, object]) -> bytes:
    return json.dumps(doc, allow_nan=False).encode()
