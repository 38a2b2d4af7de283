"""Missions for the planar vehicle: the MAVLink mission protocol and mission flight, as pure policies.

:class:`MissionProtocol` speaks the MAVLink mission protocol as QGroundControl and MAVSDK
expect of PX4: it takes decoded messages (and ``now_s``) and returns the messages to send
and what changed; it owns no socket and no clock.

* Upload: MISSION_COUNT, then the vehicle asks for each item with MISSION_REQUEST_INT and
  answers the last with MISSION_ACK. A request unanswered for :data:`REQUEST_TIMEOUT_S` is
  sent again, at most :data:`REQUEST_RETRIES` times, then the upload is cancelled
  (MISSION_ACK ``OPERATION_CANCELLED``). An item out of order is answered with a request
  for the expected one. Every item is checked as it arrives; a refused item ends the
  upload with a MISSION_ACK error and a reason (for STATUSTEXT), and the stored mission
  stays as it was. The new mission replaces the old one only when the last item is in.
* Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or the older
  MISSION_REQUEST) -> MISSION_ITEM_INT (MISSION_ITEM), each item exactly as uploaded.
* MISSION_CLEAR_ALL clears; MISSION_SET_CURRENT picks the item to fly next.
* Fence and rally types: downloads are empty, an empty upload or a clear is accepted,
  anything else is refused (``MAV_MISSION_UNSUPPORTED``): the planar vehicle has neither.

Items (anything else is refused at upload, naming what is supported):

* ``MAV_CMD_NAV_WAYPOINT``: param1 hold time (s, >= 0), param2 acceptance radius (m; 0
  means :data:`DEFAULT_ACCEPTANCE_M`), in ``MAV_FRAME_GLOBAL(_INT)`` (altitude above MSL),
  ``MAV_FRAME_GLOBAL_RELATIVE_ALT(_INT)`` (altitude above home, what QGroundControl's Plan
  view uses) or ``MAV_FRAME_LOCAL_NED``. Planar mapping: north = x, altitude above home =
  y; the east offset must be within :data:`EAST_TOLERANCE_M` of 0 (the home meridian),
  else the item is refused because the vehicle is planar. The planar point must pass the
  controller's target check (an admissible steady state reaches it).
* ``MAV_CMD_NAV_TAKEOFF`` (QGroundControl starts every multicopter plan with one): a
  waypoint at the item's altitude, at its position when it has one, else above home;
  no hold, the default acceptance radius.
* ``MAV_CMD_NAV_RETURN_TO_LAUNCH``: fly home (planar (0, 0)) and hold there.

:class:`MissionExecutor` flies a stored mission: :meth:`MissionExecutor.update` takes the
position and ``now_s`` (simulated time in lockstep) and returns the reference to fly and
the items reached. An item is reached inside its acceptance radius; the next one starts
after its hold time; after the last (or an RTL item) the mission is finished.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field

from autopilot.wire import frames
from autopilot.wire.mavlink import mavlink2

__all__ = [
    "DEFAULT_ACCEPTANCE_M",
    "EAST_TOLERANCE_M",
    "MissionExecutor",
    "MissionItem",
    "MissionProtocol",
    "MissionStep",
    "ProtocolReply",
    "Refused",
    "Send",
    "decode_item",
    "planar_point",
]

M = mavlink2
DEFAULT_ACCEPTANCE_M = 0.2  # when an item's param2 is 0
EAST_TOLERANCE_M = 0.05  # a planar vehicle flies on the home meridian only
REQUEST_TIMEOUT_S = 0.5  # an item request unanswered this long is sent again
REQUEST_RETRIES = 5
MAX_ITEMS = 500
HOME_M = (0.0, 0.0)  # planar position of the home point
INT32_MAX = 2**31 - 1  # COMMAND_INT's "no value" for x and y

_MISSION, _FENCE, _RALLY, _ALL = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE,
                                  M.MAV_MISSION_TYPE_RALLY, M.MAV_MISSION_TYPE_ALL)
_GLOBAL_MSL = (M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT)
_GLOBAL_RELATIVE = (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
_FRAMES_TEXT = "GLOBAL(_INT), GLOBAL_RELATIVE_ALT(_INT) or LOCAL_NED"


@dataclass(frozen=True)
class Refused:
    """Why a position, item or request is refused, with the MAV_MISSION_RESULT to answer."""

    result: int
    reason: str


def planar_point(frame: int, x: float, y: float, z: float, home: frames.Home,
                 active_m: tuple[float, float]) -> tuple[float, float] | Refused:
    """The planar (x, y-up) point, m, of a MAVLink position in ``frame``; NaN keeps ``active_m``'s value.

    Global frames take degrees for ``x``/``y`` (latitude, longitude); ``MAV_FRAME_LOCAL_NED``
    takes metres (north, east, down). Callers scale the integer fields first.
    """
    if frame in _GLOBAL_MSL or frame in _GLOBAL_RELATIVE:
        if math.isnan(x) != math.isnan(y):
            return Refused(M.MAV_MISSION_INVALID_PARAM5_X, "latitude and longitude must both be given or both NaN")
        if math.isnan(x):
            north_m, east_m = active_m[0], 0.0
        else:
            north_m, east_m, _ = frames.planar_from_global(x, y, home.alt_m, home)
        up_m = active_m[1] if math.isnan(z) else (z - home.alt_m if frame in _GLOBAL_MSL else z)
    elif frame == M.MAV_FRAME_LOCAL_NED:
        north_m = active_m[0] if math.isnan(x) else x
        east_m = 0.0 if math.isnan(y) else y
        up_m = active_m[1] if math.isnan(z) else -z
    else:
        return Refused(M.MAV_MISSION_UNSUPPORTED_FRAME, f"frame {frame} is not supported (use {_FRAMES_TEXT})")
    if not (math.isfinite(north_m) and math.isfinite(east_m) and math.isfinite(up_m)):
        return Refused(M.MAV_MISSION_INVALID_PARAM5_X, "position is not finite")
    if abs(east_m) > EAST_TOLERANCE_M:
        return Refused(M.MAV_MISSION_INVALID_PARAM6_Y,
                       f"east offset {east_m:.2f} m: the vehicle is planar and flies only on the home meridian "
                       f"(|east| <= {EAST_TOLERANCE_M} m)")
    return (north_m, up_m)


@dataclass(frozen=True)
class MissionItem:
    """One stored item: its wire fields as uploaded (so a download returns them unchanged) and its meaning.

    ``x``/``y`` are MISSION_ITEM_INT's integers (degrees x 1e7 in global frames, metres x
    1e4 in local ones); ``reference_m`` is the planar point to fly, ``hold_s`` and
    ``acceptance_m`` when it counts as reached and left.
    """

    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float
    reference_m: tuple[float, float]
    hold_s: float
    acceptance_m: float

    def to_int_message(self, seq: int, target: tuple[int, int]) -> mavlink2.MAVLink_message:
        return M.MAVLink_mission_item_int_message(target[0], target[1], seq, self.frame, self.command, 0,
                                                  self.autocontinue, *self.params, self.x, self.y, self.z,
                                                  _MISSION)

    def to_float_message(self, seq: int, target: tuple[int, int]) -> mavlink2.MAVLink_message:
        scale = 1e-7 if self.frame != M.MAV_FRAME_LOCAL_NED else 1e-4
        return M.MAVLink_mission_item_message(target[0], target[1], seq, self.frame, self.command, 0,
                                              self.autocontinue, *self.params, self.x * scale, self.y * scale,
                                              self.z, _MISSION)


def decode_item(msg: mavlink2.MAVLink_message, home: frames.Home) -> MissionItem | Refused:
    """A MISSION_ITEM_INT or MISSION_ITEM as a :class:`MissionItem`, or why it cannot be flown here."""
    frame, command = int(msg.frame), int(msg.command)
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if msg.get_type() == "MISSION_ITEM_INT":
        x_int, y_int = int(msg.x), int(msg.y)
    else:  # the float form: store it as the integer form would carry it
        scale = 1e4 if frame == M.MAV_FRAME_LOCAL_NED else 1e7
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
            return Refused(M.MAV_MISSION_INVALID_PARAM5_X, "position is not finite")
        x_int, y_int = int(round(msg.x * scale)), int(round(msg.y * scale))
    if command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
        return MissionItem(frame, command, int(msg.autocontinue), params, x_int, y_int, float(msg.z), HOME_M,
                           0.0, DEFAULT_ACCEPTANCE_M)
    if command not in (M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_TAKEOFF):
        return Refused(M.MAV_MISSION_UNSUPPORTED, f"command {command} is not flown here "
                                                  "(NAV_WAYPOINT = 16, NAV_TAKEOFF = 22, NAV_RETURN_TO_LAUNCH = 20)")
    takeoff = command == M.MAV_CMD_NAV_TAKEOFF
    hold_s, acceptance_m = (0.0, 0.0) if takeoff else (params[0], params[1])  # a takeoff's param1 is a pitch
    if not (math.isfinite(hold_s) and 0.0 <= hold_s <= 3600.0):
        return Refused(M.MAV_MISSION_INVALID_PARAM1, f"hold time {hold_s:g} s is outside 0 .. 3600 s")
    if not (math.isfinite(acceptance_m) and 0.0 <= acceptance_m <= 100.0):
        return Refused(M.MAV_MISSION_INVALID_PARAM2, f"acceptance radius {acceptance_m:g} m is outside 0 .. 100 m")
    scale = 1e-4 if frame == M.MAV_FRAME_LOCAL_NED else 1e-7
    x, y = (x_int * scale, y_int * scale) if not (takeoff and x_int == 0 and y_int == 0) else _home(frame, home)
    point = planar_point(frame, x, y, float(msg.z), home, (math.nan, math.nan))
    if isinstance(point, Refused):
        return point
    return MissionItem(frame, command, int(msg.autocontinue), params, x_int, y_int, float(msg.z), point, hold_s,
                       acceptance_m if acceptance_m > 0 else DEFAULT_ACCEPTANCE_M)


def _home(frame: int, home: frames.Home) -> tuple[float, float]:
    """The home point's x, y in ``frame`` (degrees in the global frames, metres in the local one)."""
    return (0.0, 0.0) if frame == M.MAV_FRAME_LOCAL_NED else (home.lat_deg, home.lon_deg)


