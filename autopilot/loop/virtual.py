"""Several step-form loops in one thread on a virtual clock: an in-process closed loop.

A step-form loop has ``next_wake_s()`` (when it next has something due, on the shared clock)
and ``wake()`` (read its links, do what is due now): :class:`autopilot.loop.flight.FlightLoop`
and :class:`vehicle_sim.runner.Runner` both are. :func:`run_virtual` advances a
:class:`VirtualClock` from one due time to the next and wakes every loop there, again while
any in-memory endpoint (:mod:`autopilot.links.memory`) still holds a datagram, so a message
sent at an instant is handled at that instant. Compute takes no virtual time; whatever a loop
measures with its own wall timer (the controller's compute) is still real. Lockstep loops
answer each other at once, so a lockstep flight passes at one instant of the virtual clock:
``until`` is checked between every round of wakes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Protocol

from autopilot.links.memory import MemoryEndpoint

__all__ = ["StepLoop", "VirtualClock", "run_virtual"]

class StepLoop(Protocol):
    def next_wake_s(self) -> float: ...
    def wake(self) -> None: ...


class VirtualClock:
    """A clock that only moves when told to; call it for the time (s)."""

    def __init__(self, start_s: float = 0.0) -> None:
        self.now_s = start_s

    def __call__(self) -> float:
        return self.now_s

    def advance_to(self, t_s: float) -> None:
        if t_s > self.now_s:
            self.now_s = t_s


def run_virtual(clock: VirtualClock, loops: Sequence[StepLoop], endpoints: Sequence[MemoryEndpoint],
                until: Callable[[], bool], max_s: float) -> None:
    """Wake ``loops`` at their due times until ``until()`` or ``max_s`` of virtual time have passed.

    The loops must have been started.
    """
    stop_s = clock.now_s + max_s
    next_wakes = tuple(loop.next_wake_s for loop in loops)  # bound once: this loop runs thousands of times
    wakes = tuple(loop.wake for loop in loops)
    pendings = tuple(endpoint.pending for endpoint in endpoints)

    def pending() -> bool:
        for endpoint_pending in pendings:
            if endpoint_pending():
                return True
        return False

    while not until():
        due_s = math.inf
        for next_wake_s in next_wakes:
            wake_s = next_wake_s()
            if wake_s < due_s:
                due_s = wake_s
        if due_s > stop_s:  # nothing due before the end (inf: nothing due at all)
            clock.advance_to(stop_s)
            return
        clock.advance_to(due_s)
        for wake in wakes:
            wake()
        # Deliver what was sent at this instant; in lockstep the whole flight happens here.
        while pending() and not until():
            for wake in wakes:
                wake()
