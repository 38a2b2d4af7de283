"""A scripted autopilot for the gcs tests: the real ground link and mode machine, a kinematic vehicle.

:class:`autopilot.loop.ground_link.GroundLink` (the real streams, commands, ACKs, STATUSTEXTs and
parameter protocol) serves a ``udpin`` loopback port; behind it :class:`FakeVehicle` runs the
autopilot's own OFFBOARD/HOLD rules (:class:`autopilot.loop.mode_machine.ModeMachine`), refuses
targets with |x| or |y| > 10 m (a "target refused" STATUSTEXT) in place of the controller, and
moves toward its reference at most ``speed_m_s``, in wall time, in a thread.
"""

from __future__ import annotations

import select
import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.loop.ground_link import GroundLink
from autopilot.loop.mode_machine import ModeMachine
from autopilot.params import ControllerConfig
from autopilot.wire import frames, param_table
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.modes import FlightMode

M = mavlink2
OFFBOARD_TIMEOUT_S = 0.5
LIMIT_M = 10.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class FakeVehicle:
    """The flight loop's side of :class:`autopilot.loop.ground_link.Vehicle`, kinematically."""

    system_id: int = 1
    component_id: int = 1
    speed_m_s: float = 5.0
    gain_per_s: float = 4.0
    boot_s: float = field(default_factory=time.monotonic)
    position_m: list[float] = field(default_factory=lambda: [0.0, 0.0])
    velocity_m_s: list[float] = field(default_factory=lambda: [0.0, 0.0])
    reference: tuple[float, float] = (0.0, 0.0)
    config: ControllerConfig = field(default_factory=ControllerConfig)
    ground: GroundLink | None = None
    texts: list[str] = field(default_factory=list)
    mode_changes: list[FlightMode] = field(default_factory=list)
    entered: dict[FlightMode, threading.Event] = field(
        default_factory=lambda: {mode: threading.Event() for mode in FlightMode})  # set on entering a mode
    modes: ModeMachine = field(init=False)

    def __post_init__(self) -> None:
        self.modes = ModeMachine(OFFBOARD_TIMEOUT_S, self._apply, self.event)

    @property
    def mode(self) -> FlightMode:
        return self.modes.mode

    def state(self) -> np.ndarray:
        x, y = self.position_m
        vx, vy = self.velocity_m_s
        return np.array([x, y, 0.0, 0.05, vx, vy, 0.0, 0.0])

    def reference_m(self) -> tuple[float, float]:
        return self.reference

    def health(self) -> dict[str, float]:
        return {"SOLVE_MS": 1.5, "MISSES": 0.0, "FALLBACKS": 0.0, "GAMMA": 2.0, "DHAT_X": 0.01, "DHAT_Y": -0.02}

    def load_fraction(self) -> float:
        return 0.02

    def params(self) -> ControllerConfig:
        return self.config

    def check_reference(self, ref: tuple[float, float]) -> str | None:
        """The controller's check: |x|, |y| <= 10 m, else the reason."""
        for name, value in zip("xy", ref, strict=True):
            if abs(value) > LIMIT_M:
                return f"{name} = {value:.1f} m is outside |{name}| <= {LIMIT_M:g} m"
        return None

    def _apply(self, ref: tuple[float, float]) -> str | None:
        """The controller's part: the check, then the reference; a refusal is announced."""
        reason = self.check_reference(ref)
        if reason is not None:
            self.event(M.MAV_SEVERITY_WARNING, f"target refused: {reason}")
            return reason
        self.reference = ref
        return None

    def reposition(self, reference_m: tuple[float, float]) -> str | None:
        before = self.mode
        reason = self.modes.reposition(reference_m)
        self._note_mode(before)
        return reason

    def start_mission(self, first: int | None) -> str | None:
        """Fly to the first item, kinematically; no item sequencing (the flight loop's, tested apart)."""
        items = self.ground.mission.items if self.ground is not None else ()
        if not items:
            return "mission refused: no mission uploaded"
        reason = self._apply(items[first or 0].reference_m)
        if reason is None:
            before = self.mode
            self.modes.enter(FlightMode.MISSION, "mission")
            self._note_mode(before)
        return reason

    def set_mission_current(self, seq: int) -> None:
        del seq  # no sequencing here

    def mission_changed(self) -> None:
        pass  # no sequencing here

    def mission_status(self) -> tuple[int, int, int]:
        total = len(self.ground.mission.items) if self.ground is not None else 0
        return (0, total, M.MISSION_STATE_ACTIVE if self.mode is FlightMode.MISSION else M.MISSION_STATE_NOT_STARTED)

    def _note_mode(self, before: FlightMode) -> None:
        if self.mode is not before:
            self.mode_changes.append(self.mode)
            self.entered[self.mode].set()

    def request_mode(self, mode: FlightMode) -> str | None:
        if mode is FlightMode.MISSION:
            return self.start_mission(None)
        before = self.mode
        reason = self.modes.request(mode, time.monotonic(), (self.position_m[0], self.position_m[1]))
        self._note_mode(before)
        return reason

    def offer_setpoint(self, reference_m: tuple[float, float], now_s: float) -> None:
        self.modes.offer_setpoint(reference_m, now_s)

    def refuse_setpoint(self, reason: str, now_s: float) -> None:
        del now_s
        self.modes.refuse_setpoint(reason)

    def set_param(self, name: str, value: float) -> str | None:
        try:
            self.config = param_table.apply(self.config, name, value)
        except param_table.ParamRefused as exc:
            return str(exc)
        return None

    def event(self, severity: int, text: str, key: str | None = None) -> None:
        self.texts.append(text)
        if self.ground is not None:
            self.ground.statustext(severity, text)

    def advance(self, dt_s: float, now_s: float) -> None:
        """Move toward the reference for ``dt_s``; the mode machine drops to HOLD when the stream stops."""
        before = self.mode
        self.modes.tick(now_s)
        self._note_mode(before)
        for i in range(2):
            error = self.reference[i] - self.position_m[i]
            v = max(-self.speed_m_s, min(self.speed_m_s, self.gain_per_s * error))
            self.velocity_m_s[i] = v
            self.position_m[i] += v * dt_s


