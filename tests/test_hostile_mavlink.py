"""Hostile MAVLink during a real-time flight: 100,000 datagrams into each end of the simulator
link and into the autopilot's ground-station port, against an unloaded flight of the same plan.

Arrangement: vehicle-sim <-> ``tests.hostile_link`` relay <-> autopilot. The relay binds the
port the autopilot's ``--sim udpout:`` sends to, so its hostile frames reach the autopilot
from the one address that socket accepts (a ``udpout`` link drops datagrams from any other),
and reach the simulator from the address it serves as its autopilot. The ground-station port
is a server and takes them from a socket of the relay's own. Both flights run through the
relay; only the loaded one floods.

CPU: on 2 or more cores the autopilot is pinned to core 0 and the simulator and relay to
core 1 in both flights, so the sender's CPU does not land on the measured loop.
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

from autopilot.sim_protocol import mavlink2 as M
from tests.procs import GroundStation, Ports, Program, free_port, programs

COUNT = 100_000  # hostile datagrams per target
RATE_HZ = 5000.0  # per target: about 250 kB/s of MAVLink, well within a UDP link
FLIGHT_S = 28.0
P99_MARGIN = 1.20
POSITION_ONLY = 0b0000_1101_1111_1000


def _pin(prog: Program, core: int) -> None:
    if (os.cpu_count() or 1) >= 2:
        os.sched_setaffinity(prog.pid, {core})


def _wait_text(prog: Program, words: str, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if words in prog.stdout():
            return True
        try:
            prog.wait(0.05)  # returns only if it died
        except subprocess.TimeoutExpired:
            continue
        return False
    return False


def _goto(gs: GroundStation, x_m: float, y_m: float) -> M.MAVLink_message | None:
    setpoint = gs.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                           x_m, 0.0, -y_m, 0, 0, 0, 0, 0, 0, 0, 0)
    offboard = gs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          6, 0, 0, 0, 0, 0)
    rec = gs.wait_for(lambda r: r.msg.get_type() == "COMMAND_ACK" and r.msg.command == M.MAV_CMD_DO_SET_MODE,
                      5.0, tick=lambda: (gs.send(setpoint), gs.send(offboard)))
    return None if rec is None else rec.msg


def _fly(workdir: Path, flood: bool) -> dict:
    """One real-time flight to (2, 3) through the relay; the counts and reports of every party."""
    workdir.mkdir()
    ports, relay_port = Ports(), free_port()
    out = {"relay": workdir / "relay.json", "report": workdir / "report.json", "log": workdir / "truth.csv"}
    with programs(workdir) as start:
        relay = start("relay", "tests.hostile_link", "--listen", str(relay_port), "--sim", str(ports.sim),
                      "--gcs", str(ports.gcs), "--count", str(COUNT), "--rate", str(RATE_HZ),
                      "--json", str(out["relay"]))
        _pin(relay, 1)
        assert _wait_text(relay, "ready", 10.0), relay.stderr()
        sim = start("vehicle-sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{ports.sim}", "--no-zenoh",
                    "--log", str(out["log"]))
        _pin(sim, 1)
        ap = start("autopilot", "autopilot", "--sim", f"udpout:127.0.0.1:{relay_port}",
                   "--gcs", f"udpin:127.0.0.1:{ports.gcs}", "--no-zenoh", "--duration", str(FLIGHT_S),
                   "--report", str(out["report"]))
        _pin(ap, 0)
        gs = GroundStation(ports.gcs)
        try:
            hb = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == 1, 10.0,
                             tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)
            assert hb is not None, ap.stderr()
            ack = _goto(gs, 2.0, 3.0)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            if flood:
                relay.signal(signal.SIGUSR1)
            assert ap.wait(FLIGHT_S + 30.0) == 0, ap.stderr()
        finally:
            gs.close()
        alive = {"relay": relay.popen.poll() is None, "vehicle-sim": sim.popen.poll() is None}
        assert relay.stop() == 0, relay.stderr()
        assert sim.stop() == 0, sim.stderr()
        stderr = {p.name: p.stderr() for p in (relay, sim, ap)}
        summary = sim.stdout()
    with out["log"].open() as fh:
        rows = list(csv.DictReader(fh))
    match = re.search(r"ignored commands (\{.*?\}); rejected frames (\{.*?\})", summary)
    assert match is not None, summary
    return {"relay": json.loads(out["relay"].read_text()), "report": json.loads(out["report"].read_text()),
            "rows": rows, "stderr": stderr, "alive": alive,
            "sim_ignored": json.loads(match.group(1)), "sim_rejected": json.loads(match.group(2))}


@pytest.mark.timeout(200)
def test_hostile_flood_on_every_port_changes_nothing_that_flies(tmp_path: Path) -> None:
    clean = _fly(tmp_path / "clean", flood=False)
    loaded = _fly(tmp_path / "flood", flood=True)
    relay, rep = loaded["relay"], loaded["report"]
    sent = {target: sum(kinds.values()) for target, kinds in relay["sent"].items()}
    non_finite_rows = sum(1 for row in loaded["rows"]
                          if not (math.isfinite(float(row["u1_n"])) and math.isfinite(float(row["u2_n"]))))
    p99_clean, p99_loaded = clean["report"]["compute"]["p99"], loaded["report"]["compute"]["p99"]
    print(f"\nhostile flood: {sent} datagrams in {relay['flood_s']:.1f} s ({RATE_HZ:g}/s per target), by kind "
          f"{relay['sent']}")
    print(f"autopilot rejected {rep['rejected_frames']}, setpoint refusals {rep['setpoint_refusals']}")
    print(f"vehicle-sim rejected {loaded['sim_rejected']}, ignored commands {loaded['sim_ignored']}")
    print(f"commands sniffed {relay['commands']} (non-finite {relay['non_finite_commands']}), trajectory rows "
          f"{len(loaded['rows'])} (non-finite thrust {non_finite_rows}); compute p99 {p99_loaded:.2f} ms loaded vs "
          f"{p99_clean:.2f} ms clean (x{p99_loaded / p99_clean:.2f}); misses {rep['misses']} vs "
          f"{clean['report']['misses']}; cycles {rep['cycles']} vs {clean['report']['cycles']}")
    assert sent == {"autopilot_sim": COUNT, "sim": COUNT, "autopilot_gcs": COUNT}
    for run in (clean, loaded):
        assert all(run["alive"].values()), run["alive"]
        for name, text in run["stderr"].items():
            assert "Traceback" not in text, (name, text[-3000:])
    assert relay["non_finite_commands"] == 0 and relay["commands"] > 200
    assert non_finite_rows == 0
    assert p99_loaded <= P99_MARGIN * p99_clean, (p99_loaded, p99_clean)
    rejected = rep["rejected_frames"]
    for side in ("sim", "gcs"):
        for reason in ("bad_prefix", "bad_crc", "truncated", "unknown_message"):
            assert rejected[side].get(reason, 0) > 0, (side, reason, rejected[side])
    assert rejected["state"].get("non_finite", 0) > 0
    assert rejected["ground"].get("wrong_target", 0) >= relay["sent"]["autopilot_gcs"]["wrong_target"]
    assert loaded["sim_ignored"].get("non_finite", 0) > 0
    assert sum(loaded["sim_rejected"].values()) > COUNT // 2
    assert rep["stale_episodes"] == 0 and rep["sim_restarts"] == 0
