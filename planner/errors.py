"""Errors raised by the planner.

Every error the planner raises derives from :class:`PlannerError`:

- :class:`PlannerInputError` (also a ``ValueError``): an input that cannot be planned with — a
  NaN state, an obstacle trajectory of the wrong length, an unknown actuator model. The CLI maps
  it to exit status 2. Pydantic's ``ValidationError`` (a ``ValueError`` too) is raised directly
  by the config and problem models and names the offending field.
- :class:`SolverError`: a QP or NLP backend could not be set up or crashed. A solve that merely
  fails (infeasible, iteration cap) is *not* an exception: it is reported in ``Plan.status``.

Foreign errors (osqp, casadi) are re-raised ``from`` the original.
"""

from __future__ import annotations


class PlannerError(Exception):
    """Base class of every error raised by :mod:`planner`."""


class PlannerInputError(PlannerError, ValueError):
    """An input the planner cannot use; the message names the field."""


class SolverError(PlannerError):
    """A solver backend failed to set up or crashed (not a mere infeasible solve)."""
