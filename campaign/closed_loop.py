"""One seeded closed-loop flight in-process: the simulator's runner and the autopilot's loop on one virtual clock.

Both sides are the programs' own code: ``vehicle_sim``'s :class:`~vehicle_sim.sim.Simulator`
and :class:`~vehicle_sim.runner.Runner` (real-time mode: state units at ``state_rate_hz``,
its seeded loss and delay each way, the failsafe watchdog, actuation latency reported in
each unit) and the autopilot's real-time loop in step form (delay compensation, repeated
commands, stale state, the controller with its deadline budget). They are joined by a
:class:`~campaign.memory_link.MemoryLink`, which quantises every float field to float32
as the wire does. The generators are vehicle-sim's: ``SeedSequence(seed).spawn(4)`` for
gust, noise, up and down, so flight ``i`` is the same flight wherever it runs.

Co-simulation on a virtual clock (real-time semantics, not lockstep): the clock jumps to
the earliest of the two sides' next wake-ups (and the next target change); events within
half a microsecond are one instant; then the runner and the loop are woken in turn until
neither has input pending. Compute takes no virtual time; each cycle's compute is
measured by the controller's wall-clock timer, and a cycle over the deadline is counted
as a deadline overrun. The truth is recorded at every integration step, and the flight
stops early once the vehicle is lost.
"""

from __future__ import annotations

import json
import math
from array import array
from collections import Counter
from collections.abc import MutableSequence
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.links.flight_log import FlightLog
from autopilot.links.memory import memory_pair
from autopilot.links.transport import MavlinkLink
from campaign.loop_step import LoopStep
from campaign.memory_link import MemoryLink
from campaign.spec import FlightSpec
from vehicle_sim.disturbances import StateNoise, Wind
from vehicle_sim.link_faults import FaultyChannel, LinkFaults
from vehicle_sim.runner import COMPONENT_ID, Runner, RunnerConfig
from vehicle_sim.sim import Simulator

__all__ = ["VERDICTS", "Flight", "fly"]

VERDICTS = ("arrived", "refused", "timed_out", "limit_violated", "left_box", "lost")
_SAME_INSTANT_S = 0.5e-6
_MAX_ROUNDS = 16  # wake-ups per instant; two or three suffice (state in, command out, command in)


