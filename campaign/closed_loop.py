"""One seeded closed-loop flight in-process: the simulator's runner and the autopilot's loop on one virtual clock.

Both sides are the programs' own code in step form: ``vehicle_sim``'s
:class:`~vehicle_sim.sim.Simulator` and :class:`~vehicle_sim.runner.Runner` (real-time
mode: state units at ``state_rate_hz``, its seeded loss and delay each way, the failsafe
watchdog, the actuation latency reported in each unit) and the autopilot's
:class:`~autopilot.loop.flight.FlightLoop` (delay compensation, repeated commands, stale
state, the mode machine, the controller), driven by :func:`autopilot.loop.virtual.run_virtual`:
the clock jumps to the earliest next wake-up and every loop is woken until no message is
pending (real-time semantics on a virtual clock, not lockstep). They are joined by a
:class:`~campaign.memory_link.MemoryLink`, which quantises every float field to float32
as the wire does. The generators are vehicle-sim's, ``SeedSequence(seed).spawn(4)`` for
gust, noise, up and down, so flight ``i`` is the same flight wherever it runs.

Targets are given at their times with :meth:`FlightLoop.reposition` (HOLD at the point).
Compute takes no virtual time; each cycle's compute is measured by the controller's timer,
this thread's CPU time (``time.thread_time``: what the cycle costs, without the preemption
of a shared machine, which the real-time benchmarks measure), the solver gets no time
limit (:class:`_Recorder`), and a cycle over the deadline is counted as a deadline overrun.
The truth is recorded at every integration step (the simulator's ``record``), and the flight
stops early once the vehicle is lost.

What depends only on the belief and the controller configuration (the controller's
:class:`~autopilot.core.controller.ControllerDesign`: limits and design cells, each a model,
terminal set, MPC matrices and solver) is made once per process
(:func:`~autopilot.core.controller.controller_design` shares it, and every cell is made
before the first flight's first cycle) and shared by the flights flown there; each flight's
controller and estimator start fresh, and a solver keeps nothing from one solve to the next.
"""

from __future__ import annotations

import gc
import json
import math
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.core.controller import Controller, StepResult
from autopilot.core.outcome import FallbackKind
from autopilot.links.flight_log import FlightLog
from autopilot.links.memory import memory_pair
from autopilot.links.transport import MavlinkLink
from autopilot.loop.flight import FlightLoop, FlightOptions
from autopilot.loop.virtual import VirtualClock, run_virtual
from campaign.memory_link import MemoryLink
from campaign.spec import FlightSpec
from vehicle_sim import compiled
from vehicle_sim.disturbances import StateNoise, Wind
from vehicle_sim.link_faults import FaultyChannel, LinkFaults
from vehicle_sim.runner import COMPONENT_ID, Runner, RunnerConfig
from vehicle_sim.sim import Simulator

compiled.enable()  # the simulator's inner loops compiled in every process that flies campaign flights

__all__ = ["VERDICTS", "Flight", "fly"]

VERDICTS = ("arrived", "refused", "timed_out", "limit_violated", "left_box", "lost")


class _Recorder:
    """Keeps every result of the loop's controller, and runs its solver without a wall-clock limit.

    A limit on the wall clock would make the flight depend on the machine's load (virtual
    time gives the cycle its whole budget); a cycle whose measured compute exceeds the
    deadline is counted as a deadline overrun instead.
    """

    def __init__(self, controller: Controller) -> None:
        self.results: list[StepResult] = []
        step, coast = controller.step, controller.coast

        def unlimited_step(state: np.ndarray, time_limit_s: float | None = None, **kwargs: Any) -> StepResult:
            del time_limit_s
            result = step(state, time_limit_s=None, **kwargs)
            self.results.append(result)
            return result

        def recorded_coast() -> StepResult:
            result = coast()
            self.results.append(result)
            return result

        controller.step = unlimited_step  # type: ignore[method-assign]
        controller.coast = recorded_coast  # type: ignore[method-assign]


