"""The autopilot's .tlog as mavlogdump.py reads it: each message once, one sequence per direction, flushed."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil

from autopilot.wire.mavlink import mavlink2 as M
from tests.procs import GroundStation, Ports, programs

MAVLOGDUMP = Path(sys.executable).parent / "mavlogdump.py"


def dump(path: Path, types: str, source_system: int) -> list[dict]:
    """``mavlogdump.py --format json`` of ``path``: one dict per message."""
    out = subprocess.run([sys.executable, str(MAVLOGDUMP), "--format", "json", "--types", types,
                          "--source-system", str(source_system), str(path)],
                         capture_output=True, text=True, timeout=60, check=True).stdout
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def test_a_60_s_flight_tlog_has_each_stream_once_at_its_rate(tmp_path: Path) -> None:
    ports, tlog, tlog_sim = Ports(), tmp_path / "gcs.tlog", tmp_path / "sim.tlog"
    with programs(tmp_path) as start:
        # three ground-station links, as by default: every outgoing message must still be recorded once
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh",
                   "--gcs", f"udpout:127.0.0.1:{ports.gcs + 1}", "--gcs", f"udpout:127.0.0.1:{ports.gcs + 2}",
                   "--tlog", str(tlog), "--tlog-sim", str(tlog_sim))
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(2.0, 3.0)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--no-zenoh",
                        "--duration", "60")
            assert sim.wait(timeout_s=120) == 0, sim.stderr()
        finally:
            gs.close()
        ap.signal(signal.SIGKILL)  # no clean close: what was flushed must read
        ap.wait(timeout_s=10)
    msgs = dump(tlog, "ATTITUDE,HEARTBEAT", 1)
    # Streams follow the vehicle's clock: simulated time in lockstep, which ATTITUDE carries in time_boot_ms.
    att_s = np.array([m["data"]["time_boot_ms"] for m in msgs if m["meta"]["type"] == "ATTITUDE"]) * 1e-3
    # Heartbeats between the first and the last ATTITUDE: before the simulator's first state unit the
    # autopilot beats on the wall clock, and a slow start (a loaded machine) adds beats there.
    kinds = [m["meta"]["type"] for m in msgs]
    first, last = kinds.index("ATTITUDE"), len(kinds) - 1 - kinds[::-1].index("ATTITUDE")
    beats = kinds[first:last].count("HEARTBEAT")
    span_s = att_s[-1] - att_s[0]
    assert span_s > 50.0 and len(att_s) == pytest.approx(10 * span_s, abs=2)  # 10 Hz, each once (not 30)
    att_gaps = np.diff(att_s)
    assert np.median(att_gaps) == pytest.approx(0.1, abs=0.01) and att_gaps.min() > 0.05  # no copies
    assert beats == pytest.approx(span_s, abs=4)  # 1 Hz (a mode change sends one at once)
    reader = mavutil.mavlink_connection(str(tlog))
    seqs = []
    while (msg := reader.recv_match(blocking=False)) is not None:
        if msg.get_srcSystem() == 1:
            seqs.append(msg.get_seq())
    steps = [(b - a) % 256 for a, b in zip(seqs, seqs[1:], strict=False)]
    assert len(seqs) > 100 and set(steps) == {1}  # one sequence stream
    sim_units = dump(tlog_sim, "ODOMETRY", 1)
    commands = dump(tlog_sim, "HIL_ACTUATOR_CONTROLS", 1)
    assert len(sim_units) >= 590 and len(commands) >= 590  # 60 s of 10 Hz lockstep, both directions