class _TracedSimulator(Simulator):
    """The simulator core, recording the truth after every integration step."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.trace = array("d", self._state)

    def advance_steps(self, steps: int, trace: MutableSequence[float] | None = None) -> None:
        super().advance_steps(steps, self.trace if trace is None else trace)


class _Clock:
    """The virtual clock both sides read (seconds)."""

    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


class Flight:
    """One flight of a :class:`~campaign.spec.FlightSpec`, set up and ready to :meth:`run`."""

    def __init__(self, spec: FlightSpec, flight_log: Path | None = None, *, wire_bytes: bool = False) -> None:
        """``wire_bytes`` joins the two sides by real MAVLink bytes (:mod:`autopilot.links.memory`), the same
        flight at about three times the cost; the default models the wire (:mod:`campaign.memory_link`)."""
        self.spec = spec
        gust_rng, noise_rng, up_rng, down_rng = (np.random.default_rng(s)
                                                 for s in np.random.SeedSequence(spec.seed).spawn(4))
        self.clock = _Clock()
        if wire_bytes:
            ap_point, sim_point = memory_pair()
            ap_end, sim_end = MavlinkLink(ap_point, 1, 1), MavlinkLink(sim_point, 1, COMPONENT_ID)
            self._pending = (ap_point.pending, sim_point.pending)
        else:
            ap_end, sim_end = MemoryLink.pair((1, 1), (1, COMPONENT_ID))
            self._pending = (lambda: ap_end.pending, lambda: sim_end.pending)
        self.sim = _TracedSimulator(spec.truth, spec.start, gust_rng, step_s=spec.step_s,
                                    thruster_tau_s=spec.thruster_tau_s,
                                    wind=Wind(spec.wind_n, spec.gust_std_n, spec.gust_tau_s))
        self.runner = Runner(
            self.sim, sim_end, RunnerConfig(rate_hz=spec.state_rate_hz, control_period_s=spec.controller.dt_s),
            noise=StateNoise(*spec.noise), noise_rng=noise_rng,
            up=FaultyChannel(LinkFaults(spec.drop_up, spec.delay_up_s), up_rng),
            down=FaultyChannel(LinkFaults(spec.drop_down, spec.delay_down_s), down_rng),
            clock=self.clock, wait=lambda timeout_s: None)
        self._log = FlightLog(flight_log, spec.belief, spec.controller) if flight_log is not None else None
        self.loop = LoopStep(spec.belief, spec.controller, sim_link=ap_end, clock=self.clock, flight_log=self._log)
        self.refusal = ""
        self.lost = False

    def _give_target(self, xy_m: tuple[float, float]) -> None:
        reason = self.loop.reposition(xy_m)
        if reason is not None and not self.refusal:
            self.refusal = reason

    def run(self) -> dict[str, Any]:
        """Fly the whole duration (or until lost); returns the row of outcome and metrics."""
        spec, clock, runner, loop = self.spec, self.clock, self.runner, self.loop
        end_s = spec.duration_s
        targets = list(spec.targets)
        while targets and targets[0].at_s <= 0.0:
            self._give_target(targets.pop(0).xy_m)
        runner._t0 = clock.now_s  # noqa: SLF001 - TEMPORARY until the runner's step form lands
        runner._heartbeat(clock.now_s)  # noqa: SLF001
        runner._emit(clock.now_s)  # noqa: SLF001
        loop.start()
        self._settle_instant()
        lost_m = spec.verdict.lost_m
        next_check_s = 0.0
        try:
            while True:
                t = min(runner._next_wake_s(), loop.next_wake_s())  # noqa: SLF001
                if targets:
                    t = min(t, targets[0].at_s)
                if t > end_s + _SAME_INSTANT_S:
                    break
                clock.now_s = t + _SAME_INSTANT_S
                while targets and targets[0].at_s <= clock.now_s:
                    self._give_target(targets.pop(0).xy_m)
                self._settle_instant()
                if clock.now_s >= next_check_s:
                    next_check_s = clock.now_s + spec.controller.dt_s
                    x, y, psi = self.sim.trace[-8:-5]
                    if not (abs(psi) <= math.pi / 2 and math.hypot(x, y) <= lost_m):  # also catches NaN
                        self.lost = True
                        break
        finally:
            if self._log is not None:
                self._log.close()
        return outcome(spec, np.frombuffer(self.sim.trace, dtype=float).reshape(-1, 8), loop, self.refusal)

    def _settle_instant(self) -> None:
        """Wake the runner and the loop in turn until neither has input pending."""
        now = self.clock.now_s
        ap_pending, sim_pending = self._pending
        for _ in range(_MAX_ROUNDS):
            self.runner._pump(now)  # noqa: SLF001 - TEMPORARY until the runner's step form lands
            self.runner._realtime_tick(now)  # noqa: SLF001
            self.loop.wake()
            if not (ap_pending() or sim_pending()):
                return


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
    run = np.convolve(ok.astype(np.int32), np.ones(window, dtype=np.int32), mode="valid")
    hits = np.flatnonzero(run == window)
    return start + int(hits[0]) if hits.size else None


def outcome(spec: FlightSpec, trace: np.ndarray, loop: LoopStep, refusal: str) -> dict[str, Any]:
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
    results = loop.results
    compute = np.array([r.total_s for r in results]) if results else np.zeros(1)
    fallbacks = Counter(r.fallback for r in results if r.fallback is not None)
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
        "stale_episodes": loop.stale_episodes,
    })
    return row