class _Script:
    """A step-form loop of its own: gives the targets at their times and stops a lost flight."""

    def __init__(self, flight: Flight) -> None:
        self._flight = flight
        self._targets = list(flight.spec.targets)
        self._check_s = 0.0
        self.lost = False

    def next_wake_s(self) -> float:
        return min(self._targets[0].at_s, self._check_s) if self._targets else self._check_s

    def wake(self) -> None:
        now = self._flight.clock()
        while self._targets and self._targets[0].at_s <= now:
            self._flight.give_target(self._targets.pop(0).xy_m)
        if now >= self._check_s:
            self._check_s = now + self._flight.spec.controller.dt_s
            x, y, psi = self._flight.sim.trace[-8:-5]
            if not (abs(psi) <= math.pi / 2 and math.hypot(x, y) <= self._flight.spec.verdict.lost_m):  # NaN too
                self.lost = True


class Flight:
    """One flight of a :class:`~campaign.spec.FlightSpec`, set up and ready to :meth:`run`."""

    def __init__(self, spec: FlightSpec, flight_log: Path | None = None, *, wire_bytes: bool = False) -> None:
        """``wire_bytes`` joins the two sides by real MAVLink bytes (:mod:`autopilot.links.memory`), the same
        flight at 1.3 to 1.5 times the cost; the default models the wire (:mod:`campaign.memory_link`)."""
        self.spec = spec
        gust_rng, noise_rng, up_rng, down_rng = (np.random.default_rng(s)
                                                 for s in np.random.SeedSequence(spec.seed).spawn(4))
        self.clock = VirtualClock()
        if wire_bytes:
            ap_point, sim_point = memory_pair()
            ap_end, sim_end = MavlinkLink(ap_point, 1, 1), MavlinkLink(sim_point, 1, COMPONENT_ID)
            self._endpoints: tuple[Any, ...] = (ap_point, sim_point)
        else:
            ap_end, sim_end = MemoryLink.pair((1, 1), (1, COMPONENT_ID))
            self._endpoints = (ap_end, sim_end)
        self.sim = Simulator(spec.truth, spec.start, gust_rng, step_s=spec.step_s, thruster_tau_s=spec.thruster_tau_s,
                             wind=Wind(spec.wind_n, spec.gust_std_n, spec.gust_tau_s), record=True)
        self.runner = Runner(
            self.sim, sim_end, RunnerConfig(rate_hz=spec.state_rate_hz, control_period_s=spec.controller.dt_s),
            noise=StateNoise(*spec.noise), noise_rng=noise_rng,
            up=FaultyChannel(LinkFaults(spec.drop_up, spec.delay_up_s), up_rng),
            down=FaultyChannel(LinkFaults(spec.drop_down, spec.delay_down_s), down_rng),
            clock=self.clock, wait=lambda timeout_s: None)
        self._log = FlightLog(flight_log, spec.belief, spec.controller) if flight_log is not None else None
        self.loop = FlightLoop(FlightOptions(), spec.belief, spec.controller, sim_link=ap_end, clock=self.clock,
                               wait=lambda timeout_s: None, flight_log=self._log, log=lambda line: None,
                               timer=time.thread_time)
        self.loop.controller.design.prepare()  # once per process: no measured cycle makes a cell
        self.recorder = _Recorder(self.loop.controller)
        self.refusal = ""

    def give_target(self, xy_m: tuple[float, float]) -> None:
        """Reposition the loop at ``xy_m`` (as MAV_CMD_DO_REPOSITION would); the first refusal is kept."""
        reason = self.loop.reposition(xy_m)
        if reason is not None and not self.refusal:
            self.refusal = reason

    def run(self) -> dict[str, Any]:
        """Fly the whole duration (or until lost); returns the row of outcome and metrics."""
        script = _Script(self)
        script.wake()  # the targets due at 0, before the first state
        self.runner.start()
        self.loop.start()
        try:
            run_virtual(self.clock, (script, self.runner, self.loop), self._endpoints, lambda: script.lost,
                        self.spec.duration_s)
        finally:
            gc.unfreeze()  # the loop froze the objects of its start; many flights share this process
            if self._log is not None:
                self._log.close()
        trace = np.frombuffer(self.sim.trace, dtype=float).reshape(-1, 8)
        return outcome(self.spec, trace, self.recorder.results, self.loop.stale.episodes, self.refusal)


def fly(spec: FlightSpec, flight_log: Path | None = None) -> dict[str, Any]:
    """Fly ``spec`` and return its row: the drawn inputs, the verdict and the metrics."""
    return Flight(spec, flight_log).run()


