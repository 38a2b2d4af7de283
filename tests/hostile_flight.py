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


def _udp_drops(pid: int) -> dict[tuple[int, int], int]:
    """The kernel's drop count for each of ``pid``'s UDP sockets, keyed by (local port, remote port).

    A datagram the kernel drops because the socket's buffer is full never reaches the parser, so
    the counts by reason can only be checked against what arrived. ``/proc/net/udp`` holds the
    count only while the socket is open: poll it while the process runs.
    """
    inodes = set()
    try:
        fds = os.listdir(f"/proc/{pid}/fd")
    except OSError:
        return {}
    for fd in fds:
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    drops = {}
    with open("/proc/net/udp") as fh:
        next(fh)  # sl local rem st tx:rx tr:when retrnsmt uid timeout inode ref pointer drops
        for line in fh:
            fields = line.split()
            if fields[9] in inodes:
                local, remote = (int(addr.split(":")[1], 16) for addr in fields[1:3])
                drops[(local, remote)] = int(fields[12])
    return drops


def _wait_counting_drops(ap: Program, timeout_s: float, gcs_port: int, sim_port: int) -> tuple[int, dict[str, int]]:
    """Wait for the autopilot to exit; its return code and the kernel drops on its two links."""
    deadline, drops = time.monotonic() + timeout_s, {"sim": 0, "gcs": 0}
    while True:
        for (local, remote), n in _udp_drops(ap.pid).items():  # counters only grow while a socket lives
            if local == gcs_port:
                drops["gcs"] = max(drops["gcs"], n)
            elif remote == sim_port:
                drops["sim"] = max(drops["sim"], n)
        try:
            return ap.wait(min(0.2, max(deadline - time.monotonic(), 0.01))), drops
        except subprocess.TimeoutExpired:
            if time.monotonic() > deadline:
                raise


def fly(workdir: Path, *, flood: bool, flight_s: float, count: int, rate_hz: float, pool: int | None = None,
        target_m: tuple[float, float] = (2.0, 3.0), flight_log: bool = False) -> dict[str, Any]:
    """Fly to ``target_m`` for ``flight_s`` seconds; with ``flood``, ``count`` hostile datagrams per
    target at ``rate_hz`` (drawn from ``pool`` distinct ones) start once the target is accepted.

    Returns the relay's counts, the autopilot's report, the datagrams the kernel dropped from
    the autopilot's sockets (``kernel_drops``, by link), the simulator's trajectory rows and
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
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(*target_m)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            if flood:
                relay.signal(signal.SIGUSR1)
            code, kernel_drops = _wait_counting_drops(ap, flight_s + 30.0, ports.gcs, relay_port)
            assert code == 0, ap.stderr()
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
              "kernel_drops": kernel_drops, "rows": rows, "stderr": stderr, "alive": alive,
              "sim_ignored": json.loads(match.group(1)), "sim_rejected": json.loads(match.group(2))}
    if flight_log:
        result["cycles"] = read_flight_log(workdir / "flight.jsonl")[1]
    return result
