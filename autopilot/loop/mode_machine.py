"""The OFFBOARD/HOLD mode machine, as PX4 runs it for an offboard API.

* OFFBOARD is entered only with a setpoint received within ``offboard_timeout_s`` that the
  controller accepts; the latest setpoint that could not be decoded, or that the controller
  refused, keeps it out (the reason is the answer).
* In OFFBOARD every new setpoint becomes the target (through the same acceptance).
* When the stream stops for ``offboard_timeout_s``, the vehicle switches to HOLD and keeps
  the last accepted target.
* HOLD on request holds where the vehicle is; :meth:`ModeMachine.reposition` holds at a new
  point (what MAV_CMD_DO_REPOSITION asks), through the same acceptance.
* MISSION and RTL are flown by the flight loop, which enters them with
  :meth:`ModeMachine.enter` once their first target is accepted; HOLD and OFFBOARD requests
  leave them by the rules above.

The machine decides; applying a target and telling the world are injected
(``apply(reference_m) -> reason | None`` and ``announce(severity, text, key)``), so the flight
loop, the test's kinematic vehicle and an in-process closed loop share these rules.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from autopilot.wire.mavlink import mavlink2
from autopilot.wire.modes import FlightMode
from autopilot.wire.statustext import OFFBOARD_REFUSED, SETPOINT_REFUSED

__all__ = ["ModeMachine"]

M = mavlink2
Reference = tuple[float, float]


class ModeMachine:
    """OFFBOARD/HOLD rules on the loop's clock; see the module docstring."""

    def __init__(self, offboard_timeout_s: float, apply: Callable[[Reference], str | None],
                 announce: Callable[[int, str, str | None], None]) -> None:
        self.offboard_timeout_s = offboard_timeout_s
        self._apply = apply
        self._announce = announce
        self.mode = FlightMode.HOLD
        self.setpoint: Reference | None = None
        self.setpoint_s = -math.inf
        self._setpoint_refusal: str | None = None  # the latest setpoint could not be decoded

    def _set_mode(self, mode: FlightMode, why: str) -> None:
        if mode is not self.mode:
            self.mode = mode
            self._announce(M.MAV_SEVERITY_INFO, f"mode {mode.value} ({why})", None)

    def enter(self, mode: FlightMode, why: str) -> None:
        """Switch to ``mode`` (MISSION, RTL, or HOLD when a mission ends), its target already accepted."""
        self._set_mode(mode, why)

    def request(self, mode: FlightMode, now_s: float, position_m: Reference | None) -> str | None:
        """A ground station asks for HOLD or OFFBOARD; None when granted, else the reason."""
        if mode is FlightMode.HOLD:
            if position_m is not None:
                self._apply(position_m)
            self._set_mode(FlightMode.HOLD, "hold requested")
            return None
        if self._setpoint_refusal is not None:
            return f"{OFFBOARD_REFUSED}: {self._setpoint_refusal}"
        if self.setpoint is None or now_s - self.setpoint_s > self.offboard_timeout_s:
            return f"{OFFBOARD_REFUSED}: stream setpoints first (none in the last {self.offboard_timeout_s:g} s)"
        reason = self._apply(self.setpoint)
        if reason is not None:
            return f"{OFFBOARD_REFUSED}: {reason}"
        self._set_mode(FlightMode.OFFBOARD, "offboard")
        return None

    def reposition(self, reference_m: Reference) -> str | None:
        """HOLD at ``reference_m`` if the controller accepts it; else the reason (mode and target unchanged)."""
        reason = self._apply(reference_m)
        if reason is None:
            self._set_mode(FlightMode.HOLD, "reposition")
        return reason

    def offer_setpoint(self, reference_m: Reference, now_s: float) -> None:
        """A decoded setpoint arrived: it keeps OFFBOARD alive and, in OFFBOARD, becomes the target."""
        self.setpoint, self.setpoint_s = reference_m, now_s
        self._setpoint_refusal = None
        if self.mode is FlightMode.OFFBOARD:
            self._apply(reference_m)

    def refuse_setpoint(self, reason: str) -> None:
        """A setpoint that could not be decoded: say why; the active target stays."""
        self._setpoint_refusal = reason
        self._announce(M.MAV_SEVERITY_WARNING, f"{SETPOINT_REFUSED}: {reason}", "setpoint")

    def tick(self, now_s: float) -> None:
        """The offboard timeout: a stream silent for ``offboard_timeout_s`` drops OFFBOARD for HOLD."""
        if self.mode is FlightMode.OFFBOARD and now_s - self.setpoint_s > self.offboard_timeout_s:
            self._set_mode(FlightMode.HOLD, "offboard setpoints lost; holding the last accepted target")

    def next_timeout_s(self) -> float:
        """When :meth:`tick` would next change the mode (inf when it cannot)."""
        if self.mode is FlightMode.OFFBOARD:
            return self.setpoint_s + self.offboard_timeout_s + 1e-4
        return math.inf
