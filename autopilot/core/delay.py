"""Loop-delay compensation: control the state the command will meet, not the one measured.

Between the measurement of a state and the instant the command computed from it takes
effect, the vehicle moves on under the commands already sent: link latency to the
autopilot, the wait for the release, compute, link latency back. Ignored, that delay
destabilises this tightly tuned loop (measured: 25 ms each way diverges).

The simulator reports, with every state unit, the *actuation latency* of the command in
force: simulated time from the measurement that command answered to the instant it took
effect. That latency is the link latency (both ways) plus the autopilot's own share, the
state's age at the release and the response time, which the autopilot measures for every
command it sends. A report names no command, but the one in force at a unit measured at
``t_u`` reporting ``L`` is the latest sent whose answered unit ``t_m <= t_u - L``; so

    link latency   = median over reports of (L - own share of that command),
    command m acts at  t_m + link latency + own share of m   (t_m: the unit it answered),

and the state measured at ``t_k`` is propagated to the instant the command being computed
will act, ``t_k + link latency + age_k + median response``, through the commands that take
effect in between: each segment by the belief's nonlinear dynamics
(:func:`~autopilot.core.model.predict_floats`) under the held thrusts and the estimated external
force: the hover linearisation without the force drifts off within a couple of periods in
a strong wind, and the envelope's delayed flights in strong wind were the ones lost.
A lost state unit only makes ``age_k`` larger, which is measured. In lockstep the
simulator waits for each answer, the delay is zero and nothing is predicted.

Until the first report is filed, the units that report no command of ours in force bound the
link latency from below: the first command sent, answering ``t_m`` with own share ``s``, has
not acted by such a unit's ``t_u``, so the link latency exceeds ``t_u - t_m - s``. That
bound is the estimate meanwhile (on a 100 ms link it is 90 ms at the second release, where
zero predicted the tilt-up into a wind a period too short), and no report is read as a link
below it.

A report may fit more than one command: every command that acted by the unit's time with that
latency and whose next one had not, on the link the report would then read, and whose reading
is not below the floor (a report that only readings below it fit proves the floor wrong, as
when the first command never acted, and the floor is dropped). Commands with about the same own
share read the same link, whichever it is about. Otherwise (a release that answered an older
unit than the one before, or two releases answering one unit when no newer one reached the
autopilot between them, a period apart in own share) the report is not filed: each reading is a
possible link, so before any report is filed the smallest raises the floor, and the next report
that fits more than one command files the one link both allow, if there is exactly one. Taking
the latest command that fits (the rule until this one) misread the start-up reports, and with
units lost at start-up (each is two messages) no report was filed for several cycles: the
tilt-up ran on states a period old and overshot the tilt limit (docs/robustness.md, "The link
estimate at start-up, and the heavier weights again", traces both).
"""

from __future__ import annotations

import itertools
import math
import statistics
from collections import deque

import numpy as np

from autopilot.core.estimator import VelocityForceFilter
from autopilot.core.model import predict_floats
from autopilot.params import VehicleParams

__all__ = ["DelayCompensator"]

# Readings this close are one link (the latency crosses the wire as float32)
_SAME_LINK_S = 0.001
_RK4_STEP_S = 0.05  # longest RK4 step of a segment (the force estimator takes two per 100 ms period)


