"""When a control cycle is released: an absolute schedule in real time, simulated time in lockstep.

Real time (:class:`ReleaseSchedule`): release k is due at ``t0 + k T`` on the loop's clock, so
the schedule never drifts. A cycle that ends after the next release loses those releases: they
are skipped and counted as slips (a whole period lost, as ArduPilot's scheduler counts them),
not run late.

Lockstep (:class:`LockstepSchedule`): release k happens when a state unit stamped at or after
``anchor + k T`` (simulated microseconds) arrives. The first unit anchors the schedule, and so
does a unit from before the previous release (the simulator restarted).
"""

from __future__ import annotations

import math

__all__ = ["LockstepSchedule", "ReleaseSchedule"]


class ReleaseSchedule:
    """Absolute real-time releases ``t0 + k period_s``; see the module docstring."""

    def __init__(self, period_s: float, t0_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ValueError(f"period {period_s!r} s must be a finite number > 0")
        self.period_s = period_s
        self.t0_s = t0_s
        self.k = 0

    @property
    def next_release_s(self) -> float:
        return self.t0_s + self.k * self.period_s

    def due(self, now_s: float) -> bool:
        return now_s >= self.next_release_s

    def after_cycle(self, end_s: float) -> int:
        """Move to the first release after ``end_s`` (at least the next one); returns the releases skipped."""
        next_k = max(self.k + 1, math.floor((end_s - self.t0_s) / self.period_s) + 1)
        slips = next_k - self.k - 1
        self.k = next_k
        return slips


class LockstepSchedule:
    """Releases on simulated time carried by the state units; see the module docstring."""

    def __init__(self, period_s: float) -> None:
        self.period_usec = int(round(period_s * 1e6))
        if self.period_usec <= 0:
            raise ValueError(f"period {period_s!r} s must be at least a microsecond")
        self.anchor_usec = -1  # no unit yet
        self.next_release_usec = -1

    def release(self, unit_usec: int) -> bool:
        """True when the unit stamped ``unit_usec`` releases a cycle (then the next release is set)."""
        if self.anchor_usec < 0 or unit_usec < self.next_release_usec - self.period_usec:
            self.anchor_usec = self.next_release_usec = unit_usec  # first unit, or the simulator restarted
        if unit_usec < self.next_release_usec:
            return False
        k_now = (unit_usec - self.anchor_usec) // self.period_usec
        self.next_release_usec = self.anchor_usec + (k_now + 1) * self.period_usec
        return True
