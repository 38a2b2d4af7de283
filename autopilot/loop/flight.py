"""The autopilot process loop: receive, step the controller core, send, measure, publish.

Schedule. In real time, release k is due at ``t0 + k T`` on the monotonic clock (no drift);
between releases the loop waits in ``select`` on its sockets, so messages are handled as
they come, at most ``_POLL_LIMIT`` datagrams per link per wake-up (a flood delays a release
by one such batch, not by the whole backlog). In lockstep (``lockstep=True``) the schedule
follows *simulated* time: release k happens when a state unit stamped at or after
``t0 + k T`` arrives, and the command goes
back at once; compute is still measured in wall time. A state unit received twice (the
simulator re-sends when its answer was lost) is answered with the same command again, so
lockstep runs stay deterministic.

Each cycle uses the newest state unit and hands the solver only the time left before the
deadline. A cycle over the deadline is an overrun; a cycle that ends after the next
release is a slip, and the lost releases are skipped, not run late (see
:mod:`autopilot.loop.deadline`).

Loop delay. In real time the state handed to the controller is the measured one predicted
to the instant its command will act, through the commands still in flight
(:mod:`autopilot.core.delay`, from the actuation latency the simulator reports), and every
command is sent a second time ``_REPEAT_AFTER_S`` later, so a lost command acts a few
milliseconds late rather than a period late. Lockstep has no loop delay.

Garbage collection. Start-up objects are frozen out of the collector, and automatic
collection is paused inside a cycle, so a collection triggered by message parsing (a flood
allocates a lot) runs between cycles, never within the measured compute.

Stale state. No state unit for ``stale_periods`` periods (wall time in real time; in
lockstep, simulated time cannot pass without the simulator, so a stall of
``lockstep_stall_s`` wall seconds counts), or a sign since the latest unit that the
simulator is gone (its port answered a command with ICMP "port unreachable": the process
died; over TCP, the connection closed) -> "state stale" is reported (STATUSTEXT,
Zenoh ``events``, stderr) and every cycle sends the core's coast command: the next input
of the last plan while it lasts, then the target's trim thrust. Closed-loop control
resumes by itself with the first fresh state; the estimator skips the gap. A simulator
that restarts (its clock goes back) is reported and re-anchors the lockstep schedule.

Offboard. Streamed setpoints are applied in OFFBOARD mode; the mode is entered only with a
setpoint received within ``offboard_timeout_s`` that the controller accepts, and when the
stream stops for that long the vehicle switches to HOLD and keeps the last accepted target.
"""

from __future__ import annotations

import gc
import math
import select
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from autopilot.core.controller import Controller, StepResult
from autopilot.core.delay import DelayCompensator
from autopilot.core.fault_injection import FaultPlan
from autopilot.core.model import linearise
from autopilot.links.flight_log import FlightLog
from autopilot.links.telemetry import Telemetry
from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.loop.deadline import CycleRecord, TimingMonitor
from autopilot.loop.ground_link import GroundLink
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire import frames, param_table
from autopilot.wire.mavlink import mavlink2
from autopilot.wire.modes import FlightMode
from autopilot.wire.signing import Signing
from autopilot.wire.sim_link import StateAssembler, StateUnit, encode_actuator

__all__ = ["FlightLoop", "FlightOptions"]

M = mavlink2
_SEND_MARGIN_S = 0.5e-3  # kept back from the solver's time limit for the send itself
_EVENT_REPEAT_S = 2.0  # the same event (by key) is not repeated more often than this
_PLAN_INTERVAL_S = 0.05  # wall time between plan messages: 10 Hz in real time, capped in lockstep
_REPEAT_AFTER_S = 0.005  # real time: each command is sent a second time this much later
_CHORE_GUARD_S = 3e-3  # no housekeeping this close before a release, so it cannot delay the cycle
_POLL_LIMIT = 16  # datagrams read per link per wake-up, so a flood cannot delay a release


