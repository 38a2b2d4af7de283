"""The flight loop: receive, step the controller core, send, then measure, publish and serve.

The loop owns no socket and no clock: its links (the simulator link and the ground-station
links, anything shaped like :class:`autopilot.links.transport.MavlinkLink`), its clock and its
wait are passed in, as :class:`vehicle_sim.runner.Runner` takes them. The ``autopilot``
program gives it UDP/TCP links, ``time.monotonic`` and a ``select`` wait; a test or a
campaign gives it in-memory links (:mod:`autopilot.links.memory`) and a virtual clock, and
drives it with the step form: :meth:`FlightLoop.start`, then :meth:`FlightLoop.wake` at
:meth:`FlightLoop.next_wake_s` (or whenever input arrived). :meth:`FlightLoop.run` is that
same step form around the injected wait.

Schedule (:mod:`autopilot.loop.schedule`). In real time, release k is due at ``t0 + k T`` on
the loop's clock; between releases the loop waits on its links, so messages are handled as
they come, at most ``_POLL_LIMIT`` datagrams per link per wake-up (a flood delays a release
by one such batch, not by the whole backlog). A cycle that ends after the next release is a
slip: the lost releases are skipped and counted, not run late. In lockstep the schedule
follows *simulated* time: a cycle is released by the arrival of a state unit stamped at or
after ``t0 + k T``, and the command goes back at once; compute is still measured by the
controller's timer. A unit received twice (the simulator re-sends when its answer was lost)
is answered with the same command again, so lockstep runs stay deterministic.

Command first. At a release the loop reads the simulator link alone (the freshest state
unit), and nothing stands between that unit and the actuator command but the delay
compensation, the estimator, target selection and the MPC (the solver gets only the time
left before the deadline). Everything else (records, events, telemetry, the flight log,
ground-station input and streams, housekeeping) runs after the command has gone, in the
rest of the period; no ground-station input is read and no housekeeping starts within
``_CHORE_GUARD_S`` of a release. In real time each after-command task is shed when its
learned cost would take it past the next release less that guard (:mod:`autopilot.loop.shedding`);
sheds are counted by task in the report (``shed``), never silent. In lockstep nothing is
shed: simulated time waits for the loop. The report times each stage outside the controller:
``receive`` (reading and decoding the simulator link before the cycle), ``send`` (encoding
and sending the command) and ``after_command``. Every new unit is filtered into the force
estimate as it arrives (:meth:`~autopilot.core.delay.DelayCompensator.filter_state`), so a
release filters only the units it reads itself (usually one, 20 ms of dynamics).

Warm release. In real time with ``options.warm_lead_s > 0`` (the program sets it when it runs
under SCHED_FIFO), the loop wakes that long before each release and rehearses the command
path on the latest unit: the delay prediction, target selection, the safe command and the MPC
(:meth:`~autopilot.core.controller.Controller.rehearse`, which keeps nothing) and the
command's encoding, nothing sent. The rest of the lead it waits busily, watching only the
simulator link, instead of sleeping. A process that sleeps most of its period comes back to
cold caches and a vCPU that must be woken; the sitl_flight benchmark
(``docs/benchmarks.md``) measures the response with and without. The rehearsal changes no
command: the campaign and tests fly without it, and a test flies both ways.

Ground-station streams run on the loop's clock in real time and, in lockstep, on simulated
time (:mod:`autopilot.loop.stream_clock`), as PX4 lockstep does.

Loop delay. In real time the state handed to the controller is the measured one predicted
to the instant its command will act, through the commands still in flight
(:mod:`autopilot.core.delay`, from the actuation latency the simulator reports), and every
command is sent ``_REPEATS`` more times, ``_REPEAT_AFTER_S`` apart, so a lost command acts
a few milliseconds late rather than a period late (the delay prediction assumes it acts). Lockstep has no loop delay.

Garbage collection. :meth:`FlightLoop.start` freezes start-up objects out of the collector,
and automatic collection is paused inside a cycle, so a collection triggered by message
parsing runs between cycles, never within the measured compute.

Stale state (:mod:`autopilot.loop.stale`) -> "state stale" is reported (STATUSTEXT, Zenoh
``events``, stderr) and every cycle sends the core's coast command: the next input of the
last plan while it lasts, then the target's trim thrust. Closed-loop control resumes by
itself with the first fresh state; the estimator skips the gap. A simulator that restarts
(its clock goes back) is reported and re-anchors the lockstep schedule.

Modes (:mod:`autopilot.loop.mode_machine`): OFFBOARD for streamed setpoints, HOLD otherwise,
and the two AUTO modes the loop flies itself: MISSION and RTL.

Missions. In MISSION mode every new state unit advances the
:class:`~autopilot.loop.mission.MissionExecutor` on the unit's simulated time (so hold
times follow simulated time in lockstep); each item's point goes through the same target
check as any setpoint, and a refusal ends the mission in HOLD with the reason. HOLD or
OFFBOARD interrupt a mission, and MISSION resumes it where it was; a mission changed or
cleared while flying ends in HOLD where the vehicle is. RTL flies home and holds there.

Set-up. The loops of one process share the controller's set-up for their belief and
configuration (:func:`autopilot.core.controller.controller_design`); each loop's
controller still starts from a fresh state. A design cell not yet made is made in the cycle
that first flies it (about 60 ms); the ``autopilot`` program and the campaign make them all
before the first cycle (:meth:`~autopilot.core.controller.ControllerDesign.prepare`).

Parameters. A parameter change (:meth:`FlightLoop.set_param`, from PARAM_SET) is refused
at once, naming the limit, when its value is out of range or the active reference would not
be admissible under it. An accepted change is in force once the cells of its design are made:
as many as fit in the idle part of each period (the first where a cell's learned cost fits
before the next release, as for the shed tasks, and each further one where twice it does:
a cell's cost varies more; all at once in lockstep), then the switch to the new
controller, after a command and never in a cycle. A change that the reference or the
estimate has made inadmissible by then is dropped, with a warning.

Recording. Everything published as telemetry also goes to the optional ``recorder``
(``(topic, payload, simulated time s)``, e.g. :meth:`autopilot.links.mcap_log.McapRecorder.record`).
"""

