"""The one place where the planar frame meets MAVLink's frames. Pure functions only.

Planar frame: x horizontal, y up, ``psi`` the body's counter-clockwise tilt.
MAVLink local NED: north = planar x, east = 0, down = -planar y; the body tilt is the pitch
(nose up positive), and ``psi_dot`` is the pitch rate. The planar vehicle never rolls or
yaws. Global positions come from a home point: north offsets become latitude, up becomes
altitude (a local flat-earth approximation, exact to well below a millimetre over the
+-10 m box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "EARTH_RADIUS_M",
    "Home",
    "global_from_planar",
    "planar_from_global",
    "ned_from_planar_position",
    "ned_from_planar_velocity",
    "planar_position_from_ned",
    "planar_velocity_from_ned",
    "quaternion_from_pitch",
    "pitch_from_quaternion",
]

EARTH_RADIUS_M = 6_378_137.0  # WGS-84 equatorial radius


def ned_from_planar_position(x_m: float, y_m: float) -> tuple[float, float, float]:
    """Planar (x, y-up) position to local NED (north, east, down), metres."""
    return (x_m, 0.0, -y_m)


def planar_position_from_ned(north_m: float, down_m: float) -> tuple[float, float]:
    """Local NED north and down to planar (x, y-up), metres. East is ignored."""
    return (north_m, -down_m)


def ned_from_planar_velocity(vx_m_s: float, vy_m_s: float) -> tuple[float, float, float]:
    """Planar velocity to local NED velocity (vn, ve, vd), m/s."""
    return (vx_m_s, 0.0, -vy_m_s)


def planar_velocity_from_ned(vn_m_s: float, vd_m_s: float) -> tuple[float, float]:
    """Local NED north and down velocity to planar (vx, vy-up), m/s."""
    return (vn_m_s, -vd_m_s)


def quaternion_from_pitch(pitch_rad: float) -> tuple[float, float, float, float]:
    """Attitude quaternion (w, x, y, z), body FRD to local NED, for a pure pitch (psi)."""
    half = 0.5 * pitch_rad
    return (math.cos(half), 0.0, math.sin(half), 0.0)


def pitch_from_quaternion(q: tuple[float, float, float, float] | list[float]) -> float:
    """Pitch (rad, nose up positive, wrapped to (-pi, pi]) of a pure-pitch quaternion (w, x, y, z).

    The planar vehicle never rolls or yaws, so the x and z parts are ignored; unlike an
    Euler extraction this stays exact past +-pi/2 (a vehicle that has flipped).
    """
    w, _, y, _ = q
    angle = 2.0 * math.atan2(float(y), float(w))
    return math.atan2(math.sin(angle), math.cos(angle))


@dataclass(frozen=True)
class Home:
    """The geodetic point that planar (0, 0) maps to (degrees, metres above MSL)."""

    lat_deg: float = 47.397742  # PX4 SITL's default home, Zurich
    lon_deg: float = 8.545594
    alt_m: float = 488.0


def global_from_planar(x_m: float, y_m: float, home: Home) -> tuple[float, float, float]:
    """Planar position to (latitude deg, longitude deg, altitude m MSL) about ``home``."""
    lat = home.lat_deg + math.degrees(x_m / EARTH_RADIUS_M)
    return (lat, home.lon_deg, home.alt_m + y_m)


def planar_from_global(lat_deg: float, lon_deg: float, alt_m: float, home: Home) -> tuple[float, float, float]:
    """Geodetic point to (planar x m, east offset m, planar y m) about ``home``; inverse of
    :func:`global_from_planar`. ``alt_m`` is above MSL; the east offset is what a planar
    vehicle cannot fly, returned so that callers can refuse it.
    """
    x_m = math.radians(lat_deg - home.lat_deg) * EARTH_RADIUS_M
    east_m = math.radians(lon_deg - home.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(home.lat_deg))
    return (x_m, east_m, alt_m - home.alt_m)
