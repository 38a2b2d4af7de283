"""Hostile MAVLink during a real-time flight: 100,000 datagrams into each end of the simulator
link and into the autopilot's ground-station port, against an unloaded flight of the same plan
(the arrangement is in :mod:`tests.hostile_flight`).

What flies must not change: no crash, no non-finite command, every hostile frame counted
by reason, the vehicle at its target, no fallbacks or stale episodes that the clean flight
did not have, no more than 5 % of the state units handed to the autopilot lost in it beyond
the datagrams the kernel dropped from its full socket (read from ``/proc/net/udp``). What
the flood costs in time (compute, misses) moves with the machine's load, so it is measured
where there are enough cycles to resolve it, beside a clean flight in the same run:
``benchmarks/hostile_flood.py``; this test only prints it.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from tests.hostile_flight import fly

COUNT = 100_000  # hostile datagrams per target
RATE_HZ = 5000.0  # per target: about 250 kB/s of MAVLink, well within a UDP link
FLIGHT_S = 28.0
TARGET_M = (2.0, 3.0)
ARRIVAL_M = 0.1
SIM_RATE_HZ = 50.0  # vehicle-sim's real-time state rate (its default)


def _final_error_m(rows: list[dict[str, str]]) -> float:
    last = rows[-1]
    return math.hypot(float(last["x_m"]) - TARGET_M[0], float(last["y_m"]) - TARGET_M[1])


@pytest.mark.timeout(240)
def test_hostile_flood_on_every_port_changes_nothing_that_flies(tmp_path: Path) -> None:
    plan = {"flight_s": FLIGHT_S, "count": COUNT, "rate_hz": RATE_HZ, "target_m": TARGET_M}
    clean = fly(tmp_path / "clean", flood=False, **plan)
    loaded = fly(tmp_path / "flood", flood=True, **plan)
    relay, rep, rep_clean = loaded["relay"], loaded["report"], clean["report"]
    sent = {target: sum(kinds.values()) for target, kinds in relay["sent"].items()}
    non_finite_rows = sum(1 for row in loaded["rows"]
                          if not (math.isfinite(float(row["u1_n"])) and math.isfinite(float(row["u2_n"]))))
    p99_clean, p99_loaded = rep_clean["compute"]["p99"], rep["compute"]["p99"]
    errors = {"clean": _final_error_m(clean["rows"]), "flood": _final_error_m(loaded["rows"])}
    print(f"\nhostile flood: {sent} datagrams in {relay['flood_s']:.1f} s ({RATE_HZ:g}/s per target), by kind "
          f"{relay['sent']}")
    for name, run in (("clean", clean), ("flood", loaded)):
        report = run["report"]
        print(f"{name}: state units: simulated {round(report['sim_s'] * SIM_RATE_HZ) + 1} between the first and the "
              f"last received, relayed {run['relay']['units_down']}, received {report['state_units']}; datagrams "
              f"the kernel dropped from the autopilot's sockets {run['kernel_drops']}")
    print(f"autopilot rejected {rep['rejected_frames']}, setpoint refusals {rep['setpoint_refusals']}")
    print(f"vehicle-sim rejected {loaded['sim_rejected']}, ignored commands {loaded['sim_ignored']}")
    print(f"commands sniffed {relay['commands']} (non-finite {relay['non_finite_commands']}), trajectory rows "
          f"{len(loaded['rows'])} (non-finite thrust {non_finite_rows})")
    print(f"loaded vs clean: compute p99 {p99_loaded:.2f} vs {p99_clean:.2f} ms (x{p99_loaded / p99_clean:.2f}); "
          f"misses {rep['misses']} vs {rep_clean['misses']}; fallbacks {rep['fallbacks']} vs "
          f"{rep_clean['fallbacks']}; state units {rep['state_units']} vs {rep_clean['state_units']}; "
          f"final error {errors['flood'] * 100:.1f} vs {errors['clean'] * 100:.1f} cm")
    assert sent == {"autopilot_sim": COUNT, "sim": COUNT, "autopilot_gcs": COUNT}
    for run in (clean, loaded):
        assert all(run["alive"].values()), run["alive"]
        for name, text in run["stderr"].items():
            assert "Traceback" not in text, (name, text[-3000:])
    assert relay["non_finite_commands"] == 0 and relay["commands"] > 200
    assert non_finite_rows == 0
    # What flies: the same arrival, and nothing the clean flight did not need.
    assert max(errors.values()) < ARRIVAL_M, errors
    assert rep["fallbacks"] == rep_clean["fallbacks"] == {}, (rep["fallbacks"], rep_clean["fallbacks"])
    # State units lost in the autopilot: received against those the relay handed to its socket. Units the
    # simulator and the relay (sharing a core with the flood) fell behind on, on a loaded machine, are the
    # harness's, not the autopilot's: printed, not asserted. Under the flood the kernel drops datagrams
    # when the socket's buffer is full (the default buffer; a 1 MiB one queued 0.5 s of junk ahead of the
    # state and lost the vehicle), and how many depends on how promptly a shared core lets the autopilot
    # drain it: 14 of 1,188 state units with a CPU hog on both cores, 68 of 1,284 on a host running at half
    # its speed. That share is a timing figure (``benchmarks/hostile_flood.py``). Here the kernel's drops are
    # read from the autopilot's sockets; they are of any kind, so they bound the state units among them, and
    # the rest must reach the parser (the 5 % covers the units relayed after the autopilot's last cycle).
    for run in (clean, loaded):
        received, relayed, dropped = run["report"]["state_units"], run["relay"]["units_down"], run["kernel_drops"]
        assert received + dropped["sim"] >= 0.95 * relayed, (received, dropped, relayed)
    assert clean["report"]["state_units"] >= 0.95 * clean["relay"]["units_down"]
    # The autopilot keeps draining both links under 5,000 datagrams a second each: on this machine the kernel
    # dropped 2 % of the flood at the simulator link and 6 % at the ground port; a reader that skipped every
    # other period would lose half.
    for link, target in (("sim", "autopilot_sim"), ("gcs", "autopilot_gcs")):
        assert loaded["kernel_drops"][link] < 0.25 * sent[target], (link, loaded["kernel_drops"], sent)
    assert rep["stale_episodes"] == 0 and rep["sim_restarts"] == 0
    # Every kind of junk reached its parser and was counted by reason.
    rejected = rep["rejected_frames"]
    for side in ("sim", "gcs"):
        for reason in ("bad_prefix", "bad_crc", "truncated", "unknown_message"):
            assert rejected[side].get(reason, 0) > 0, (side, reason, rejected[side])
    assert rejected["state"].get("non_finite", 0) > 0
    # Every wrong-target frame that reached the ground port was refused as such (the kernel's drops there
    # are of any kind, so they bound the wrong-target frames that never arrived).
    assert (rejected["ground"].get("wrong_target", 0) + loaded["kernel_drops"]["gcs"]
            >= relay["sent"]["autopilot_gcs"]["wrong_target"]), (rejected["ground"], loaded["kernel_drops"])
    assert loaded["sim_ignored"].get("non_finite", 0) > 0
    assert sum(loaded["sim_rejected"].values()) > COUNT // 2
