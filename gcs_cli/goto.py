"""``gcs goto X Y``: fly to a planar position in OFFBOARD mode, as offboard APIs do.

Sequence: stream SET_POSITION_TARGET_LOCAL_NED at 10 Hz (``MAV_FRAME_LOCAL_NED``,
position only: north = x, east = 0, down = -y); after the first three setpoints, send
MAV_CMD_DO_SET_MODE (custom mode enabled, PX4 main mode 6 = OFFBOARD) until a COMMAND_ACK
comes (3 attempts, 1 s apart); keep streaming until the vehicle has *arrived*: within
``tolerance_m`` of the target and slower than ``settle_speed_m_s``, continuously for
``settle_s``, with OFFBOARD accepted. Then stop streaming: the autopilot falls back to HOLD
and keeps the target.

Failures: a DENIED (or other non-ACCEPTED) ACK, or a STATUSTEXT starting ``target refused``,
``setpoint refused`` or ``offboard refused`` while this goto runs, is a refusal (the
autopilot's text is the message); no arrival within ``timeout_s`` is a timeout; no vehicle
HEARTBEAT for ``lost_s``, or a heartbeat showing another mode after OFFBOARD was accepted,
is a lost vehicle.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from rich.console import Console
from rich.live import Live
from rich.text import Text

from autopilot.wire import frames, modes
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.modes import FlightMode
from autopilot.wire.setpoints import encode_position_setpoint
from autopilot.wire.statustext import REFUSAL_PREFIXES
from gcs_cli.exit_codes import ExitCode, GcsError, Interrupted
from gcs_cli.link import PendingCommand, VehicleLink, text_of

__all__ = ["GotoOptions", "GotoTracker", "Progress", "ProgressView", "Verdict", "goto"]

M = mavlink2
SETPOINT_INTERVAL_S = 0.1  # 10 Hz, twice what PX4 needs to stay in OFFBOARD
SETPOINTS_BEFORE_MODE = 3  # PX4 enters OFFBOARD only with a setpoint stream already running
REASON_WAIT_S = 0.5  # after a DENIED ack, how long to wait for the STATUSTEXT giving the reason
PLAIN_LINE_INTERVAL_S = 1.0


@dataclass(frozen=True)
class GotoOptions:
    target_m: tuple[float, float]  # planar (x, y-up)
    tolerance_m: float = 0.1
    settle_speed_m_s: float = 0.05
    settle_s: float = 0.5
    timeout_s: float = 60.0
    lost_s: float = 3.0  # three missed 1 Hz heartbeats


@dataclass(frozen=True)
class Progress:
    elapsed_s: float
    distance_m: float | None  # None until the first LOCAL_POSITION_NED
    speed_m_s: float | None
    mode: str  # the vehicle's mode from its latest heartbeat, or "?"
    accepted: bool  # OFFBOARD acknowledged


@dataclass(frozen=True)
class Verdict:
    code: ExitCode
    message: str


class GotoTracker:
    """The goto's decisions from the messages it is shown; no I/O, time passed in."""

    def __init__(self, options: GotoOptions, start_s: float) -> None:
        self.options = options
        self.start_s = start_s
        self.mode_command = PendingCommand(M.MAV_CMD_DO_SET_MODE, (
            float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(modes.PX4_MAIN_OFFBOARD), 0.0, 0.0, 0.0, 0.0, 0.0))
        self.setpoints_sent = 0
        self.next_setpoint_s = start_s
        self.position_m: tuple[float, float] | None = None
        self.speed_m_s: float | None = None
        self.mode: FlightMode | None = None
        self.heartbeat_s = start_s
        self.refusal: str | None = None
        self._settled_since_s: float | None = None
        self._denied_s: float | None = None
        self._left_offboard_to: str | None = None  # the mode the vehicle switched to after accepting

    # ---- schedule -----------------------------------------------------------------------
    def setpoint_due(self, now_s: float) -> bool:
        return now_s >= self.next_setpoint_s

    def setpoint_sent(self, now_s: float) -> None:
        self.setpoints_sent += 1
        due = self.next_setpoint_s + SETPOINT_INTERVAL_S  # absolute schedule; restart after a stall
        self.next_setpoint_s = due if due > now_s else now_s + SETPOINT_INTERVAL_S

    def mode_due(self, now_s: float) -> bool:
        return self.setpoints_sent >= SETPOINTS_BEFORE_MODE and self.mode_command.due(now_s)

    def next_action_s(self) -> float:
        """When the loop must next act (setpoint or command retry) if no message comes."""
        return min(self.next_setpoint_s, self.mode_command.next_s if self.mode_command.result is None else math.inf)

    @property
    def accepted(self) -> bool:
        return self.mode_command.result == M.MAV_RESULT_ACCEPTED

    # ---- input --------------------------------------------------------------------------
    def on_message(self, msg: mavlink2.MAVLink_message, now_s: float) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_ACK":
            if self.mode_command.on_ack(msg) and not self.accepted and self._denied_s is None:
                self._denied_s = now_s
        elif kind == "STATUSTEXT":
            text = text_of(msg.text)
            if self.refusal is None and text.startswith(REFUSAL_PREFIXES):
                self.refusal = text
        elif kind == "HEARTBEAT":
            self.heartbeat_s = now_s
            self.mode = modes.mode_from_heartbeat(int(msg.custom_mode))
            if self.accepted and self.mode is not FlightMode.OFFBOARD and self._left_offboard_to is None:
                self._left_offboard_to = self.mode.value if self.mode else f"custom_mode {msg.custom_mode}"
        elif kind == "LOCAL_POSITION_NED":
            self.position_m = frames.planar_position_from_ned(msg.x, msg.z)
            self.speed_m_s = math.hypot(*frames.planar_velocity_from_ned(msg.vx, msg.vz))
            if self._distance_m() <= self.options.tolerance_m and self.speed_m_s < self.options.settle_speed_m_s:
                if self._settled_since_s is None:
                    self._settled_since_s = now_s
            else:
                self._settled_since_s = None

    def _distance_m(self) -> float:
        if self.position_m is None:
            return math.inf
        tx, ty = self.options.target_m
        return math.hypot(self.position_m[0] - tx, self.position_m[1] - ty)

    # ---- output -------------------------------------------------------------------------
    def progress(self, now_s: float) -> Progress:
        return Progress(elapsed_s=now_s - self.start_s,
                        distance_m=None if self.position_m is None else self._distance_m(),
                        speed_m_s=self.speed_m_s, mode=self.mode.value if self.mode else "?",
                        accepted=self.accepted)

    def verdict(self, now_s: float) -> Verdict | None:
        """How the goto ended, or None while it goes on."""
        o = self.options
        tx, ty = o.target_m
        where = f"({tx:g}, {ty:g}) m"
        if self.refusal is not None:
            return Verdict(ExitCode.REFUSED, f"goto {where} refused by the autopilot: {self.refusal}")
        if self._denied_s is not None and now_s - self._denied_s >= REASON_WAIT_S:
            return Verdict(ExitCode.REFUSED, f"goto {where}: OFFBOARD denied (MAV_RESULT {self.mode_command.result}), "
                                             f"no reason given")
        if (self.accepted and self._settled_since_s is not None
                and now_s - self._settled_since_s >= o.settle_s):
            return Verdict(ExitCode.OK, f"arrived at {where}: {self._distance_m():.3f} m off, "
                                        f"settled, after {now_s - self.start_s:.1f} s")
        if self._left_offboard_to is not None:
            return Verdict(ExitCode.VEHICLE_LOST, f"goto {where}: the vehicle left OFFBOARD for "
                                                  f"{self._left_offboard_to} (another ground station?)")
        if now_s - self.heartbeat_s > o.lost_s:
            return Verdict(ExitCode.VEHICLE_LOST, f"goto {where}: vehicle lost, no HEARTBEAT for {o.lost_s:g} s")
        if self.mode_command.given_up(now_s):
            return Verdict(ExitCode.TIMED_OUT, f"goto {where}: no COMMAND_ACK to DO_SET_MODE OFFBOARD after "
                                               f"{self.mode_command.attempts} attempts")
        if now_s - self.start_s >= o.timeout_s:
            left = "no position received" if self.position_m is None else f"{self._distance_m():.2f} m to go"
            return Verdict(ExitCode.TIMED_OUT, f"goto {where}: timed out after {o.timeout_s:g} s, {left}")
        return None


