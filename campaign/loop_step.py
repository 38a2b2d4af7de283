"""TEMPORARY: the step form of the autopilot's real-time loop, until ``FlightLoop`` has its own.

``FlightLoop`` (``autopilot/loop/flight.py``) runs its schedule inside ``run()`` and waits in
``select`` on its sockets; the injectable version (``start`` / ``next_wake_s`` / ``wake`` /
``on_state`` / ``reposition``) is being landed on main. Until then this class gives the
campaign that interface over the same per-cycle parts the loop uses: the
:class:`~autopilot.core.controller.Controller` step with the deadline budget, the
:class:`~autopilot.core.delay.DelayCompensator` prediction, the command repeated 5 ms later,
the simulator heartbeat, stale-state coasting, the HOLD reference at the first state.
One difference on purpose: the solver gets no wall-clock time limit (virtual time gives it
the whole budget, and a limit on the wall clock would make the flight depend on the
machine's load); a cycle whose measured compute exceeds the deadline is counted.
It is deleted when the loop lands, and the campaign then drives ``FlightLoop`` itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from autopilot.core.controller import Controller, StepResult
from autopilot.core.delay import DelayCompensator
from autopilot.core.model import linearise
from autopilot.links.flight_log import FlightLog
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.sim_link import StateAssembler, StateUnit, encode_actuator

__all__ = ["LoopStep"]

_REPEAT_AFTER_S = 0.005
_STALE_PERIODS = 3


class LoopStep:
    """The real-time flight loop in step form, on an injected clock; see the module docstring."""

    def __init__(self, model: VehicleParams, config: ControllerConfig, *, sim_link: Any,
                 clock: Callable[[], float], flight_log: FlightLog | None = None) -> None:
        self.model, self.config = model, config
        self.period_s = config.dt_s
        self.sim = sim_link
        self.clock = clock
        self.flight_log = flight_log
        self.controller = Controller(model, config)
        self.delay = DelayCompensator(linearise(model), np.full(2, model.hover_thrust_n),
                                      max_delay_s=2.0 * self.period_s)
        self.assembler = StateAssembler()
        self.latest: StateUnit | None = None
        self.results: list[StepResult] = []
        self._arrival_s = -math.inf
        self._has_reference = False
        self._stale = False
        self._t0 = 0.0
        self._k = 0
        self._next_heartbeat_s = 0.0
        self._repeat_s = math.inf
        self._last_command: mavlink2.MAVLink_message | None = None
        self.stale_episodes = 0
        self.refusals: list[str] = []

    def start(self) -> None:
        self._t0 = self.clock()
        self._k = 0

    def next_wake_s(self) -> float:
        due = [self._t0 + self._k * self.period_s, self._next_heartbeat_s, self._repeat_s]
        if self.latest is not None and not self._stale:
            due.append(self._arrival_s + _STALE_PERIODS * self.period_s + 1e-4)
        return min(due)

    def on_state(self, unit: StateUnit, now_s: float) -> bool:
        if self.latest is not None and unit.time_usec <= self.latest.time_usec:
            return False
        self.latest, self._arrival_s = unit, now_s
        self.delay.observe_unit(unit.actuation_latency_s)
        if not self._has_reference:
            self.reposition((round(float(unit.state[0]), 2), round(float(unit.state[1]), 2)))
        self._stale = False
        return True

    def reposition(self, reference_m: tuple[float, float]) -> str | None:
        decision = self.controller.set_reference(reference_m)
        if not decision.accepted:
            self.refusals.append(decision.reason)
            return decision.reason
        self._has_reference = True
        return None

    def wake(self) -> None:
        now = self.clock()
        for rec in self.sim.poll():
            unit = self.assembler.add(rec.msg)
            if unit is not None:
                self.on_state(unit, now)
        if now >= self._next_heartbeat_s:
            self._next_heartbeat_s = now + 1.0
            self.sim.send(self.sim.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                                        0, 0, mavlink2.MAV_STATE_ACTIVE))
        if now >= self._repeat_s and self._last_command is not None:
            self._repeat_s = math.inf
            self.sim.send(self._last_command)
        if self.latest is not None and not self._stale and now - self._arrival_s > _STALE_PERIODS * self.period_s:
            self._stale = True
            self.stale_episodes += 1
        release = self._t0 + self._k * self.period_s
        if now >= release:
            self._cycle(release, now)
            self._k = max(self._k + 1, int((now - self._t0) / self.period_s) + 1)

    def _cycle(self, release_s: float, now_s: float) -> None:
        unit = self.latest
        if unit is None or not self._has_reference:
            return
        age = now_s - self._arrival_s
        loop_delay = 0.0
        if self._stale:
            result = self.controller.coast()
        else:
            loop_delay = self.delay.delay_s(age)
            state = self.delay.predict(unit.state, unit.time_usec, loop_delay)
            # No wall-clock time limit: on a shared machine it would make the flight depend on
            # the load. A cycle whose measured compute exceeds the deadline is counted instead.
            result = self.controller.step(state, time_limit_s=None)
        command = encode_actuator(self.sim.mav, unit.time_usec, result.u_n, self.model.thrust_limit_n)
        self.sim.send(command)
        sent = self.clock()
        self._last_command = command
        self._repeat_s = sent + _REPEAT_AFTER_S
        self.delay.record_command(unit.time_usec, result.u_n, age, sent - release_s)
        self.results.append(result)
        if self.flight_log is not None:
            self.flight_log.write({
                "time_s": unit.time_s, "state": unit.state, "reference_m": self.controller.reference_m,
                "x_ref": result.x_ref, "u_ref_n": result.u_ref, "d_hat": result.d_hat, "u_n": result.u_n,
                "cost": result.cost, "gamma": result.gamma, "terminal_active": result.terminal_active,
                "estimator_ms": result.estimator_s * 1e3, "ots_ms": result.ots_s * 1e3,
                "mpc_ms": result.mpc_s * 1e3, "compute_ms": result.total_s * 1e3,
                "response_ms": (sent - release_s) * 1e3, "loop_delay_ms": loop_delay * 1e3,
                "deadline_ms": self.config.deadline_s * 1e3, "source": result.source.value,
                "fallback": result.fallback, "status": result.status, "mode": "OFFBOARD", "stale": self._stale})
