"""The three programs as separate processes: a lockstep flight and a real-time flight.

Usage: ``python benchmarks/sitl_flight.py [--json PATH] [--duration-s 60] [--only lockstep|realtime]``

(a) Lockstep: ``vehicle-sim --lockstep`` and ``autopilot --lockstep`` fly 60 simulated
    seconds: (5, 5) from the start, (-5, 8) at 20 s and (0, 0) at 40 s of simulated time,
    switched by a scripted ground station that follows simulated time on Zenoh. Figures:
    ``realtime_factor`` (target >= 30) and ``state_to_command_ms`` p50/p99 (state unit
    received to command sent, autopilot side; target p99 <= 3 ms).
(b) Real time: the same three targets, flown by ``gcs goto`` processes, 60 s of wall
    time. Figures: ``misses`` (target 0), ``release_jitter_ms`` p99 (target <= 2 ms),
    ``compute_ms`` p99.

Every process is started on fresh loopback ports and killed by pid at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from autopilot.links.flight_log import read_flight_log  # noqa: E402
from autopilot.links.telemetry import make_config  # noqa: E402
from autopilot.links.transport import MavlinkLink, open_endpoint  # noqa: E402
from autopilot.wire.mavlink import mavlink2 as M  # noqa: E402
from autopilot.wire.zenoh_keys import key  # noqa: E402

TARGETS = ((0.0, (5.0, 5.0)), (20.0, (-5.0, 8.0)), (40.0, (0.0, 0.0)))
POSITION_ONLY = 0b0000_1101_1111_1000


def _port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Procs:
    """Started programs, all killed by pid on exit."""

    def __init__(self, workdir: Path) -> None:
        self.workdir = workdir
        self.started: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        with (self.workdir / f"{name}.err").open("wb") as err, (self.workdir / f"{name}.out").open("wb") as out:
            proc = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=out, stderr=err,
                                    stdin=subprocess.DEVNULL)
        self.started.append(proc)
        return proc

    def __enter__(self) -> _Procs:
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self.started:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


def _stop(proc: subprocess.Popen[bytes], timeout_s: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    proc.wait(timeout=timeout_s)


def _setpoint(link: MavlinkLink, x_m: float, y_m: float) -> None:
    link.send(link.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                            x_m, 0.0, -y_m, 0, 0, 0, 0, 0, 0, 0, 0))


def lockstep_flight(workdir: Path, duration_s: float) -> dict[str, Any]:
    sim_port, gcs_port, z_port = _port(), _port(), _port(socket.SOCK_STREAM)
    zenoh_ep = f"tcp/127.0.0.1:{z_port}"
    report = workdir / "lockstep-report.json"
    flight_log = workdir / "lockstep-flight.jsonl"
    sim_time = {"s": 0.0}
    seen = threading.Event()

    def on_state(sample: zenoh.Sample) -> None:
        sim_time["s"] = json.loads(sample.payload.to_bytes())["time_s"]
        seen.set()

    with _Procs(workdir) as procs:
        ap = procs.start("ap-lockstep", "autopilot", "--lockstep", "--sim", f"udpout:127.0.0.1:{sim_port}",
                         "--gcs", f"udpin:127.0.0.1:{gcs_port}", "--zenoh-listen", zenoh_ep,
                         "--report", str(report), "--flight-log", str(flight_log), "--quiet")
        session = zenoh.open(make_config(connect=[zenoh_ep]))
        sub = session.declare_subscriber(key(1, "state"), on_state)
        gcs = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{gcs_port}"), 255, 190)
        try:
            # Offboard towards the first target before the simulator exists, so the flight
            # starts at simulated time 0 with that target.
            deadline = time.monotonic() + 20.0
            acked = False
            while not acked and time.monotonic() < deadline:
                _setpoint(gcs, *TARGETS[0][1])
                gcs.send(gcs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                     M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
                end = time.monotonic() + 0.1
                while (left := end - time.monotonic()) > 0 and not acked:
                    if select.select([gcs.fileno()], [], [], left)[0]:
                        acked = any(r.msg.get_type() == "COMMAND_ACK" and r.msg.result == M.MAV_RESULT_ACCEPTED
                                    for r in gcs.poll())
            if not acked:
                raise RuntimeError("the autopilot never accepted OFFBOARD; see " + str(workdir))
            wall0 = time.monotonic()
            sim = procs.start("sim-lockstep", "vehicle_sim", "--lockstep", "--link", f"udpin:127.0.0.1:{sim_port}",
                              "--no-zenoh", "--duration", str(duration_s))
            switched: list[tuple[float, tuple[float, float]]] = []
            index = 0
            while sim.poll() is None and time.monotonic() - wall0 < 600:
                while index + 1 < len(TARGETS) and sim_time["s"] >= TARGETS[index + 1][0]:
                    index += 1
                    switched.append((sim_time["s"], TARGETS[index][1]))
                _setpoint(gcs, *TARGETS[index][1])
                seen.wait(0.02)
                seen.clear()
            sim.wait(timeout=30)
        finally:
            gcs.close()
            sub.undeclare()
            session.close()
        _stop(ap)
    rep = json.loads(report.read_text())
    _, log = read_flight_log(flight_log)
    ends = [t for t, _ in switched] + [float(log["time_s"][-1]) + 1.0]
    errors = []
    for end_s, (_, target) in zip(ends, TARGETS, strict=False):
        last = np.flatnonzero(log["time_s"] < end_s)[-1]
        errors.append(float(np.hypot(*(log["state"][last, :2] - np.array(target)))))
    return {
        "arrival_error_m": [round(e, 4) for e in errors],
        "realtime_factor": rep["realtime_factor"], "sim_s": rep["sim_s"], "cycles": rep["cycles"],
        "misses": rep["misses"], "state_to_command_ms": {k: rep["response"][k] for k in ("p50", "p99", "max")},
        "compute_ms": {k: rep["compute"][k] for k in ("p50", "p99", "max")},
        "target_switches_sim_s": [round(t, 2) for t, _ in switched],
    }


def realtime_flight(workdir: Path, duration_s: float, extra_args: tuple[str, ...] = ()) -> dict[str, Any]:
    sim_port, gcs_port, z_port = _port(), _port(), _port(socket.SOCK_STREAM)
    report = workdir / "realtime-report.json"
    gcs_args = ["--link", f"udpout:127.0.0.1:{gcs_port}", "--connect-timeout", "20"]
    arrivals: list[dict[str, Any]] = []
    with _Procs(workdir) as procs:
        sim = procs.start("sim-rt", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--no-zenoh")
        ap = procs.start("ap-rt", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs",
                         f"udpin:127.0.0.1:{gcs_port}", "--zenoh-listen", f"tcp/127.0.0.1:{z_port}",
                         "--report", str(report), "--duration", str(duration_s), "--quiet", *extra_args)
        t0 = time.monotonic()
        for _, (x, y) in TARGETS:
            start = time.monotonic()
            goto = procs.start(f"goto-{x:g}-{y:g}", "gcs_cli", "goto", str(x), str(y), *gcs_args)
            code = goto.wait(timeout=60)
            arrivals.append({"target_m": [x, y], "exit_code": code, "seconds": round(time.monotonic() - start, 2)})
        ap.wait(timeout=duration_s + 30 - (time.monotonic() - t0))
        _stop(sim)
    rep = json.loads(report.read_text())
    return {
        "misses": rep["misses"], "cycles": rep["cycles"], "slips": rep["slips"],
        "release_jitter_ms": {k: rep["release_jitter"][k] for k in ("p50", "p99", "max")},
        "compute_ms": {k: rep["compute"][k] for k in ("p50", "p99", "max")},
        "response_ms": {k: rep["response"][k] for k in ("p50", "p99", "max")},
        "gotos": arrivals,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--duration-s", type=float, default=60.0, help="length of each flight")
    parser.add_argument("--only", choices=("lockstep", "realtime"), default=None)
    parser.add_argument("--rt-priority", type=int, default=None,
                        help="also fly the real-time flight with autopilot --rt-priority PRIO (SCHED_FIFO)")
    args = parser.parse_args(argv)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="sitl-bench-") as tmp:
        workdir = Path(tmp)
        if args.only in (None, "lockstep"):
            results["lockstep"] = lockstep_flight(workdir, args.duration_s)
        if args.only in (None, "realtime"):
            results["realtime"] = realtime_flight(workdir, args.duration_s)
            if args.rt_priority is not None:
                results["realtime_fifo"] = realtime_flight(workdir, args.duration_s,
                                                           ("--rt-priority", str(args.rt_priority)))
    table = Table(title="SITL flight, three processes")
    table.add_column("flight")
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_column("target")
    if "lockstep" in results:
        ls = results["lockstep"]
        table.add_row("lockstep", "realtime_factor", f"{ls['realtime_factor']:.1f}", ">= 30")
        table.add_row("", "state_to_command_ms p50 / p99",
                      f"{ls['state_to_command_ms']['p50']:.3f} / {ls['state_to_command_ms']['p99']:.3f}", "p99 <= 3")
        table.add_row("", "misses", str(ls["misses"]), "")
        table.add_row("", "error before each switch (m)", ", ".join(f"{e:.3f}" for e in ls["arrival_error_m"]), "")
    for name in ("realtime", "realtime_fifo"):
        if name not in results:
            continue
        rt = results[name]
        table.add_row("real time" if name == "realtime" else "real time, SCHED_FIFO", "misses", str(rt["misses"]),
                      "0")
        table.add_row("", "release_jitter_ms p50 / p99",
                      f"{rt['release_jitter_ms']['p50']:.3f} / {rt['release_jitter_ms']['p99']:.3f}", "p99 <= 2")
        table.add_row("", "compute_ms p50 / p99", f"{rt['compute_ms']['p50']:.3f} / {rt['compute_ms']['p99']:.3f}", "")
        table.add_row("", "gotos (exit code, s)",
                      ", ".join(f"{g['exit_code']}/{g['seconds']}" for g in rt["gotos"]), "0 each")
    Console().print(table)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
