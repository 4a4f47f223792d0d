"""Errors of the vcan guest tool.

``VcanGuestError`` is the one base error: a missing host tool, a failed download or unpack,
a guest that does not boot or does not report within its timeout.
"""


class VcanGuestError(Exception):
    """The vcan guest could not be prepared or run; the message says what is missing."""
