"""MAVLink over UDP and TCP, with pymavlink's connection strings, for select()-driven loops.

Connection strings (pymavlink's own format):

* ``udpin:HOST:PORT`` binds and serves every peer that has sent to it within
  ``peer_timeout_s`` (several ground stations at once; replies go to each of them).
* ``udpout:HOST:PORT`` sends to a fixed address from an ephemeral port and reads replies.
* ``tcp:HOST:PORT`` connects as a client and reconnects (at most once a second) when the
  peer goes away.

:class:`MavlinkLink` adds framing: it packs outgoing messages with its own sequence
numbers and parses incoming bytes with one parser per peer, so a truncated frame from
one peer cannot corrupt another's stream. Over UDP a frame never spans datagrams, and
every MAVLink sender puts whole frames in a datagram, so a datagram is cut into frames by
their headers before pymavlink sees them: bytes where a frame should start end the
datagram (``bad_prefix``, counted once per datagram), and a frame that runs past its end
is dropped (``truncated``) rather than joined to the next datagram. Junk thus costs a
header check, not a byte-by-byte resynchronisation (``benchmarks/hostile_flood.py`` measures
it). A ``udpout`` link is point to point: its
socket is connected to the destination, so the kernel drops datagrams from any other
address (and the link drops any that slip through, ``foreign_source``), and an ICMP "port
unreachable" answering a send is seen: :attr:`MavlinkLink.peer_gone` counts such signs
that the peer is gone (over TCP: a refused, reset or closed connection). With a
:class:`~autopilot.wire.signing.Signing` every frame sent is signed and every frame received
must be (see :mod:`autopilot.wire.signing`).

Nothing received ever raises; what is dropped is counted in :attr:`MavlinkLink.rejected`
by reason: ``foreign_source``, ``truncated``, ``parse_error``, ``bad_prefix`` (bytes
where a frame should start), ``bad_length``, ``bad_crc``, ``bad_flags`` (unknown incompatibility
flags), ``bad_data`` (any other undecodable frame), ``unknown_message`` (an id outside the
common dialect), and the signing reasons ``unsigned``, ``bad_signature``,
``stale_timestamp``, ``replay``. Nothing here blocks: the owner waits on
:meth:`MavlinkLink.fileno` with ``select`` and then calls :meth:`MavlinkLink.poll`.
"""

from __future__ import annotations

import errno
import socket
import time
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol

from autopilot.errors import TetheredError
from autopilot.wire.datagram import split_datagram
from autopilot.wire.mavlink import frame, mavlink2, new_mav, payload_of
from autopilot.wire.signing import Signing

__all__ = ["Endpoint", "EndpointError", "MavlinkLink", "Received", "broadcast", "open_endpoint", "parse_endpoint"]

Address = tuple[str, int]
_MAX_DATAGRAM = 65535
_MAX_PEERS = 64
_BAD_DATA_REASONS = (("Bad prefix", "bad_prefix"), ("invalid MAVLink message length", "bad_length"),
                     ("invalid MAVLink CRC", "bad_crc"), ("invalid incompat_flags", "bad_flags"))
class EndpointError(TetheredError, ValueError):
    """A connection string is malformed or its socket cannot be opened."""


