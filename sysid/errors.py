"""Errors raised by step-response identification.

Every error sysid raises derives from :class:`SysidError`. Errors caused by the input (a log
or table that cannot be read, a signal the DBC does not define, timestamps out of order, a log
without a usable step) also derive from :class:`ValueError`, so the command lines map them to
exit status 2; anything else (a fit that fails numerically, an output that cannot be written)
exits with status 1. Foreign errors (python-can, cantools, numpy, OS) are re-raised ``from`` the
original.

::

    SysidError
     +-- SysidInputError (also ValueError)
     |    +-- LogReadError        unreadable file or lines
     |    +-- SignalError         unknown message/signal/column, bad unit
     |    +-- TimestampError      unsorted or duplicated timestamps
     |    +-- NoUsableStepsError  no step survived segmentation and fitting
     +-- OutputError              an output file could not be written
"""

from __future__ import annotations


class SysidError(Exception):
    """Base of every error raised by :mod:`sysid`."""


class SysidInputError(SysidError, ValueError):
    """The input cannot be used as given (exit status 2)."""


class LogReadError(SysidInputError):
    """A log, table or data folder cannot be read, or has unreadable lines."""


class SignalError(SysidInputError):
    """A message, signal or column named on the command line does not exist or is unusable."""


class TimestampError(SysidInputError):
    """Timestamps of a signal are not strictly increasing (unsorted or duplicated)."""


class NoUsableStepsError(SysidInputError):
    """No command step in the input could be used for identification."""


class OutputError(SysidError):
    """An output file could not be written."""
