"""The autopilot link's typed errors (each message one line) and the MAVLink result names."""

from __future__ import annotations

MAV_RESULT_NAMES = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
    7: "COMMAND_LONG_ONLY",
    8: "COMMAND_INT_ONLY",
    9: "COMMAND_UNSUPPORTED_MAV_FRAME",
}


class AutopilotError(RuntimeError):
    """Base of every autopilot-link error. Messages are one line."""


class AutopilotTimeout(AutopilotError, TimeoutError):
    """The autopilot did not answer (no heartbeat, not ready, no telemetry) in time."""


class WrongAutopilot(AutopilotError, ValueError):
    """The autopilot's heartbeat names another autopilot or vehicle type than the mission's
    flavour: its mode numbers mean other modes (PX4's OFFBOARD request is RTL on an ArduCopter,
    ArduCopter's GUIDED is ACRO on a Plane). A configuration error: a restart cannot mend it."""


class CommandTimeout(AutopilotError, TimeoutError):
    """A COMMAND_LONG got no COMMAND_ACK after all retries."""

    def __init__(self, message: str, command: str = "", attempts: int = 0):
        super().__init__(message)
        self.command = command
        self.attempts = attempts


class CommandFailed(AutopilotError):
    """A COMMAND_LONG was acknowledged with a result other than ACCEPTED."""

    def __init__(self, message: str, command: str = "", result: str = ""):
        super().__init__(message)
        self.command = command
        self.result = result


class PreflightFailed(AutopilotError):
    """The pre-flight sequence did not end airborne in the control mode."""


class UnsupportedAutopilot(AutopilotError, ValueError):
    """The backend cannot drive this autopilot flavour or feature."""