def _first_settled(ok: np.ndarray, start: int, window: int) -> int | None:
    """First index >= ``start`` from which ``ok`` holds for ``window`` samples, or None."""
    ok = ok[start:]
    if window <= 0:
        window = 1
    if ok.size < window:
        return None
    count = np.concatenate(([0], np.cumsum(ok, dtype=np.int64)))  # count[i]: True values before i
    hits = np.flatnonzero(count[window:] - count[:-window] == window)
    return start + int(hits[0]) if hits.size else None


def outcome(spec: FlightSpec, trace: np.ndarray, results: list[StepResult], stale_episodes: int,
            refusal: str) -> dict[str, Any]:
    """Verdict and metrics of a flight from the truth at every integration step and the loop's cycles."""
    cfg, verdict = spec.controller, spec.verdict
    h = spec.step_s
    times = np.arange(trace.shape[0]) * h
    finite = bool(np.all(np.isfinite(trace)))
    x, y, psi, theta = trace[:, 0], trace[:, 1], trace[:, 2], trace[:, 3]
    with np.errstate(invalid="ignore"):
        max_psi = float(np.nanmax(np.abs(psi)))
        max_rel = float(np.nanmax(np.abs(psi - theta)))
        max_rest = float(np.nanmax(np.abs(trace[:, 4:])))
        max_dist = float(np.nanmax(np.hypot(x, y)))
        max_pos = float(np.nanmax(np.maximum(np.abs(x), np.abs(y))))
    lost = not finite or max_psi > math.pi / 2 or max_dist > verdict.lost_m
    tol = math.radians(verdict.angle_tolerance_deg)
    excesses = {"psi": max_psi - cfg.psi_limit_rad, "psi_minus_theta": max_rel - cfg.relative_angle_limit_rad}
    limit, excess = max(excesses.items(), key=lambda kv: kv[1])
    excess_deg = math.degrees(excess)
    violated = excess > tol
    if not violated and max_rest > cfg.state_limit:
        limit, excess_deg, violated = "rate_or_speed", max_rest - cfg.state_limit, True
    last = spec.targets[-1]
    i0 = min(int(round(last.at_s / h)), trace.shape[0] - 1)
    err = np.hypot(x - last.xy_m[0], y - last.xy_m[1])
    speed = np.hypot(trace[:, 4], trace[:, 5])
    ok = (err <= verdict.tolerance_m) & (speed <= verdict.settle_speed_m_s)
    settled = _first_settled(ok, i0, int(round(verdict.settle_s / h)))
    settle_s = float(times[settled] - last.at_s) if settled is not None else math.nan
    direction = np.array(last.xy_m) - trace[i0, :2]
    norm = float(np.linalg.norm(direction))
    if norm > 1e-6 and finite:
        along = ((trace[i0:, :2] - np.array(last.xy_m)) @ (direction / norm))
        overshoot = max(0.0, float(np.max(along)))
    else:
        overshoot = 0.0
    if lost:
        outcome_name = "lost"
    elif max_pos > cfg.state_limit:
        outcome_name = "left_box"
    elif violated:
        outcome_name = "limit_violated"
    elif refusal:
        outcome_name = "refused"
    elif settled is not None:
        outcome_name = "arrived"
    else:
        outcome_name = "timed_out"
    compute = np.array([r.total_s for r in results]) if results else np.zeros(1)
    fallbacks: Counter[FallbackKind] = Counter(r.fallback for r in results if r.fallback is not None)
    inputs = np.array([r.u_n for r in results]) if results else np.zeros((1, 2))
    row = spec.inputs()
    row.update({
        "verdict": outcome_name, "refusal": refusal,
        "limit": limit if violated else "", "limit_excess": excess_deg if violated else 0.0,
        "settle_s": settle_s, "overshoot_m": overshoot,
        "final_x_m": float(x[-1]), "final_y_m": float(y[-1]), "final_error_m": float(err[-1]),
        "flown_s": float(times[-1]),
        "max_psi_deg": math.degrees(max_psi), "max_psi_minus_theta_deg": math.degrees(max_rel),
        "max_input_n": float(np.max(np.abs(inputs))),
        "cycles": len(results), "fallbacks": sum(fallbacks.values()),
        "fallbacks_by_kind": json.dumps(dict(sorted(fallbacks.items()))),
        "deadline_overruns": int(np.count_nonzero(compute > cfg.deadline_s)),
        "compute_p99_ms": float(np.percentile(compute, 99) * 1e3), "compute_max_ms": float(compute.max() * 1e3),
        "stale_episodes": stale_episodes,
    })
    return row
