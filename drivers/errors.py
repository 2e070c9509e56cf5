"""The error tree shared by every wmr-hil process.

Each class also inherits the matching built-in, as python-can's ``CanError`` tree does, so
callers may catch either. Command-line entry points map these to a one-line message and an
exit status in one place (:func:`exit_status`).
"""

from __future__ import annotations

import errno


class WmrError(Exception):
    """Root of all wmr-hil errors."""


class ConfigError(WmrError, ValueError):
    """A configuration, trajectory or robot description file, or a flag, is invalid.

    Examples: an unknown TOML key, a negative mass, an unreadable file, a trajectory whose
    speed exceeds the robot's limits.
    """


class BusUnavailableError(WmrError, ConnectionError):
    """The CAN bus could not be opened.

    Examples: ``vcan0`` does not exist, the kernel has no AF_CAN, an interface name that
    python-can does not know.
    """


class FrameError(WmrError, ValueError):
    """A frame could not be encoded or decoded.

    Examples: a value outside a signal's range, a wrong DLC, an unknown identifier.
    """


class EncodeError(FrameError):
    """A value does not fit the signal it is to be encoded in."""


class DecodeError(FrameError):
    """A received frame is not a valid frame of the protocol."""


class DriverFaultError(WmrError, RuntimeError):
    """A motor driver or sensor node reported a fault, or the peer process died."""


class WatchdogError(WmrError, TimeoutError):
    """A deadline on the bus expired.

    Examples: no plant heartbeat at start-up, sensor frames missing for too many cycles.
    """


#: Exit status of bad input (a usage or configuration error), as argparse's and python-can's
USAGE_STATUS = 2
#: Exit status per error class, most specific first. Run-time faults get their own codes so
#: that scripts can tell them apart.
EXIT_STATUS: tuple[tuple[type[BaseException], int], ...] = (
    (ConfigError, USAGE_STATUS),
    (BusUnavailableError, USAGE_STATUS),
    (WatchdogError, 3),
    (DriverFaultError, 4),
    (FrameError, 4),
    (WmrError, 1),
)


def exit_status(error: BaseException) -> int:
    """Return the process exit status for ``error`` (see :data:`EXIT_STATUS`)."""
    for cls, status in EXIT_STATUS:
        if isinstance(error, cls):
            return status
    return errno.EIO
