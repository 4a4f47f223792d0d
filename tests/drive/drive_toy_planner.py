"""A toy planner for the planner-runner tests (importable by the spawned worker)."""

from __future__ import annotations

import os
import time
from typing import Any


class ToyPlanner:
    """Doubles a number; sleeps when asked; raises on 'fail'; exits on 'die'."""

    def __init__(self, config: dict[str, Any]) -> None:
        if config.get("broken"):
            raise ValueError("bad planner config")
        self.scale = config.get("scale", 2)
        self.pid = os.getpid()

    def plan(self, request: Any) -> Any:
        if request == "fail":
            raise RuntimeError("solver blew up")
        if request == "die":
            os._exit(3)
        if isinstance(request, tuple) and request[0] == "sleep":
            time.sleep(request[1])
            return "slept"
        if request == "pid":
            return self.pid
        return request * self.scale


def make(config: dict[str, Any]) -> ToyPlanner:
    return ToyPlanner(config)
