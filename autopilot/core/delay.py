"""Loop-delay compensation: control the state the command will meet, not the one measured.

Between the measurement of a state and the instant the command computed from it takes
effect, the vehicle moves on under the commands already sent: link latency to the
autopilot, the wait for the release, compute, link latency back. Ignored, that delay
destabilises this tightly tuned loop (measured: 25 ms each way diverges).

The simulator reports, with every state unit, the *actuation latency* of the command in
force: simulated time from the measurement that command answered to the instant it took
effect. That latency is the link latency (both ways) plus the autopilot's own share, the
state's age at the release and the response time, which the autopilot measures for every
command it sends. So

    link latency   = median(reported latency) - median(own share),
    command m acts at  t_m + link latency + own share of m   (t_m: the unit it answered),

and the state measured at ``t_k`` is propagated to the instant the command being computed
will act, ``t_k + link latency + age_k + median response``, through the commands that take
effect in between, each segment by the exact zero-order hold of the linear affine model.
A lost state unit only makes ``age_k`` larger, which is measured. In lockstep the
simulator waits for each answer, the delay is zero and nothing is predicted.
"""

from __future__ import annotations

import statistics
from collections import deque

import numpy as np

from autopilot.core.model import DiscreteModel, LinearModel, discretise

__all__ = ["DelayCompensator"]

_RESOLUTION_USEC = 1000  # segments are rounded to 1 ms, so their propagators can be cached


class DelayCompensator:
    """Estimates the loop delay and predicts the state over it (pure; no clock of its own)."""

    def __init__(self, model: LinearModel, initial_thrust_n: np.ndarray, max_delay_s: float,
                 window: int = 21) -> None:
        self._model = model
        self.max_delay_s = max_delay_s
        self._reported: deque[float] = deque(maxlen=window)
        self._own: deque[float] = deque(maxlen=window)
        self._response: deque[float] = deque(maxlen=window)
        # (unit time_usec, own share s, thrust_n) of the latest commands sent
        self._commands: deque[tuple[int, float, np.ndarray]] = deque(maxlen=8)
        self._initial = np.asarray(initial_thrust_n, dtype=float)
        self._propagators: dict[int, DiscreteModel] = {}

    def observe_unit(self, actuation_latency_s: float | None) -> None:
        """File the latency a state unit reports for the command in force (None: none of ours is).

        Units with no command of ours in force say nothing about the link: counted as zero
        latency, the first ones after start-up hid the real delay and the take-off diverged.
        """
        if actuation_latency_s is not None:
            self._reported.append(actuation_latency_s)

    def record_command(self, unit_time_usec: int, thrust_n: np.ndarray, state_age_s: float,
                       response_s: float) -> None:
        """File a command sent in answer to the unit stamped ``unit_time_usec``, and its timing."""
        if self._commands and unit_time_usec < self._commands[-1][0]:
            self._commands.clear()  # the simulator restarted: its clock went back
        self._commands.append((unit_time_usec, state_age_s + response_s, np.asarray(thrust_n, dtype=float)))
        self._own.append(state_age_s + response_s)
        self._response.append(response_s)

    @property
    def link_latency_s(self) -> float:
        """Latency outside the autopilot, both ways together (s); 0 until measured."""
        if not self._reported or not self._own:
            return 0.0
        return max(0.0, statistics.median(self._reported) - statistics.median(self._own))

    def measured_delay_s(self, state_age_s: float) -> float:
        """Loop delay of a cycle whose state is ``state_age_s`` old at its release (s)."""
        response = statistics.median(self._response) if self._response else 0.0
        return self.link_latency_s + state_age_s + response

    def delay_s(self, state_age_s: float) -> float:
        """:meth:`measured_delay_s`, capped at ``max_delay_s``: the delay the prediction covers."""
        return min(self.max_delay_s, self.measured_delay_s(state_age_s))

    def predict(self, state: np.ndarray, time_usec: int, delay_s: float) -> np.ndarray:
        """``state`` measured at ``time_usec`` propagated by ``delay_s`` (this cycle's :meth:`delay_s`),
        to when this cycle's command will act."""
        end_usec = time_usec + int(round(delay_s * 1e6))
        if end_usec <= time_usec:
            return state
        link_usec = self.link_latency_s * 1e6
        thrust = self._initial
        switches: list[tuple[int, np.ndarray]] = []
        for unit_usec, own_s, command in self._commands:
            effect_usec = unit_usec + int(round(link_usec + own_s * 1e6))
            if effect_usec <= time_usec:
                thrust = command  # in force at the measurement
            elif effect_usec < end_usec:
                switches.append((effect_usec, command))
        x, t = state, time_usec
        for effect_usec, command in [*sorted(switches, key=lambda s: s[0]), (end_usec, None)]:
            x = self._propagate(x, thrust, effect_usec - t)
            t = effect_usec
            if command is not None:
                thrust = command
        return x

    def _propagate(self, x: np.ndarray, thrust_n: np.ndarray, duration_usec: int) -> np.ndarray:
        key = int(round(duration_usec / _RESOLUTION_USEC))
        if key <= 0:
            return x
        prop = self._propagators.get(key)
        if prop is None:  # at most max_delay_s / 1 ms of them
            prop = self._propagators[key] = discretise(self._model, key * _RESOLUTION_USEC * 1e-6)
        return prop.ad @ x + prop.bd @ thrust_n + prop.cd
