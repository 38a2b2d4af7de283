"""Injected solver faults in the real autopilot process: refused unless enabled; handled and counted."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from autopilot.core.fault_injection import TEST_HOOKS_ENV, parse_fault_spec
from tests.procs import ROOT, lockstep_flight

SPEC = "seed=0,count=100,max_streak=10"  # streaks of 1 to 10 cycles


def test_the_hook_is_refused_when_test_hooks_are_off() -> None:
    env = {k: v for k, v in os.environ.items() if k != TEST_HOOKS_ENV}
    run = subprocess.run([sys.executable, "-m", "autopilot", "--inject-solver-faults", SPEC, "--no-zenoh"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    assert run.returncode == 2
    assert TEST_HOOKS_ENV in run.stderr and len(run.stderr.strip().splitlines()) == 1


def test_100_injected_faults_are_handled_counted_and_control_recovers(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(TEST_HOOKS_ENV, "1")
    plan = parse_fault_spec(SPEC)
    report, log = lockstep_flight(tmp_path, (5.0, 5.0), (plan.last_cycle + 1) / 10.0 + 8.0,
                                  "--inject-solver-faults", SPEC)
    faulty = np.array([f == "injected_fault" for f in log["fallback"]])
    print(f"\ninjected {len(plan.cycles)} faults in {len(plan.streaks)} streaks of "
          f"{min(n for _, n in plan.streaks)}..{max(n for _, n in plan.streaks)}; report fallbacks "
          f"{report['fallbacks']}; sources {report['sources']}")
    assert report["fallbacks"].get("injected_fault") == 100
    assert faulty.sum() == 100
    u = log["u_n"]
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 20.0)
    assert set(log["source"][faulty]) <= {"previous_plan", "lqr_fallback"}
    after = log["time_s"] >= log["time_s"][np.flatnonzero(faulty)[-1]] + 5.0
    assert after.sum() > 20
    err = np.hypot(log["state"][after, 0] - 5.0, log["state"][after, 1] - 5.0)
    assert err.max() < 0.05, err.max()
