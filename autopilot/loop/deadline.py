"""Deadline monitoring of the 10 Hz loop: per-cycle records and the timing report.

Vocabulary (as ArduPilot's scheduler uses it):

* **release** k is due at ``t0 + k T``; **release jitter** is how late the cycle started.
* **response** is release to command sent; a cycle whose response exceeds the deadline is
  an **overrun** (it still sent a safe command, late).
* a **slip** is a whole period lost: the cycle ended after the next release was due, so
  at least one release never happened. Slips are counted apart from overruns.
* **misses** counts every deadline not met: each overrun, plus each release lost to a
  slip (``misses = overruns + periods_lost``).
* **receive**, **send** and **after command** are the stages outside the controller: reading
  and decoding the simulator link before the cycle, encoding and sending the command, and
  the work done once it is out.
* **state age** is how old the state used by the cycle was at its release (since it
  arrived); **loop delay** is the whole measurement-to-actuation delay the cycle
  compensated (see :mod:`autopilot.core.delay`).

All times in the report are milliseconds; the monitor itself holds seconds. It is a pure
accumulator: the loop measures, :meth:`TimingMonitor.record` files a cycle,
:meth:`TimingMonitor.record_slip` the releases a late cycle cost, and
:meth:`TimingMonitor.report` summarises. Percentiles cover the last ``window`` cycles
(default 2^16, 1.8 hours at 10 Hz); counts cover the whole run.
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.core.outcome import FallbackKind, MpcStatus, Source

__all__ = ["CycleRecord", "HISTOGRAM_EDGES_MS", "TimingMonitor"]

# Response-time histogram bins (ms); the last bin is open-ended.
HISTOGRAM_EDGES_MS: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0)
_MEASURES = ("compute", "response", "release_jitter", "state_age", "loop_delay", "estimator", "ots", "mpc",
             "receive", "send", "after_command")


@dataclass(frozen=True)
class CycleRecord:
    """What one cycle measured (seconds) and how it ended."""

    release_jitter_s: float
    state_age_s: float
    estimator_s: float
    ots_s: float
    mpc_s: float
    compute_s: float
    response_s: float
    iterations: int
    solver_status: MpcStatus
    source: Source  # which path produced the input
    fallback: FallbackKind | None  # None when the optimal solution was applied
    loop_delay_s: float = 0.0  # measurement-to-actuation delay compensated (autopilot.core.delay)
    receive_s: float = 0.0  # reading and decoding the simulator link before the cycle
    send_s: float = 0.0  # encoding and sending the command


class TimingMonitor:
    """Accumulates :class:`CycleRecord` s against a deadline and a period."""

    def __init__(self, period_s: float, deadline_s: float, window: int = 1 << 16) -> None:
        self.period_s = period_s
        self.deadline_s = deadline_s
        self._samples: dict[str, deque[float]] = {m: deque(maxlen=window) for m in _MEASURES}
        self._histogram = np.zeros(len(HISTOGRAM_EDGES_MS), dtype=np.int64)
        self.cycles = 0
        self.misses = 0
        self.overruns = 0
        self.slips = 0
        self.periods_lost = 0
        self.consecutive_misses = 0
        self.max_consecutive_misses = 0
        self.fallbacks: Counter[FallbackKind] = Counter()
        self.sources: Counter[Source] = Counter()
        self.solver_status: Counter[MpcStatus] = Counter()
        self.iterations_max = 0

    def record(self, rec: CycleRecord) -> bool:
        """File one cycle; returns True if it overran its deadline."""
        self.cycles += 1
        for name, value in (("compute", rec.compute_s), ("response", rec.response_s),
                            ("release_jitter", rec.release_jitter_s), ("state_age", rec.state_age_s),
                            ("loop_delay", rec.loop_delay_s), ("receive", rec.receive_s), ("send", rec.send_s),
                            ("estimator", rec.estimator_s), ("ots", rec.ots_s), ("mpc", rec.mpc_s)):
            self._samples[name].append(value)
        response_ms = rec.response_s * 1e3
        self._histogram[int(np.searchsorted(HISTOGRAM_EDGES_MS, response_ms, side="right")) - 1] += 1
        overrun = rec.response_s > self.deadline_s
        if overrun:
            self.overruns += 1
            self._miss(1)
        else:
            self.consecutive_misses = 0
        if rec.fallback is not None:
            self.fallbacks[rec.fallback] += 1
        self.sources[rec.source] += 1
        self.solver_status[rec.solver_status] += 1
        self.iterations_max = max(self.iterations_max, rec.iterations)
        return overrun

    def record_after_command(self, took_s: float) -> None:
        """File the time the last cycle's after-command work took (telemetry, log, ground stations)."""
        self._samples["after_command"].append(took_s)

    def record_slip(self, periods_lost: int) -> None:
        """File a slip: the last cycle ended ``periods_lost`` whole releases late."""
        if periods_lost <= 0:
            return
        self.slips += 1
        self.periods_lost += periods_lost
        self._miss(periods_lost)

    def _miss(self, count: int) -> None:
        self.misses += count
        self.consecutive_misses += count
        self.max_consecutive_misses = max(self.max_consecutive_misses, self.consecutive_misses)

    def _stats_ms(self, name: str) -> dict[str, float | None]:
        data = np.fromiter(self._samples[name], dtype=float) * 1e3
        if data.size == 0:
            return {"p50": None, "p95": None, "p99": None, "max": None, "mean": None}
        p50, p95, p99 = np.percentile(data, [50, 95, 99])
        return {"p50": float(p50), "p95": float(p95), "p99": float(p99), "max": float(data.max()),
                "mean": float(data.mean())}

    def report(self, **extra: Any) -> dict[str, Any]:
        """The timing and deadline-miss report (JSON-ready; times in ms)."""
        edges = list(HISTOGRAM_EDGES_MS)
        return {
            "cycles": self.cycles,
            "period_ms": self.period_s * 1e3,
            "deadline_ms": self.deadline_s * 1e3,
            "misses": self.misses,
            "overruns": self.overruns,
            "slips": self.slips,
            "periods_lost": self.periods_lost,
            "max_consecutive_misses": self.max_consecutive_misses,
            "fallbacks": dict(self.fallbacks),
            "fallback_cycles": int(sum(self.fallbacks.values())),
            "sources": dict(self.sources),
            "solver_status": dict(self.solver_status),
            "iterations_max": self.iterations_max,
            **{name: self._stats_ms(name) for name in _MEASURES},
            "response_histogram": {
                "edges_ms": edges,
                "counts": [int(c) for c in self._histogram],
            },
            **extra,
        }
