"""The drivers' exception hierarchy. Every driver raises these, never a vendor's own types:
the boundary converts (``raise DriverIOError(...) from error``)."""

from __future__ import annotations


class DriverError(Exception):
    """Base of every driver failure. ``device`` names the device (for example ``"motor"``)."""

    def __init__(self, message: str, device: str = "") -> None:
        super().__init__(f"{device}: {message}" if device else message)
        self.device = device


class DriverUnavailableError(DriverError):
    """The implementation cannot be used here: a vendor library or an OS facility is missing."""


class DriverConnectionError(DriverError):
    """The device could not be reached, refused the connection, or the link was lost."""


class DriverTimeoutError(DriverError):
    """The device did not answer within the allowed time."""


class DriverProtocolError(DriverError):
    """The device answered with something the protocol does not allow (wrong id, length, value)."""


class DriverStateError(DriverError):
    """A command was given in a lifecycle state that does not allow it (e.g. motion while only
    connected, or anything while faulted)."""


class DeviceFaultError(DriverError):
    """The device reports a fault of its own (protective stop, over-temperature, stall...)."""
