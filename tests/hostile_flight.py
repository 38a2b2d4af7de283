"""One real-time flight through the ``tests.hostile_link`` relay, clean or flooded.

Shared by ``tests/test_hostile_mavlink.py`` (the acceptance counts) and
``benchmarks/hostile_flood.py`` (the compute figures, over longer flights).

Arrangement: vehicle-sim <-> relay <-> autopilot. The relay binds the port the
autopilot's ``--sim udpout:`` sends to, so its hostile frames reach the autopilot from the
one address that socket accepts (a ``udpout`` link drops datagrams from any other), and
reach the simulator from the address it serves as its autopilot. The ground-station port
is a server and takes them from a socket of the relay's own. Both kinds of flight run
through the relay; only a flooded one floods.

CPU: on 2 or more cores the autopilot is pinned to core 0 and the simulator and relay to
core 1, so the sender's CPU does not land on the measured loop.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path
from typing import Any

from autopilot.links.flight_log import read_flight_log
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.setpoints import encode_position_setpoint
from tests.procs import GroundStation, Ports, Program, free_port, programs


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
    setpoint = encode_position_setpoint(gs.mav, x_m, y_m)
    offboard = gs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                          6, 0, 0, 0, 0, 0)
    rec = gs.wait_for(lambda r: r.msg.get_type() == "COMMAND_ACK" and r.msg.command == M.MAV_CMD_DO_SET_MODE,
                      5.0, tick=lambda: (gs.send(setpoint), gs.send(offboard)))
    return None if rec is None else rec.msg


def fly(workdir: Path, *, flood: bool, flight_s: float, count: int, rate_hz: float, pool: int | None = None,
        target_m: tuple[float, float] = (2.0, 3.0), flight_log: bool = False) -> dict[str, Any]:
    """Fly to ``target_m`` for ``flight_s`` seconds; with ``flood``, ``count`` hostile datagrams per
    target at ``rate_hz`` (drawn from ``pool`` distinct ones) start once the target is accepted.

    Returns the relay's counts, the autopilot's report, the simulator's trajectory rows and
    its ignored/rejected counts, every program's stderr and which stayed alive; with
    ``flight_log``, also the autopilot's per-cycle records (``cycles``).
    """
    workdir.mkdir(parents=True)
    ports, relay_port = Ports(), free_port()
    out = {"relay": workdir / "relay.json", "report": workdir / "report.json", "log": workdir / "truth.csv"}
    count = count if flood else 0
    with programs(workdir) as start:
        relay = start("relay", "tests.hostile_link", "--listen", str(relay_port), "--sim", str(ports.sim),
                      "--gcs", str(ports.gcs), "--count", str(count), "--pool", str(pool or count),
                      "--rate", str(rate_hz), "--json", str(out["relay"]))
        _pin(relay, 1)
        assert _wait_text(relay, "ready", 180.0), relay.stderr()  # it draws the frames first (CPU-bound)
        sim = start("vehicle-sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{ports.sim}", "--no-zenoh",
                    "--log", str(out["log"]))
        _pin(sim, 1)
        log_args = ["--flight-log", str(workdir / "flight.jsonl")] if flight_log else []
        ap = start("autopilot", "autopilot", "--sim", f"udpout:127.0.0.1:{relay_port}",
                   "--gcs", f"udpin:127.0.0.1:{ports.gcs}", "--no-zenoh", "--duration", str(flight_s),
                   "--report", str(out["report"]), *log_args)
        _pin(ap, 0)
        gs = GroundStation(ports.gcs)
        try:
            hb = gs.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == 1, 10.0,
                             tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)
            assert hb is not None, ap.stderr()
            ack = _goto(gs, *target_m)
            assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            if flood:
                relay.signal(signal.SIGUSR1)
            assert ap.wait(flight_s + 30.0) == 0, ap.stderr()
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
    result = {"relay": json.loads(out["relay"].read_text()), "report": json.loads(out["report"].read_text()),
              "rows": rows, "stderr": stderr, "alive": alive,
              "sim_ignored": json.loads(match.group(1)), "sim_rejected": json.loads(match.group(2))}
    if flight_log:
        result["cycles"] = read_flight_log(workdir / "flight.jsonl")[1]
    return result
