"""The ground-station side of the autopilot: what QGroundControl, MAVProxy, MAVSDK and `gcs` see.

Streams (to every ground-station endpoint; rates in wall-clock time, changeable with
MAV_CMD_SET_MESSAGE_INTERVAL): HEARTBEAT, SYS_STATUS (``load`` = loop compute / period),
EXTENDED_SYS_STATE at 1 Hz; ATTITUDE, LOCAL_POSITION_NED, GLOBAL_POSITION_INT (from the
home point), POSITION_TARGET_LOCAL_NED, DEBUG_VECT ``LOAD`` (theta, theta_dot) at 10 Hz;
NAMED_VALUE_FLOAT controller health (``SOLVE_MS``, ``MISSES``, ``FALLBACKS``, ``GAMMA``,
``DHAT_X``, ``DHAT_Y``) at 1 Hz; MISSION_CURRENT at 1 Hz and on every change,
MISSION_ITEM_REACHED as items are reached; STATUSTEXT for events.

Accepted: SET_POSITION_TARGET_LOCAL_NED (see :mod:`autopilot.wire.setpoints`), COMMAND_LONG and
COMMAND_INT (a truthful COMMAND_ACK for each, DENIED for bad parameters, UNSUPPORTED for
commands this autopilot lacks), PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET (see
:mod:`autopilot.wire.param_table`), the mission protocol (see :mod:`autopilot.loop.mission`).
Commands beyond modes and streams: ``MAV_CMD_DO_REPOSITION`` (HOLD at the point, in the
global frames or, in COMMAND_INT, MAV_FRAME_LOCAL_NED; COMMAND_LONG's altitude is above
MSL, as PX4 reads it; NaN keeps that coordinate of the active target),
``MAV_CMD_MISSION_START`` (param1 = first item) and ``MAV_CMD_NAV_RETURN_TO_LAUNCH``.
Messages addressed to another system or component are ignored and counted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from autopilot.links.transport import Address, MavlinkLink, Received
from autopilot.loop.mission import INT32_MAX, MissionProtocol, ProtocolReply, Refused, planar_point
from autopilot.wire import frames, modes, param_table, statustext
from autopilot.wire.mavlink import mavlink2, new_mav
from autopilot.wire.modes import FlightMode
from autopilot.wire.setpoints import POSITION_ONLY_MASK, Refusal, decode_setpoint
from autopilot.wire.sim_link import LOAD_VECT_NAME

__all__ = ["GroundLink", "Vehicle"]

M = mavlink2
_TYPE = M.MAV_TYPE_QUADROTOR  # ground stations treat it as a multicopter; the planar vehicle has two rotors
_AUTOPILOT = M.MAV_AUTOPILOT_PX4  # so MAVSDK and QGC decode custom_mode as PX4 does
_BASE_MODE = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED | M.MAV_MODE_FLAG_GUIDED_ENABLED
_SENSORS = M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_GPS

# Default stream intervals (s), by message id.
_DEFAULT_INTERVALS_S = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 0.1,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 0.1,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.1,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 0.1,
    M.MAVLINK_MSG_ID_DEBUG_VECT: 0.1,
    M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT: 1.0,
    M.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
}
_MISSION_MESSAGES = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                     "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT",
                     "MISSION_ACK")


class Vehicle(Protocol):
    """What the ground link needs from the flight loop."""

    system_id: int
    component_id: int
    mode: FlightMode
    boot_s: float

    def state(self) -> np.ndarray | None: ...
    def reference_m(self) -> tuple[float, float] | None: ...
    def health(self) -> dict[str, float]: ...
    def load_fraction(self) -> float: ...
    def params(self) -> param_table.ControllerConfig: ...
    def request_mode(self, mode: FlightMode) -> str | None: ...
    def offer_setpoint(self, reference_m: tuple[float, float], now_s: float) -> None: ...
    def refuse_setpoint(self, reason: str, now_s: float) -> None: ...
    def set_param(self, name: str, value: float) -> str | None: ...
    def check_reference(self, reference_m: tuple[float, float]) -> str | None: ...
    def reposition(self, reference_m: tuple[float, float]) -> str | None: ...
    def start_mission(self, first: int | None) -> str | None: ...
    def set_mission_current(self, seq: int) -> None: ...
    def mission_changed(self) -> None: ...
    def mission_status(self) -> tuple[int, int, int]: ...
    def event(self, severity: int, text: str, key: str | None = None) -> None: ...


@dataclass
class _Stream:
    interval_s: float
    next_s: float = 0.0


class GroundLink:
    """Serves several MAVLink ground-station links for one vehicle."""

    def __init__(self, links: list[MavlinkLink], vehicle: Vehicle, home: frames.Home,
                 clock: Callable[[], float], recorder: Callable[[bytes], None] | None = None) -> None:
        self.links = links
        self.recorder = recorder  # a .tlog: every message once, as one ground station sees the vehicle
        self._record_mav = new_mav(vehicle.system_id, vehicle.component_id)  # its one outgoing sequence
        self.vehicle = vehicle
        self.home = home
        self.clock = clock
        self.streams = {mid: _Stream(iv) for mid, iv in _DEFAULT_INTERVALS_S.items()}
        self.ignored: dict[str, int] = {}
        self.setpoint_refusals = 0
        self._text_id = 0
        self.mission = MissionProtocol(home, vehicle.check_reference)

    # ---- incoming -------------------------------------------------------------------
    def handle(self, link: MavlinkLink, received: Received) -> None:
        msg, kind = received.msg, received.msg.get_type()
        if self.recorder is not None:
            self.recorder(bytes(msg.get_msgbuf()))
        if kind in ("SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG", "COMMAND_INT", "PARAM_REQUEST_LIST",
                    "PARAM_REQUEST_READ", "PARAM_SET", *_MISSION_MESSAGES) and not self._for_us(msg):
            self.ignored["wrong_target"] = self.ignored.get("wrong_target", 0) + 1
            return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._on_setpoint(msg)
        elif kind == "COMMAND_LONG":
            self._on_command(link, received.addr, msg, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                          msg.param5, msg.param6, msg.param7), M.MAV_FRAME_GLOBAL)
        elif kind == "COMMAND_INT":
            scale = 1e-4 if msg.frame == M.MAV_FRAME_LOCAL_NED else 1e-7  # metres x 1e4, else degrees x 1e7
            self._on_command(link, received.addr, msg, (msg.param1, msg.param2, msg.param3, msg.param4,
                                                          _int_coordinate(msg.x, scale),
                                                          _int_coordinate(msg.y, scale), msg.z), int(msg.frame))
        elif kind in _MISSION_MESSAGES:
            self._mission_reply(self.mission.handle(msg, (link, received.addr), self.clock()))
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(param_table.PARAMS)):
                self._send_to(link, self._param_value(index), received.addr)
        elif kind == "PARAM_REQUEST_READ":
            index = self._param_index(msg.param_id, msg.param_index)
            if index is not None:
                self._send_to(link, self._param_value(index), received.addr)
        elif kind == "PARAM_SET":
            self._on_param_set(link, received.addr, msg)

    def _for_us(self, msg: mavlink2.MAVLink_message) -> bool:
        system = getattr(msg, "target_system", 0)
        component = getattr(msg, "target_component", 0)
        return system in (0, self.vehicle.system_id) and component in (0, self.vehicle.component_id)

    def _on_setpoint(self, msg: mavlink2.MAVLink_message) -> None:
        state = self.vehicle.state()
        position = (float(state[0]), float(state[1])) if state is not None else None
        active = self.vehicle.reference_m() or position or (0.0, 0.0)
        decoded = decode_setpoint(msg, active, position)
        if isinstance(decoded, Refusal):
            self.setpoint_refusals += 1
            self.vehicle.refuse_setpoint(decoded.reason, self.clock())
            return
        self.vehicle.offer_setpoint(decoded.reference_m, self.clock())

    def _ack(self, link: MavlinkLink, addr: Address, msg: mavlink2.MAVLink_message, command: int,
             result: int) -> None:
        self._send_to(link, link.mav.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                 msg.get_srcComponent()), addr)

    def _on_command(self, link: MavlinkLink, addr: Address, msg: mavlink2.MAVLink_message,
                    p: tuple[float, ...], frame: int) -> None:
        cmd = int(msg.command)
        ok = M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
                self._deny(link, addr, msg, cmd, "set mode: base mode must enable custom modes (PX4 encoding)")
                return
            main = int(p[1]) if math.isfinite(p[1]) else -1
            sub = int(p[2]) if math.isfinite(p[2]) else 0
            mode = modes.mode_from_custom(main, sub)
            if mode is None:
                self._deny(link, addr, msg, cmd, f"set mode: PX4 main {main} sub {sub} is not flown here "
                                                 f"(OFFBOARD = 6, HOLD = 4/3, MISSION = 4/4, RTL = 4/5)")
                return
            reason = self.vehicle.request_mode(mode)
            if reason is not None:
                self._deny(link, addr, msg, cmd, reason)
                return
            self._ack(link, addr, msg, cmd, ok)
            self.streams[M.MAVLINK_MSG_ID_HEARTBEAT].next_s = 0.0  # show the new mode at once
        elif cmd in (M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_MISSION_START, M.MAV_CMD_NAV_RETURN_TO_LAUNCH):
            reason = self._fly_command(cmd, p, frame)
            if reason is not None:
                self._deny(link, addr, msg, cmd, reason)
                return
            self._ack(link, addr, msg, cmd, ok)
            self.streams[M.MAVLINK_MSG_ID_HEARTBEAT].next_s = 0.0
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                self._ack(link, addr, msg, cmd, ok)  # always armed: the simulated vehicle is airborne
            else:
                self._deny(link, addr, msg, cmd, "disarm refused: the vehicle is airborne")
        elif cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                wanted = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
            else:
                wanted = int(p[0]) if math.isfinite(p[0]) else -1
            reply = self._one_shot(link, wanted)
            if reply is None:
                self._deny(link, addr, msg, cmd, f"request message: id {wanted} is not available")
                return
            self._ack(link, addr, msg, cmd, ok)
            self._send_to(link, reply, addr)
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            stream = self.streams.get(mid)
            if stream is None or not math.isfinite(p[1]):
                self._deny(link, addr, msg, cmd, f"message interval: id {mid} is not streamed here")
                return
            interval_us = p[1]
            stream.interval_s = (_DEFAULT_INTERVALS_S[mid] if interval_us == 0 else
                                 math.inf if interval_us < 0 else max(interval_us * 1e-6, 0.01))
            self._ack(link, addr, msg, cmd, ok)
        else:
            self._ack(link, addr, msg, cmd, M.MAV_RESULT_UNSUPPORTED)

    def _fly_command(self, cmd: int, p: tuple[float, ...], frame: int) -> str | None:
        """Reposition, mission start or RTL; None if the vehicle took it, else the reason."""
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.vehicle.request_mode(FlightMode.RTL)
        if cmd == M.MAV_CMD_MISSION_START:
            first = p[0] if math.isfinite(p[0]) else 0.0
            if first < 0 or first != int(first):
                return f"mission start: first item {p[0]:g} is not an item number"
            return self.vehicle.start_mission(int(first))
        state = self.vehicle.state()
        active = self.vehicle.reference_m() or ((float(state[0]), float(state[1])) if state is not None else (0.0, 0.0))
        point = planar_point(frame, p[4], p[5], p[6], self.home, active)
        if isinstance(point, Refused):
            return f"reposition refused: {point.reason}"
        return self.vehicle.reposition(point)

    def _mission_reply(self, reply: ProtocolReply) -> None:
        """Send what the mission protocol answered, announce its texts, tell the vehicle what changed."""
        for severity, text in reply.texts:  # the reason first, so it is there when the ACK is read
            self.vehicle.event(severity, text)
        for send in reply.sends:
            link, addr = send.peer
            self._send_to(link, send.msg, addr)
        if reply.mission_changed:
            self.vehicle.mission_changed()
        if reply.set_current is not None:
            self.vehicle.set_mission_current(reply.set_current)
        if reply.mission_changed or reply.set_current is not None:
            self.broadcast(self._mission_current())

    def mission_progress(self, reached: tuple[int, ...]) -> None:
        """Items just reached (if any): MISSION_ITEM_REACHED for each, then MISSION_CURRENT."""
        for seq in reached:
            self.broadcast(self.links[0].mav.mission_item_reached_encode(seq))
            self.vehicle.event(M.MAV_SEVERITY_INFO, f"mission item {seq} reached")
        self.broadcast(self._mission_current())

    def _mission_current(self) -> mavlink2.MAVLink_message:
        seq, total, state = self.vehicle.mission_status()
        mode = 1 if self.vehicle.mode is FlightMode.MISSION else 2  # in mission mode, or suspended
        return self.links[0].mav.mission_current_encode(seq, total, state, mode)

    def _deny(self, link: MavlinkLink, addr: Address, msg: mavlink2.MAVLink_message, cmd: int,
              reason: str) -> None:
        self._ack(link, addr, msg, cmd, M.MAV_RESULT_DENIED)
        self.vehicle.event(M.MAV_SEVERITY_WARNING, reason)  # one per command: not rate-limited

    # ---- parameters -----------------------------------------------------------------
    @staticmethod
    def _param_index(param_id: bytes | str, index: int) -> int | None:
        name = param_id.decode("ascii", "replace") if isinstance(param_id, bytes) else str(param_id)
        name = name.rstrip("\x00")
        if index >= 0:
            return index if index < len(param_table.PARAMS) else None
        for i, spec in enumerate(param_table.PARAMS):
            if spec.name == name:
                return i
        return None

    def _param_value(self, index: int) -> mavlink2.MAVLink_message:
        spec = param_table.PARAMS[index]
        value = param_table.read(self.vehicle.params(), spec.name)
        return self.links[0].mav.param_value_encode(spec.name.encode(), value, M.MAV_PARAM_TYPE_REAL32,
                                                    len(param_table.PARAMS), index)

    def _on_param_set(self, link: MavlinkLink, addr: Address, msg: mavlink2.MAVLink_message) -> None:
        index = self._param_index(msg.param_id, -1)
        if index is None:
            name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) else msg.param_id
            self.vehicle.event(M.MAV_SEVERITY_WARNING,
                               f"{statustext.PARAM_SET_REFUSED}: unknown parameter {name.rstrip(chr(0))!r}",
                               key="param:unknown")
            return
        reason = self.vehicle.set_param(param_table.PARAMS[index].name, float(msg.param_value))
        if reason is not None:
            self.vehicle.event(M.MAV_SEVERITY_WARNING, f"{statustext.PARAM_SET_REFUSED}: {reason}",
                               key=f"param:{param_table.PARAMS[index].name}")
        # Either way, answer with the value now in force (the old one when refused).
        self._send_to(link, self._param_value(index), addr)

    # ---- outgoing -------------------------------------------------------------------
    def broadcast(self, msg: mavlink2.MAVLink_message) -> None:
        for link in self.links:
            link.send(msg)
        self._record(msg)

    def _send_to(self, link: MavlinkLink, msg: mavlink2.MAVLink_message, addr: Address) -> None:
        link.send_to(msg, addr)
        self._record(msg)

    def _record(self, msg: mavlink2.MAVLink_message) -> None:
        """Record an outgoing message once, in the recorder's own sequence (each link keeps its own)."""
        if self.recorder is not None:
            self.recorder(msg.pack(self._record_mav))
            self._record_mav.seq = (self._record_mav.seq + 1) % 256

    def statustext(self, severity: int, text: str) -> None:
        """Broadcast ``text``, in MAVLink 2 chunks when it is longer than 50 bytes."""
        self._text_id = self._text_id % 65535 + 1
        for chunk, text_id, seq in statustext.split(text, self._text_id):
            self.broadcast(self.links[0].mav.statustext_encode(severity, chunk, text_id, seq))

    def _one_shot(self, link: MavlinkLink, msg_id: int) -> mavlink2.MAVLink_message | None:
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                    | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT)
            return link.mav.autopilot_version_encode(caps, 0x00010000, 0, 0, 0, b"\0" * 8, b"\0" * 8,
                                                     b"\0" * 8, 0, 0, self.vehicle.system_id)
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            return self._heartbeat(link)
        if msg_id == M.MAVLINK_MSG_ID_HOME_POSITION:
            return link.mav.home_position_encode(int(self.home.lat_deg * 1e7), int(self.home.lon_deg * 1e7),
                                                 int(self.home.alt_m * 1e3), 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0],
                                                 0.0, 0.0, 0.0)
        return None

    def _heartbeat(self, link: MavlinkLink) -> mavlink2.MAVLink_message:
        return link.mav.heartbeat_encode(_TYPE, _AUTOPILOT, _BASE_MODE, modes.custom_mode(self.vehicle.mode),
                                         M.MAV_STATE_ACTIVE)

    def tick(self, now_s: float) -> None:
        """Send whatever stream is due at wall time ``now_s``; re-request a mission item that did not come."""
        if self.mission.uploading:
            self._mission_reply(self.mission.tick(now_s))
        for mid, stream in self.streams.items():
            due = stream.next_s
            if now_s < due:
                continue
            # Keep an absolute schedule; after a long pause restart it rather than burst.
            stream.next_s = due + stream.interval_s if now_s - due < stream.interval_s else now_s + stream.interval_s
            for msg in self._stream_messages(mid, now_s):
                self.broadcast(msg)

    def _stream_messages(self, mid: int, now_s: float) -> list[mavlink2.MAVLink_message]:
        mav = self.links[0].mav
        boot_ms = int((now_s - self.vehicle.boot_s) * 1e3) & 0xFFFFFFFF
        if mid == M.MAVLINK_MSG_ID_HEARTBEAT:
            return [self._heartbeat(self.links[0])]
        if mid == M.MAVLINK_MSG_ID_SYS_STATUS:
            load = int(min(1000, max(0, round(self.vehicle.load_fraction() * 1000))))
            health = _SENSORS if self.vehicle.state() is not None and not self.vehicle.health().get("stale") else 0
            return [mav.sys_status_encode(_SENSORS, _SENSORS, health, load, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0)]
        if mid == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return [mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, M.MAV_LANDED_STATE_IN_AIR)]
        if mid == M.MAVLINK_MSG_ID_MISSION_CURRENT:
            return [self._mission_current()]
        if mid == M.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT:
            return [mav.named_value_float_encode(boot_ms, name.encode(), float(value))
                    for name, value in self.vehicle.health().items() if math.isfinite(float(value))]
        if mid == M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED:
            ref = self.vehicle.reference_m()
            if ref is None:
                return []
            n, e, d = frames.ned_from_planar_position(*ref)
            return [mav.position_target_local_ned_encode(boot_ms, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
                                                         n, e, d, 0, 0, 0, 0, 0, 0, 0, 0)]
        state = self.vehicle.state()
        if state is None:
            return []
        x, y, psi, theta, vx, vy, psi_dot, theta_dot = (float(v) for v in state)
        if mid == M.MAVLINK_MSG_ID_ATTITUDE:
            return [mav.attitude_encode(boot_ms, 0.0, psi, 0.0, 0.0, psi_dot, 0.0)]
        if mid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            n, e, d = frames.ned_from_planar_position(x, y)
            vn, ve, vd = frames.ned_from_planar_velocity(vx, vy)
            return [mav.local_position_ned_encode(boot_ms, n, e, d, vn, ve, vd)]
        if mid == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = frames.global_from_planar(x, y, self.home)
            vn, _, vd = frames.ned_from_planar_velocity(vx, vy)
            return [mav.global_position_int_encode(
                boot_ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1e3)), int(round(y * 1e3)),
                _int16(vn * 100), 0, _int16(vd * 100), 0)]
        if mid == M.MAVLINK_MSG_ID_DEBUG_VECT:
            return [mav.debug_vect_encode(LOAD_VECT_NAME.encode(), int((now_s - self.vehicle.boot_s) * 1e6),
                                          theta, theta_dot, 0.0)]
        return []


def _int_coordinate(value: int, scale: float) -> float:
    """A COMMAND_INT x or y field in degrees or metres; INT32_MAX (no value) is NaN."""
    return math.nan if value == INT32_MAX else value * scale


def _int16(value: float) -> int:
    return int(max(-32768, min(32767, round(value))))
