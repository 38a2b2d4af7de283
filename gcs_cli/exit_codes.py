"""Exit codes of every ``gcs`` command, and the errors that carry them to ``main``."""

from __future__ import annotations

import enum

from autopilot.errors import TetheredError

__all__ = ["ExitCode", "GcsError", "Interrupted", "NoVehicle", "Refused", "TimedOut", "UsageError", "VehicleLost"]


class ExitCode(enum.IntEnum):
    OK = 0  # arrived / done
    USAGE = 2  # bad flags, arguments, files or endpoints (argparse uses 2 too)
    REFUSED = 3  # the autopilot refused (DENIED ack, "... refused: ..." STATUSTEXT, parameter kept)
    TIMED_OUT = 4  # no arrival within --timeout, no answer to a command, no report within --wait
    NO_VEHICLE = 5  # no HEARTBEAT from the system id within --connect-timeout
    VEHICLE_LOST = 6  # mid-goto: heartbeats stopped, or the vehicle left OFFBOARD
    INTERRUPTED = 130  # SIGINT (128 + 2, the shell's convention)


class GcsError(TetheredError):
    """A command's failure: a one-line message and the exit code it maps to."""

    code: ExitCode = ExitCode.USAGE

    def __init__(self, message: str, code: ExitCode | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code

    @property  # type: ignore[override]
    def exit_code(self) -> int:
        return int(self.code)


class UsageError(GcsError):
    code = ExitCode.USAGE


class Refused(GcsError):
    code = ExitCode.REFUSED


class TimedOut(GcsError):
    code = ExitCode.TIMED_OUT


class NoVehicle(GcsError):
    code = ExitCode.NO_VEHICLE


class VehicleLost(GcsError):
    code = ExitCode.VEHICLE_LOST


class Interrupted(GcsError):
    code = ExitCode.INTERRUPTED
