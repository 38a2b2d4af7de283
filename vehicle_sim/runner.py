"""The simulator's I/O loop: the truth core on one side, the MAVLink link to the autopilot on the other.

Link
    The simulator binds ``udpin:127.0.0.1:4560+i`` (``--link``) and serves every peer
    that has sent it valid MAVLink within the last 5 s (the autopilot registers with its
    1 Hz HEARTBEAT or its first command). It sends, as MAVLink system ``1+i``, component
    :data:`COMPONENT_ID` (200, ``MAV_COMP_ID_IMU``: the simulator stands in for the
    vehicle's sensors):

    * state units (``autopilot.wire.sim_link``: ODOMETRY + DEBUG_VECT ``LOAD`` with one
      ``time_usec`` = simulated microseconds since this simulator started; strictly
      increasing, never reused; a resent unit repeats its ``time_usec``);
    * HEARTBEAT at start and at 1 Hz of wall time: ``MAV_TYPE_GENERIC``,
      ``MAV_AUTOPILOT_INVALID`` (it is not a flight controller), ``MAV_STATE_ACTIVE``.

    It accepts HIL_ACTUATOR_CONTROLS (``controls[0..1]`` x the truth's thrust limit = u1,
    u2 in N) and holds the latest accepted one (zero-order hold from the next
    integration step). Other messages only register the peer. Each unit reports the
    actuation latency of the command in force (simulated time from the measurement that
    command answered to its taking effect; "none" before the first command and while the
    failsafe flies), so the autopilot can compensate the loop delay it cannot see (link
    latency both ways). With ``--signing-key`` the link signs every frame and drops any
    not signed with the key (:mod:`autopilot.wire.signing`).

Real-time mode (default)
    State unit k is released at wall time ``t0 + k / rate`` (absolute schedule, no drift)
    with simulated time ``k / rate``; between releases the loop waits in ``select`` on the
    socket. A command is accepted when its ``time_usec`` is not later than the latest
    emitted unit's and either later than the last accepted command's, or equal to it with
    controls not yet accepted for that unit: when no newer unit reached the autopilot it
    plans again from the same one, and that new command must act. A copy of a command
    already accepted for its unit (the autopilot sends each command several times) is
    counted as a repeat and ignored, even when it arrives after a newer one. A command
    acts from the simulated instant it arrived (rounded down to a step). Releases the loop
    missed (the process was suspended) are skipped and counted as late, not replayed.

Lockstep mode (``--lockstep``)
    The simulator emits a unit and waits for the HIL_ACTUATOR_CONTROLS whose ``time_usec``
    equals it (answers to older units are ignored); it then applies the command, advances
    ``--control-period-s`` of simulated time and emits the next unit at once. So a run is
    as fast as the autopilot answers, and two runs with the same seed and the same
    answers give byte-identical trajectory logs. An unanswered unit is re-sent every
    ``resend_interval_s`` (50 ms) of wall time, which covers lost packets. Until the
    first answer the simulator waits with simulated time stopped at 0, however long
    (start order does not matter and does not change the run).

Failsafe
    When the autopilot has answered and then stays silent for ``--failsafe-timeout-s``
    (real-time mode: simulated time since the last accepted command; lockstep: wall time
    waiting for the answer, since simulated time cannot pass without one), the simulator
    engages the failsafe: :func:`vehicle_sim.failsafe.attitude_hold` (hover thrust of
    the truth, PD on psi to 0) flies the vehicle, a warning goes to stderr and the
    engagement is counted. In lockstep it then free-runs at real time: one control period
    per control period of wall time, a fresh unit after each, so a dead autopilot shows a
    vehicle under failsafe. The first accepted command ends the failsafe (real-time: any
    fresh command; lockstep: an answer to the latest unit, which resumes lockstep).
    Before the first command the failsafe law flies the vehicle too, without a warning.

Restarts
    Either side may restart, no flag needed. A new autopilot registers and starts
    answering. A restarted simulator starts again at ``time_usec`` 0 from the start
    state: the autopilot should treat a unit older than the last it saw as a simulator
    restart (reset its estimator and schedule). Commands echoing a ``time_usec`` later
    than the latest unit (answers to a previous simulator) are ignored.

Telemetry and log
    The truth (:meth:`vehicle_sim.sim.TruthSample.as_dict`) is published on Zenoh key
    ``tethered/<sysid>/truth`` at most every ``truth_period_s`` (50 ms) of wall time,
    at emission of a unit. The trajectory log (``--log``) has one CSV row per emitted
    unit; see :mod:`vehicle_sim.trajectory_log`.

Link faults (``--drop-*``, ``--delay-*``) act per packet; "down" is simulator ->
autopilot (state, heartbeat), "up" is autopilot -> simulator (commands), on the wall
clock, through :class:`vehicle_sim.link_faults.FaultyChannel` queues this loop releases.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from autopilot.links.transport import Received
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.sim_link import LOCKSTEP_FLAG, decode_actuator, encode_state
from vehicle_sim.disturbances import StateNoise
from vehicle_sim.failsafe import CommandWatchdog
from vehicle_sim.link_faults import FaultyChannel, LinkFaults
from vehicle_sim.sim import Simulator, SimulatorError, TruthSample, whole_steps

__all__ = ["COMPONENT_ID", "RunStats", "Runner", "RunnerConfig"]

COMPONENT_ID = 200  # MAV_COMP_ID_IMU
_MAX_WAIT_S = 0.1  # longest single wait, so a stop request is seen promptly


class Link(Protocol):
    mav: mavlink2.MAVLink

    def fileno(self) -> int: ...
    def poll(self) -> list[Received]: ...
    def send(self, msg: mavlink2.MAVLink_message) -> None: ...


class Publisher(Protocol):
    def publish(self, topic: str, payload: Mapping[str, object]) -> None: ...


class SampleSink(Protocol):
    def write(self, sample: TruthSample) -> None: ...


@dataclass(frozen=True)
class RunnerConfig:
    """Loop settings; times in seconds (wall unless named simulated)."""

    lockstep: bool = False
    rate_hz: float = 50.0  # real-time: state units per second
    control_period_s: float = 0.1  # lockstep: simulated time per answered unit
    failsafe_timeout_s: float = 0.5
    resend_interval_s: float = 0.05  # lockstep: re-send an unanswered unit this often
    heartbeat_period_s: float = 1.0
    truth_period_s: float = 0.05  # shortest interval between truth publications
    duration_s: float | None = None  # stop once this much simulated time has passed

    def __post_init__(self) -> None:
        for name in ("rate_hz", "control_period_s", "failsafe_timeout_s", "resend_interval_s",
                     "heartbeat_period_s", "truth_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise SimulatorError(f"{name} = {value!r} must be a finite number > 0")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s >= 0.0):
            raise SimulatorError(f"duration {self.duration_s!r} s must be a finite number >= 0")


@dataclass
class RunStats:
    """Counters of one run; :attr:`ignored` and :attr:`failsafe_engagements` tell why commands did not act."""

    commands: int = 0  # accepted actuator commands
    ignored: dict[str, int] = field(default_factory=dict)  # commands not applied, by reason
    units: int = 0  # fresh state units emitted
    resends: int = 0  # lockstep re-sends of an unanswered unit
    late_releases: int = 0  # real-time releases skipped because the loop was late
    failsafe_engagements: int = 0
    sim_time_s: float = 0.0
    wall_time_s: float = 0.0

    @property
    def real_time_factor(self) -> float:
        return self.sim_time_s / self.wall_time_s if self.wall_time_s > 0.0 else 0.0

    def summary(self) -> str:
        return (f"simulated {self.sim_time_s:.3f} s in {self.wall_time_s:.3f} s wall "
                f"(real-time factor {self.real_time_factor:.2f}), {self.commands} commands received, "
                f"{self.failsafe_engagements} failsafe engagement(s)")


class Runner:
    """Runs one :class:`Simulator` against one link until :meth:`stop` or the duration; see the module docstring."""

    def __init__(
        self,
        sim: Simulator,
        link: Link,
        config: RunnerConfig,
        *,
        noise: StateNoise = StateNoise(),
        noise_rng: np.random.Generator | None = None,
        up: FaultyChannel[Received] | None = None,
        down: FaultyChannel[mavlink2.MAVLink_message] | None = None,
        telemetry: Publisher | None = None,
        log: SampleSink | None = None,
        report: Callable[[str], None] = lambda line: None,
        clock: Callable[[], float] = time.monotonic,
        wait: Callable[[float], None] | None = None,
    ) -> None:
        if noise.active and noise_rng is None:
            raise SimulatorError("state noise needs a random generator")
        self.sim, self.link, self.config = sim, link, config
        self._noise, self._noise_rng = noise, noise_rng
        self._up: FaultyChannel[Received] = up or FaultyChannel(LinkFaults())
        self._down: FaultyChannel[mavlink2.MAVLink_message] = down or FaultyChannel(LinkFaults())
        self._telemetry, self._log, self._report = telemetry, log, report
        self._clock = clock
        self._wait = wait or self._select_wait
        step = sim.step_s
        if config.lockstep:
            self._period_usec = whole_steps(config.control_period_s, step, "control period") * sim.step_usec
        else:
            self._period_usec = whole_steps(1.0 / config.rate_hz, step, "state period (1 / rate)") * sim.step_usec
        if self._period_usec == 0:
            raise SimulatorError("the state period must be at least one integration step")
        self._duration_usec = None if config.duration_s is None else round(config.duration_s * 1e6)
        self._watchdog = CommandWatchdog(round(config.failsafe_timeout_s * 1e6))
        self.stats = RunStats()
        self._stopped = False
        self._t0 = 0.0
        self._unit: list[mavlink2.MAVLink_message] = []
        self._unit_usec = 0  # time_usec of the latest emitted unit
        self._unit_sent_s = 0.0  # wall time the latest unit was last sent
        self._last_command_unit_usec = -1  # real-time: time_usec of the last accepted command
        self._accepted_controls: set[tuple[float, float]] = set()  # the controls accepted for that unit
        # of the autopilot command in force (always 0 in lockstep); None before the first and in failsafe
        self._actuation_latency_usec: int | None = None
        self._free_run_next_s: float | None = None  # lockstep failsafe: wall time of the next advance
        self._next_heartbeat_s = 0.0
        self._next_truth_s = 0.0
        self._flag_warned = False

    def stop(self) -> None:
        """Ask the loop to end after its current wait (safe to call from a signal handler)."""
        self._stopped = True

    def _select_wait(self, timeout_s: float) -> None:
        select.select([self.link.fileno()], [], [], timeout_s)

    def _elapsed_usec(self, now_s: float) -> int:
        return round((now_s - self._t0) * 1e6)

    # -- the loop ---------------------------------------------------------------------------

    def run(self) -> RunStats:
        """Serve the link until stopped or the duration has passed; returns the counters."""
        self.start()
        while not self._stopped and not self.done:
            self._wait(min(max(0.0, self.next_wake_s() - self._clock()), _MAX_WAIT_S))
            self.wake()
        return self.finish()

    # The step form, for a caller that drives the loop itself (an in-process closed loop on a
    # virtual clock): start(), then wake() at next_wake_s() or whenever the link has input.

    def start(self) -> None:
        """Anchor simulated time at the clock's now and emit the first unit."""
        self._t0 = now = self._clock()
        self._heartbeat(now)
        self._emit(now)

    @property
    def done(self) -> bool:
        """True once the configured duration of simulated time has passed."""
        return self._duration_usec is not None and self.sim.time_usec >= self._duration_usec

    def wake(self) -> None:
        """Read the link, then do what is due at the clock's now (emit, apply, re-send, failsafe)."""
        now = self._clock()
        self._pump(now)
        if self.config.lockstep:
            self._lockstep_tick(now)
        else:
            self._realtime_tick(now)

    def finish(self) -> RunStats:
        """The counters of the run so far."""
        self.stats.sim_time_s = self.sim.time_s
        self.stats.wall_time_s = self._clock() - self._t0
        self.stats.failsafe_engagements = self._watchdog.engagements
        return self.stats

    def next_wake_s(self) -> float:
        """When the loop next has something due on its clock (input wakes it earlier)."""
        wake_s = self._next_heartbeat_s
        for channel in (self._up, self._down):
            release = channel.next_release_s()
            if release is not None and release < wake_s:
                wake_s = release
        deadline = self._watchdog.deadline_usec()
        if self.config.lockstep:
            if self._free_run_next_s is not None:
                wake_s = min(wake_s, self._free_run_next_s)
            else:
                wake_s = min(wake_s, self._unit_sent_s + self.config.resend_interval_s)
        else:
            wake_s = min(wake_s, self._t0 + (self._unit_usec + self._period_usec) * 1e-6)
        if deadline is not None:
            wake_s = min(wake_s, self._t0 + deadline * 1e-6)
        return wake_s

    def _pump(self, now_s: float) -> None:
        for received in self.link.poll():
            self._up.push(received, now_s)
        for received in self._up.due(now_s):
            self._on_message(received, now_s)
        self._flush_down(now_s)
        if now_s >= self._next_heartbeat_s:
            self._heartbeat(now_s)

    def _flush_down(self, now_s: float) -> None:
        for msg in self._down.due(now_s):
            self.link.send(msg)

    def _heartbeat(self, now_s: float) -> None:
        self._down.push(self.link.mav.heartbeat_encode(
            mavlink2.MAV_TYPE_GENERIC, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, mavlink2.MAV_STATE_ACTIVE), now_s)
        self._flush_down(now_s)
        self._next_heartbeat_s = now_s + self.config.heartbeat_period_s

    # -- state units ------------------------------------------------------------------------

    def _emit(self, now_s: float) -> None:
        """Emit a fresh unit of the current truth (noisy copy on the wire, truth in the log)."""
        if self._log is not None or self._telemetry is not None:  # the full sample only where it is used
            sample = self.sim.sample()
            if self._log is not None:
                self._log.write(sample)
            if self._telemetry is not None and now_s >= self._next_truth_s:
                self._telemetry.publish("truth", sample.as_dict())
                self._next_truth_s = now_s + self.config.truth_period_s
        truth, time_usec = self.sim.state, self.sim.time_usec
        emitted = self._noise.apply(truth, self._noise_rng) if self._noise.active else truth
        latency_usec = self._actuation_latency_usec
        self._unit = encode_state(self.link.mav, time_usec, emitted,
                                  None if latency_usec is None else latency_usec * 1e-6)
        self._unit_usec = time_usec
        self.stats.units += 1
        self._send_unit(now_s)

    def _send_unit(self, now_s: float) -> None:
        for msg in self._unit:
            self._down.push(msg, now_s)
        self._flush_down(now_s)
        self._unit_sent_s = now_s

    # -- commands ---------------------------------------------------------------------------

    def _ignore(self, reason: str) -> None:
        self.stats.ignored[reason] = self.stats.ignored.get(reason, 0) + 1

    def _on_message(self, received: Received, now_s: float) -> None:
        msg = received.msg
        if msg.get_type() != "HIL_ACTUATOR_CONTROLS":
            return
        if bool(msg.flags & LOCKSTEP_FLAG) != self.config.lockstep and not self._flag_warned:
            self._flag_warned = True
            ours = "lockstep" if self.config.lockstep else "real-time"
            theirs = "real-time" if self.config.lockstep else "lockstep"
            self._report(f"warning: {received.addr[0]}:{received.addr[1]} sends {theirs} commands "
                         f"but the simulator runs in {ours} mode")
        thrust, reason = decode_actuator(msg, self.sim.params.thrust_limit_n)
        if thrust is None:
            self._ignore(reason)
            return
        t_usec = int(msg.time_usec)
        controls = (msg.controls[0], msg.controls[1])  # what tells a re-planned command from a copy
        if t_usec > self._unit_usec:
            self._ignore("unknown_unit")  # never emitted by this run (e.g. before a restart)
        elif self.config.lockstep:
            if t_usec < self._unit_usec:
                self._ignore("stale")
            else:
                self._accept(thrust, self._elapsed_usec(now_s))
                self._actuation_latency_usec = 0  # the simulator waited for it
                self._free_run_next_s = None
                self.sim.advance_steps(self._period_usec // self.sim.step_usec)
                self._emit(now_s)
        elif t_usec < self._last_command_unit_usec:
            self._ignore("stale")
        elif t_usec == self._last_command_unit_usec and controls in self._accepted_controls:
            self._ignore("repeat")  # the autopilot sends each command more than once; the first copy is in force
        else:
            self._advance_realtime(self._elapsed_usec(now_s), self._unit_usec + self._period_usec)
            if t_usec != self._last_command_unit_usec:
                self._accepted_controls.clear()
            self._accepted_controls.add(controls)
            self._last_command_unit_usec = t_usec
            self._actuation_latency_usec = self.sim.time_usec - t_usec  # reported in later units
            self._accept(thrust, self.sim.time_usec)

    def _accept(self, thrust_n: np.ndarray, watchdog_usec: int) -> None:
        first = self._watchdog.last_command_usec is None
        if self._watchdog.command(watchdog_usec):
            what = "first actuator command" if first else "actuator commands resumed; failsafe cleared"
            self._report(f"{what} at t = {self.sim.time_s:.3f} s")
        self.sim.set_command(thrust_n)
        self.stats.commands += 1

    def _engage(self) -> None:
        self.sim.set_failsafe()
        self._actuation_latency_usec = None  # the failsafe flies: no autopilot command in force
        self._report(f"warning: no actuator command for {self.config.failsafe_timeout_s:g} s: failsafe "
                     f"(attitude hold at hover thrust) engaged at t = {self.sim.time_s:.3f} s")

    # -- real-time mode ---------------------------------------------------------------------

    def _advance_realtime(self, target_usec: int, limit_usec: int) -> None:
        """Advance to ``target_usec`` rounded down to a step and capped at ``limit_usec``; failsafe on time."""
        step = self.sim.step_usec
        target_usec = min(target_usec - target_usec % step, limit_usec)
        deadline = self._watchdog.deadline_usec()
        if deadline is not None and deadline <= target_usec:
            self.sim.advance_steps(-(-(deadline - self.sim.time_usec) // step))
            if self._watchdog.check(self.sim.time_usec):
                self._engage()
        self.sim.advance_steps((target_usec - self.sim.time_usec) // step)

    def _realtime_tick(self, now_s: float) -> None:
        elapsed_usec = self._elapsed_usec(now_s)
        release = elapsed_usec // self._period_usec
        current = self._unit_usec // self._period_usec
        if release <= current:
            self._advance_realtime(elapsed_usec, self._unit_usec + self._period_usec)
            return
        self.stats.late_releases += release - current - 1
        self._advance_realtime(release * self._period_usec, release * self._period_usec)
        self._emit(now_s)

    # -- lockstep mode ----------------------------------------------------------------------

    def _lockstep_tick(self, now_s: float) -> None:
        if self._free_run_next_s is not None:
            if now_s >= self._free_run_next_s:
                self.sim.advance_steps(self._period_usec // self.sim.step_usec)
                self._emit(now_s)
                self._free_run_next_s += self.config.control_period_s
            return
        if self._watchdog.check(self._elapsed_usec(now_s)):
            self._engage()
            self._free_run_next_s = now_s + self.config.control_period_s
        elif now_s - self._unit_sent_s >= self.config.resend_interval_s:
            self.stats.resends += 1
            self._send_unit(now_s)
