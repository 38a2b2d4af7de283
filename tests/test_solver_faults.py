"""Injected solver faults in the real autopilot process: refused unless enabled; handled and counted."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from autopilot.fault_injection import TEST_HOOKS_ENV, parse_fault_spec
from autopilot.flight_log import read_flight_log
from autopilot.sim_protocol import mavlink2 as M
from tests.procs import ROOT, GroundStation, Ports, programs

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
    ports = Ports()
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh",
                   "--inject-solver-faults", SPEC, "--report", str(tmp_path / "report.json"),
                   "--flight-log", str(tmp_path / "flight.jsonl"))
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            assert gs.goto(5.0, 5.0).msg.result == M.MAV_RESULT_ACCEPTED
            duration_s = (plan.last_cycle + 1) / 10.0 + 8.0
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--no-zenoh",
                        "--duration", f"{duration_s:.1f}")
            assert sim.wait(timeout_s=120) == 0, sim.stderr()
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()
    report = json.loads((tmp_path / "report.json").read_text())
    _, log = read_flight_log(tmp_path / "flight.jsonl")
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
