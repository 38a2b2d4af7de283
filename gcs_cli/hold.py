"""``gcs hold``: switch the vehicle to HOLD (PX4 AUTO/LOITER) at its current position."""

from __future__ import annotations

from rich.console import Console

from autopilot.wire import modes
from autopilot.wire.mavlink import mavlink2
from gcs_cli.exit_codes import Refused
from gcs_cli.link import VehicleLink

__all__ = ["REASON_WAIT_S", "hold"]

M = mavlink2
REASON_WAIT_S = 0.5  # after a DENIED ack, how long to wait for the STATUSTEXT giving the reason


def hold(link: VehicleLink, console: Console) -> None:
    """Send DO_SET_MODE HOLD until acknowledged; raises Refused or TimedOut."""
    result = link.run_command(M.MAV_CMD_DO_SET_MODE, (
        float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(modes.PX4_MAIN_AUTO), float(modes.PX4_AUTO_LOITER),
        0.0, 0.0, 0.0, 0.0))
    if result != M.MAV_RESULT_ACCEPTED:
        reason = link.await_statustext(lambda text: True, REASON_WAIT_S)
        raise Refused(f"HOLD refused (MAV_RESULT {result}): {reason or 'no reason given'}")
    console.print(f"vehicle {link.system_id}: HOLD")
