"""Soak: a real-time flight with a new random target every 10 s while a CPU hog spins on one core.

    python benchmarks/soak.py [--minutes M] [--seed S] [--json PATH] [--autopilot-arg ARG ...]

Starts vehicle-sim and autopilot on fresh loopback ports, and a busy-loop subprocess pinned
to the last core. It streams OFFBOARD setpoints at 10 Hz; once the autopilot has acknowledged
OFFBOARD and reports a position (start-up, at most 30 s; OFFBOARD is asked for again, and
the drop counted, whenever its HEARTBEAT shows another mode), every 10 s the target moves to a
point drawn uniformly (seeded ``numpy`` Generator) from the admissible box |x|, |y| <= 5 m.
A target is reached when LOCAL_POSITION_NED is within 0.1 m of it at the end of its 10 s.
Prints and (with --json) writes: targets reached, deadline misses, compute p99 (ms), the
autopilot's RSS growth (MB) between the end of the first window and the end of the run, and
the run's conditions (``benchmarks/machine.py``: CPU, steal and load; the machine is shared).
Every process it starts is stopped (SIGINT, then SIGKILL by pid) at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil
from machine import RunConditions  # benchmarks/machine.py

from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.modes import FlightMode, mode_from_heartbeat

ROOT = Path(__file__).resolve().parent.parent

TARGET_PERIOD_S = 10.0
STARTUP_LIMIT_S = 30.0  # bound on the programs' start-up, before the first window
BOX_M = 5.0
TOLERANCE_M = 0.1
POSITION_ONLY = 0b0000_1101_1111_1000


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(args: list[str], workdir: Path, name: str) -> subprocess.Popen:
    with (workdir / f"{name}.out").open("wb") as out, (workdir / f"{name}.err").open("wb") as err:
        return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdout=out, stderr=err, stdin=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5)


class Station:
    """Streams one setpoint at 10 Hz and keeps the latest position."""

    def __init__(self, port: int) -> None:
        self.link = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 255, 190)
        self.mav = self.link.mav
        self.position_m: tuple[float, float] | None = None
        self.mode: FlightMode | None = None  # the autopilot's, from its HEARTBEAT
        self.offboard_drops = 0  # times the autopilot left OFFBOARD after it had flown it
        self._next_s = 0.0

    def pump(self, target_m: tuple[float, float], until_s: float) -> None:
        while (now := time.monotonic()) < until_s:
            if now >= self._next_s:
                self._next_s = now + 0.1
                self.link.send(self.mav.set_position_target_local_ned_encode(
                    0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY, target_m[0], 0.0, -target_m[1],
                    0, 0, 0, 0, 0, 0, 0, 0))
                if self.mode is not FlightMode.OFFBOARD:  # as a companion computer would: ask again
                    self.link.send(self.mav.heartbeat_encode(6, 8, 0, 0, 0))
                    self.link.send(self.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
            ready, _, _ = select.select([self.link.fileno()], [], [], max(0.0, min(until_s, self._next_s) - now))
            if ready:
                for rec in self.link.poll():
                    msg = rec.msg
                    if msg.get_type() == "LOCAL_POSITION_NED":
                        self.position_m = (msg.x, -msg.z)
                    elif msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 1:
                        mode = mode_from_heartbeat(msg.custom_mode)
                        if self.mode is FlightMode.OFFBOARD and mode is not FlightMode.OFFBOARD:
                            self.offboard_drops += 1
                        self.mode = mode


def soak(minutes: float, seed: int, workdir: Path, autopilot_args: tuple[str, ...] = ()) -> dict:
    rng = np.random.default_rng(seed)
    sim_port, gcs_port = _free_port(), _free_port()
    zenoh = f"tcp/127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    report_path = workdir / "report.json"
    hog = _start(["-c", "while True: pass"], workdir, "hog")
    cores = os.cpu_count() or 1
    os.sched_setaffinity(hog.pid, {cores - 1})
    sim = _start(["-m", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--zenoh-connect", zenoh],
                 workdir, "vehicle-sim")
    ap = _start(["-m", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs", f"udpin:127.0.0.1:{gcs_port}",
                 "--zenoh-listen", zenoh, "--report", str(report_path), "--quiet", *autopilot_args], workdir,
                "autopilot")
    station = Station(gcs_port)
    windows = max(1, int(round(minutes * 60.0 / TARGET_PERIOD_S)))
    reached, errors_m, targets = 0, [], []
    rss_start_mb = rss_end_mb = math.nan
    try:
        proc = psutil.Process(ap.pid)
        ready_by_s = time.monotonic() + STARTUP_LIMIT_S  # the windows start once OFFBOARD flies
        while not (station.mode is FlightMode.OFFBOARD and station.position_m is not None):
            if time.monotonic() >= ready_by_s:
                raise RuntimeError(f"soak: no OFFBOARD flight within {STARTUP_LIMIT_S:g} s of start")
            station.pump((0.0, 0.0), time.monotonic() + 0.1)
        for k in range(windows):
            target = (float(rng.uniform(-BOX_M, BOX_M)), float(rng.uniform(-BOX_M, BOX_M)))
            targets.append(target)
            station.pump(target, time.monotonic() + TARGET_PERIOD_S)
            pos = station.position_m
            error = math.dist(pos, target) if pos is not None else math.inf
            errors_m.append(error)
            reached += error <= TOLERANCE_M
            if k == 0:
                rss_start_mb = proc.memory_info().rss / 2**20
        rss_end_mb = proc.memory_info().rss / 2**20
    finally:
        station.link.close()
        for p in (ap, sim, hog):
            _stop(p)
    report = json.loads(report_path.read_text())
    return {"minutes": minutes, "seed": seed, "targets": windows, "targets_reached": reached,
            "final_error_m_max": max(errors_m), "misses": report["misses"], "overruns": report["overruns"],
            "slips": report["slips"], "deadline_ms": report["deadline_ms"], "cycles": report["cycles"],
            "compute_ms": report["compute"], "response_ms": report["response"],
            "rss_start_mb": rss_start_mb, "rss_end_mb": rss_end_mb, "rss_growth_mb": rss_end_mb - rss_start_mb,
            "fallbacks": report["fallbacks"], "cpu_hog_core": cores - 1, "offboard_drops": station.offboard_drops,
            "windows": [{"target_m": t, "final_error_m": e} for t, e in zip(targets, errors_m, strict=False)]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0, help="flight length (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the target sequence (default 0)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--autopilot-arg", action="append", default=[], metavar="ARG",
                   help="pass ARG to the autopilot (repeatable), e.g. --autopilot-arg=--warm-lead-ms=0")
    args = p.parse_args(argv)
    if not args.minutes > 0:
        p.error("--minutes must be > 0")
    conditions = RunConditions()
    with tempfile.TemporaryDirectory(prefix="soak-") as tmp:
        result = soak(args.minutes, args.seed, Path(tmp), tuple(args.autopilot_arg))
    result["autopilot_args"] = args.autopilot_arg
    result["conditions"] = conditions.finish()
    print(f"soak {result['minutes']:g} min, seed {result['seed']}: targets reached {result['targets_reached']}/"
          f"{result['targets']} (worst final error {result['final_error_m_max']:.3f} m), misses {result['misses']} "
          f"at {result['deadline_ms']:g} ms (overruns {result['overruns']}, slips {result['slips']}), "
          f"compute p99 {result['compute_ms']['p99']:.2f} ms (max {result['compute_ms']['max']:.2f}), "
          f"response p99 {result['response_ms']['p99']:.2f} ms, cycles {result['cycles']}, "
          f"OFFBOARD drops {result['offboard_drops']}, fallbacks {result['fallbacks']}, RSS "
          f"{result['rss_start_mb']:.1f} -> {result['rss_end_mb']:.1f} MB (growth {result['rss_growth_mb']:+.2f} MB)")
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
