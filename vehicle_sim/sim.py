"""The truth vehicle as a pure core: state, held command, disturbances; advanced in whole RK4 steps.

:class:`Simulator` touches no socket or clock. The loop sets the latest actuator command
(zero-order hold: it acts from the next integration step until replaced), switches the
failsafe law on or off, and calls :meth:`Simulator.advance`. Simulated time is kept in
integer microseconds, so it is exact, monotonic and never reused.

Advancing moves simulated time at once; the steps themselves are integrated when the truth is
next needed (read, sampled, or its command or failsafe law changed), in one call however many
pieces they were advanced in. The numbers are those of one call per step (RK4 and the gust
are per step), so a loop that advances at every wake-up pays for integration only when it
looks at the vehicle.

Each integration step: the command (the held one, or :func:`~vehicle_sim.failsafe.attitude_hold`
of the state at the start of the step while the failsafe is on) is saturated at the
truth's thrust limit; with a thruster time constant ``tau`` the applied thrust follows it
as a first-order lag, discretised exactly and held within the step
(``T <- c + (T - c) exp(-step / tau)`` after each step); then one RK4 step of
:func:`~vehicle_sim.dynamics.integrate` with the external force of that step.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass

import numpy as np

from autopilot.errors import TetheredError
from autopilot.params import VehicleParams
from vehicle_sim.disturbances import GustProcess, Wind
from vehicle_sim.dynamics import State, integrate
from vehicle_sim.failsafe import attitude_hold

__all__ = ["DEFAULT_STEP_S", "SimulatorError", "Simulator", "TruthSample", "whole_steps"]

DEFAULT_STEP_S = 1e-3


class SimulatorError(TetheredError, ValueError):
    """A simulator setting is inconsistent (for example a period that is not a whole number of steps)."""


def whole_steps(duration_s: float, step_s: float, what: str) -> int:
    """``duration_s / step_s`` as an integer >= 0, or :class:`SimulatorError` naming ``what``."""
    steps = round(duration_s / step_s)
    if steps < 0 or not math.isclose(steps * step_s, duration_s, rel_tol=1e-9, abs_tol=1e-12):
        raise SimulatorError(f"{what} = {duration_s} s is not a whole number of integration steps of {step_s} s")
    return steps


@dataclass(frozen=True)
class TruthSample:
    """The truth at one instant, with what acts on it."""

    time_usec: int
    state: State  # [x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s, theta_dot_rad_s]
    thrust_n: tuple[float, float]  # applied (after saturation and lag)
    force_n: tuple[float, float]  # external force of the coming step
    failsafe: bool
    load_position_m: tuple[float, float]  # (x, y) of the load

    def as_dict(self) -> dict[str, float | bool | int]:
        """Field names with units, as the ``truth`` telemetry topic publishes them."""
        x, y, psi, theta, vx, vy, psi_dot, theta_dot = self.state
        return {
            "time_s": self.time_usec * 1e-6, "x_m": x, "y_m": y, "psi_rad": psi, "theta_rad": theta,
            "vx_m_s": vx, "vy_m_s": vy, "psi_dot_rad_s": psi_dot, "theta_dot_rad_s": theta_dot,
            "load_x_m": self.load_position_m[0], "load_y_m": self.load_position_m[1],
            "u1_n": self.thrust_n[0], "u2_n": self.thrust_n[1],
            "fx_n": self.force_n[0], "fy_n": self.force_n[1], "failsafe": self.failsafe,
        }


class Simulator:
    """Fixed-step RK4 simulation of the truth vehicle; see the module docstring."""

    def __init__(
        self,
        params: VehicleParams,
        start_state: State | np.ndarray,
        rng: np.random.Generator,
        *,
        step_s: float = DEFAULT_STEP_S,
        thruster_tau_s: float = 0.0,
        wind: Wind = Wind(),
        record: bool = False,
    ) -> None:
        """``record`` keeps the truth at every integration step in :attr:`trace`."""
        if not (math.isfinite(step_s) and 0.0 < step_s <= 0.1):
            raise SimulatorError(f"integration step {step_s!r} s must lie in (0, 0.1]")
        step_usec = step_s * 1e6
        if abs(step_usec - round(step_usec)) > 1e-6:
            raise SimulatorError(f"integration step {step_s} s must be a whole number of microseconds")
        if not (math.isfinite(thruster_tau_s) and thruster_tau_s >= 0.0):
            raise SimulatorError(f"thruster time constant {thruster_tau_s!r} s must be >= 0")
        start = tuple(float(v) for v in start_state)
        if len(start) != 8 or not all(math.isfinite(v) for v in start):
            raise SimulatorError(f"start state {start!r} must be 8 finite numbers")
        self.params = params
        self.step_s = step_s
        self.step_usec = int(round(step_usec))
        self._lag = math.exp(-step_s / thruster_tau_s) if thruster_tau_s > 0.0 else 0.0
        self._wind = wind
        self._gust = GustProcess(wind, step_s, rng) if wind.gusty else None
        self._state: State = start  # type: ignore[assignment]
        self._trace = array("d", start) if record else None
        self._owed = 0  # steps advanced but not yet integrated
        self.time_usec = 0
        hover = params.hover_thrust_n
        self._command: tuple[float, float] = (hover, hover)
        self._thrust: tuple[float, float] = (hover, hover)
        self.failsafe = True  # no command yet: the failsafe law flies

    @property
    def time_s(self) -> float:
        return self.time_usec * 1e-6

    @property
    def state(self) -> np.ndarray:
        """A copy of the truth state."""
        self._catch_up()
        return np.array(self._state)

    @property
    def trace(self) -> array[float]:
        """With ``record``: the start state, then the eight numbers of the truth after every step so far."""
        if self._trace is None:
            raise SimulatorError("this simulator does not record a trace (Simulator(..., record=True))")
        self._catch_up()
        return self._trace

    def set_command(self, thrust_n: tuple[float, float] | np.ndarray) -> None:
        """Hold ``thrust_n`` (N; saturated at the thrust limit) from the next step; leaves failsafe."""
        limit = self.params.thrust_limit_n
        u1, u2 = (float(v) for v in thrust_n)
        if not (math.isfinite(u1) and math.isfinite(u2)):
            raise SimulatorError(f"actuator command ({u1}, {u2}) N is not finite")
        self._catch_up()
        self._command = (min(max(u1, -limit), limit), min(max(u2, -limit), limit))
        self.failsafe = False

    def set_failsafe(self) -> None:
        """Fly the failsafe law from the next step until the next :meth:`set_command`."""
        self._catch_up()
        self.failsafe = True

    def _force(self) -> tuple[float, float]:
        return self._gust.force_n if self._gust is not None else self._wind.constant_n

    def sample(self) -> TruthSample:
        self._catch_up()
        x, y, _, theta = self._state[:4]
        lr = self.params.tether_length_m
        return TruthSample(self.time_usec, self._state, self._thrust, self._force(), self.failsafe,
                           (x + lr * math.sin(theta), y - lr * math.cos(theta)))

    def advance(self, duration_s: float) -> None:
        """Integrate ``duration_s`` (a whole number of steps) with the held command or the failsafe law."""
        self.advance_steps(whole_steps(duration_s, self.step_s, "advance duration"))

    def advance_steps(self, steps: int) -> None:
        """Advance ``steps`` integration steps (integrated when next needed; see the module docstring)."""
        if steps > 0:
            self._owed += steps
            self.time_usec += steps * self.step_usec

    def _catch_up(self) -> None:
        """Integrate the steps advanced since the truth was last needed; see the module docstring for each step."""
        steps, self._owed = self._owed, 0
        if steps == 0:
            return
        p, h, trace = self.params, self.step_s, self._trace
        if not self.failsafe and self._lag == 0.0:
            self._thrust = self._command
            forces = self._gust.forces_n(steps) if self._gust is not None else None
            self._state = integrate(self._state, self._command, p, h, steps, self._wind.constant_n, trace, forces)
            return
        forces = self._gust.forces_n(steps) if self._gust is not None else [self._wind.constant_n] * steps
        lag = self._lag
        state, thrust = self._state, self._thrust
        for force in forces:
            command = attitude_hold(state[2], state[6], p) if self.failsafe else self._command
            if lag == 0.0:
                thrust = command
            state = integrate(state, thrust, p, h, 1, force, trace)
            if lag > 0.0:
                thrust = (command[0] + (thrust[0] - command[0]) * lag,
                          command[1] + (thrust[1] - command[1]) * lag)
        self._state, self._thrust = state, thrust
