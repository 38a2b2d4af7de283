"""Flight modes and their PX4 custom-mode encoding (what MAVSDK and QGroundControl expect).

The autopilot says it is PX4 (``MAV_AUTOPILOT_PX4``) so ground stations decode
``HEARTBEAT.custom_mode`` as PX4 does: ``main_mode << 16 | sub_mode << 24``.

* ``OFFBOARD`` (main mode 6): the reference follows the streamed
  SET_POSITION_TARGET_LOCAL_NED setpoints.
* ``HOLD`` (main mode 4 AUTO, sub mode 3 LOITER): the reference stays where it is. The
  autopilot starts in HOLD at its first known position, falls back to HOLD (keeping the
  last accepted target) when the offboard setpoint stream stops, and an explicit HOLD
  command from a ground station holds the current position; ``MAV_CMD_DO_REPOSITION``
  holds at the point it names.
* ``MISSION`` (main mode 4 AUTO, sub mode 4 MISSION): the uploaded mission is flown
  (:mod:`autopilot.loop.mission`); HOLD and OFFBOARD interrupt it, and it ends in HOLD at
  its last item (or in RTL after an RTL item).
* ``RTL`` (main mode 4 AUTO, sub mode 5 RTL): fly home (planar (0, 0)) and hold there.
"""

from __future__ import annotations

import enum

__all__ = ["FlightMode", "custom_mode", "mode_from_custom", "mode_from_heartbeat"]

PX4_MAIN_AUTO = 4
PX4_MAIN_OFFBOARD = 6
PX4_AUTO_LOITER = 3
PX4_AUTO_MISSION = 4
PX4_AUTO_RTL = 5


class FlightMode(enum.Enum):
    HOLD = "HOLD"
    OFFBOARD = "OFFBOARD"
    MISSION = "MISSION"
    RTL = "RTL"


_AUTO_SUB = {FlightMode.HOLD: PX4_AUTO_LOITER, FlightMode.MISSION: PX4_AUTO_MISSION, FlightMode.RTL: PX4_AUTO_RTL}


def custom_mode(mode: FlightMode) -> int:
    """``HEARTBEAT.custom_mode`` for ``mode`` in PX4's encoding."""
    if mode is FlightMode.OFFBOARD:
        return PX4_MAIN_OFFBOARD << 16
    return (PX4_MAIN_AUTO << 16) | (_AUTO_SUB[mode] << 24)


def mode_from_custom(main_mode: int, sub_mode: int = 0) -> FlightMode | None:
    """The mode that PX4 main/sub mode numbers ask for, or None if this autopilot lacks it."""
    if main_mode == PX4_MAIN_OFFBOARD:
        return FlightMode.OFFBOARD
    if main_mode == PX4_MAIN_AUTO:
        return next((mode for mode, sub in _AUTO_SUB.items() if sub == sub_mode), None)
    return None


def mode_from_heartbeat(custom: int) -> FlightMode | None:
    """Decode ``HEARTBEAT.custom_mode``; None for a mode this autopilot does not fly."""
    return mode_from_custom((custom >> 16) & 0xFF, (custom >> 24) & 0xFF)
