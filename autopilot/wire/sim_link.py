"""The simulator link's wire format: one state unit per instant, one actuator command back.

The link is MAVLink 2, common dialect, as PX4 SITL does it:

* **State unit** (simulator -> autopilot): two messages with the *same* ``time_usec``
  (simulated time, microseconds since the simulator started):

  - ``ODOMETRY`` in local NED (``frame_id = child_frame_id = MAV_FRAME_LOCAL_NED``):
    position ``x`` (north) = planar x, ``z`` (down) = -planar y; ``q`` the pitch
    quaternion of psi; velocities in local NED; ``pitchspeed`` = psi_dot. All float32,
    so no precision is lost (unlike HIL_STATE_QUATERNION's int16 cm/s velocities).
  - ``DEBUG_VECT`` named ``LOAD``: ``x`` = theta (rad), ``y`` = theta_dot (rad/s),
    ``z`` = actuation latency (s): simulated time from the measurement of the unit that
    the command now in force answered to the instant that command took effect (0 in
    lockstep; in real time it is link delay both ways plus the autopilot's wait and
    compute), or ``NO_COMMAND`` (-1) when no autopilot command is in force (before the
    first one, and while the simulator's failsafe flies). MAVLink has no message for a
    slung load; this is the documented container.

  :class:`StateAssembler` joins the halves; a unit is complete only when both arrived.
* **Actuator command** (autopilot -> simulator): ``HIL_ACTUATOR_CONTROLS`` with
  ``controls[0]`` = u1 / thrust limit, ``controls[1]`` = u2 / thrust limit (normalised to
  [-1, 1]), the other 14 zero; ``time_usec`` echoes the state unit the command answers
  (how lockstep knows its answer arrived; in real time, two commands may answer one unit
  when no newer one arrived, and their controls tell them apart from copies); ``flags``
  bit 0 (``LOCKSTEP``) set when the autopilot runs in lockstep; ``mode`` =
  ``MAV_MODE_FLAG_SAFETY_ARMED``.

Everything here is pure: encoders return message objects, decoders validate what they are
given and never raise on hostile content (they return ``None`` and a reason).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.wire import frames
from autopilot.wire.mavlink import mavlink2

__all__ = [
    "LOAD_VECT_NAME",
    "LOCKSTEP_FLAG",
    "NO_COMMAND",
    "StateAssembler",
    "StateUnit",
    "decode_actuator",
    "encode_actuator",
    "encode_state",
]

LOAD_VECT_NAME = "LOAD"
NO_COMMAND = -1.0  # the LOAD vector's latency field when no autopilot command is in force
LOCKSTEP_FLAG = mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
_NAN_COV = [math.nan] + [0.0] * 20  # first element NaN: covariance unknown (MAVLink convention)

# Magnitudes no state of this vehicle can reach, however badly it flies: a half beyond one
# is rejected (``implausible``), so a corrupted or forged state never reaches the solver
# (which would spend its whole time limit on a state absurdly far outside its box).
PLAUSIBLE_POSITION_M = 1e3
PLAUSIBLE_SPEED_M_S = 100.0
PLAUSIBLE_RATE_RAD_S = 100.0
PLAUSIBLE_LOAD_ANGLE_RAD = 1e3  # theta is not wrapped: the load may have swung round


@dataclass(frozen=True)
class StateUnit:
    """The full 8-dimensional state of one simulated instant."""

    time_usec: int
    state: np.ndarray  # [x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s, theta_dot_rad_s]
    # measurement-to-actuation delay of the command in force; None when none of the autopilot's is
    actuation_latency_s: float | None = None

    @property
    def time_s(self) -> float:
        return self.time_usec * 1e-6


def encode_state(mav: mavlink2.MAVLink, time_usec: int, state: np.ndarray,
                 actuation_latency_s: float | None = None) -> list[mavlink2.MAVLink_message]:
    """The two messages of one state unit (ODOMETRY, then DEBUG_VECT ``LOAD``).

    ``actuation_latency_s`` is None when no autopilot command is in force (sent as ``NO_COMMAND``).
    """
    x, y, psi, theta, vx, vy, psi_dot, theta_dot = np.asarray(state, dtype=float).tolist()
    north, east, down = frames.ned_from_planar_position(x, y)
    vn, ve, vd = frames.ned_from_planar_velocity(vx, vy)
    odom = mav.odometry_encode(
        time_usec, mavlink2.MAV_FRAME_LOCAL_NED, mavlink2.MAV_FRAME_LOCAL_NED,
        north, east, down, list(frames.quaternion_from_pitch(psi)),
        vn, ve, vd, 0.0, psi_dot, 0.0, _NAN_COV, _NAN_COV,
        0, mavlink2.MAV_ESTIMATOR_TYPE_NAIVE, 100,
    )
    latency = NO_COMMAND if actuation_latency_s is None else max(0.0, float(actuation_latency_s))
    load = mav.debug_vect_encode(LOAD_VECT_NAME.encode(), time_usec, theta, theta_dot, latency)
    return [odom, load]


def _all_finite(values: tuple[float, ...] | list[float]) -> bool:
    for value in values:
        if not math.isfinite(value):
            return False
    return True


class StateAssembler:
    """Joins ODOMETRY and DEBUG_VECT ``LOAD`` halves with equal ``time_usec`` into units.

    Feed it every message from the link; :meth:`add` returns a :class:`StateUnit` when a
    unit completes. A half whose partner never comes is dropped when a newer half arrives.
    Malformed (``odometry_frame``), non-finite (``non_finite``) and physically implausible
    halves (``implausible``: beyond the ``PLAUSIBLE_*`` magnitudes) are rejected and do not
    displace a pending half; :attr:`rejected` counts them by reason.
    """

    def __init__(self) -> None:
        self._odom: tuple[int, tuple[float, ...]] | None = None
        self._load: tuple[int, tuple[float, float, float]] | None = None
        self.rejected: dict[str, int] = {}

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def add(self, msg: mavlink2.MAVLink_message) -> StateUnit | None:
        kind = msg.get_type()
        if kind == "ODOMETRY":
            if msg.frame_id != mavlink2.MAV_FRAME_LOCAL_NED or msg.child_frame_id != mavlink2.MAV_FRAME_LOCAL_NED:
                self._reject("odometry_frame")
                return None
            q = msg.q
            values = (msg.x, msg.z, frames.pitch_from_quaternion(q), msg.vx, msg.vz, msg.pitchspeed)
            if not (_all_finite(values) and _all_finite(q)):
                self._reject("non_finite")
                return None
            north, down, _, vn, vd, rate = values
            if (max(abs(north), abs(down)) > PLAUSIBLE_POSITION_M or math.hypot(vn, vd) > PLAUSIBLE_SPEED_M_S
                    or abs(rate) > PLAUSIBLE_RATE_RAD_S):
                self._reject("implausible")
                return None
            self._odom = (int(msg.time_usec), values)
        elif kind == "DEBUG_VECT":
            name = msg.name.decode("ascii", "replace") if isinstance(msg.name, bytes) else str(msg.name)
            if name.rstrip("\x00") != LOAD_VECT_NAME:
                return None
            if not (math.isfinite(msg.x) and math.isfinite(msg.y) and math.isfinite(msg.z)):
                self._reject("non_finite")
                return None
            if abs(msg.x) > PLAUSIBLE_LOAD_ANGLE_RAD or abs(msg.y) > PLAUSIBLE_RATE_RAD_S:
                self._reject("implausible")
                return None
            self._load = (int(msg.time_usec), (msg.x, msg.y, msg.z))
        else:
            return None
        if self._odom is None or self._load is None or self._odom[0] != self._load[0]:
            return None
        (t_usec, (north, down, psi, vn, vd, psi_dot)), (_, (theta, theta_dot, latency_s)) = self._odom, self._load
        self._odom = self._load = None
        x, y = frames.planar_position_from_ned(north, down)
        vx, vy = frames.planar_velocity_from_ned(vn, vd)
        return StateUnit(t_usec, np.array([x, y, psi, theta, vx, vy, psi_dot, theta_dot]),
                         None if latency_s < 0.0 else latency_s)


def encode_actuator(
    mav: mavlink2.MAVLink,
    time_usec: int,
    thrust_n: np.ndarray,
    thrust_limit_n: float,
    lockstep: bool = False,
) -> mavlink2.MAVLink_message:
    """HIL_ACTUATOR_CONTROLS for thrusts ``thrust_n`` (N), normalised by ``thrust_limit_n``.

    Raises ``ValueError`` for a non-finite thrust: nothing non-finite is ever sent.
    """
    u = np.asarray(thrust_n, dtype=float)
    if u.shape != (2,):
        raise ValueError(f"actuator command {u!r} is not two finite thrusts")
    u1, u2 = u.tolist()
    if not (math.isfinite(u1) and math.isfinite(u2)):
        raise ValueError(f"actuator command {u!r} is not two finite thrusts")
    controls = [0.0] * 16
    controls[0] = min(max(u1 / thrust_limit_n, -1.0), 1.0)
    controls[1] = min(max(u2 / thrust_limit_n, -1.0), 1.0)
    return mav.hil_actuator_controls_encode(
        time_usec, controls, mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, LOCKSTEP_FLAG if lockstep else 0
    )


def decode_actuator(
    msg: mavlink2.MAVLink_message, thrust_limit_n: float
) -> tuple[np.ndarray | None, str]:
    """Thrusts (N) from HIL_ACTUATOR_CONTROLS, or ``(None, reason)`` if unusable.

    Normalised controls outside [-1, 1] are saturated, not refused (as an ESC would).
    """
    c0, c1 = msg.controls[0], msg.controls[1]
    if not (math.isfinite(c0) and math.isfinite(c1)):
        return None, "non_finite"
    return np.array([min(max(c0, -1.0), 1.0) * thrust_limit_n, min(max(c1, -1.0), 1.0) * thrust_limit_n]), "ok"
