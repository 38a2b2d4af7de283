"""What flies the truth vehicle when the autopilot's commands stop, and when that happens.

* :func:`attitude_hold`: the failsafe command. Total thrust is the truth's hover thrust
  (``(m_d + m_l) g``, split evenly); the difference between the thrusters is a PD law that
  drives ``psi`` to 0 (natural frequency :data:`HOLD_NATURAL_FREQUENCY_RAD_S`, critically
  damped). The vehicle stays level and roughly holds height; it drifts with any wind and
  the load is left to swing. Evaluated at every integration step.
* :class:`CommandWatchdog`: engaged until the first command, then engaged again whenever
  no command has come for ``timeout_usec`` on the clock the caller feeds it (the runner
  feeds simulated time in real-time mode and wall time in lockstep). It counts engagements.
"""

from __future__ import annotations

from autopilot.params import VehicleParams

__all__ = ["HOLD_DAMPING", "HOLD_NATURAL_FREQUENCY_RAD_S", "CommandWatchdog", "attitude_hold"]

HOLD_NATURAL_FREQUENCY_RAD_S = 4.0
HOLD_DAMPING = 1.0


def attitude_hold(psi_rad: float, psi_dot_rad_s: float, params: VehicleParams) -> tuple[float, float]:
    """Thrusts ``(u1_n, u2_n)`` that hold hover thrust and steer ``psi`` to 0, saturated at the limit."""
    w = HOLD_NATURAL_FREQUENCY_RAD_S
    psi_ddot = -w * w * psi_rad - 2.0 * HOLD_DAMPING * w * psi_dot_rad_s
    half_diff = 0.5 * psi_ddot * params.inertia_kg_m2 / params.arm_length_m
    hover, limit = params.hover_thrust_n, params.thrust_limit_n
    return (min(max(hover - half_diff, -limit), limit), min(max(hover + half_diff, -limit), limit))


class CommandWatchdog:
    """Command timeout on an integer microsecond clock; see the module docstring."""

    def __init__(self, timeout_usec: int) -> None:
        if timeout_usec <= 0:
            raise ValueError(f"failsafe timeout {timeout_usec} us must be > 0")
        self.timeout_usec = timeout_usec
        self.engaged = True
        self.engagements = 0
        self.last_command_usec: int | None = None

    def command(self, now_usec: int) -> bool:
        """A command arrived at ``now_usec``; True if that ends an engagement (or the initial wait)."""
        was_engaged = self.engaged
        self.engaged = False
        self.last_command_usec = now_usec
        return was_engaged

    def deadline_usec(self) -> int | None:
        """When the watchdog will engage if no command comes; ``None`` while engaged."""
        if self.engaged or self.last_command_usec is None:
            return None
        return self.last_command_usec + self.timeout_usec

    def check(self, now_usec: int) -> bool:
        """True exactly when the watchdog engages at ``now_usec``."""
        deadline = self.deadline_usec()
        if deadline is None or now_usec < deadline:
            return False
        self.engaged = True
        self.engagements += 1
        return True
