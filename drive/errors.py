"""Errors raised by :mod:`drive`.

Every error is a :class:`DriveError`; foreign errors (python-can, OS) are re-raised from it with
``from e``::

    DriveError
     +-- BusError          the CAN bus cannot be opened or used
     +-- FrameLogError(DriveError, ValueError)   a frame log cannot be opened (bad path/format)
"""

from __future__ import annotations


class DriveError(Exception):
    """Base of every error raised by :mod:`drive`."""


class BusError(DriveError):
    """The CAN bus cannot be opened or used."""


class FrameLogError(DriveError, ValueError):
    """A frame log cannot be opened: unsupported extension or unwritable path."""