from __future__ import annotations

import gc
import math
import select
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from autopilot.core.controller import Controller, ControllerDesign, StepResult, controller_design
from autopilot.core.delay import DelayCompensator
from autopilot.core.estimator import velocity_force_filter
from autopilot.core.fault_injection import FaultPlan
from autopilot.errors import ControllerError
from autopilot.links.transport import Address, Received
from autopilot.loop import payloads
from autopilot.loop.deadline import CycleRecord, TimingMonitor
from autopilot.loop.events import EventLimiter
from autopilot.loop.ground_link import GroundLink
from autopilot.loop.mission import HOME_M, MissionExecutor
from autopilot.loop.mode_machine import ModeMachine
from autopilot.loop.schedule import LockstepSchedule, ReleaseSchedule
from autopilot.loop.shedding import Shedder
from autopilot.loop.stale import StaleDetector
from autopilot.loop.stream_clock import StreamClock
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.wire import frames, param_table
from autopilot.wire.mavlink import frame, mavlink2, payload_of
from autopilot.wire.modes import FlightMode
from autopilot.wire.sim_link import StateAssembler, StateUnit, encode_actuator
from autopilot.wire.statustext import PARAM_SET_REFUSED, TARGET_REFUSED

__all__ = ["FlightLoop", "FlightOptions", "Link", "Publisher", "RowSink"]

M = mavlink2
_SEND_MARGIN_S = 0.5e-3  # kept back from the solver's time limit for the send itself
_EVENT_REPEAT_S = 2.0  # the same event (by key) is not repeated more often than this
_PLAN_INTERVAL_S = 0.05  # loop-clock time between plan messages: every cycle at 10 Hz
_REPEAT_AFTER_S = 0.005  # real time: each command is sent again this much later, ...
_REPEATS = 5  # ... this many times: at 20 % loss all six are lost 0.0064 % of the time (four: 0.16 %)
_CELL_COST_MARGIN = 2.0  # a second design cell in one idle time only where twice its learned cost fits
_CHORE_GUARD_S = 3e-3  # no housekeeping this close before a release, so it cannot delay the cycle
_COMPENSATED_PERIODS = 4  # the longest loop delay predicted over, in periods (longer is warned of and counted)
_POLL_LIMIT = 16  # datagrams read per link per wake-up, so a flood cannot delay a release
_LOCKSTEP_IDLE_S = 0.05  # lockstep: longest wait for a state unit before housekeeping runs


class Link(Protocol):
    """What the loop needs of a MAVLink link (:class:`autopilot.links.transport.MavlinkLink`)."""

    mav: mavlink2.MAVLink
    rejected: dict[str, int]

    @property
    def peer_gone(self) -> int: ...
    def fileno(self) -> int: ...
    def poll(self, limit: int | None = None) -> list[Received]: ...
    def send(self, msg: mavlink2.MAVLink_message) -> None: ...
    def send_to(self, msg: mavlink2.MAVLink_message, addr: Address) -> None: ...
    def close(self) -> None: ...


class Publisher(Protocol):
    """Telemetry out (:class:`autopilot.links.telemetry.Telemetry`)."""

    def publish(self, topic: str, payload: Mapping[str, Any]) -> None: ...


class RowSink(Protocol):
    """Flight-log rows out (:class:`autopilot.links.flight_log.FlightLog`)."""

    def write(self, row: Mapping[str, Any]) -> None: ...


@dataclass(frozen=True)
class FlightOptions:
    """How the loop behaves; times in seconds of the loop's clock."""

    system_id: int = 1
    component_id: int = 1
    lockstep: bool = False
    stale_periods: int = 3
    lockstep_stall_s: float = 1.0
    offboard_timeout_s: float = 0.5
    duration_s: float | None = None  # real time: on the loop's clock; lockstep: simulated
    home: frames.Home = field(default_factory=frames.Home)
    publish_plan: bool = True
    warm_lead_s: float = 0.0  # real time: rehearse and wait busily this long before each release (0: off)


