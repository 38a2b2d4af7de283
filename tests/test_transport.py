"""MAVLink framing over real loopback sockets: several peers, garbage, restarts."""

from __future__ import annotations

import select
import socket

import pytest

from autopilot.links.transport import EndpointError, MavlinkLink, open_endpoint, parse_endpoint


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_poll(link: MavlinkLink, count: int, timeout_s: float = 2.0) -> list:
    got: list = []
    while len(got) < count:
        ready, _, _ = select.select([link.fileno()], [], [], timeout_s)
        if not ready:
            break
        got.extend(link.poll())
    return got


@pytest.mark.parametrize("text,problem", [
    ("udp:127.0.0.1:1", "must look like"),
    ("udpin:127.0.0.1:x", "not a number"),
    ("udpout:127.0.0.1:70000", "outside 1..65535"),
])
def test_bad_connection_strings_name_the_problem(text: str, problem: str) -> None:
    with pytest.raises(EndpointError, match=problem):
        parse_endpoint(text)


def test_server_answers_every_client_and_survives_garbage() -> None:
    port = _free_port()
    server = MavlinkLink(open_endpoint(f"udpin:127.0.0.1:{port}"), 1, 1)
    clients = [MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 255, 190 + i) for i in range(2)]
    try:
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.sendto(b"\xfd\x09garbage-that-looks-like-a-frame", ("127.0.0.1", port))
        raw.close()
        for c in clients:
            c.send(c.mav.heartbeat_encode(6, 8, 0, 0, 0))
        got = _wait_poll(server, 2)
        assert sorted(r.msg.get_srcComponent() for r in got) == [190, 191]
        assert len(server.peers()) == 2
        server.send(server.mav.statustext_encode(6, b"hello"))
        for c in clients:
            (reply,) = _wait_poll(c, 1)
            assert reply.msg.get_type() == "STATUSTEXT" and reply.msg.get_srcSystem() == 1
    finally:
        server.close()
        for c in clients:
            c.close()


def test_client_sending_before_the_server_exists_does_not_fail() -> None:
    port = _free_port()
    client = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 1, 1)
    try:
        for _ in range(3):  # ICMP port unreachable must not surface as an exception
            client.send(client.mav.heartbeat_encode(6, 8, 0, 0, 0))
            assert client.poll() == []
        server = MavlinkLink(open_endpoint(f"udpin:127.0.0.1:{port}"), 2, 1)
        try:
            client.send(client.mav.heartbeat_encode(6, 8, 0, 0, 0))
            assert [r.msg.get_type() for r in _wait_poll(server, 1)] == ["HEARTBEAT"]
        finally:
            server.close()
    finally:
        client.close()


def test_a_closed_destination_port_is_seen_and_a_pending_error_loses_no_datagram() -> None:
    port = _free_port()
    client = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 1, 1)
    try:
        client.send(client.mav.heartbeat_encode(6, 8, 0, 0, 0))  # answered by ICMP port unreachable
        ready, _, _ = select.select([client.fileno()], [], [], 2.0)
        assert ready and client.poll() == [] and client.peer_gone == 1
        client.send(client.mav.heartbeat_encode(6, 8, 0, 0, 0))  # a second error now pending, unread
        server = MavlinkLink(open_endpoint(f"udpin:127.0.0.1:{port}"), 2, 1)
        try:
            select.select([client.fileno()], [], [], 2.0)
            client.send(client.mav.statustext_encode(6, b"after"))  # clears the pending error, then goes
            got = _wait_poll(server, 1)
            assert [r.msg.get_type() for r in got] == ["STATUSTEXT"], got
            assert client.peer_gone == 2
        finally:
            server.close()
    finally:
        client.close()
