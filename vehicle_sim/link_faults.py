"""Packet loss and delay on one direction of the simulator link, as a pure queue.

A :class:`FaultyChannel` sits between the loop and the socket. :meth:`~FaultyChannel.push`
drops an item with probability ``drop_probability`` (drawn from the caller's generator)
or queues it for release ``delay_s`` later; the loop asks :meth:`~FaultyChannel.due` for
what may go now and waits on the socket no longer than :meth:`~FaultyChannel.next_release_s`.
The delay is constant, so order is kept. Times are whatever clock the caller uses (the
simulator uses the wall clock: loss and delay are properties of the network).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from autopilot.errors import TetheredError

__all__ = ["FaultyChannel", "LinkFaults", "LinkFaultError"]

T = TypeVar("T")


class LinkFaultError(TetheredError, ValueError):
    """A link fault setting is out of range."""


@dataclass(frozen=True)
class LinkFaults:
    """Faults of one link direction: independent per-packet loss, constant added delay."""

    drop_probability: float = 0.0  # in [0, 1)
    delay_s: float = 0.0  # >= 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.drop_probability) and 0.0 <= self.drop_probability < 1.0):
            raise LinkFaultError(f"drop probability {self.drop_probability!r} must lie in [0, 1)")
        if not (math.isfinite(self.delay_s) and self.delay_s >= 0.0):
            raise LinkFaultError(f"delay {self.delay_s!r} s must be a finite number >= 0")


class FaultyChannel(Generic[T]):
    """FIFO that loses and delays items per :class:`LinkFaults`; counts what it dropped."""

    def __init__(self, faults: LinkFaults, rng: np.random.Generator | None = None) -> None:
        if faults.drop_probability > 0.0 and rng is None:
            raise LinkFaultError("a lossy channel needs a random generator")
        self.faults = faults
        self._rng = rng
        self._queue: deque[tuple[float, T]] = deque()
        self.dropped = 0
        self.passed = 0

    def push(self, item: T, now_s: float) -> None:
        """Offer ``item`` at time ``now_s``: lost, or released at ``now_s + delay_s``."""
        if self._rng is not None and self.faults.drop_probability > 0.0 \
                and self._rng.random() < self.faults.drop_probability:
            self.dropped += 1
            return
        self._queue.append((now_s + self.faults.delay_s, item))

    def due(self, now_s: float) -> list[T]:
        """Every queued item whose release time is at or before ``now_s``, oldest first."""
        queue = self._queue
        if not queue or queue[0][0] > now_s:
            return []
        out = []
        while queue and queue[0][0] <= now_s:
            out.append(queue.popleft()[1])
        self.passed += len(out)
        return out

    def next_release_s(self) -> float | None:
        """Release time of the oldest queued item, or ``None`` when empty."""
        return self._queue[0][0] if self._queue else None