class FakeAutopilot:
    """Serves ``udpin:127.0.0.1:<port>`` from a thread; use as a context manager."""

    def __init__(self, vehicle: FakeVehicle | None = None, ignore_commands: int = 0) -> None:
        self.port = free_udp_port()
        self.endpoint = f"udpout:127.0.0.1:{self.port}"
        self.vehicle = vehicle or FakeVehicle()
        self.link = MavlinkLink(open_endpoint(f"udpin:127.0.0.1:{self.port}"), self.vehicle.system_id,
                                self.vehicle.component_id)
        self.ground = GroundLink([self.link], self.vehicle, frames.Home(), time.monotonic)
        self.vehicle.ground = self.ground
        self.ignore_commands = ignore_commands  # drop this many COMMAND_LONGs (to test retries)
        self.commands_seen: list[tuple[int, int]] = []  # (command, confirmation)
        self.setpoints_seen = 0
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._run, name="fake-autopilot", daemon=True)

    def _run(self) -> None:
        last = time.monotonic()
        while not self._stop.is_set():
            ready, _, _ = select.select([self.link.fileno()], [], [], 0.01)
            now = time.monotonic()
            with self._lock:
                if ready:
                    for rec in self.link.poll():
                        self._handle(rec)
                self.vehicle.advance(now - last, now)
                self.ground.tick(now)
            last = now

    def _handle(self, rec) -> None:
        kind = rec.msg.get_type()
        if kind == "COMMAND_LONG" and rec.msg.command != M.MAV_CMD_REQUEST_MESSAGE:
            self.commands_seen.append((rec.msg.command, rec.msg.confirmation))
            if self.ignore_commands > 0:
                self.ignore_commands -= 1
                return
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.setpoints_seen += 1
        self.ground.handle(self.link, rec)

    def __enter__(self) -> FakeAutopilot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.link.close()
