"""Reference governor: the MPC is given a reference at most a set distance from the vehicle.

The prediction model is the hover linearisation. Far from hover it is wrong in ways the
estimator cannot absorb: on a long step the plan climbs at full thrust, then cuts thrust
to stop the climb while it tilts to brake, and a tilted body with half its hover thrust
brakes at half the rate the model predicts; in wind, the vehicle overshoots into the box
limits and flips. With the reference on the segment from the vehicle's position to the
requested one, at most ``distance_m`` away, every plan is a step of at most that size,
the vehicle cruises (the LQR law chasing a point ``distance_m`` ahead settles at a steady
speed) and the last ``distance_m`` is the same step as any short one, which ends exactly
at the requested reference (so the loop stays offset-free).
"""

from __future__ import annotations

import math

__all__ = ["governed_reference", "governor_distance"]

MIN_DISTANCE_SHARE = 0.35  # the distance never shrinks below this share of the configured one


def governor_distance(distance_m: float, tilt_rad: float, tilt_limit_rad: float) -> float:
    """``distance_m`` scaled by the tilt left between the target's trim and the limit.

    In a strong wind the trim tilt uses most of the tilt limit, so the vehicle can
    accelerate and brake downwind by only the rest: at 23 degrees of trim under a 28 degree
    limit it brakes at about 1 m/s^2. The step, and so the speed, shrinks with that room.
    """
    room = max(0.0, tilt_limit_rad - abs(tilt_rad)) / tilt_limit_rad
    return distance_m * min(1.0, max(MIN_DISTANCE_SHARE, room))


def governed_reference(position_m: tuple[float, float], reference_m: tuple[float, float],
                       distance_m: float) -> tuple[float, float]:
    """The point of the segment from ``position_m`` to ``reference_m`` (m) at most
    ``distance_m`` (m) from ``position_m``; ``reference_m`` itself when ``distance_m <= 0``."""
    dx, dy = reference_m[0] - position_m[0], reference_m[1] - position_m[1]
    gap = math.hypot(dx, dy)
    if distance_m <= 0.0 or gap <= distance_m:
        return reference_m
    scale = distance_m / gap
    return (position_m[0] + scale * dx, position_m[1] + scale * dy)