@dataclass(frozen=True)
class Send:
    """A message for one peer (the ground station a request came from)."""

    peer: Hashable
    msg: mavlink2.MAVLink_message


@dataclass(frozen=True)
class ProtocolReply:
    """What one message or tick decided: messages to send, texts to announce, and changes."""

    sends: tuple[Send, ...] = ()
    texts: tuple[tuple[int, str], ...] = ()  # (MAV_SEVERITY, text) for STATUSTEXT
    mission_changed: bool = False  # a new mission was stored, or the mission was cleared
    set_current: int | None = None  # MISSION_SET_CURRENT asked for this item


@dataclass
class _Upload:
    peer: Hashable
    target: tuple[int, int]
    count: int
    items: list[MissionItem] = field(default_factory=list)
    sent_s: float = 0.0
    retries: int = 0


class MissionProtocol:
    """The vehicle's side of the MAVLink mission protocol, for one vehicle (see the module docstring).

    ``check(reference_m)`` is the controller's target check: None if an admissible steady
    state reaches the point, else the reason.
    """

    def __init__(self, home: frames.Home, check: Callable[[tuple[float, float]], str | None]) -> None:
        self.home = home
        self.check = check
        self.items: tuple[MissionItem, ...] = ()
        self._upload: _Upload | None = None

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    def handle(self, msg: mavlink2.MAVLink_message, peer: Hashable, now_s: float) -> ProtocolReply:
        """Answer one mission-protocol message from ``peer``; other messages get an empty reply."""
        kind = msg.get_type()
        target = (msg.get_srcSystem(), msg.get_srcComponent())
        mission_type = int(getattr(msg, "mission_type", _MISSION))
        if kind == "MISSION_COUNT":
            return self._on_count(int(msg.count), mission_type, peer, target, now_s)
        if kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            return self._on_item(msg, peer, now_s)
        if kind == "MISSION_REQUEST_LIST":
            count = len(self.items) if mission_type == _MISSION else 0
            return ProtocolReply(sends=(Send(peer, M.MAVLink_mission_count_message(*target, count, mission_type)),))
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            seq = int(msg.seq)
            if mission_type != _MISSION or not 0 <= seq < len(self.items):
                return ProtocolReply(sends=(Send(peer, _ack(target, M.MAV_MISSION_INVALID_SEQUENCE, mission_type)),))
            item = self.items[seq]
            reply = item.to_int_message(seq, target) if kind == "MISSION_REQUEST_INT" else \
                item.to_float_message(seq, target)
            return ProtocolReply(sends=(Send(peer, reply),))
        if kind == "MISSION_CLEAR_ALL":
            ack = Send(peer, _ack(target, M.MAV_MISSION_ACCEPTED, mission_type))
            if mission_type in (_MISSION, _ALL):
                self.items = ()
                return ProtocolReply(sends=(ack,), texts=((M.MAV_SEVERITY_INFO, "mission cleared"),),
                                     mission_changed=True)
            return ProtocolReply(sends=(ack,))
        if kind == "MISSION_SET_CURRENT":
            seq = int(msg.seq)
            if not 0 <= seq < len(self.items):
                return ProtocolReply(texts=((M.MAV_SEVERITY_WARNING,
                                             f"mission set current refused: item {seq} of {len(self.items)}"),))
            return ProtocolReply(set_current=seq)
        if kind == "MISSION_ACK" and self._upload is not None and self._upload.peer == peer:
            self._upload = None  # the ground station gave up (or ended) its upload
        return ProtocolReply()

    def tick(self, now_s: float) -> ProtocolReply:
        """Re-request an item that did not come; cancel the upload after the retries."""
        up = self._upload
        if up is None or now_s - up.sent_s < REQUEST_TIMEOUT_S:
            return ProtocolReply()
        if up.retries >= REQUEST_RETRIES:
            self._upload = None
            return ProtocolReply(
                sends=(Send(up.peer, _ack(up.target, M.MAV_MISSION_OPERATION_CANCELLED, _MISSION)),),
                texts=((M.MAV_SEVERITY_WARNING, f"mission upload cancelled: item {len(up.items)} never came "
                                                f"({REQUEST_RETRIES} requests); the stored mission is unchanged"),))
        up.retries += 1
        return ProtocolReply(sends=(self._request(up, now_s),))

    # ---- upload ---------------------------------------------------------------------
    def _on_count(self, count: int, mission_type: int, peer: Hashable, target: tuple[int, int],
                  now_s: float) -> ProtocolReply:
        if mission_type in (_FENCE, _RALLY):
            if count == 0:
                return ProtocolReply(sends=(Send(peer, _ack(target, M.MAV_MISSION_ACCEPTED, mission_type)),))
            name = "fence" if mission_type == _FENCE else "rally point"
            return self._refuse(peer, target, mission_type, Refused(
                M.MAV_MISSION_UNSUPPORTED, f"{name} upload refused: the planar vehicle has no {name}s"))
        if mission_type != _MISSION:
            return self._refuse(peer, target, mission_type,
                                Refused(M.MAV_MISSION_UNSUPPORTED, f"mission type {mission_type} is not supported"))
        if self._upload is not None and self._upload.peer != peer:
            return self._refuse(peer, target, mission_type, Refused(
                M.MAV_MISSION_DENIED, "mission upload refused: another ground station is uploading"))
        if count > MAX_ITEMS:
            return self._refuse(peer, target, mission_type, Refused(
                M.MAV_MISSION_NO_SPACE, f"mission upload refused: {count} items, at most {MAX_ITEMS}"))
        if count == 0:
            self._upload = None
            self.items = ()
            return ProtocolReply(sends=(Send(peer, _ack(target, M.MAV_MISSION_ACCEPTED, _MISSION)),),
                                 texts=((M.MAV_SEVERITY_INFO, "mission cleared (empty upload)"),),
                                 mission_changed=True)
        self._upload = _Upload(peer, target, count)
        return ProtocolReply(sends=(self._request(self._upload, now_s),))

    def _on_item(self, msg: mavlink2.MAVLink_message, peer: Hashable, now_s: float) -> ProtocolReply:
        up = self._upload
        if up is None or up.peer != peer or int(getattr(msg, "mission_type", _MISSION)) != _MISSION:
            return ProtocolReply()
        seq = int(msg.seq)
        if seq != len(up.items):  # a repeat or a skip: ask again for the one expected
            return ProtocolReply(sends=(self._request(up, now_s),))
        item = decode_item(msg, self.home)
        if isinstance(item, Refused):
            return self._fail(up, seq, item)
        reason = self.check(item.reference_m)
        if reason is not None:
            return self._fail(up, seq, Refused(M.MAV_MISSION_INVALID, reason))
        up.items.append(item)
        if len(up.items) < up.count:
            up.retries = 0
            return ProtocolReply(sends=(self._request(up, now_s),))
        self._upload = None
        self.items = tuple(up.items)
        return ProtocolReply(sends=(Send(peer, _ack(up.target, M.MAV_MISSION_ACCEPTED, _MISSION)),),
                             texts=((M.MAV_SEVERITY_INFO, f"mission accepted: {len(self.items)} items"),),
                             mission_changed=True)

    def _request(self, up: _Upload, now_s: float) -> Send:
        up.sent_s = now_s
        return Send(up.peer, M.MAVLink_mission_request_int_message(*up.target, len(up.items), _MISSION))

    def _fail(self, up: _Upload, seq: int, refused: Refused) -> ProtocolReply:
        self._upload = None
        return self._refuse(up.peer, up.target, _MISSION, Refused(
            refused.result, f"mission item {seq} refused: {refused.reason}; the stored mission is unchanged"))

    @staticmethod
    def _refuse(peer: Hashable, target: tuple[int, int], mission_type: int, refused: Refused) -> ProtocolReply:
        return ProtocolReply(sends=(Send(peer, _ack(target, refused.result, mission_type)),),
                             texts=((M.MAV_SEVERITY_WARNING, refused.reason),))


