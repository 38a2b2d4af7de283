"""After-command work that is shed, and counted, when it would push the next release late.

The loop runs its after-command tasks (telemetry, the flight log, ground-station input and
streams, the timing report) in the rest of the period. Each task's cost is learned from its
runs on the loop's clock: a run sets the estimate to its duration, or to half the standing
estimate if that is more, so one slow run counts at once and fast runs wear it down. A task
whose estimate would take it past the limit (the next release less a guard) is not run, and
is counted under its name; nothing is shed silently. While a task is shed its estimate
halves every ``half_life_s`` of the loop's clock, so a task that was slow for a while is
tried again: a task that stays too slow costs one late release per retry, not one per cycle.
"""

from __future__ import annotations

from collections import Counter

__all__ = ["Shedder"]


class Shedder:
    """Admits or sheds named tasks against a time limit from their learned cost (seconds)."""

    def __init__(self, half_life_s: float = 5.0) -> None:
        self.half_life_s = half_life_s
        self._cost: dict[str, tuple[float, float]] = {}  # task -> (estimate s, when it was set)
        self.shed: Counter[str] = Counter()

    def estimate_s(self, task: str, now_s: float) -> float:
        """What ``task`` is expected to take if started at ``now_s``."""
        cost_s, at_s = self._cost.get(task, (0.0, now_s))
        return cost_s * 0.5 ** (max(0.0, now_s - at_s) / self.half_life_s)

    def admit(self, task: str, now_s: float, limit_s: float) -> bool:
        """True if ``task`` may run at ``now_s`` and still end by ``limit_s``; else it is shed and counted."""
        if now_s + self.estimate_s(task, now_s) <= limit_s:
            return True
        self.shed[task] += 1
        return False

    def ran(self, task: str, start_s: float, end_s: float) -> None:
        """File a run of ``task`` from ``start_s`` to ``end_s``."""
        self._cost[task] = (max(end_s - start_s, 0.5 * self.estimate_s(task, start_s)), end_s)