class DelayCompensator:
    """Estimates the loop delay and predicts the state over it (pure; no clock of its own)."""

    def __init__(self, params: VehicleParams, initial_thrust_n: np.ndarray, max_delay_s: float,
                 force_filter: VelocityForceFilter, window: int = 21) -> None:
        self._params = params
        self.max_delay_s = max_delay_s
        self._link: deque[float] = deque(maxlen=window)  # one sample per report: L - own share
        self._ours_acted = False  # a unit has reported a command of ours in force
        self._link_floor_s = 0.0  # the link latency is above this: units with none of ours in force yet
        # the readings of the last report that fitted commands reading different links
        self._ambiguous: list[float] | None = None
        self._response: deque[float] = deque(maxlen=window)
        # (unit time_usec, own share s, thrust_n) of the latest commands sent
        self._commands: deque[tuple[int, float, np.ndarray]] = deque(maxlen=8)
        self._initial = np.asarray(initial_thrust_n, dtype=float)
        self.force_filter = force_filter
        self._filtered: tuple[int, np.ndarray] | None = None  # the last unit filtered: time, state
        self._stepped_usec: int | None = None  # the last unit the filter stepped to
        # Medians of the windows, kept until a window changes (each cycle reads them several times).
        self._link_latency_cache_s: float | None = None
        self._response_median_cache_s: float | None = None

    def observe_unit(self, time_usec: int, actuation_latency_s: float | None) -> None:
        """File the latency the state unit measured at ``time_usec`` reports for the command in
        force (None: none of ours is), less that command's own share.

        Units with no command of ours in force are not samples of the link: counted as zero
        latency, the first ones after start-up hid the real delay and the take-off diverged.
        Each report is paired with its own command: the medians of the reports and of the own
        shares taken apart mix two populations (at 20 % loss of the 50 Hz units the state
        ages are 0 or one unit interval, and each command is reported by several units), which
        read a link without delay as one unit interval and predicted every state that much too far.
        Until one of ours is in force, each unit raises the floor under the link latency: the
        first command sent has not acted by its time. A report that fits commands reading
        different links is filed only once a second one tells which (the module docstring).
        """
        commands = self._commands
        if actuation_latency_s is None:
            if not self._ours_acted and commands:
                unit_usec, own_s, _ = commands[0]
                floor_s = (time_usec - unit_usec) / 1e6 - own_s
                if floor_s > self._link_floor_s:
                    self._link_floor_s = floor_s
                    self._link_latency_cache_s = None
            return
        self._ours_acted = True
        readings = self._readings(time_usec, actuation_latency_s)
        if not readings:
            return
        if max(readings) - min(readings) <= _SAME_LINK_S:  # one link, whichever command it is about
            self._file_link(readings[-1])
            return
        earlier, self._ambiguous = self._ambiguous, readings
        if earlier is not None:
            gaps = [b - a for r in (earlier, readings) for a, b in itertools.pairwise(sorted(r))
                    if b - a > _SAME_LINK_S]
            tolerance_s = 0.5 * min(gaps, default=0.0)
            common = [(r, e) for r in readings for e in earlier if abs(r - e) < tolerance_s]
            if len(common) == 1:  # the one link both reports allow: a sample of each
                self._ambiguous = None
                self._file_link(common[0][1])
                self._file_link(common[0][0])
                return
        if not self._link and min(readings) > self._link_floor_s:  # the link is one of the readings
            self._link_floor_s = min(readings)
            self._link_latency_cache_s = None

    def _readings(self, time_usec: int, latency_s: float) -> list[float]:
        """The links a report of ``latency_s`` by the unit at ``time_usec`` may read, one for each
        command it may be about (oldest first): one that acted by then with that latency
        (answered unit at or before ``time_usec`` less ``latency_s``), whose next command would
        not have acted by then on that link, and whose reading is not below the floor. A report
        that only readings below the floor fit proves the floor wrong (its first command never
        acted, or the simulator held it back): the floor is dropped and the readings kept."""
        commands = self._commands
        acted_by_usec = time_usec - int(round(latency_s * 1e6))
        readings = []
        for k, (unit_usec, own_s, _) in enumerate(commands):
            if unit_usec > acted_by_usec:
                break
            link_s = latency_s - own_s
            if k + 1 < len(commands):
                next_usec, next_own_s, _ = commands[k + 1]
                if next_usec + (link_s + next_own_s) * 1e6 <= time_usec - _SAME_LINK_S * 1e6:
                    continue  # the next command would be the one in force
            readings.append(link_s)
        above = [r for r in readings if r >= self._link_floor_s - _SAME_LINK_S]
        if readings and not above:  # the floor was wrong (a first command that never acted): dropped
            self._link_floor_s = 0.0
            self._link_latency_cache_s = None
            return readings
        return above

    def _file_link(self, link_s: float) -> None:
        self._link.append(link_s)
        self._link_latency_cache_s = None

    def record_command(self, unit_time_usec: int, thrust_n: np.ndarray, state_age_s: float,
                       response_s: float) -> None:
        """File a command sent in answer to the unit stamped ``unit_time_usec``, and its timing."""
        if self._commands and unit_time_usec < self._commands[-1][0]:
            self._commands.clear()  # the simulator restarted: its clock went back
            self._filtered = None
            self._ambiguous = None  # its readings were of the commands just forgotten
        self._commands.append((unit_time_usec, state_age_s + response_s, np.asarray(thrust_n, dtype=float)))
        self._response.append(response_s)
        self._response_median_cache_s = None

    @property
    def link_latency_s(self) -> float:
        """Latency outside the autopilot, both ways together (s); until a report is filed, the
        floor the units with no command of ours in force set (0 before the first command)."""
        if self._link_latency_cache_s is None:
            self._link_latency_cache_s = (max(0.0, statistics.median(self._link)) if self._link
                                          else self._link_floor_s)
        return self._link_latency_cache_s

    def measured_delay_s(self, state_age_s: float) -> float:
        """Loop delay of a cycle whose state is ``state_age_s`` old at its release (s)."""
        if self._response_median_cache_s is None:
            self._response_median_cache_s = statistics.median(self._response) if self._response else 0.0
        return self.link_latency_s + state_age_s + self._response_median_cache_s

    def delay_s(self, state_age_s: float) -> float:
        """:meth:`measured_delay_s`, capped at ``max_delay_s``: the delay the prediction covers."""
        return min(self.max_delay_s, self.measured_delay_s(state_age_s))

    def predict(self, state: np.ndarray, time_usec: int, delay_s: float,
                force_n: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
        """``state`` measured at ``time_usec`` propagated by ``delay_s`` (this cycle's :meth:`delay_s`),
        to when this cycle's command will act, under the external force ``force_n`` (N)."""
        return self.propagate(state, time_usec, time_usec + int(round(delay_s * 1e6)), force_n)

    def propagate(self, state: np.ndarray, from_usec: int, to_usec: int,
                  force_n: tuple[float, float] = (0.0, 0.0), *, ours_acted: bool = True) -> np.ndarray:
        """``state`` at simulated ``from_usec`` carried to ``to_usec`` through the commands in force
        between (each from the instant it acts), under the external force ``force_n`` (N); under
        the initial thrusts throughout when ``ours_acted`` is False. A state the dynamics
        overflow from is returned as it is."""
        if to_usec <= from_usec:
            return state
        link_usec = self.link_latency_s * 1e6
        thrust = self._initial
        switches: list[tuple[int, np.ndarray]] = []
        for unit_usec, own_s, command in self._commands if ours_acted else ():
            effect_usec = unit_usec + int(round(link_usec + own_s * 1e6))
            if effect_usec <= from_usec:
                thrust = command  # in force at the start
            elif effect_usec < to_usec:
                switches.append((effect_usec, command))
        x: tuple[float, ...] = tuple(np.asarray(state, dtype=float).tolist())
        fx_n, fy_n = float(force_n[0]), float(force_n[1])
        t = from_usec
        try:
            for effect_usec, switch_to in [*sorted(switches, key=lambda s: s[0]), (to_usec, None)]:
                duration_s = (effect_usec - t) / 1e6  # a division: 100000 us is exactly the period's 0.1 s
                if duration_s > 0.0:
                    x = predict_floats(self._params, x, float(thrust[0]), float(thrust[1]), duration_s,
                                       math.ceil(duration_s / _RK4_STEP_S), fx_n, fy_n)
                t = effect_usec
                if switch_to is not None:
                    thrust = switch_to
        except (ValueError, OverflowError):  # an absurd state overflows the dynamics (math.sin(inf))
            return state
        return np.array(x) if all(map(math.isfinite, x)) else state

    def filter_state(self, time_usec: int, state: np.ndarray) -> None:
        """Filter a measured state unit into the force estimate; every new unit, as it arrives.

        The previous unit, its velocity replaced by the filtered one, is carried to
        ``time_usec`` through the commands that were in force meanwhile (:meth:`propagate`,
        no force), and the filter (:class:`~autopilot.core.estimator.VelocityForceFilter`)
        reads the force off the measured velocity's departure from it. This is the force
        estimator run on the measurements, where the commands' timeline is known, rather than
        on predicted states whose horizon changes with the measured delay. Until a unit has
        reported a command of ours in force (:meth:`observe_unit`), none has acted and the
        carry is under the initial thrusts: the vehicle hovers on its own (vehicle-sim's
        failsafe holds it level), so the estimate is ready when the first command is computed;
        a wind blowing from the first instant was the envelope's commonest way to lose the
        vehicle. The filter restarts from the measured velocity (its force estimate kept) when
        there is no previous unit, the gap is not 1 ms to ``max_delay_s`` long or the carry
        overflows.
        """
        measured = np.array(state, dtype=float)
        previous = self._filtered
        if previous is not None and time_usec == previous[0]:
            return  # the same unit again: nothing new
        if not np.isfinite(measured).all():
            self._filtered = None
            return
        self._filtered = (time_usec, measured)
        f = self.force_filter
        vx, vy = float(measured[4]), float(measured[5])
        tau_s = (time_usec - previous[0]) / 1e6 if previous is not None else 0.0
        if previous is None or not 1e-3 <= tau_s <= self.max_delay_s:
            f.restart(vx, vy, max(tau_s, 0.0))
            self._stepped_usec = None
            return
        start = previous[1].copy()
        start[4], start[5] = f.velocity
        # Until a unit reports one of ours in force, none has acted: the vehicle flies on its own.
        carried = self.propagate(start, previous[0], time_usec, ours_acted=self._ours_acted)
        if carried is start or not f.step(tau_s, float(carried[4]), float(carried[5]), vx, vy):
            f.restart(vx, vy, tau_s)
            self._stepped_usec = None
            return
        self._stepped_usec = time_usec

    def force_estimate(self, time_usec: int) -> tuple[float, float] | None:
        """The filter's force estimate (N) if it stepped to the unit stamped ``time_usec``, else None."""
        return self.force_filter.force_n if self._stepped_usec == time_usec else None
