"""Event rate limiting: the same event, by key, at most once per interval of the loop's clock."""

from __future__ import annotations

import math

__all__ = ["EventLimiter"]


class EventLimiter:
    """``allow(key, now_s)`` is True at most once per ``interval_s`` for each key."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self._last_s: dict[str, float] = {}
        self.suppressed = 0

    def allow(self, key: str | None, now_s: float) -> bool:
        if key is None:
            return True
        if now_s - self._last_s.get(key, -math.inf) < self.interval_s:
            self.suppressed += 1
            return False
        self._last_s[key] = now_s
        return True
