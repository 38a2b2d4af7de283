"""A lossy, slow simulator link: 20 % loss and 100 ms added delay, each way (the envelope's
worst); the vehicle still reaches (5, 5).

The autopilot compensates the loop delay the simulator reports (autopilot.core.delay: the
nonlinear prediction through the commands in flight, the force estimate sampled on the
measured states) and sends each command six times, 5 ms apart.

Real time (the simulator's loss and delay act on the wall clock). The settle time is truth
time from the first cycle flying the (5, 5) target to the last truth sample outside 0.1 m,
from the simulator's trajectory log, next to the same flight on a clean link. The two flights
fly at once, each with its own ports, so they share the host's conditions.
"""

from __future__ import annotations

import csv
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from autopilot.links.flight_log import read_flight_log
from autopilot.wire.mavlink import mavlink2 as M
from tests.procs import GroundStation, Ports, programs

FLIGHT_S = 16.0
TOLERANCE_M = 0.1
FAULTS = ("--drop-up", "0.2", "--drop-down", "0.2", "--delay-up-ms", "100", "--delay-down-ms", "100")


def _fly(workdir: Path, faults: tuple[str, ...]) -> dict:
    workdir.mkdir()
    ports = Ports()
    truth, flight, report = workdir / "truth.csv", workdir / "flight.jsonl", workdir / "report.json"
    with programs(workdir) as start:
        sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh", "--log", str(truth), *faults)
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh", "--duration", str(FLIGHT_S),
                   "--flight-log", str(flight), "--report", str(report))
        gs = GroundStation(ports.gcs)
        try:
            # The autopilot opens its ground link after the design is made; a setpoint sent before
            # that is lost, and an OFFBOARD request that then arrives alone is refused (rightly).
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(5.0, 5.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            assert ap.wait(FLIGHT_S + 20.0) == 0, ap.stderr()
        finally:
            gs.close()
        assert sim.stop() == 0, sim.stderr()
    _, log = read_flight_log(flight)
    flying = np.all(np.isclose(np.vstack(log["reference_m"]), [5.0, 5.0]), axis=1)
    t_goto = float(log["time_s"][np.argmax(flying)])
    with truth.open() as fh:
        rows = list(csv.DictReader(fh))
    t = np.array([int(r["time_usec"]) for r in rows]) * 1e-6
    err = np.hypot(np.array([float(r["x_m"]) for r in rows]) - 5.0, np.array([float(r["y_m"]) for r in rows]) - 5.0)
    outside = np.nonzero(err >= TOLERANCE_M)[0]
    settle_s = float(t[outside[-1]] - t_goto) if len(outside) else 0.0
    rep = json.loads(report.read_text())
    return {"settle_s": settle_s, "final_error_m": float(err[-1]),
            "max_error_last_2s_m": float(err[t >= t[-1] - 2].max()),
            "end_s": float(t[-1] - t_goto), "misses": rep["misses"], "stale_episodes": rep["stale_episodes"],
            "state_units": rep["state_units"], "delay_capped_cycles": rep["delay_capped_cycles"]}


@pytest.mark.timeout(120)
def test_lossy_delayed_link_still_converges_to_5_5(tmp_path: Path) -> None:
    with ThreadPoolExecutor(2) as pool:
        flights = pool.submit(_fly, tmp_path / "clean", ()), pool.submit(_fly, tmp_path / "lossy", FAULTS)
        clean, lossy = (f.result() for f in flights)
    print(f"\nlossy link ({' '.join(FAULTS)}): settle {lossy['settle_s']:.2f} s vs clean {clean['settle_s']:.2f} s; "
          f"final error {lossy['final_error_m'] * 100:.1f} cm vs {clean['final_error_m'] * 100:.1f} cm; "
          f"state units {lossy['state_units']} vs {clean['state_units']}; stale episodes "
          f"{lossy['stale_episodes']} vs {clean['stale_episodes']}; misses {lossy['misses']} vs {clean['misses']}; "
          f"cycles over the compensated delay {lossy['delay_capped_cycles']} vs {clean['delay_capped_cycles']}")
    for run in (clean, lossy):
        assert run["max_error_last_2s_m"] < TOLERANCE_M, run
        assert run["settle_s"] < run["end_s"] - 2.0, run
    assert clean["delay_capped_cycles"] == 0, clean


@pytest.mark.timeout(60)
def test_a_loop_delay_beyond_the_compensation_is_reported(tmp_path: Path) -> None:
    ports, report = Ports(), tmp_path / "report.json"
    with programs(tmp_path) as start:
        sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh",
                    "--delay-up-ms", "220", "--delay-down-ms", "220")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh", "--duration", "4",
                   "--report", str(report))
        assert ap.wait(30.0) == 0, ap.stderr()
        assert sim.stop() == 0, sim.stderr()
    rep = json.loads(report.read_text())
    warnings = [line for line in ap.stderr().splitlines() if "the delay compensation covers" in line]
    print(f"\n440 ms of link delay: {rep['delay_capped_cycles']} of {rep['cycles']} cycles capped; {warnings[:1]}")
    assert rep["delay_capped_cycles"] > 0 and warnings, ap.stderr()
    assert "exceeds the 400 ms" in warnings[0]
