"""After-command work that is shed, and counted, when it would push the next release late.

The loop runs its after-command tasks (telemetry, the flight log, ground-station input and
streams) in the rest of the period. Each task's cost is learned from its runs on the loop's
clock as a decaying maximum: a slow run raises the estimate at once, each later run or shed
halves what is left above the newest duration, so a task that was slow once is tried again
within a few cycles. A task whose estimated cost would end past the limit (the next release
less a guard) is not run this time and is counted under its name; nothing is shed silently.
"""

from __future__ import annotations

from collections import Counter

__all__ = ["Shedder"]

_DECAY = 0.5  # what is kept of the old estimate at each run or shed


class Shedder:
    """Admits or sheds named tasks against a time limit from their learned cost (seconds)."""

    def __init__(self) -> None:
        self.cost_s: dict[str, float] = {}
        self.shed: Counter[str] = Counter()

    def admit(self, task: str, now_s: float, limit_s: float) -> bool:
        """True if ``task`` may run at ``now_s`` and still end by ``limit_s``; else it is shed and counted."""
        cost = self.cost_s.get(task, 0.0)
        if now_s + cost <= limit_s:
            return True
        self.shed[task] += 1
        self.cost_s[task] = cost * _DECAY
        return False

    def ran(self, task: str, took_s: float) -> None:
        """File how long a run of ``task`` took."""
        self.cost_s[task] = max(took_s, self.cost_s.get(task, 0.0) * _DECAY)
