"""An in-memory simulator link for in-process flights: message objects, quantised as the wire does.

:meth:`MemoryLink.pair` gives the two ends. ``send`` hands the other end the message with
every ``float`` field rounded to float32 (what packing a MAVLink 2 frame does: the state's
positions, quaternion, velocities and rates, the command's normalised controls), without
building the bytes, so nothing but the quantisation of the wire is modelled here; delay
and loss are the simulator's own seeded :class:`~vehicle_sim.link_faults.FaultyChannel` s.
``tests/test_campaign_loop.py`` checks the rounding against pack and parse of the real
frames. Packing and parsing the real bytes costs about 155 us per state unit, three
times the rest of a cycle at 50 units/s (measured: see the campaign section of the README).
"""

from __future__ import annotations

import struct
from collections import deque

from autopilot.links.transport import Received
from autopilot.wire.mavlink import mavlink2, new_mav

__all__ = ["MemoryLink"]

_ADDRESS = ("memory", 0)


class _Plan:
    """Where a message type's float fields are: scalar names, array names with their slice of the flat list."""

    def __init__(self, msg: mavlink2.MAVLink_message) -> None:
        scalars: list[str] = []
        arrays: list[tuple[str, int]] = []
        for name, ftype in zip(msg.fieldnames, msg.fieldtypes, strict=True):
            if ftype == "float":
                value = getattr(msg, name)
                if isinstance(value, list):
                    arrays.append((name, len(value)))
                else:
                    scalars.append(name)
        self.scalars = tuple(scalars)
        at = len(scalars)
        self.arrays: tuple[tuple[str, int, int], ...] = ()
        for name, length in arrays:
            self.arrays += ((name, at, at + length),)
            at += length
        self.packer = struct.Struct(f"<{at}f")


_PLANS: dict[type, _Plan] = {}  # message class -> its plan


def quantised(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    """``msg`` with every float field (and float array element) rounded to float32, in place."""
    plan = _PLANS.get(type(msg))
    if plan is None:
        plan = _PLANS[type(msg)] = _Plan(msg)
    fields = vars(msg)
    flat = [fields[name] for name in plan.scalars]
    for name, _, _ in plan.arrays:
        flat += fields[name]
    rounded = plan.packer.unpack(plan.packer.pack(*flat))
    fields.update(zip(plan.scalars, rounded, strict=False))  # the scalars come first; the arrays follow
    for name, start, stop in plan.arrays:
        fields[name] = list(rounded[start:stop])
    return msg


class MemoryLink:
    """One end of an in-memory link; satisfies the loop's and the runner's ``Link`` protocols."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = new_mav(system_id, component_id)
        self.peer: MemoryLink | None = None
        self.inbox: deque[Received] = deque()
        self.rejected: dict[str, int] = {}
        self.peer_gone = 0

    @classmethod
    def pair(cls, ids_a: tuple[int, int], ids_b: tuple[int, int]) -> tuple[MemoryLink, MemoryLink]:
        a, b = cls(*ids_a), cls(*ids_b)
        a.peer, b.peer = b, a
        return a, b

    def pending(self) -> bool:
        """True when a message is waiting (what :func:`autopilot.loop.virtual.run_virtual` asks)."""
        return bool(self.inbox)

    def poll(self, limit: int | None = None) -> list[Received]:
        """Every message sent by the other end since the last call (``limit`` is ignored: no flood here)."""
        del limit
        inbox = self.inbox
        if not inbox:
            return []
        out = list(inbox)
        inbox.clear()
        return out

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        if self.peer is None:
            raise RuntimeError("a MemoryLink is made in pairs (MemoryLink.pair)")
        self.peer.inbox.append(Received(quantised(msg), _ADDRESS))

    def send_to(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> None:
        del addr
        self.send(msg)

    def fileno(self) -> int:
        raise OSError("an in-memory link has no file descriptor: inject a wait")

    def close(self) -> None:
        self.inbox.clear()