@dataclass(frozen=True)
class EndpointSpec:
    kind: str  # "udpin", "udpout" or "tcp"
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str) -> EndpointSpec:
    """Parse ``udpin:HOST:PORT``, ``udpout:HOST:PORT`` or ``tcp:HOST:PORT``."""
    parts = text.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "tcp"):
        raise EndpointError(f"endpoint {text!r} must look like udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT")
    kind, host, port_text = parts
    try:
        port = int(port_text)
    except ValueError:
        raise EndpointError(f"endpoint {text!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise EndpointError(f"endpoint {text!r}: port {port} is outside 1..65535")
    return EndpointSpec(kind, host or "127.0.0.1", port)


class Endpoint(Protocol):
    spec: EndpointSpec
    datagram: bool  # True when every read is one whole datagram (UDP)

    peer_gone: int  # signs that the peer is gone (ICMP port unreachable, a closed connection)

    def fileno(self) -> int: ...
    def accepts(self, addr: Address) -> bool: ...
    def send(self, data: bytes) -> None: ...
    def receive(self, limit: int | None = None) -> list[tuple[bytes, Address]]: ...
    def peers(self) -> list[Address]: ...
    def note_peer(self, addr: Address) -> None: ...
    def close(self) -> None: ...


def _drain(sock: socket.socket, limit: int | None,
           on_refused: Callable[[], None] | None = None) -> list[tuple[bytes, Address]]:
    """Read waiting datagrams from a non-blocking UDP socket, at most ``limit`` of them."""
    out: list[tuple[bytes, Address]] = []
    while limit is None or len(out) < limit:
        try:
            data, addr = sock.recvfrom(_MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            break
        except ConnectionRefusedError:  # ICMP port unreachable, answering an earlier send
            if on_refused is not None:
                on_refused()
            continue
        except OSError:
            continue
        out.append((data, addr))
    return out


class UdpServer:
    """``udpin``: bound socket; replies go to every peer that sent valid MAVLink within ``peer_timeout_s``."""

    datagram = True
    peer_gone = 0  # an unconnected socket hears no ICMP errors; peers expire instead

    def __init__(self, spec: EndpointSpec, peer_timeout_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.spec = spec
        self._clock = clock
        self._timeout_s = peer_timeout_s
        self._peers: OrderedDict[Address, float] = OrderedDict()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.bind((spec.host, spec.port))
        except OSError as exc:
            self.sock.close()
            raise EndpointError(f"cannot bind {spec}: {exc.strerror}") from exc
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def accepts(self, addr: Address) -> bool:
        del addr  # a server hears anyone
        return True

    def peers(self) -> list[Address]:
        now = self._clock()
        for addr in [a for a, seen in self._peers.items() if now - seen > self._timeout_s]:
            del self._peers[addr]
        return list(self._peers)

    def note_peer(self, addr: Address) -> None:
        """Serve ``addr`` from now on (called once it has sent a valid MAVLink frame)."""
        self._peers[addr] = self._clock()
        self._peers.move_to_end(addr)
        while len(self._peers) > _MAX_PEERS:
            self._peers.popitem(last=False)

    def send(self, data: bytes) -> None:
        for addr in self.peers():
            self.send_to(data, addr)

    def send_to(self, data: bytes, addr: Address) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            pass  # a vanished peer; it expires from the peer table by itself

    def receive(self, limit: int | None = None) -> list[tuple[bytes, Address]]:
        """Waiting datagrams, at most ``limit`` of them (the rest stay queued in the socket)."""
        return _drain(self.sock, limit)

    def close(self) -> None:
        self.sock.close()


class UdpClient:
    """``udpout``: sends to one fixed address; accepts datagrams from that address only."""

    datagram = True

    def __init__(self, spec: EndpointSpec) -> None:
        self.spec = spec
        try:
            self.addr = (socket.gethostbyname(spec.host), spec.port)
        except OSError as exc:
            raise EndpointError(f"cannot resolve {spec}: {exc}") from exc
        self.peer_gone = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.connect(self.addr)  # no traffic: it filters the source and reports ICMP errors
        except OSError as exc:
            self.sock.close()
            raise EndpointError(f"cannot reach {spec}: {exc.strerror}") from exc
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def _refused(self) -> None:
        self.peer_gone += 1

    def accepts(self, addr: Address) -> bool:
        return addr == self.addr

    def peers(self) -> list[Address]:
        return [self.addr]

    def note_peer(self, addr: Address) -> None:
        del addr  # the destination is fixed

    def send(self, data: bytes) -> None:
        for _ in range(2):
            try:
                self.sock.send(data)
                return
            except ConnectionRefusedError:  # an earlier send met a closed port; reporting it clears it
                self._refused()
            except OSError:
                return  # a full buffer: UDP semantics

    def receive(self, limit: int | None = None) -> list[tuple[bytes, Address]]:
        """Waiting datagrams, at most ``limit`` of them (the rest stay queued in the socket)."""
        return _drain(self.sock, limit, self._refused)

    def close(self) -> None:
        self.sock.close()


class TcpClient:
    """``tcp``: a client connection that reconnects at most once a second."""

    datagram = False

    def __init__(self, spec: EndpointSpec, clock: Callable[[], float] = time.monotonic) -> None:
        self.spec = spec
        self._clock = clock
        self._last_attempt = -1e9
        self.sock: socket.socket | None = None
        self._connected = False
        self.peer_gone = 0
        self._dummy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a quiet fd while disconnected
        self._reconnect()

    def _reconnect(self) -> None:
        if self._clock() - self._last_attempt < 1.0:
            return
        self._last_attempt = self._clock()
        if self.sock is not None:
            self.sock.close()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        code = self.sock.connect_ex((self.spec.host, self.spec.port))
        self._connected = code in (0, errno.EINPROGRESS, errno.EISCONN)

    def fileno(self) -> int:
        return self.sock.fileno() if self.sock is not None else self._dummy.fileno()

    def accepts(self, addr: Address) -> bool:
        del addr  # bytes come from the one connected peer
        return True

    def peers(self) -> list[Address]:
        return [(self.spec.host, self.spec.port)] if self._connected else []

    def note_peer(self, addr: Address) -> None:
        del addr  # one connection, one peer

    def send(self, data: bytes) -> None:
        if self.sock is None or not self._connected:
            self._reconnect()
            return
        try:
            self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            pass  # drop rather than block the loop
        except OSError:
            self._lost()

    def receive(self, limit: int | None = None) -> list[tuple[bytes, Address]]:
        """What one ``recv`` returns (``limit`` does not apply: a stream has no datagrams to count)."""
        del limit
        if self.sock is None:
            return []
        try:
            data = self.sock.recv(_MAX_DATAGRAM)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            self._lost()
            return []
        if not data:  # orderly close by the peer
            self._lost()
            return []
        return [(data, (self.spec.host, self.spec.port))]

    def _lost(self) -> None:
        if self._connected:
            self.peer_gone += 1
        self._connected = False
        self._reconnect()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self._dummy.close()


def open_endpoint(text: str) -> Endpoint:
    """Open the endpoint a connection string names (see the module docstring)."""
    spec = parse_endpoint(text)
    if spec.kind == "udpin":
        return UdpServer(spec)
    if spec.kind == "udpout":
        return UdpClient(spec)
    return TcpClient(spec)


class Received(NamedTuple):
    """One parsed message and the address it came from (a tuple: cheap to make for every message)."""

    msg: mavlink2.MAVLink_message
    addr: Address


class MavlinkLink:
    """MAVLink 2 framing over one endpoint: pack with our ids, parse per peer, count what is dropped."""

    def __init__(self, endpoint: Endpoint, system_id: int, component_id: int,
                 recorder: Callable[[bytes], None] | None = None, signing: Signing | None = None) -> None:
        self.endpoint = endpoint
        self.recorder = recorder  # receives every valid frame, in and out (e.g. a TlogWriter)
        self.signing = signing
        self.mav = new_mav(system_id, component_id)
        if signing is not None:
            signing.attach(self.mav)
        self._parsers: OrderedDict[Address, mavlink2.MAVLink] = OrderedDict()
        self.rejected: dict[str, int] = {}
        self.received = 0
        self.sent = 0

    def fileno(self) -> int:
        return self.endpoint.fileno()

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def _parser(self, addr: Address) -> mavlink2.MAVLink:
        parser = self._parsers.get(addr)
        if parser is None:
            parser = new_mav(self.mav.srcSystem, self.mav.srcComponent)  # no key: signatures are checked here
            self._parsers[addr] = parser
            while len(self._parsers) > _MAX_PEERS:
                self._parsers.popitem(last=False)
        else:
            self._parsers.move_to_end(addr)
        return parser

    def _bad_data(self, msg: mavlink2.MAVLink_message) -> None:
        reason = str(getattr(msg, "reason", ""))
        self._reject(next((code for prefix, code in _BAD_DATA_REASONS if reason.startswith(prefix)), "bad_data"))

    def poll(self, limit: int | None = None) -> list[Received]:
        """Every complete, CRC-valid (and, with signing, properly signed) message since the last call.

        ``limit`` bounds the datagrams read in one call, so a flood cannot hold the caller.
        """
        out: list[Received] = []
        for data, addr in self.endpoint.receive(limit):
            if not self.endpoint.accepts(addr):
                self._reject("foreign_source")
                continue
            if self.endpoint.datagram:
                frames, dropped = split_datagram(data)
                if dropped is not None:
                    self._reject(dropped)
            else:
                frames = [data]  # a stream: the peer's parser joins and resynchronises it
            for one in frames:
                out.extend(self._parse(one, addr))
        return out

    def _parse(self, data: bytes, addr: Address) -> list[Received]:
        """The messages pymavlink decodes from ``data`` (one frame, or stream bytes), checked."""
        out: list[Received] = []
        parser = self._parser(addr)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on hostile bytes
            self._reject("parse_error")
            self._parsers.pop(addr, None)  # start that peer's stream afresh
            return out
        if self.endpoint.datagram and parser.buf_len() > 0:  # a frame's header lied about it
            self._reject("truncated")
            self._parsers.pop(addr, None)
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self._bad_data(msg)
            elif kind == "UNKNOWN" or kind.startswith("UNKNOWN_"):
                self._reject("unknown_message")
            elif self.signing is not None and (reason := self.signing.check(msg.get_msgbuf())) is not None:
                self._reject(reason)
            else:
                self.received += 1
                self.endpoint.note_peer(addr)
                if self.recorder is not None:
                    self.recorder(bytes(msg.get_msgbuf()))
                out.append(Received(msg, addr))
        return out

    def _pack(self, msg: mavlink2.MAVLink_message, payload: bytes | None = None) -> bytes:
        """This link's frame of ``msg`` (its sequence, and with signing its signature); ``payload`` if packed."""
        if self.signing is not None:
            self.signing.before_pack(self.mav)
            data = msg.pack(self.mav)  # signed: the signature covers this link's sequence and id
        else:
            data = frame(msg, payload_of(msg) if payload is None else payload, self.mav.seq, self.mav.srcSystem,
                         self.mav.srcComponent)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.sent += 1
        if self.recorder is not None:
            self.recorder(data)
        return data

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        """Pack ``msg`` with this link's ids and send it to every current peer."""
        self.endpoint.send(self._pack(msg))

    def send_packed(self, packed: Sequence[tuple[mavlink2.MAVLink_message, bytes]]) -> None:
        """Send messages whose fields were already packed (:func:`broadcast`), in one datagram, in this link's frames.

        Each frame carries this link's own sequence number: MAVLink counts per link, so sharing
        another link's bytes would show gaps to this link's peers.
        """
        data = b"".join(self._pack(msg, payload) for msg, payload in packed)
        if data:
            self.endpoint.send(data)

    def send_to(self, msg: mavlink2.MAVLink_message, addr: Address) -> None:
        """Pack ``msg`` and send it to one peer (``udpin`` only; others send to their peer)."""
        data = self._pack(msg)
        send_to = getattr(self.endpoint, "send_to", None)
        if send_to is None:
            self.endpoint.send(data)
        else:
            send_to(data, addr)

    def peers(self) -> list[Address]:
        return self.endpoint.peers()

    @property
    def peer_gone(self) -> int:
        """Signs so far that the peer is gone: ICMP port unreachable (``udpout``), a lost connection (``tcp``)."""
        return self.endpoint.peer_gone

    def close(self) -> None:
        self.endpoint.close()


_DATAGRAM_BYTES = 1200  # frames sent together in one datagram up to this size (a loopback or LAN MTU holds it)


def broadcast(links: Sequence[MavlinkLink], msgs: Sequence[mavlink2.MAVLink_message]) -> None:
    """Send ``msgs`` on every link, each packed once; a link frames them with its own sequence.

    Frames go out several to a datagram, as PX4 sends them (whole frames only, so every
    MAVLink parser reads them), which saves a system call per message and per link.
    """
    batches: list[list[tuple[mavlink2.MAVLink_message, bytes]]] = [[]]
    size = 0
    for msg in msgs:
        payload = payload_of(msg)
        frame_bytes = len(payload) + 12 + 13  # header and CRC, and a signature if signing
        if batches[-1] and size + frame_bytes > _DATAGRAM_BYTES:
            batches.append([])
            size = 0
        batches[-1].append((msg, payload))
        size += frame_bytes
    for link in links:
        for batch in batches:
            link.send_packed(batch)
