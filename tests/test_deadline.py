"""The timing monitor against counts and percentiles computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.core.outcome import MpcStatus, Source
from autopilot.loop.deadline import CycleRecord, TimingMonitor


def _rec(response_ms: float, fallback: MpcStatus | None = None) -> CycleRecord:
    s = response_ms * 1e-3
    return CycleRecord(release_jitter_s=1e-4, state_age_s=5e-3, estimator_s=1e-5, ots_s=1e-5, mpc_s=s / 2,
                       compute_s=s / 2, response_s=s, iterations=3,
                       solver_status=MpcStatus.SOLVED if fallback is None else fallback,
                       source=Source.QP if fallback is None else Source.LQR_FALLBACK, fallback=fallback)


def test_overruns_slips_and_runs_of_misses_are_counted_apart() -> None:
    mon = TimingMonitor(period_s=0.1, deadline_s=0.020)
    pattern = [1.0, 25.0, 30.0, 2.0, 150.0, 1.0, 21.0]  # ms; 150 ms loses one period
    for ms in pattern:
        mon.record(_rec(ms, fallback=MpcStatus.TIME_LIMIT_REACHED if ms > 20 else None))
        mon.record_slip(1 if ms > 100 else 0)
    rep = mon.report()
    assert rep["cycles"] == 7
    assert rep["overruns"] == 4
    assert rep["slips"] == 1 and rep["periods_lost"] == 1
    assert rep["misses"] == 5  # four overruns plus the release lost to the slip
    assert rep["max_consecutive_misses"] == 2  # 25, 30; then the slip's 1 + 1 lost release
    assert rep["fallbacks"] == {"time_limit_reached": 4}
    assert rep["solver_status"] == {"solved": 3, "time_limit_reached": 4}
    assert sum(rep["response_histogram"]["counts"]) == 7


def test_percentiles_match_numpy_and_are_ordered() -> None:
    rng = np.random.default_rng(3)
    values = rng.gamma(2.0, 1.0, 1000)
    mon = TimingMonitor(period_s=0.1, deadline_s=0.020)
    for v in values:
        mon.record(_rec(float(v)))
    stats = mon.report()["response"]
    assert stats["p50"] == pytest.approx(np.percentile(values, 50))
    assert stats["p99"] == pytest.approx(np.percentile(values, 99))
    assert stats["p50"] <= stats["p95"] <= stats["p99"] <= stats["max"]
    assert mon.report()["misses"] == int(np.sum(values > 20.0))