def _ack(target: tuple[int, int], result: int, mission_type: int) -> mavlink2.MAVLink_message:
    return M.MAVLink_mission_ack_message(target[0], target[1], result, mission_type)


@dataclass(frozen=True)
class MissionStep:
    """What one :meth:`MissionExecutor.update` decided."""

    reference_m: tuple[float, float]  # the point to fly now
    current: int  # the item being flown (== the item count once finished)
    reached: tuple[int, ...]  # items reached in this update, in order
    finished: bool
    returned_home: bool  # finished by an RTL item: hold at home


class MissionExecutor:
    """Flies a stored mission item by item (see the module docstring); pure, time from the caller."""

    def __init__(self, items: tuple[MissionItem, ...], start: int = 0) -> None:
        if not items:
            raise ValueError("a mission needs at least one item")
        if not 0 <= start < len(items):
            raise ValueError(f"start item {start} is outside 0 .. {len(items) - 1}")
        self.items = items
        self.current = start
        self._reached_s: float | None = None  # when the current item was reached
        self.finished = False
        self.returned_home = False

    def update(self, position_m: tuple[float, float], now_s: float) -> MissionStep:
        """Advance with the vehicle at ``position_m`` (planar, m) at time ``now_s`` (s)."""
        reached: list[int] = []
        while not self.finished:
            item = self.items[self.current]
            if self._reached_s is None:
                if math.dist(position_m, item.reference_m) > item.acceptance_m:
                    break
                self._reached_s = now_s
                reached.append(self.current)
            if item.command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
                self.finished = self.returned_home = True
                break
            if now_s - self._reached_s < item.hold_s:
                break
            if self.current + 1 == len(self.items):
                self.finished = True
                break
            self.current += 1
            self._reached_s = None
        return MissionStep(self.items[self.current].reference_m, len(self.items) if self.finished else self.current,
                           tuple(reached), self.finished, self.returned_home)
