"""In-memory datagram endpoints: two programs' loops in one process, over real MAVLink bytes.

``MavlinkLink(MemoryEndpoint)`` packs, frames, parses and signs exactly as it does over UDP,
so the wire's float32 quantisation and every check on received frames are the real ones;
only the socket is gone. A datagram sent on one end of a :func:`memory_pair` is readable on
the other at once (delay and loss are the business of whoever drives the loops, for example
the simulator's link-fault channels). There is no file descriptor: a loop driven over
memory endpoints is given its ``wait`` (see :class:`autopilot.loop.flight.FlightLoop`).
"""

from __future__ import annotations

from collections import deque

from autopilot.links.transport import Address, EndpointError, EndpointSpec

__all__ = ["MemoryEndpoint", "memory_pair"]


class MemoryEndpoint:
    """One end of an in-memory datagram link; see :func:`memory_pair`."""

    datagram = True
    peer_gone = 0  # a peer in the same process cannot vanish without the caller knowing

    def __init__(self, address: Address) -> None:
        self.address = address
        self.spec = EndpointSpec("memory", address[0], address[1])
        self.peer: MemoryEndpoint | None = None
        self._inbox: deque[tuple[bytes, Address]] = deque()
        self.closed = False

    def fileno(self) -> int:
        raise EndpointError(f"{self.spec} has no file descriptor: drive its loop with an injected wait")

    def pending(self) -> bool:
        """True when a datagram is waiting to be received."""
        return bool(self._inbox)

    def accepts(self, addr: Address) -> bool:
        return self.peer is not None and addr == self.peer.address

    def send(self, data: bytes) -> None:
        peer = self.peer
        if peer is not None and not peer.closed and not self.closed:
            peer._inbox.append((bytes(data), self.address))

    def send_to(self, data: bytes, addr: Address) -> None:
        if self.peer is not None and addr == self.peer.address:
            self.send(data)

    def receive(self, limit: int | None = None) -> list[tuple[bytes, Address]]:
        count = len(self._inbox) if limit is None else min(limit, len(self._inbox))
        return [self._inbox.popleft() for _ in range(count)]

    def peers(self) -> list[Address]:
        return [] if self.peer is None else [self.peer.address]

    def note_peer(self, addr: Address) -> None:
        del addr  # the one peer is fixed at pairing

    def close(self) -> None:
        self.closed = True
        self._inbox.clear()


def memory_pair(a: Address = ("memory", 1), b: Address = ("memory", 2)) -> tuple[MemoryEndpoint, MemoryEndpoint]:
    """Two connected endpoints: what one sends, the other receives."""
    if a == b:
        raise EndpointError(f"the two ends of a memory link need different addresses, both are {a}")
    left, right = MemoryEndpoint(a), MemoryEndpoint(b)
    left.peer, right.peer = right, left
    return left, right