@dataclass(frozen=True)
class FlightOptions:
    """How the loop is wired and timed (endpoints in pymavlink's connection-string format)."""

    sim_endpoint: str
    gcs_endpoints: tuple[str, ...]
    system_id: int = 1
    component_id: int = 1
    lockstep: bool = False
    stale_periods: int = 3
    lockstep_stall_s: float = 1.0
    offboard_timeout_s: float = 0.5
    duration_s: float | None = None
    home: frames.Home = field(default_factory=frames.Home)
    publish_plan: bool = True
    gcs_signing_key: bytes | None = None  # MAVLink 2 signing on every ground-station link
    sim_signing_key: bytes | None = None  # MAVLink 2 signing on the simulator link


class FlightLoop:
    """One vehicle's flight software; :meth:`run` flies until asked to stop."""

    def __init__(self, options: FlightOptions, model: VehicleParams, config: ControllerConfig,
                 telemetry: Telemetry | None = None, flight_log: FlightLog | None = None,
                 gcs_recorder: Callable[[bytes], None] | None = None, fault_plan: FaultPlan | None = None,
                 clock: Callable[[], float] = time.monotonic, log: Callable[[str], None] | None = None) -> None:
        self.options = options
        self.model = model
        self.config = config
        self.period_s = config.dt_s
        self.telemetry = telemetry
        self.flight_log = flight_log
        self.clock = clock
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.system_id = options.system_id
        self.component_id = options.component_id
        self.controller = Controller(model, config, fault_plan=fault_plan)
        self.delay = DelayCompensator(linearise(model), np.full(2, model.hover_thrust_n),
                                      max_delay_s=2.0 * self.period_s)
        self.monitor = TimingMonitor(self.period_s, config.deadline_s)
        sim_key, gcs_key = options.sim_signing_key, options.gcs_signing_key
        self.sim = MavlinkLink(open_endpoint(options.sim_endpoint), options.system_id, options.component_id,
                               signing=Signing(sim_key) if sim_key is not None else None)
        self.gcs_links = [MavlinkLink(open_endpoint(e), options.system_id, options.component_id,
                                      recorder=gcs_recorder,
                                      signing=Signing(gcs_key, link_id=i + 1) if gcs_key is not None else None)
                          for i, e in enumerate(options.gcs_endpoints)]
        self.ground = GroundLink(self.gcs_links, self, options.home, clock)
        self.assembler = StateAssembler()
        self.mode = FlightMode.HOLD
        self.boot_s = clock()
        self.latest: StateUnit | None = None
        self._latest_arrival_s = -math.inf
        self._gone_at_latest = 0  # the sim link's peer_gone count when the latest unit arrived
        self._stale = False
        self._has_reference = False
        self._setpoint: tuple[float, float] | None = None
        self._setpoint_s = -math.inf
        self._refused: tuple[tuple[float, float], str] | None = None  # the controller refused it
        self._setpoint_refusal: str | None = None  # the latest setpoint could not be decoded
        self._last_result: StepResult | None = None
        self._last_command: tuple[int, mavlink2.MAVLink_message] | None = None
        self._pending_config: ControllerConfig | None = None
        self._events_last: dict[str, float] = {}
        self._next_sim_heartbeat_s = 0.0
        self._repeat_command_s = math.inf
        self._next_report_s = 0.0
        self._plan_published_s = -math.inf
        self._load_fraction = 0.0
        self.state_units = 0
        self.targets_accepted = 0
        self.sim_restarts = 0
        self.stale_episodes = 0
        self.delay_capped_cycles = 0  # real time: cycles whose loop delay exceeded what is compensated
        self.sim_time_start_usec: int | None = None
        self.wall_start_s = clock()

    # ---- Vehicle protocol (used by GroundLink) ----------------------------------------
    def state(self) -> np.ndarray | None:
        return None if self.latest is None else self.latest.state

    def reference_m(self) -> tuple[float, float] | None:
        return self.controller.reference_m if self._has_reference else None

    def params(self) -> ControllerConfig:
        return self._pending_config or self.config

    def load_fraction(self) -> float:
        return self._load_fraction

    def health(self) -> dict[str, float]:
        result = self._last_result
        rep = self.monitor
        d_hat = result.d_hat if result is not None else np.zeros(8)
        return {
            "SOLVE_MS": (result.mpc_s * 1e3) if result is not None else math.nan,
            "MISSES": float(rep.misses),
            "FALLBACKS": float(sum(rep.fallbacks.values())),
            "GAMMA": float(result.gamma) if result is not None else math.nan,
            "DHAT_X": float(d_hat[4]),
            "DHAT_Y": float(d_hat[5]),
            "stale": float(self._stale),
        }

    def event(self, severity: int, text: str, key: str | None = None) -> None:
        """Report an event on stderr, STATUSTEXT and Zenoh; repeats by ``key`` are rate-limited."""
        now = self.clock()
        if key is not None:
            if now - self._events_last.get(key, -math.inf) < _EVENT_REPEAT_S:
                return
            self._events_last[key] = now
        self._log(f"autopilot[{self.system_id}]: {text}")
        self.ground.statustext(severity, text)
        if self.telemetry is not None:
            self.telemetry.publish("events", {"time_s": now - self.boot_s, "severity": severity, "text": text})

    def request_mode(self, mode: FlightMode) -> str | None:
        if mode is FlightMode.HOLD:
            state = self.state()
            if state is not None:
                self._apply_reference((float(state[0]), float(state[1])), announce=True)
            self._set_mode(FlightMode.HOLD, "hold requested")
            return None
        if self._setpoint_refusal is not None:
            return f"offboard refused: {self._setpoint_refusal}"
        if self._setpoint is None or self.clock() - self._setpoint_s > self.options.offboard_timeout_s:
            return "offboard refused: stream setpoints first (none in the last " \
                   f"{self.options.offboard_timeout_s:g} s)"
        if self._refused is not None and self._refused[0] == self._setpoint:
            return f"offboard refused: {self._refused[1]}"
        reason = self._apply_reference(self._setpoint, announce=True)
        if reason is not None:
            return f"offboard refused: {reason}"
        self._set_mode(FlightMode.OFFBOARD, "offboard")
        return None

    def offer_setpoint(self, reference_m: tuple[float, float], now_s: float) -> None:
        self._setpoint, self._setpoint_s = reference_m, now_s
        self._setpoint_refusal = None
        if self.mode is FlightMode.OFFBOARD:
            self._apply_reference(reference_m, announce=True)

    def refuse_setpoint(self, reason: str, now_s: float) -> None:
        """A setpoint that could not be decoded: say why; the active target stays."""
        del now_s
        self._setpoint_refusal = reason
        self.event(M.MAV_SEVERITY_WARNING, f"setpoint refused: {reason}", key="setpoint")

    def set_param(self, name: str, value: float) -> str | None:
        try:
            new = param_table.apply(self.params(), name, value)
        except param_table.ParamRefused as exc:
            return str(exc)
        if new.input_limit_n > self.model.thrust_limit_n:
            return f"{name} = {value:g}: above the vehicle's thrust limit {self.model.thrust_limit_n:g} N"
        self._pending_config = new  # applied between cycles, off the 10 Hz path
        self.event(M.MAV_SEVERITY_INFO, f"param {name} = {value:g}")
        return None

    # ---- internals --------------------------------------------------------------------
    def _set_mode(self, mode: FlightMode, why: str) -> None:
        if mode is not self.mode:
            self.mode = mode
            self.event(M.MAV_SEVERITY_INFO, f"mode {mode.value} ({why})")

    def _apply_reference(self, reference_m: tuple[float, float], announce: bool) -> str | None:
        """Ask the controller for a new reference; None if accepted, else the reason."""
        if self._has_reference and tuple(self.controller.reference_m) == tuple(reference_m):
            return None
        if self._refused is not None and self._refused[0] == reference_m:
            return self._refused[1]
        decision = self.controller.set_reference(reference_m)
        if not decision.accepted:
            self._refused = (reference_m, decision.reason)
            self.event(M.MAV_SEVERITY_WARNING, f"target refused: {decision.reason}", key="target")
            return decision.reason
        self._refused = None
        self._has_reference = True
        self.targets_accepted += 1
        if announce:
            self.event(M.MAV_SEVERITY_INFO, f"target accepted: x {reference_m[0]:.2f} m, y {reference_m[1]:.2f} m")
        self._publish_target()
        return None

    def _on_state(self, unit: StateUnit, now_s: float) -> bool:
        """File a state unit; True if it is new (not a re-send of the latest)."""
        if self.latest is not None and unit.time_usec == self.latest.time_usec:
            return False
        if self.latest is not None and unit.time_usec < self.latest.time_usec:
            self.sim_restarts += 1
            self.sim_time_start_usec = unit.time_usec
            self.controller.forget_last_state()  # the estimator must not bridge two simulator runs
            self.event(M.MAV_SEVERITY_WARNING, "simulator restarted (its clock went back)")
        if self.sim_time_start_usec is None:
            self.sim_time_start_usec = unit.time_usec
        self.latest = unit
        self._latest_arrival_s = now_s
        self._gone_at_latest = self.sim.peer_gone
        self.state_units += 1
        self.delay.observe_unit(unit.actuation_latency_s)
        if not self._has_reference:  # start in HOLD where the vehicle is
            self._apply_reference((round(float(unit.state[0]), 2), round(float(unit.state[1]), 2)),
                                  announce=True)
        if self._stale:
            self._stale = False
            self.event(M.MAV_SEVERITY_NOTICE, "state restored: closed-loop control resumed")
        return True

    def _service(self, timeout_s: float) -> list[StateUnit]:
        """Wait up to ``timeout_s`` for input and handle it; returns the new state units."""
        fds = [self.sim.fileno(), *(link.fileno() for link in self.gcs_links)]
        units: list[StateUnit] = []
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            return units
        if not ready:
            return units
        now = self.clock()
        if self.sim.fileno() in ready:
            for rec in self.sim.poll(_POLL_LIMIT):
                unit = self.assembler.add(rec.msg)
                if unit is not None:
                    if self._on_state(unit, now):
                        units.append(unit)
                    elif self._last_command is not None and self._last_command[0] == unit.time_usec:
                        self.sim.send(self._last_command[1])  # lost answer: send it again
        for link in self.gcs_links:
            if link.fileno() in ready:
                for rec in link.poll(_POLL_LIMIT):
                    self.ground.handle(link, rec)
        return units

    def _check_stale(self, now_s: float) -> None:
        limit = (self.options.lockstep_stall_s if self.options.lockstep
                 else self.options.stale_periods * self.period_s)
        if self.latest is None or self._stale:
            return
        if now_s - self._latest_arrival_s > limit:
            why = f"none for {limit:.2f} s"
        elif self.sim.peer_gone > self._gone_at_latest:
            why = "the simulator is gone (its port is closed)"
        else:
            return
        self._stale = True
        self.stale_episodes += 1
        self.event(M.MAV_SEVERITY_WARNING, f"state stale: {why}; coasting on the last plan")

    def _chores(self, now_s: float) -> None:
        """Wall-clock housekeeping: heartbeats, streams, stale and offboard timeouts, reports.

        Run after a cycle's command has gone out, never between a release and its command.
        """
        if now_s >= self._next_sim_heartbeat_s:
            self._next_sim_heartbeat_s = now_s + 1.0
            self.sim.send(self.sim.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                                        M.MAV_STATE_ACTIVE))
        if now_s >= self._repeat_command_s and self._last_command is not None:
            self._repeat_command_s = math.inf
            self.sim.send(self._last_command[1])  # once more: a lost command then acts 5 ms late, not a period
        self.ground.tick(now_s)
        self._check_stale(now_s)
        if (self.mode is FlightMode.OFFBOARD
                and now_s - self._setpoint_s > self.options.offboard_timeout_s):
            self._set_mode(FlightMode.HOLD, "offboard setpoints lost; holding the last accepted target")
        if self.telemetry is not None and now_s >= self._next_report_s:
            self._next_report_s = now_s + 1.0
            self.telemetry.publish("timing", self.report())
            if self._has_reference:
                self._publish_target()  # also on every change; once a second for late joiners

    def _cycle(self, release_s: float, state_age_s: float, start_s: float) -> CycleRecord | None:
        """One control cycle, with the garbage collector paused (it runs between cycles instead)."""
        gc.disable()
        try:
            return self._cycle_body(release_s, state_age_s, start_s)
        finally:
            gc.enable()

    def _cycle_body(self, release_s: float, state_age_s: float, start_s: float) -> CycleRecord | None:
        """One control cycle; returns its timing record (None when there is nothing to fly)."""
        if self._pending_config is not None:
            self._reconfigure()
        unit = self.latest
        if unit is None or not self._has_reference:
            return None
        loop_delay = 0.0
        if self._stale:
            result = self.controller.coast()
        else:
            state = unit.state
            if not self.options.lockstep:  # lockstep has no loop delay: the simulator waits
                loop_delay = self.delay.delay_s(state_age_s)
                state = self.delay.predict(state, unit.time_usec, loop_delay)
            time_left = self.config.deadline_s - (self.clock() - release_s) - _SEND_MARGIN_S
            result = self.controller.step(state, time_limit_s=max(time_left, 0.0))
        command = encode_actuator(self.sim.mav, unit.time_usec, result.u_n, self.model.thrust_limit_n,
                                  lockstep=self.options.lockstep)
        self.sim.send(command)
        sent_s = self.clock()
        self._last_command = (unit.time_usec, command)
        if not self.options.lockstep:  # in lockstep a lost answer is re-requested by the simulator
            self._repeat_command_s = sent_s + _REPEAT_AFTER_S
        self._last_result = result
        self.delay.record_command(unit.time_usec, result.u_n, state_age_s, sent_s - release_s)
        if result.fallback is not None:
            self.event(M.MAV_SEVERITY_WARNING, f"fallback {result.fallback}: {result.status}",
                       key=f"fallback:{result.fallback}")
        if loop_delay >= self.delay.max_delay_s:  # capped: said after the command went out
            self.delay_capped_cycles += 1
            self.event(M.MAV_SEVERITY_WARNING,
                       f"loop delay {self.delay.measured_delay_s(state_age_s) * 1e3:.0f} ms exceeds the "
                       f"{self.delay.max_delay_s * 1e3:.0f} ms the delay compensation covers: control may be "
                       "unstable", key="loop_delay")
        return CycleRecord(
            release_jitter_s=start_s - release_s, state_age_s=state_age_s,
            estimator_s=result.estimator_s, ots_s=result.ots_s, mpc_s=result.mpc_s,
            compute_s=result.total_s, response_s=sent_s - release_s, iterations=result.iterations,
            solver_status=result.status, source=result.source.value, fallback=result.fallback,
            loop_delay_s=loop_delay)

    def _reconfigure(self) -> None:
        new = self._pending_config
        self._pending_config = None
        if new is None:
            return
        self.controller = self.controller.reconfigure(new)
        self.config = new
        self.monitor.deadline_s = new.deadline_s

    def _finish_cycle(self, rec: CycleRecord | None) -> None:
        if rec is None:
            return
        if self.monitor.record(rec):  # an overrun
            self.event(M.MAV_SEVERITY_WARNING,
                       f"deadline miss: response {rec.response_s * 1e3:.1f} ms > "
                       f"{self.monitor.deadline_s * 1e3:.0f} ms",
                       key="deadline")
        self._load_fraction = rec.compute_s / self.period_s
        if self.telemetry is not None:
            self._publish_cycle(rec)
        if self.flight_log is not None:
            self._log_cycle(rec)

    def _log_cycle(self, rec: CycleRecord) -> None:
        unit, result = self.latest, self._last_result
        if self.flight_log is None or unit is None or result is None:
            return
        self.flight_log.write({
            "time_s": unit.time_s, "state": unit.state, "reference_m": self.controller.reference_m,
            "x_ref": result.x_ref, "u_ref_n": result.u_ref, "d_hat": result.d_hat, "u_n": result.u_n,
            "cost": result.cost, "gamma": result.gamma, "terminal_active": result.terminal_active,
            "estimator_ms": rec.estimator_s * 1e3, "ots_ms": rec.ots_s * 1e3, "mpc_ms": rec.mpc_s * 1e3,
            "compute_ms": rec.compute_s * 1e3, "response_ms": rec.response_s * 1e3,
            "loop_delay_ms": rec.loop_delay_s * 1e3, "deadline_ms": self.monitor.deadline_s * 1e3,
            "source": rec.source, "fallback": rec.fallback, "status": rec.solver_status, "mode": self.mode.value,
            "stale": self._stale})

    # ---- telemetry ----------------------------------------------------------------------
    def _publish_target(self) -> None:
        if self.telemetry is None:
            return
        x_ref, u_ref = self.controller.target
        self.telemetry.publish("target", {
            "reference_x_m": self.controller.reference_m[0], "reference_y_m": self.controller.reference_m[1],
            "x_ref": x_ref, "u_ref_n": u_ref, "gamma": self.controller.gamma, "mode": self.mode.value})

    def _publish_cycle(self, rec: CycleRecord) -> None:
        tel, unit, result = self.telemetry, self.latest, self._last_result
        if tel is None or unit is None or result is None:
            return
        s = unit.state
        tel.publish("state", {
            "time_s": unit.time_s, "x_m": s[0], "y_m": s[1], "psi_rad": s[2], "theta_rad": s[3],
            "vx_m_s": s[4], "vy_m_s": s[5], "psi_dot_rad_s": s[6], "theta_dot_rad_s": s[7],
            "u_n": result.u_n, "mode": self.mode.value, "stale": self._stale})
        tel.publish("d_hat", {"time_s": unit.time_s, "d_hat": result.d_hat})
        now = self.clock()
        if self.options.publish_plan and now - self._plan_published_s >= _PLAN_INTERVAL_S:
            self._plan_published_s = now
            tel.publish("plan", {"time_s": unit.time_s, "dt_s": self.period_s, "x_plan": result.x_plan,
                                 "u_plan_n": result.u_plan, "cost": result.cost})
        tel.publish("cycle", {
            "time_s": unit.time_s, "release_jitter_ms": rec.release_jitter_s * 1e3,
            "state_age_ms": rec.state_age_s * 1e3, "loop_delay_ms": rec.loop_delay_s * 1e3,
            "estimator_ms": rec.estimator_s * 1e3,
            "ots_ms": rec.ots_s * 1e3, "mpc_ms": rec.mpc_s * 1e3, "compute_ms": rec.compute_s * 1e3,
            "response_ms": rec.response_s * 1e3, "iterations": rec.iterations, "status": rec.solver_status,
            "source": rec.source, "fallback": rec.fallback,
            "terminal_active": result.terminal_active, "gamma": result.gamma,
            "target_status": result.target_status})

    # ---- the loops ----------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "system_id": self.system_id,
            "mode": "lockstep" if self.options.lockstep else "realtime",
            "state_units": self.state_units,
            "stale_episodes": self.stale_episodes,
            "delay_capped_cycles": self.delay_capped_cycles,
            "sim_restarts": self.sim_restarts,
            "wall_s": self.clock() - self.wall_start_s,
            "rejected_frames": {"sim": dict(self.sim.rejected),
                                "gcs": _sum_counts(link.rejected for link in self.gcs_links),
                                "state": dict(self.assembler.rejected), "ground": dict(self.ground.ignored)},
            "setpoint_refusals": self.ground.setpoint_refusals,
            "targets_accepted": self.targets_accepted,
        }
        if self.options.lockstep:
            sim_s = self.sim_elapsed_s()
            extra["sim_s"] = sim_s
            extra["realtime_factor"] = sim_s / extra["wall_s"] if extra["wall_s"] > 0 else None
        return self.monitor.report(**extra)

    def sim_elapsed_s(self) -> float:
        if self.latest is None or self.sim_time_start_usec is None:
            return 0.0
        return (self.latest.time_usec - self.sim_time_start_usec) * 1e-6

    def run(self, should_stop: Callable[[], bool]) -> dict[str, Any]:
        """Fly until ``should_stop()`` or the configured duration; returns the report."""
        self.wall_start_s = self.clock()
        gc.freeze()  # start-up objects leave the collector's generations: collections stay short
        if self.options.lockstep:
            self._run_lockstep(should_stop)
        else:
            self._run_realtime(should_stop)
        return self.report()

    def _run_realtime(self, should_stop: Callable[[], bool]) -> None:
        t0 = self.clock()
        k = 0
        duration = self.options.duration_s
        while not should_stop():
            release = t0 + k * self.period_s
            while (now := self.clock()) < release:
                if release - now <= _CHORE_GUARD_S:  # housekeeping waits until after the command
                    self._service(release - now)
                    continue
                self._service(min(release - now, self._time_to_next_chore(now)))
                self._chores(self.clock())
            if duration is not None and now - t0 >= duration:
                break
            self._check_stale(now)
            rec = self._cycle(release, now - self._latest_arrival_s, now)
            self._finish_cycle(rec)
            self._chores(self.clock())
            end = self.clock()
            next_k = max(k + 1, int((end - t0) / self.period_s) + 1)
            self.monitor.record_slip(next_k - k - 1)
            k = next_k

    def _time_to_next_chore(self, now_s: float) -> float:
        """Seconds until the next housekeeping item is due (0 if one is overdue)."""
        due = [self._next_sim_heartbeat_s, self._repeat_command_s, *(s.next_s for s in self.ground.streams.values())]
        if self.latest is not None and not self._stale:
            due.append(self._latest_arrival_s + self.options.stale_periods * self.period_s + 1e-4)
        return max(0.0, min(due) - now_s)

    def _run_lockstep(self, should_stop: Callable[[], bool]) -> None:
        period_usec = int(round(self.period_s * 1e6))
        anchor_usec = next_release_usec = -1  # no state unit yet
        duration = self.options.duration_s
        while not should_stop():
            units = self._service(min(0.05, self._time_to_next_chore(self.clock())))
            self._chores(self.clock())
            if not units:
                continue
            unit = units[-1]
            if anchor_usec < 0 or unit.time_usec < next_release_usec - period_usec:
                anchor_usec = next_release_usec = unit.time_usec  # first unit, or the simulator restarted
            if unit.time_usec < next_release_usec:
                continue
            if duration is not None and self.sim_elapsed_s() >= duration:
                break
            # Released by the unit's arrival; state age is zero in simulated time.
            rec = self._cycle(self._latest_arrival_s, 0.0, self.clock())
            k_now = (unit.time_usec - anchor_usec) // period_usec
            next_release_usec = anchor_usec + (k_now + 1) * period_usec
            self._finish_cycle(rec)

    def close(self) -> None:
        self.sim.close()
        for link in self.gcs_links:
            link.close()


def _sum_counts(counts: Iterable[dict[str, int]]) -> dict[str, int]:
    """Counters by reason, added over several links."""
    total: dict[str, int] = {}
    for one in counts:
        for reason, n in one.items():
            total[reason] = total.get(reason, 0) + n
    return total
