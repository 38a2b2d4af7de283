"""Stale-state detection: no state unit for too long, or a sign that the simulator is gone.

The limit is ``stale_periods`` control periods of the loop's clock in real time; in lockstep,
simulated time cannot pass without the simulator, so a stall of ``lockstep_stall_s`` on the
loop's clock counts instead. A sign since the latest unit that the simulator's process is gone
(its port answered a command with ICMP "port unreachable"; over TCP, the connection closed)
makes the state stale at once. The first fresh unit ends the episode.
"""

from __future__ import annotations

import math

__all__ = ["StaleDetector"]


class StaleDetector:
    """Turns stale after ``limit_s`` without a unit, or on a new peer-gone sign; see the module docstring."""

    def __init__(self, limit_s: float) -> None:
        if not (math.isfinite(limit_s) and limit_s > 0.0):
            raise ValueError(f"stale limit {limit_s!r} s must be a finite number > 0")
        self.limit_s = limit_s
        self.stale = False
        self.episodes = 0
        self.latest_arrival_s = -math.inf
        self._gone_at_latest = 0
        self._seen = False

    def on_state(self, now_s: float, peer_gone: int) -> bool:
        """File a fresh unit's arrival; True when it ends a stale episode."""
        self._seen = True
        self.latest_arrival_s = now_s
        self._gone_at_latest = peer_gone
        ended, self.stale = self.stale, False
        return ended

    def check(self, now_s: float, peer_gone: int) -> str | None:
        """The reason, when the state turns stale at ``now_s``; None otherwise (or already stale)."""
        if not self._seen or self.stale:
            return None
        if now_s - self.latest_arrival_s > self.limit_s:
            why = f"none for {self.limit_s:.2f} s"
        elif peer_gone > self._gone_at_latest:
            why = "the simulator is gone (its port is closed)"
        else:
            return None
        self.stale = True
        self.episodes += 1
        return why

    def next_check_s(self) -> float:
        """When the timeout would next turn the state stale (inf when it cannot)."""
        if not self._seen or self.stale:
            return math.inf
        return self.latest_arrival_s + self.limit_s + 1e-4
