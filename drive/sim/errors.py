"""Errors of the simulator.

``SimError`` (a :class:`drive.errors.DriveError`) is the base of every error the simulator
raises; ``SimConfigError`` (also a ``ValueError``, so the CLI exits with status 2) is raised
for invalid scenario names, overrides and parameters that pydantic's field validation cannot
express. Foreign errors are re-raised ``from`` the original.
"""

from __future__ import annotations

from drive.errors import DriveError


class SimError(DriveError):
    """Base error of :mod:`drive.sim`."""


class SimConfigError(SimError, ValueError):
    """An invalid simulator parameter, scenario name or override."""
