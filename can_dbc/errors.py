"""Errors raised by :mod:`can_dbc`.

Every error is a :class:`CanDbcError`; foreign errors (cantools, pydantic, OS) are re-raised
from it with ``from e``. The tree::

    CanDbcError
     +-- DatabaseError(CanDbcError, ValueError)   the DBC cannot be loaded or lacks a message
     +-- MappingError(CanDbcError, ValueError)    a quantity mapping does not fit the DBC
     +-- EncodeError(CanDbcError, ValueError)     a value is missing or out of the DBC range
     +-- FrameError(CanDbcError, ValueError)      a received frame fails a check:
          +-- UnknownFrameError                    its ID is not in the database
          +-- DlcError                             its length is not the message's DLC
          +-- FrameFormatError                     error, remote, CAN-FD or wrong-ID-width frame
          +-- ChecksumError                        its checksum does not match
          +-- FrameDecodeError                     cantools could not decode its payload

Input-validation errors subclass :class:`ValueError` too, so the CLI maps them to exit status 2.
"""

from __future__ import annotations


class CanDbcError(Exception):
    """Base of every error raised by :mod:`can_dbc`."""


class DatabaseError(CanDbcError, ValueError):
    """The DBC cannot be loaded, or a message or signal it should have is missing."""


class MappingError(CanDbcError, ValueError):
    """A quantity mapping names a message, signal or unit that does not fit the DBC."""


class EncodeError(CanDbcError, ValueError):
    """A signal value to encode is missing, not a number, or outside the DBC's range."""


class FrameError(CanDbcError, ValueError):
    """A received frame fails one of the receiver's checks."""


class UnknownFrameError(FrameError):
    """The frame's arbitration ID is not in the database."""


class DlcError(FrameError):
    """The frame's length differs from the message's DLC in the database."""


class FrameFormatError(FrameError):
    """An error frame, a remote frame, a CAN-FD frame or a frame with the wrong ID width."""


class ChecksumError(FrameError):
    """The frame's checksum does not match its content."""


class FrameDecodeError(FrameError):
    """cantools could not decode the frame's payload."""
