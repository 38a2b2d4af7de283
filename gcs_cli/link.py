"""The ground station's MAVLink connection to one vehicle: ids, keep-alive, bounded waits.

``gcs`` talks to the autopilot's ground-station server (``udpin``) from a ``udpout``
endpoint as system 255, component ``MAV_COMP_ID_MISSIONPLANNER``. The server streams only
to peers that send, so :class:`VehicleLink` sends a GCS HEARTBEAT every second while it
waits. Every wait is bounded and returns within 0.1 s of the stop event being set
(the SIGINT handler sets it), raising :class:`~gcs_cli.exit_codes.Interrupted`. With a
:class:`~autopilot.wire.signing.Signing` every frame is signed and unsigned replies are dropped.
"""

from __future__ import annotations

import math
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.signing import Signing
from autopilot.wire.statustext import StatusTextAssembler
from gcs_cli.exit_codes import Interrupted, NoVehicle, TimedOut

__all__ = ["GCS_COMPONENT_ID", "GCS_SYSTEM_ID", "PendingCommand", "VehicleLink", "text_of"]

M = mavlink2
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = M.MAV_COMP_ID_MISSIONPLANNER
HEARTBEAT_INTERVAL_S = 1.0
_MAX_WAIT_S = 0.1  # longest single select, so a stop request is seen promptly


def text_of(value: bytes | str) -> str:
    """A MAVLink char[] field as text, without trailing NULs."""
    text = value.decode("utf-8", "replace") if isinstance(value, bytes) else str(value)
    return text.rstrip("\x00")


@dataclass
class PendingCommand:
    """A COMMAND_LONG re-sent until its COMMAND_ACK comes, at most ``attempts`` times, ``interval_s`` apart."""

    command: int
    params: tuple[float, float, float, float, float, float, float]
    attempts: int = 3
    interval_s: float = 1.0
    sent: int = 0
    next_s: float = -math.inf
    result: int | None = None  # MAV_RESULT of the ACK, once it came

    def due(self, now_s: float) -> bool:
        return self.result is None and self.sent < self.attempts and now_s >= self.next_s

    def given_up(self, now_s: float) -> bool:
        return self.result is None and self.sent >= self.attempts and now_s >= self.next_s

    def on_ack(self, msg: mavlink2.MAVLink_message) -> bool:
        """File ``msg`` if it is this command's COMMAND_ACK (IN_PROGRESS is not final); True if it was."""
        if msg.get_type() != "COMMAND_ACK" or msg.command != self.command or self.sent == 0:
            return False
        if msg.result != M.MAV_RESULT_IN_PROGRESS:
            self.result = int(msg.result)
        return True


class VehicleLink:
    """One vehicle (by system id) over one MAVLink endpoint."""

    def __init__(self, endpoint: str, system_id: int, stop: threading.Event,
                 clock: Callable[[], float] = time.monotonic, signing: Signing | None = None) -> None:
        self.link = MavlinkLink(open_endpoint(endpoint), GCS_SYSTEM_ID, GCS_COMPONENT_ID, signing=signing)
        self.endpoint = endpoint
        self.system_id = system_id
        self.component_id = 0  # broadcast until the autopilot's heartbeat names it
        self.stop = stop
        self.clock = clock
        self.heartbeat: mavlink2.MAVLink_heartbeat_message | None = None
        self.heartbeat_s = -math.inf  # when the latest vehicle heartbeat arrived
        self._next_keepalive_s = -math.inf
        self._texts = StatusTextAssembler()

    @property
    def mav(self) -> mavlink2.MAVLink:
        return self.link.mav

    def send(self, msg: mavlink2.MAVLink_message) -> None:
        self.link.send(msg)

    def send_command(self, pending: PendingCommand, now_s: float) -> None:
        """Send (or re-send) ``pending``; the confirmation field counts the attempts."""
        self.send(self.mav.command_long_encode(self.system_id, self.component_id, pending.command, pending.sent,
                                               *pending.params))
        pending.sent += 1
        pending.next_s = now_s + pending.interval_s

    def receive(self, timeout_s: float) -> list[mavlink2.MAVLink_message]:
        """Messages from the vehicle within at most ``timeout_s`` (capped at 0.1 s); keeps the link alive.

        Chunked STATUSTEXT comes out as one message carrying the whole text.
        """
        now = self.clock()
        if now >= self._next_keepalive_s:
            self._next_keepalive_s = now + HEARTBEAT_INTERVAL_S
            self.send(self.mav.heartbeat_encode(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE))
        if self.stop.is_set():
            raise Interrupted("interrupted")
        ready, _, _ = select.select([self.link.fileno()], [], [], min(max(timeout_s, 0.0), _MAX_WAIT_S))
        if not ready:
            return []
        now = self.clock()
        out = []
        for received in self.link.poll():
            msg = received.msg
            if msg.get_srcSystem() != self.system_id:
                continue
            if msg.get_type() == "HEARTBEAT" and msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                self.heartbeat, self.heartbeat_s = msg, now
                self.component_id = msg.get_srcComponent()
            if msg.get_type() == "STATUSTEXT":  # pass on whole texts only, chunks joined
                text = self._texts.add(msg.get_srcSystem(), msg.get_srcComponent(), text_of(msg.text),
                                       msg.id, msg.chunk_seq)
                if text is None:
                    continue
                msg.text = text
            out.append(msg)
        return out

    def connect(self, timeout_s: float) -> mavlink2.MAVLink_heartbeat_message:
        """Wait for the vehicle's HEARTBEAT (asking for one each second); raises NoVehicle."""
        deadline = self.clock() + timeout_s
        ask = PendingCommand(M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0),
                             attempts=math.ceil(timeout_s) + 1)
        while self.heartbeat is None:
            now = self.clock()
            if now >= deadline:
                raise NoVehicle(f"no vehicle: no HEARTBEAT from system {self.system_id} on {self.endpoint} "
                                f"within {timeout_s:g} s (is the autopilot running?)")
            if ask.due(now):
                self.send_command(ask, now)
            self.receive(deadline - now)
        return self.heartbeat

    def run_command(self, command: int, params: tuple[float, float, float, float, float, float, float],
                    on_message: Callable[[mavlink2.MAVLink_message], None] | None = None) -> int:
        """Send a command until acknowledged; returns the MAV_RESULT, raises TimedOut without an ACK."""
        pending = PendingCommand(command, params)
        while pending.result is None:
            now = self.clock()
            if pending.given_up(now):
                raise TimedOut(f"no COMMAND_ACK for command {command} after {pending.attempts} attempts")
            if pending.due(now):
                self.send_command(pending, now)
            for msg in self.receive(pending.next_s - now):
                if not pending.on_ack(msg) and on_message is not None:
                    on_message(msg)
        return pending.result

    def await_statustext(self, accept: Callable[[str], bool], timeout_s: float) -> str | None:
        """The first STATUSTEXT that ``accept`` takes within ``timeout_s``, else None."""
        deadline = self.clock() + timeout_s
        while (now := self.clock()) < deadline:
            for msg in self.receive(deadline - now):
                if msg.get_type() == "STATUSTEXT" and accept(text_of(msg.text)):
                    return text_of(msg.text)
        return None

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
