"""Typed errors raised by drivers. Behaviours turn them into FAILURE with a reason for the journal.

Every error carries the device name (set by the adapter) so that a journal line says which device
failed and how, in words an integrator can act on.
"""
from __future__ import annotations


class DriverError(Exception):
    """Base of all driver errors."""

    kind = "driver_error"

    def __init__(self, message: str, device: str | None = None, code: str | int | None = None):
        super().__init__(message)
        self.message = message
        self.device = device
        self.code = code

    def __str__(self) -> str:
        where = f"[{self.device}] " if self.device else ""
        code = f" (code {self.code})" if self.code is not None else ""
        return f"{where}{self.message}{code}"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "device": self.device, "message": self.message,
                "code": self.code}


class DeviceTimeout(DriverError):
    """The device did not answer or finish within its deadline."""

    kind = "timeout"


class ProtocolError(DriverError):
    """The device's reply was malformed, truncated or not what the protocol allows."""

    kind = "protocol"


class DeviceFault(DriverError):
    """The device reports a fault of its own (fault code, alarm, hardware error)."""

    kind = "device_fault"


class Disconnected(DriverError):
    """The connection to the device is lost or was never made."""

    kind = "disconnected"


class SafetyLimit(DriverError):
    """A command would exceed, or the device exceeded, a configured safety limit."""

    kind = "safety_limit"


class ProtectiveStop(SafetyLimit):
    """The arm is in protective stop (e.g. contact force above the limit)."""

    kind = "protective_stop"


class JobCancelled(DriverError):
    """The job was cancelled before it finished (halt, e-stop)."""

    kind = "cancelled"


class InvalidCommand(DriverError):
    """The command's arguments are outside what the device can do (unreachable pose, bad width)."""

    kind = "invalid_command"


ERROR_KINDS = {cls.kind: cls for cls in (DriverError, DeviceTimeout, ProtocolError, DeviceFault,
                                          Disconnected, SafetyLimit, ProtectiveStop, JobCancelled,
                                          InvalidCommand)}