class _CommandRepeat:
    """The last command, its next repeat time (real time) and the unit it answered (lockstep re-sends)."""

    def __init__(self) -> None:
        self.unit_usec = -1
        self.msg: mavlink2.MAVLink_message | None = None
        self.repeat_s = math.inf
        self._left = 0

    def sent(self, unit_usec: int, msg: mavlink2.MAVLink_message, repeat_s: float) -> None:
        """File the command just sent; its copies follow from ``repeat_s`` (inf: none, lockstep)."""
        self.unit_usec, self.msg, self.repeat_s = unit_usec, msg, repeat_s
        self._left = _REPEATS if math.isfinite(repeat_s) else 0

    def due(self, now_s: float) -> mavlink2.MAVLink_message | None:
        if now_s < self.repeat_s:
            return None
        self._left -= 1
        self.repeat_s = now_s + _REPEAT_AFTER_S if self._left > 0 else math.inf
        return self.msg


class FlightLoop:
    """One vehicle's flight software; see the module docstring."""

    def __init__(self, options: FlightOptions, model: VehicleParams, config: ControllerConfig, *,
                 sim_link: Link, gcs_links: Sequence[Link] = (), clock: Callable[[], float] = time.monotonic,
                 wait: Callable[[float], None] | None = None, telemetry: Publisher | None = None,
                 flight_log: RowSink | None = None, fault_plan: FaultPlan | None = None,
                 log: Callable[[str], None] | None = None, timer: Callable[[], float] = time.perf_counter,
                 recorder: Callable[[str, Mapping[str, Any], float], None] | None = None,
                 gcs_recorder: Callable[[bytes], None] | None = None) -> None:
        self.options = options
        self.model = model
        self.config = config
        self.period_s = config.dt_s
        self.sim = sim_link
        self.gcs_links = list(gcs_links)
        self.clock = clock
        self._wait = wait or self._select_wait
        self.telemetry = telemetry
        self.recorder = recorder
        self._publishing = telemetry is not None or recorder is not None
        self.flight_log = flight_log
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.system_id = options.system_id
        self.component_id = options.component_id
        self.controller = Controller(model, config, timer=timer, fault_plan=fault_plan)
        self.delay = DelayCompensator(model, np.full(2, model.hover_thrust_n),
                                      max_delay_s=_COMPENSATED_PERIODS * self.period_s,
                                      force_filter=velocity_force_filter(model, config))
        self.monitor = TimingMonitor(self.period_s, config.deadline_s)
        self.assembler = StateAssembler()
        self.stale = StaleDetector(options.lockstep_stall_s if options.lockstep
                                   else options.stale_periods * self.period_s)
        self.modes = ModeMachine(options.offboard_timeout_s, self._apply_reference, self.event)
        self._events = EventLimiter(_EVENT_REPEAT_S)
        self.ground = GroundLink(self.gcs_links, self, options.home, clock, recorder=gcs_recorder) \
            if self.gcs_links else None
        self._mission: MissionExecutor | None = None  # the mission being flown, or paused
        self._mission_next = 0  # where MISSION starts when no mission is under way
        self._shown_mode = FlightMode.HOLD  # the mode MISSION_CURRENT last went out with
        self.boot_s = clock()
        self._streams = StreamClock(self.boot_s, _LOCKSTEP_IDLE_S) if options.lockstep else None
        self.shedder = Shedder()
        self.latest: StateUnit | None = None
        self._has_reference = False
        self._refused: tuple[tuple[float, float], str] | None = None  # the controller refused it
        self._last_result: StepResult | None = None
        self._command = _CommandRepeat()
        self._pending_config: ControllerConfig | None = None  # a parameter change not in force yet
        self._pending_design: ControllerDesign | None = None  # its design, made in the idle time
        self._pending_since_s = math.nan  # when the first parameter of the pending change was set
        self._realtime: ReleaseSchedule | None = None
        self._rehearsed_for = -math.inf  # the release the command path was last rehearsed for
        self._lockstep = LockstepSchedule(self.period_s)
        self._next_sim_heartbeat_s = -math.inf
        self._next_report_s = -math.inf
        self._plan_published_s = -math.inf
        self._load_fraction = 0.0
        self.state_units = 0
        self.targets_accepted = 0
        self.sim_restarts = 0
        self.delay_capped_cycles = 0  # real time: cycles whose loop delay exceeded what is compensated
        self.sim_time_start_usec: int | None = None
        self._units_wall_s = (math.nan, math.nan)  # loop-clock arrival of the first (since a restart) and latest unit
        self.wall_start_s = self.boot_s
        self.done = False

    # ---- what the ground link and the mode machine see ------------------------------
    @property
    def mode(self) -> FlightMode:
        return self.modes.mode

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
            "stale": float(self.stale.stale),
        }

    def event(self, severity: int, text: str, key: str | None = None) -> None:
        """Report an event on stderr, STATUSTEXT and Zenoh; repeats by ``key`` are rate-limited."""
        now = self.clock()
        if not self._events.allow(key, now):
            return
        self._log(f"autopilot[{self.system_id}]: {text}")
        if self.ground is not None:
            self.ground.statustext(severity, text)
        if self._publishing:
            self._publish("events", {"time_s": now - self.boot_s, "severity": severity, "text": text})

    def request_mode(self, mode: FlightMode) -> str | None:
        if mode is FlightMode.MISSION:
            return self.start_mission(None)
        if mode is FlightMode.RTL:
            reason = self._apply_reference(HOME_M)
            if reason is not None:
                return f"RTL refused: {reason}"
            self.modes.enter(FlightMode.RTL, "return to launch")
            return None
        state = self.state()
        position = None if state is None else (float(state[0]), float(state[1]))
        return self.modes.request(mode, self.clock(), position)

    def reposition(self, reference_m: tuple[float, float]) -> str | None:
        """HOLD at ``reference_m`` (what MAV_CMD_DO_REPOSITION asks); the reason when it is refused."""
        reason = self.modes.reposition(reference_m)
        return None if reason is None else f"reposition refused: {reason}"

    def check_reference(self, reference_m: tuple[float, float]) -> str | None:
        """None if the controller would accept ``reference_m`` now, else the reason; changes nothing."""
        decision = self.controller.check_reference(reference_m)
        return None if decision.accepted else decision.reason

    def _mission_items(self) -> tuple:
        return self.ground.mission.items if self.ground is not None else ()

    def start_mission(self, first: int | None) -> str | None:
        """Fly the stored mission from item ``first`` (None: resume, or the current item); None if started."""
        items = self._mission_items()
        if not items:
            return "mission refused: no mission uploaded"
        paused = self._mission
        resume = first is None and paused is not None and not paused.finished
        if first is None:
            first = paused.current if resume and paused is not None else self._mission_next
        if not 0 <= first < len(items):
            return f"mission refused: item {first} is outside 0 .. {len(items) - 1}"
        reason = self._apply_reference(items[first].reference_m)
        if reason is not None:
            return f"mission refused: item {first}: {reason}"
        self._mission = paused if resume else MissionExecutor(items, first)
        self.modes.enter(FlightMode.MISSION, f"mission from item {first}")
        return None

    def set_mission_current(self, seq: int) -> None:
        """MISSION_SET_CURRENT: fly item ``seq`` next (at once when flying the mission)."""
        self._mission_next, self._mission = seq, None
        if self.mode is FlightMode.MISSION:
            self.start_mission(seq)

    def mission_changed(self) -> None:
        """A new mission was stored or the mission was cleared: forget progress; stop flying the old one."""
        self._mission, self._mission_next = None, 0
        if self.mode is FlightMode.MISSION:
            self.request_mode(FlightMode.HOLD)

    def mission_status(self) -> tuple[int, int, int]:
        """(current item, item count, MISSION_STATE) for MISSION_CURRENT."""
        total, ex = len(self._mission_items()), self._mission
        if total == 0:
            return (0, 0, M.MISSION_STATE_NO_MISSION)
        if ex is None:
            return (self._mission_next, total, M.MISSION_STATE_NOT_STARTED)
        if ex.finished:
            return (ex.current, total, M.MISSION_STATE_COMPLETE)
        return (ex.current, total, M.MISSION_STATE_ACTIVE if self.mode is FlightMode.MISSION
                else M.MISSION_STATE_PAUSED)

    def _fly_mission(self, unit: StateUnit) -> None:
        """Advance the mission on a new state unit (simulated time) and apply its reference."""
        ex = self._mission
        if self.mode is not FlightMode.MISSION or ex is None or ex.finished:
            return
        step = ex.update((float(unit.state[0]), float(unit.state[1])), unit.time_s)
        if step.reached and self.ground is not None:
            self.ground.mission_progress(step.reached)
        reason = self._apply_reference(step.reference_m)
        if reason is not None:
            self.modes.enter(FlightMode.HOLD, f"mission stopped at item {step.current}: {reason}")
        elif step.finished:
            self.modes.enter(FlightMode.RTL if step.returned_home else FlightMode.HOLD, "mission complete")

    def offer_setpoint(self, reference_m: tuple[float, float], now_s: float) -> None:
        self.modes.offer_setpoint(reference_m, now_s)

    def refuse_setpoint(self, reason: str, now_s: float) -> None:
        del now_s
        self.modes.refuse_setpoint(reason)

    def set_param(self, name: str, value: float) -> str | None:
        try:
            new = param_table.apply(self.params(), name, value)
        except param_table.ParamRefused as exc:
            return str(exc)
        if new.input_limit_n > self.model.thrust_limit_n:
            return f"{name} = {value:g}: above the vehicle's thrust limit {self.model.thrust_limit_n:g} N"
        refused = self.controller.reconfiguration_refused(new)
        if refused is not None:
            return f"{name} = {value:g}: {refused}"
        if self._pending_config is None:
            self._pending_since_s = self.clock()
        # In force once its design is made, in the idle part of the periods (_make_pending).
        self._pending_config, self._pending_design = new, controller_design(self.model, new)
        self.event(M.MAV_SEVERITY_INFO, f"param {name} = {value:g}")
        return None

    def _apply_reference(self, reference_m: tuple[float, float]) -> str | None:
        """Ask the controller for a new reference; None if accepted (or already active), else the reason."""
        if self._has_reference and tuple(self.controller.reference_m) == tuple(reference_m):
            return None
        if self._refused is not None and self._refused[0] == reference_m:
            return self._refused[1]
        decision = self.controller.set_reference(reference_m)
        if not decision.accepted:
            self._refused = (reference_m, decision.reason)
            self.event(M.MAV_SEVERITY_WARNING, f"{TARGET_REFUSED}: {decision.reason}", key="target")
            return decision.reason
        self._refused = None
        self._has_reference = True
        self.targets_accepted += 1
        self.event(M.MAV_SEVERITY_INFO, f"target accepted: x {reference_m[0]:.2f} m, y {reference_m[1]:.2f} m")
        self._publish_target()
        return None

    # ---- input ------------------------------------------------------------------------
    def on_state(self, unit: StateUnit, now_s: float) -> bool:
        """File a decoded state unit arriving at ``now_s``; True if it is new (not a re-send of the latest)."""
        if self.latest is not None and unit.time_usec == self.latest.time_usec:
            return False
        if self.latest is not None and unit.time_usec < self.latest.time_usec:
            self.sim_restarts += 1
            self.sim_time_start_usec = unit.time_usec
            self._units_wall_s = (now_s, now_s)
            self.controller.forget_last_state()  # the estimator must not bridge two simulator runs
            self.event(M.MAV_SEVERITY_WARNING, "simulator restarted (its clock went back)")
        if self.sim_time_start_usec is None:
            self.sim_time_start_usec = unit.time_usec
            self._units_wall_s = (now_s, now_s)
        self._units_wall_s = (self._units_wall_s[0], now_s)
        self.latest = unit
        self.state_units += 1
        self.delay.observe_unit(unit.time_usec, unit.actuation_latency_s)
        if not self.options.lockstep:  # lockstep has no loop delay: the controller filters its states
            self.delay.filter_state(unit.time_usec, unit.state)
        if not self._has_reference:  # start in HOLD where the vehicle is
            self._apply_reference((round(float(unit.state[0]), 2), round(float(unit.state[1]), 2)))
        if self.stale.on_state(now_s, self.sim.peer_gone):
            self.event(M.MAV_SEVERITY_NOTICE, "state restored: closed-loop control resumed")
        self._fly_mission(unit)
        return True

    def _read_sim(self, now_s: float) -> StateUnit | None:
        """Handle what the simulator link holds (at most ``_POLL_LIMIT`` datagrams); the newest
        new unit read, if any."""
        newest = None
        for rec in self.sim.poll(_POLL_LIMIT):
            unit = self.assembler.add(rec.msg)
            if unit is None:
                continue
            if self.on_state(unit, now_s):
                newest = unit
                if self._streams is not None:
                    self._streams.on_unit(unit.time_usec, now_s)
            elif self._command.msg is not None and self._command.unit_usec == unit.time_usec:
                self.sim.send(self._command.msg)  # the answer was lost: send it again
        return newest

    def _read_ground(self) -> None:
        """Handle what the ground-station links hold (at most ``_POLL_LIMIT`` datagrams each)."""
        if self.ground is not None:
            for link in self.gcs_links:
                for rec in link.poll(_POLL_LIMIT):
                    self.ground.handle(link, rec)

    def _select_wait(self, timeout_s: float) -> None:
        """The process's wait: until a link has input or ``timeout_s`` passes; the rest of a warm
        lead (after the rehearsal) is waited busily, watching the simulator link alone."""
        if self._realtime is not None and self._rehearsed_for == self._realtime.next_release_s:
            until_s = min(self._realtime.next_release_s, self.clock() + timeout_s)
            sim = [self.sim.fileno()]
            while self.clock() < until_s:
                if select.select(sim, [], [], 0.0)[0]:
                    return
            return
        fds = [self.sim.fileno(), *(link.fileno() for link in self.gcs_links)]
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except InterruptedError:
            pass

    # ---- the step form ------------------------------------------------------------------
    def start(self) -> None:
        """Anchor the schedule at the clock's now; call once before :meth:`wake`."""
        self.wall_start_s = now = self.clock()
        gc.freeze()  # start-up objects leave the collector's generations: collections stay short
        if not self.options.lockstep:
            self._realtime = ReleaseSchedule(self.period_s, now)

    def next_wake_s(self) -> float:
        """When the loop next has something due on its clock (input wakes it earlier)."""
        chore = self._next_chore_s()
        if self._realtime is None:  # lockstep: released by input; housekeeping between units
            return min(chore, self.clock() + _LOCKSTEP_IDLE_S)
        release = self._realtime.next_release_s
        if self.options.warm_lead_s > 0.0 and self._rehearsed_for != release:
            release -= self.options.warm_lead_s  # the rehearsal comes first
        return chore if chore < release - _CHORE_GUARD_S else release

    def wake(self) -> None:
        """One iteration: read the links, then run what is due at the clock's now."""
        now = self.clock()
        if self._realtime is None:
            self._wake_lockstep(now)
            return
        schedule = self._realtime
        if schedule.due(now):
            if self.options.duration_s is not None and now - schedule.t0_s >= self.options.duration_s:
                self.done = True
                return
            self._read_sim(now)  # the freshest unit; ground-station input waits until after the command
            receive_s = self.clock() - now
            stale_why = self.stale.check(now, self.sim.peer_gone)
            state_age_s = now - self.stale.latest_arrival_s if self.latest is not None else 0.0
            release_s = schedule.next_release_s
            rec = self._cycle(release_s, state_age_s, now, receive_s)
            self._after_command(rec, stale_why, release_s + self.period_s - _CHORE_GUARD_S)
            self.monitor.record_slip(schedule.after_cycle(self.clock()))
            return
        self._read_sim(now)
        release_s = schedule.next_release_s
        lead_s = self.options.warm_lead_s
        if lead_s > 0.0 and now >= release_s - lead_s and self._rehearsed_for != release_s:  # as next_wake_s
            self._rehearsed_for = release_s
            self._rehearse(release_s)
            return
        if release_s - now > _CHORE_GUARD_S:  # the rest waits until after the command
            limit_s = release_s - _CHORE_GUARD_S
            if self.ground is not None:
                self._shed_or_run("ground_input", limit_s, self._read_ground)
            self._chores(self.clock(), limit_s)

    def _rehearse(self, release_s: float) -> None:
        """The command path on the latest unit as the release at ``release_s`` will run it; nothing kept or sent."""
        unit, last = self.latest, self._last_result
        if unit is None or last is None or not self._has_reference or self.stale.stale:
            return
        delay_s = self.delay.delay_s(release_s - self.stale.latest_arrival_s)
        state = self._predicted(unit, delay_s, self.delay.force_estimate(unit.time_usec))
        self.controller.rehearse(state, time_limit_s=self.options.warm_lead_s / 2.0)
        command = encode_actuator(self.sim.mav, unit.time_usec, last.u_n, self.model.thrust_limit_n)
        frame(command, payload_of(command), 0, self.system_id, self.component_id)

    def _predicted(self, unit: StateUnit, delay_s: float, force_n: tuple[float, float] | None) -> np.ndarray:
        """``unit``'s state over ``delay_s`` under the force the cycle's plan takes: ``force_n``, the
        filter's estimate for this unit, else the one the controller holds (which is last
        cycle's: zero at the second cycle of a start in wind, so it cannot stand in for a new one)."""
        return self.delay.predict(unit.state, unit.time_usec, delay_s,
                                  self.controller.external_force_n if force_n is None else force_n)

    def _wake_lockstep(self, now_s: float) -> None:
        unit = self._read_sim(now_s)
        receive_s = self.clock() - now_s
        if unit is not None:
            if self._lockstep.release(unit.time_usec):
                if self.options.duration_s is not None and self.sim_elapsed_s() >= self.options.duration_s:
                    self.done = True
                    return
                # Released by the unit's arrival; its age is zero in simulated time.
                rec = self._cycle(self.stale.latest_arrival_s, 0.0, self.clock(), receive_s)
                self._after_command(rec, None, math.inf)  # nothing is shed: simulated time waits
                return
        self._read_ground()
        self._chores(self.clock(), math.inf)

    def _after_command(self, rec: CycleRecord | None, stale_why: str | None, limit_s: float) -> None:
        """Everything a cycle does once its command is out, each task shed if it would end past ``limit_s``."""
        start_s = self.clock()
        if stale_why is not None:
            self._stale_event(stale_why)
        self._finish_cycle(rec, limit_s)
        if self.ground is not None:
            self._shed_or_run("ground_input", limit_s, self._read_ground)
        self._chores(self.clock(), limit_s)
        if self._pending_config is not None:  # right after a command, where the idle time is longest
            self._make_pending(limit_s)
        if rec is not None:
            self.monitor.record_after_command(self.clock() - start_s)

    def _shed_or_run(self, task: str, limit_s: float, work: Callable[[], object]) -> None:
        """Run ``work`` unless its learned cost would take it past ``limit_s`` (then it is shed and counted)."""
        start_s = self.clock()
        if self.shedder.admit(task, start_s, limit_s):
            work()
            self.shedder.ran(task, start_s, self.clock())

    def run(self, should_stop: Callable[[], bool]) -> dict[str, Any]:
        """Fly until ``should_stop()`` or the configured duration; returns the report."""
        self.start()
        while not should_stop() and not self.done:
            self._wait(max(0.0, self.next_wake_s() - self.clock()))
            self.wake()
        return self.report()

    # ---- the cycle ----------------------------------------------------------------------
    def _check_stale(self, now_s: float) -> None:
        why = self.stale.check(now_s, self.sim.peer_gone)
        if why is not None:
            self._stale_event(why)

    def _stale_event(self, why: str) -> None:
        self.event(M.MAV_SEVERITY_WARNING, f"state stale: {why}; coasting on the last plan")

    def _cycle(self, release_s: float, state_age_s: float, start_s: float, receive_s: float) -> CycleRecord | None:
        """One control cycle, with the garbage collector paused (it runs between cycles instead)."""
        gc.disable()
        try:
            return self._cycle_body(release_s, state_age_s, start_s, receive_s)
        finally:
            gc.enable()

    def _cycle_body(self, release_s: float, state_age_s: float, start_s: float,
                    receive_s: float) -> CycleRecord | None:
        """State to command, nothing else before the send; returns the cycle's record (None: nothing to fly)."""
        unit = self.latest
        if unit is None or not self._has_reference:
            return None
        loop_delay = 0.0
        if self.stale.stale:
            result = self.controller.coast()
        else:
            state, force = unit.state, None
            if not self.options.lockstep:  # lockstep has no loop delay: the simulator waits
                force = self.delay.force_estimate(unit.time_usec)
                loop_delay = self.delay.delay_s(state_age_s)
                state = self._predicted(unit, loop_delay, force)
            time_left = self.config.deadline_s - (self.clock() - release_s) - _SEND_MARGIN_S
            result = self.controller.step(state, time_limit_s=max(time_left, 0.0),
                                          delayed=not self.options.lockstep, force_estimate_n=force)
        encode_s = self.clock()
        command = encode_actuator(self.sim.mav, unit.time_usec, result.u_n, self.model.thrust_limit_n,
                                  lockstep=self.options.lockstep)
        self.sim.send(command)
        sent_s = self.clock()
        # ---- the command is out; the rest is bookkeeping ----
        # In lockstep a lost answer is re-requested by the simulator, so there is no repeat.
        self._command.sent(unit.time_usec, command, math.inf if self.options.lockstep else sent_s + _REPEAT_AFTER_S)
        self._last_result = result
        self.delay.record_command(unit.time_usec, result.u_n, state_age_s, sent_s - release_s)
        if result.fallback is not None:
            self.event(M.MAV_SEVERITY_WARNING, f"fallback {result.fallback}: {result.status}",
                       key=f"fallback:{result.fallback}")
        if loop_delay >= self.delay.max_delay_s:
            self.delay_capped_cycles += 1
            self.event(M.MAV_SEVERITY_WARNING,
                       f"loop delay {self.delay.measured_delay_s(state_age_s) * 1e3:.0f} ms exceeds the "
                       f"{self.delay.max_delay_s * 1e3:.0f} ms the delay compensation covers: control may be "
                       "unstable", key="loop_delay")
        return CycleRecord(
            release_jitter_s=start_s - release_s, state_age_s=state_age_s,
            estimator_s=result.estimator_s, ots_s=result.ots_s, mpc_s=result.mpc_s,
            compute_s=result.total_s, response_s=sent_s - release_s, iterations=result.iterations,
            solver_status=result.status, source=result.source, fallback=result.fallback,
            loop_delay_s=loop_delay, receive_s=receive_s, send_s=sent_s - encode_s)

    def _make_pending(self, limit_s: float) -> None:
        """The pending parameter change's design cells, as many as fit before ``limit_s``, then
        the switch to it; the next cycle flies the new controller. Never in a cycle."""
        design = self._pending_design
        assert design is not None
        margin = 1.0  # the first cell needs its learned cost to fit, each further one twice that
        while design.unmade:
            start_s = self.clock()
            if start_s + margin * self.shedder.estimate_s("design_cell", start_s) > limit_s:
                return  # deferred to the next idle time, not shed: the change waits for it
            margin = _CELL_COST_MARGIN
            design.make_next()
            self.shedder.ran("design_cell", start_s, self.clock())
        self._shed_or_run("reconfigure", limit_s, self._reconfigure)

    def _reconfigure(self) -> None:
        new, design = self._pending_config, self._pending_design
        assert new is not None and design is not None
        self._pending_config = self._pending_design = None
        try:
            self.controller = self.controller.reconfigure(new, design)
        except ControllerError as exc:  # a reference accepted since the change was checked
            self.event(M.MAV_SEVERITY_WARNING, f"{PARAM_SET_REFUSED}: dropped, {exc}", key="param")
            return
        self.delay.force_filter.configure(new.velocity_noise_m_s, new.force_drift_n2_s)
        self.config = new
        self.monitor.deadline_s = new.deadline_s
        self.event(M.MAV_SEVERITY_INFO, f"parameters in force, {self.clock() - self._pending_since_s:.2f} s "
                   "after they were set")

    def _finish_cycle(self, rec: CycleRecord | None, limit_s: float) -> None:
        unit, result = self.latest, self._last_result
        if rec is None or unit is None or result is None:
            return
        if self.monitor.record(rec):  # an overrun
            self.event(M.MAV_SEVERITY_WARNING, f"deadline miss: response {rec.response_s * 1e3:.1f} ms > "
                       f"{self.monitor.deadline_s * 1e3:.0f} ms", key="deadline")
        self._load_fraction = rec.compute_s / self.period_s
        mode, stale = self.mode.value, self.stale.stale
        flight_log = self.flight_log
        if self._publishing:
            def publish() -> None:
                self._publish("state", payloads.state_payload(unit, result, mode, stale))
                self._publish("d_hat", payloads.d_hat_payload(unit, result))
                now = self.clock()
                if self.options.publish_plan and now - self._plan_published_s >= _PLAN_INTERVAL_S:
                    self._plan_published_s = now
                    self._publish("plan", payloads.plan_payload(unit, result, self.period_s))
                self._publish("cycle", payloads.cycle_payload(unit, rec, result))
            self._shed_or_run("telemetry", limit_s, publish)
        if flight_log is not None:
            self._shed_or_run("flight_log", limit_s, lambda: flight_log.write(payloads.log_row(
                unit, rec, result, self.controller.reference_m, self.monitor.deadline_s, mode, stale)))

    def _publish(self, topic: str, payload: Mapping[str, Any]) -> None:
        """Telemetry out, and to the recorder at the simulated time of the state in force."""
        if self.telemetry is not None:
            self.telemetry.publish(topic, payload)
        if self.recorder is not None:
            self.recorder(topic, payload, self.latest.time_s if self.latest is not None else 0.0)

    def _publish_target(self) -> None:
        if self._publishing:
            self._publish("target", payloads.target_payload(
                self.controller.reference_m, self.controller.target, self.controller.gamma, self.mode.value))

    # ---- housekeeping -------------------------------------------------------------------
    def _chores(self, now_s: float, limit_s: float) -> None:
        """Heartbeat to the simulator, the command repeat, streams, timeouts and reports; after the command.

        The streams and the timing report are shed when they would end past ``limit_s``.
        """
        if now_s >= self._next_sim_heartbeat_s:
            self._next_sim_heartbeat_s = now_s + 1.0
            self.sim.send(self.sim.mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                                        M.MAV_STATE_ACTIVE))
        repeat = self._command.due(now_s)
        if repeat is not None:
            self.sim.send(repeat)  # again: a lost command then acts 5 or 10 ms late, not a period
        ground = self.ground
        if ground is not None:
            stream_s = now_s if self._streams is None else self._streams.on_wall(now_s)
            if ground.due(stream_s):
                self._shed_or_run("ground_streams", limit_s, lambda: ground.tick(stream_s))
        self._check_stale(now_s)
        self.modes.tick(now_s)
        if self.ground is not None and self.mode is not self._shown_mode:
            self._shown_mode = self.mode
            self.ground.mission_progress(())  # MISSION_CURRENT shows active / paused at once
        if self._publishing and now_s >= self._next_report_s:
            self._next_report_s = now_s + 1.0
            self._shed_or_run("timing_report", limit_s, self._publish_report)

    def _publish_report(self) -> None:
        self._publish("timing", self.report())
        if self._has_reference:
            self._publish_target()  # also on every change; once a second for late joiners

    def _next_chore_s(self) -> float:
        """When the next housekeeping item is due on the loop's clock."""
        due = min(self._next_sim_heartbeat_s, self._command.repeat_s, self.stale.next_check_s(),
                  self.modes.next_timeout_s())
        if self.ground is not None and self._streams is None:  # lockstep: streams are ticked at every wake
            due = min(due, *(s.next_s for s in self.ground.streams.values()))
        if self._publishing:
            due = min(due, self._next_report_s)
        return due

    # ---- the report ---------------------------------------------------------------------
    def report(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "system_id": self.system_id,
            "mode": "lockstep" if self.options.lockstep else "realtime",
            "state_units": self.state_units,
            "stale_episodes": self.stale.episodes,
            "delay_capped_cycles": self.delay_capped_cycles,
            "sim_restarts": self.sim_restarts,
            "wall_s": self.clock() - self.wall_start_s,
            "rejected_frames": {"sim": dict(self.sim.rejected),
                                "gcs": _sum_counts(link.rejected for link in self.gcs_links),
                                "state": dict(self.assembler.rejected),
                                "ground": dict(self.ground.ignored) if self.ground is not None else {}},
            "setpoint_refusals": self.ground.setpoint_refusals if self.ground is not None else 0,
            "targets_accepted": self.targets_accepted,
            "shed": dict(self.shedder.shed),
            "sim_s": self.sim_elapsed_s(),  # simulated time between the first and the latest unit
        }
        if self.options.lockstep:  # simulated over wall time between the first and the latest unit
            units_wall_s = self._units_wall_s[1] - self._units_wall_s[0]
            extra["realtime_factor"] = extra["sim_s"] / units_wall_s if units_wall_s > 0 else None
        return self.monitor.report(**extra)

    def sim_elapsed_s(self) -> float:
        if self.latest is None or self.sim_time_start_usec is None:
            return 0.0
        return (self.latest.time_usec - self.sim_time_start_usec) * 1e-6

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
