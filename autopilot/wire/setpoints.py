"""Decoding SET_POSITION_TARGET_LOCAL_NED into a planar reference, honouring the type_mask.

What MAVSDK's offboard plugin and MAVProxy send is accepted as PX4 accepts it, within
what a planar vehicle can do:

* frames ``MAV_FRAME_LOCAL_NED`` (absolute) and ``MAV_FRAME_LOCAL_OFFSET_NED`` (relative
  to the current position); any other frame is refused.
* position north -> planar x and down -> planar -y. An ignored component (type_mask bit
  set) keeps the active reference's value; an east component must be ignored or 0.
* velocity and acceleration fields must be ignored or zero: the MPC tracks steady
  positions, so a non-zero velocity or acceleration setpoint is refused rather than
  silently dropped. ``POSITION_TARGET_TYPEMASK_FORCE_SET`` is refused. Yaw and yaw rate
  are ignored (the planar vehicle has no yaw).
* a setpoint with every position component ignored is refused.

The result is a :class:`SetpointRequest` (planar reference) or a :class:`Refusal` with a
one-line reason; nothing here raises on hostile values. :func:`encode_position_setpoint` is the
sending side, the one encoder every ground station of this project (``gcs``, the tests, the
benchmarks, the campaign's cross-check) uses.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from autopilot.wire import frames
from autopilot.wire.mavlink import mavlink2

__all__ = ["POSITION_ONLY_MASK", "Refusal", "SetpointRequest", "decode_setpoint", "encode_position_setpoint"]

_EAST_TOLERANCE_M = 1e-3
M = mavlink2
# type_mask of a position-only setpoint: velocity, acceleration, yaw and yaw rate ignored.
POSITION_ONLY_MASK = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                      | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
_IGNORE_X = M.POSITION_TARGET_TYPEMASK_X_IGNORE
_IGNORE_Y = M.POSITION_TARGET_TYPEMASK_Y_IGNORE
_IGNORE_Z = M.POSITION_TARGET_TYPEMASK_Z_IGNORE
_DYNAMIC = (
    ("vx", M.POSITION_TARGET_TYPEMASK_VX_IGNORE), ("vy", M.POSITION_TARGET_TYPEMASK_VY_IGNORE),
    ("vz", M.POSITION_TARGET_TYPEMASK_VZ_IGNORE), ("afx", M.POSITION_TARGET_TYPEMASK_AX_IGNORE),
    ("afy", M.POSITION_TARGET_TYPEMASK_AY_IGNORE), ("afz", M.POSITION_TARGET_TYPEMASK_AZ_IGNORE),
)


@dataclass(frozen=True)
class SetpointRequest:
    reference_m: tuple[float, float]  # planar (x, y-up)


@dataclass(frozen=True)
class Refusal:
    reason: str


def decode_setpoint(
    msg: mavlink2.MAVLink_set_position_target_local_ned_message,
    active_reference_m: tuple[float, float],
    position_m: tuple[float, float] | None,
) -> SetpointRequest | Refusal:
    """The planar reference a setpoint asks for, given the active reference and position."""
    mask = int(msg.type_mask)
    if mask & M.POSITION_TARGET_TYPEMASK_FORCE_SET:
        return Refusal("force setpoints are not supported (type_mask FORCE_SET)")
    for name, bit in _DYNAMIC:
        value = getattr(msg, name)
        if not mask & bit and not (math.isfinite(value) and value == 0.0):
            return Refusal(f"{name} = {value:g}: velocity and acceleration setpoints are not supported; "
                           f"send position only")
    if mask & _IGNORE_X and mask & _IGNORE_Z:
        return Refusal("setpoint ignores both north and down: no position to track")
    values = {"north": msg.x, "east": msg.y, "down": msg.z}
    for name, bit in (("north", _IGNORE_X), ("east", _IGNORE_Y), ("down", _IGNORE_Z)):
        if not mask & bit and not math.isfinite(values[name]):
            return Refusal(f"{name} = {values[name]} is not a finite number")
    if not mask & _IGNORE_Y and abs(msg.y) > _EAST_TOLERANCE_M:
        return Refusal(f"east = {msg.y:g} m: the planar vehicle cannot move east (|east| <= {_EAST_TOLERANCE_M} m)")
    if msg.coordinate_frame == M.MAV_FRAME_LOCAL_NED:
        base = (0.0, 0.0)
    elif msg.coordinate_frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
        if position_m is None:
            return Refusal("offset setpoint refused: no vehicle position yet")
        base = position_m
    else:
        return Refusal(f"coordinate frame {msg.coordinate_frame} is not supported "
                       f"(use MAV_FRAME_LOCAL_NED or MAV_FRAME_LOCAL_OFFSET_NED)")
    x_m, y_m = frames.planar_position_from_ned(msg.x, msg.z)
    ref_x = active_reference_m[0] if mask & _IGNORE_X else base[0] + x_m
    ref_y = active_reference_m[1] if mask & _IGNORE_Z else base[1] + y_m
    return SetpointRequest((ref_x, ref_y))



def encode_position_setpoint(mav: mavlink2.MAVLink, x_m: float, y_m: float, *, target_system: int = 1,
                             target_component: int = 1, time_boot_ms: int = 0) -> mavlink2.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED for the planar position (``x_m`` north, ``y_m`` up), position only."""
    north, east, down = frames.ned_from_planar_position(x_m, y_m)
    return mav.set_position_target_local_ned_encode(time_boot_ms & 0xFFFFFFFF, target_system, target_component,
                                                    M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK, north, east, down,
                                                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
