"""The lockstep clock of the ground-station streams: simulated time while state units flow.

PX4 in lockstep runs its MAVLink streams on simulated time, so a flight at 100x sends its
10 Hz streams at 10 Hz of simulated time, and a ground station sees every sample the
vehicle took. Before the simulator starts, or while it is paused or gone, no simulated
time passes, yet ground stations still need heartbeats: then the clock follows the loop's
clock, from ``idle_s`` after the last unit. It never goes back (a simulator restart moves it
by nothing) and starts at the loop's clock, so ``time_boot_ms`` stays continuous.
"""

from __future__ import annotations

__all__ = ["StreamClock"]


class StreamClock:
    """Seconds on the streams' clock; fed state-unit stamps and the loop's clock."""

    def __init__(self, start_s: float, idle_s: float) -> None:
        self.now_s = start_s
        self.idle_s = idle_s
        self._unit_usec: int | None = None
        self._unit_wall_s = -float("inf")
        self._wall_s = start_s

    def on_unit(self, time_usec: int, wall_s: float) -> None:
        """A new state unit stamped ``time_usec`` arrived at ``wall_s`` on the loop's clock."""
        self.on_wall(wall_s)
        if self._unit_usec is not None and time_usec > self._unit_usec:
            self.now_s += (time_usec - self._unit_usec) * 1e-6
        self._unit_usec = time_usec
        self._unit_wall_s = wall_s

    def on_wall(self, wall_s: float) -> float:
        """Advance by the loop-clock time up to ``wall_s`` that passed ``idle_s`` or more after the last unit."""
        idle_from = max(self._wall_s, self._unit_wall_s + self.idle_s)
        if wall_s > idle_from:
            self.now_s += wall_s - idle_from
        self._wall_s = max(self._wall_s, wall_s)
        return self.now_s
