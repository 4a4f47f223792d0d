"""Errors raised by the amdrive daemon (``drive``).

One base error, as python-can does it (``can/exceptions.py``)::

    DriveError
     +-- BusError                          the CAN bus cannot be opened or used
     +-- FrameLogError (also ValueError)   a frame log cannot be opened (bad path/format)
     +-- ConfigError (also ValueError)     a config file or an override is invalid; names the field
     +-- InputError (also ValueError)      a message from outside (Zenoh input) is malformed
     +-- TelemetryError                    the Zenoh session or a publisher could not be set up

Foreign errors (python-can, OS, tomllib, pydantic, zenoh) are re-raised ``from`` the original.
Errors that are bad input also subclass :class:`ValueError` so the CLI maps them to exit
status 2.
"""

from __future__ import annotations


class DriveError(Exception):
    """Base of every error raised by the ``drive`` package."""


class BusError(DriveError):
    """The CAN bus cannot be opened or used."""


class FrameLogError(DriveError, ValueError):
    """A frame log cannot be opened: unsupported extension or unwritable path."""


class ConfigError(DriveError, ValueError):
    """The daemon configuration is invalid; the message names the field (``a.b.c: reason``)."""


class InputError(DriveError, ValueError):
    """An input message (goal, obstacles, pose) is malformed, stale or out of range."""


class TelemetryError(DriveError):
    """The Zenoh session, a publisher or a subscriber could not be set up."""