def setpoint_message(link: VehicleLink, target_m: tuple[float, float], boot_ms: int) -> mavlink2.MAVLink_message:
    """SET_POSITION_TARGET_LOCAL_NED for planar ``target_m``, addressed to the vehicle."""
    return encode_position_setpoint(link.mav, *target_m, target_system=link.system_id,
                                    target_component=link.component_id, time_boot_ms=boot_ms)


def progress_text(options: GotoOptions, p: Progress) -> str:
    tx, ty = options.target_m
    distance = "-" if p.distance_m is None else f"{p.distance_m:.2f} m"
    speed = "-" if p.speed_m_s is None else f"{p.speed_m_s:.2f} m/s"
    mode = p.mode if p.accepted else f"{p.mode} (asking OFFBOARD)"
    return (f"goto ({tx:g}, {ty:g}) m  mode {mode}  distance {distance}  speed {speed}  "
            f"elapsed {p.elapsed_s:.1f} s")


class ProgressView:
    """Live progress: a rich live line on a terminal, else one plain line a second."""

    def __init__(self, console: Console, options: GotoOptions) -> None:
        self.console = console
        self.options = options
        self._live = Live(console=console, refresh_per_second=8, transient=False) if console.is_terminal else None
        self._next_line_s = -math.inf

    def update(self, progress: Progress) -> None:
        text = progress_text(self.options, progress)
        if self._live is not None:
            self._live.update(Text(text))
        elif progress.elapsed_s >= self._next_line_s:
            self._next_line_s = progress.elapsed_s + PLAIN_LINE_INTERVAL_S
            self.console.print(text, soft_wrap=True)
            self.console.file.flush()

    def __enter__(self) -> ProgressView:
        if self._live is not None:
            self._live.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._live is not None:
            self._live.stop()


def goto(link: VehicleLink, options: GotoOptions, console: Console,
         clock: Callable[[], float] = time.monotonic) -> str:
    """Fly to ``options.target_m``; returns the arrival message, raises GcsError otherwise."""
    start = clock()
    tracker = GotoTracker(options, start)
    if link.heartbeat is not None:
        tracker.on_message(link.heartbeat, start)
    try:
        with ProgressView(console, options) as view:
            while True:
                now = clock()
                if tracker.setpoint_due(now):
                    link.send(setpoint_message(link, options.target_m, int((now - start) * 1e3)))
                    tracker.setpoint_sent(now)
                if tracker.mode_due(now):
                    link.send_command(tracker.mode_command, now)
                for msg in link.receive(tracker.next_action_s() - now):
                    tracker.on_message(msg, clock())
                now = clock()
                view.update(tracker.progress(now))
                verdict = tracker.verdict(now)
                if verdict is not None:
                    break
    except Interrupted:
        raise Interrupted("interrupted: setpoint stream stopped; the autopilot falls back to HOLD "
                          "at its last accepted target") from None
    if verdict.code is not ExitCode.OK:
        raise GcsError(verdict.message, verdict.code)
    return verdict.message
