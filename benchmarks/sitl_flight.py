"""The three programs as separate processes, ours and a baseline tree side by side in one run.

Usage: ``python benchmarks/sitl_flight.py [--baseline TREE] [--json PATH] [--duration-s 60]
[--repeats 3] [--rt-priority 20] [--only lockstep|realtime]``

(a) Lockstep: ``vehicle-sim --lockstep`` and ``autopilot --lockstep`` fly 60 simulated
    seconds: (5, 5) from the start, (-5, 8) at 20 s and (0, 0) at 40 s of simulated time,
    switched by a scripted ground station that follows simulated time on Zenoh (so a ground
    station is attached and Zenoh is on). Figures: ``realtime_factor`` (target >= 100; simulated
    over wall time between the first and the latest state seen on Zenoh, measured here the
    same way for every tree) and ``state_to_command_ms``. Also flown with no ground station attached (the vehicle holds
    where it starts; Zenoh on, nobody subscribed): ``lockstep_no_gcs.realtime_factor``.
    The median of ``--repeats`` flights of each.
(b) Real time: the same three targets, flown by ``gcs goto`` processes, 60 s of wall time,
    with the autopilot's three default ground-station links (a ``udpin`` server that
    ``gcs`` uses, ``udpout`` to QGroundControl's and to the offboard API's port, each with
    a socket bound there). Figures: ``response_ms`` p50/p99/max (target p99 <= 1 ms, max
    <= 5 ms), ``misses`` (target 0), and the stages outside the controller (``receive``,
    ``send``, ``after_command``; ``compute`` is the controller). Ours is flown once more with
    ``--warm-lead-ms 0`` (no rehearsal and busy wait before the releases; sleep until each):
    ``realtime_no_warm_lead``.

``--baseline TREE`` flies the same flights with the programs of another checkout (for
example ``git worktree add /tmp/base 870ef0d``), interleaved with ours, and adds the
ratios. Both autopilots get the same ``--rt-priority``. Every process is started on fresh
loopback ports and killed by pid at the end.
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
from machine import RunConditions  # noqa: E402 - benchmarks/machine.py
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from autopilot.links.flight_log import read_flight_log  # noqa: E402
from autopilot.links.telemetry import make_config  # noqa: E402
from autopilot.links.transport import MavlinkLink, open_endpoint  # noqa: E402
from autopilot.wire.mavlink import mavlink2 as M  # noqa: E402
from autopilot.wire.zenoh_keys import key  # noqa: E402

TARGETS = ((0.0, (5.0, 5.0)), (20.0, (-5.0, 8.0)), (40.0, (0.0, 0.0)))
POSITION_ONLY = 0b0000_1101_1111_1000


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Procs:
    """Started programs of one tree, all killed by pid on exit."""

    def __init__(self, workdir: Path, tree: Path) -> None:
        self.workdir = workdir
        self.tree = tree
        self.started: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        with (self.workdir / f"{name}.err").open("wb") as err, (self.workdir / f"{name}.out").open("wb") as out:
            proc = subprocess.Popen([sys.executable, "-m", *args], cwd=self.tree, stdout=out, stderr=err,
                                    stdin=subprocess.DEVNULL)
        self.started.append(proc)
        return proc

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc: object) -> None:
        for proc in self.started:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)


def stop_program(proc: subprocess.Popen[bytes], timeout_s: float = 15.0) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
    proc.wait(timeout=timeout_s)


def _setpoint(link: MavlinkLink, x_m: float, y_m: float) -> None:
    link.send(link.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, POSITION_ONLY,
                                                            x_m, 0.0, -y_m, 0, 0, 0, 0, 0, 0, 0, 0))


def _stages(rep: dict[str, Any]) -> dict[str, dict[str, float] | None]:
    """p50/p99/max of each stage the report times (a baseline's report may lack the newer ones: None)."""
    out: dict[str, dict[str, float] | None] = {}
    for name in ("receive", "compute", "send", "after_command"):
        row = rep.get(name)
        out[name] = None if row is None or row["p50"] is None else {k: row[k] for k in ("p50", "p99", "max")}
    return out


def _offboard(gcs: MavlinkLink, target: tuple[float, float], workdir: Path) -> None:
    """Stream ``target`` and ask for OFFBOARD until the autopilot accepts."""
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        _setpoint(gcs, *target)
        gcs.send(gcs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                             M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0))
        end = time.monotonic() + 0.1
        while (left := end - time.monotonic()) > 0:
            if select.select([gcs.fileno()], [], [], left)[0] and any(
                    r.msg.get_type() == "COMMAND_ACK" and r.msg.result == M.MAV_RESULT_ACCEPTED for r in gcs.poll()):
                return
    raise RuntimeError("the autopilot never accepted OFFBOARD; see " + str(workdir))


def lockstep_flight(workdir: Path, tree: Path, duration_s: float, rt_priority: int,
                    with_gcs: bool = True, autopilot_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """One lockstep flight of ``tree``'s programs; with ``with_gcs`` a scripted ground station flies the targets."""
    sim_port, gcs_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    zenoh_ep = f"tcp/127.0.0.1:{z_port}"
    report = workdir / "lockstep-report.json"
    flight_log = workdir / "lockstep-flight.jsonl"
    sim_time = {"s": 0.0}
    seen = threading.Event()
    switched: list[tuple[float, tuple[float, float]]] = []
    stamps: list[tuple[float, float]] = []  # (wall s here, simulated s) of the first and the latest state

    def on_state(sample: zenoh.Sample) -> None:
        sim_time["s"] = t_s = json.loads(sample.payload.to_bytes())["time_s"]
        stamp = (time.monotonic(), t_s)
        if len(stamps) < 2:
            stamps.append(stamp)
        else:
            stamps[1] = stamp
        seen.set()

    with Procs(workdir, tree) as procs:
        ap = procs.start("ap-lockstep", "autopilot", "--lockstep", "--sim", f"udpout:127.0.0.1:{sim_port}",
                         "--gcs", f"udpin:127.0.0.1:{gcs_port}", "--zenoh-listen", zenoh_ep,
                         "--report", str(report), "--flight-log", str(flight_log), "--quiet",
                         "--rt-priority", str(rt_priority), *autopilot_args)
        session = zenoh.open(make_config(connect=[zenoh_ep]))
        sub = session.declare_subscriber(key(1, "state"), on_state)
        gcs = None
        try:
            if with_gcs:
                gcs = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{gcs_port}"), 255, 190)
                # Offboard towards the first target before the simulator exists, so the flight
                # starts at simulated time 0 with that target.
                _offboard(gcs, TARGETS[0][1], workdir)
            else:
                time.sleep(3.0)  # the autopilot's start-up (imports, controller set-up) before the simulator
            wall0 = time.monotonic()
            sim = procs.start("sim-lockstep", "vehicle_sim", "--lockstep", "--link", f"udpin:127.0.0.1:{sim_port}",
                              "--no-zenoh", "--duration", str(duration_s))
            index = 0
            while sim.poll() is None and time.monotonic() - wall0 < 600:
                if gcs is None:
                    sim.wait(timeout=600)
                    break
                while index + 1 < len(TARGETS) and sim_time["s"] >= TARGETS[index + 1][0]:
                    index += 1
                    switched.append((sim_time["s"], TARGETS[index][1]))
                _setpoint(gcs, *TARGETS[index][1])
                seen.wait(0.02)
                seen.clear()
            sim.wait(timeout=30)
        finally:
            if gcs is not None:
                gcs.close()
            sub.undeclare()
            session.close()
        stop_program(ap)
    rep = json.loads(report.read_text())
    (wall0_s, sim0_s), (wall1_s, sim1_s) = stamps[0], stamps[-1]
    out: dict[str, Any] = {
        # Measured here, the same way for every tree: simulated over wall time between the first
        # and the latest state published on Zenoh (start-up and wind-down left out).
        "realtime_factor": (sim1_s - sim0_s) / (wall1_s - wall0_s), "sim_s": sim1_s - sim0_s,
        "autopilot_realtime_factor": rep["realtime_factor"], "cycles": rep["cycles"],
        "misses": rep["misses"], "state_to_command_ms": {k: rep["response"][k] for k in ("p50", "p99", "max")},
        "stages_ms": _stages(rep), "shed": rep.get("shed"),
    }
    if with_gcs:
        _, log = read_flight_log(flight_log)
        ends = [t for t, _ in switched] + [float(log["time_s"][-1]) + 1.0]
        errors = []
        for end_s, (_, target) in zip(ends, TARGETS, strict=False):
            last = np.flatnonzero(log["time_s"] < end_s)[-1]
            errors.append(float(np.hypot(*(log["state"][last, :2] - np.array(target)))))
        out["arrival_error_m"] = [round(e, 4) for e in errors]
        out["target_switches_sim_s"] = [round(t, 2) for t, _ in switched]
    return out


def realtime_flight(workdir: Path, tree: Path, duration_s: float, rt_priority: int,
                    autopilot_args: tuple[str, ...] = ()) -> dict[str, Any]:
    """A real-time flight of ``tree``'s programs with three ground-station links, flown by ``gcs goto``."""
    sim_port, gcs_port, z_port = free_port(), free_port(), free_port(socket.SOCK_STREAM)
    report = workdir / "realtime-report.json"
    gcs_args = ["--link", f"udpout:127.0.0.1:{gcs_port}", "--connect-timeout", "20"]
    arrivals: list[dict[str, Any]] = []
    # What stands at the two udpout links' far ends: QGroundControl's and the offboard API's sockets.
    sinks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    try:
        for sink in sinks:
            sink.bind(("127.0.0.1", 0))
        links = [f"udpin:127.0.0.1:{gcs_port}", *(f"udpout:127.0.0.1:{sink.getsockname()[1]}" for sink in sinks)]
        with Procs(workdir, tree) as procs:
            sim = procs.start("sim-rt", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--no-zenoh")
            ap = procs.start("ap-rt", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}",
                             *(arg for link in links for arg in ("--gcs", link)),
                             "--zenoh-listen", f"tcp/127.0.0.1:{z_port}", "--report", str(report),
                             "--duration", str(duration_s), "--quiet", "--rt-priority", str(rt_priority),
                             *autopilot_args)
            t0 = time.monotonic()
            for _, (x, y) in TARGETS:
                start = time.monotonic()
                goto = procs.start(f"goto-{x:g}-{y:g}", "gcs_cli", "goto", str(x), str(y), *gcs_args)
                code = goto.wait(timeout=60)
                arrivals.append({"target_m": [x, y], "exit_code": code,
                                 "seconds": round(time.monotonic() - start, 2)})
            ap.wait(timeout=duration_s + 30 - (time.monotonic() - t0))
            stop_program(sim)
    finally:
        for sink in sinks:
            sink.close()
    rep = json.loads(report.read_text())
    return {
        "misses": rep["misses"], "cycles": rep["cycles"], "slips": rep["slips"],
        "release_jitter_ms": {k: rep["release_jitter"][k] for k in ("p50", "p99", "max")},
        "compute_ms": {k: rep["compute"][k] for k in ("p50", "p99", "max")},
        "response_ms": {k: rep["response"][k] for k in ("p50", "p99", "max")},
        "stages_ms": _stages(rep), "shed": rep.get("shed"), "gcs_links": len(links),
        "gotos": arrivals,
    }


def _median_flight(flights: list[dict[str, Any]]) -> dict[str, Any]:
    """The flight with the median real-time factor, with every repeat's factor."""
    ordered = sorted(flights, key=lambda f: f["realtime_factor"])
    return {**ordered[len(ordered) // 2], "realtime_factor_repeats": [round(f["realtime_factor"], 2) for f in flights]}


def _ratio(ours: float | None, base: float | None) -> float | None:
    return None if ours in (None, 0) or base is None else round(base / ours, 2)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--duration-s", type=float, default=60.0, help="length of each flight")
    parser.add_argument("--repeats", type=int, default=3, help="lockstep flights of each kind (median)")
    parser.add_argument("--only", choices=("lockstep", "realtime"), default=None)
    parser.add_argument("--rt-priority", type=int, default=20, choices=range(1, 100), metavar="1..99",
                        help="autopilot --rt-priority (SCHED_FIFO) for every flight, ours and the baseline's")
    parser.add_argument("--baseline", type=Path, default=None, help="also fly this checkout's programs, interleaved")
    parser.add_argument("--ours-params", type=Path, default=None,
                        help="autopilot --params for our flights only (e.g. preset = \"paper\", the baseline's "
                             "controller, to compare the rest of the loop like for like)")
    args = parser.parse_args(argv)
    conditions = RunConditions()
    extra = {"ours": ("--params", str(args.ours_params.resolve())) if args.ours_params else (), "baseline": ()}
    trees = {"ours": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline is not None else {})}
    flown: dict[str, dict[str, Any]] = {name: {} for name in trees}
    with tempfile.TemporaryDirectory(prefix="sitl-bench-") as tmp:
        workdir = Path(tmp)
        if args.only in (None, "lockstep"):
            for kind, with_gcs in (("lockstep", True), ("lockstep_no_gcs", False)):
                runs: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
                for _ in range(args.repeats):
                    for name, tree in trees.items():
                        runs[name].append(lockstep_flight(workdir, tree, args.duration_s, args.rt_priority, with_gcs,
                                                                     extra[name]))
                for name in trees:
                    flown[name][kind] = _median_flight(runs[name])
        if args.only in (None, "realtime"):
            for name, tree in trees.items():
                flown[name]["realtime"] = realtime_flight(workdir, tree, args.duration_s, args.rt_priority,
                                                       extra[name])
            flown["ours"]["realtime_no_warm_lead"] = realtime_flight(
                workdir, ROOT, args.duration_s, args.rt_priority, (*extra["ours"], "--warm-lead-ms", "0"))
    results: dict[str, Any] = dict(flown["ours"])
    if args.ours_params is not None:
        results["ours_params"] = args.ours_params.read_text()
    if "baseline" in flown:
        base = flown["baseline"]
        results["baseline"] = {"tree": str(trees["baseline"]), **base}
        ratios: dict[str, Any] = {}
        for kind in ("lockstep", "lockstep_no_gcs"):
            if kind in base:
                ratios[f"{kind}.realtime_factor"] = round(results[kind]["realtime_factor"]
                                                          / base[kind]["realtime_factor"], 2)
        if "realtime" in base:
            for k in ("p50", "p99", "max"):
                ratios[f"realtime.response_ms.{k} (baseline / ours)"] = _ratio(
                    results["realtime"]["response_ms"][k], base["realtime"]["response_ms"][k])
        results["ratios"] = ratios
    _print_table(results, flown)
    if args.json is not None:
        results["conditions"] = conditions.finish()
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


def _fmt(row: dict[str, float] | None) -> str:
    return "-" if row is None else f"{row['p50']:.3f} / {row['p99']:.3f} / {row['max']:.3f}"


def _print_table(results: dict[str, Any], flown: dict[str, dict[str, Any]]) -> None:
    table = Table(title="SITL flight, three processes")
    table.add_column("flight")
    table.add_column("figure")
    for name in flown:
        table.add_column(name, justify="right")
    table.add_column("target")

    def row(kind: str, label: str, get: Any, target: str = "") -> None:
        if all(kind in f for f in flown.values()):
            table.add_row(kind, label, *(get(f[kind]) for f in flown.values()), target)

    row("lockstep", "real-time factor (gcs attached, Zenoh on)", lambda f: f"{f['realtime_factor']:.1f}", ">= 100")
    row("lockstep", "state to command p50 / p99 / max (ms)", lambda f: _fmt(f["state_to_command_ms"]))
    row("lockstep", "error before each switch (m)", lambda f: ", ".join(f"{e:.3f}" for e in f["arrival_error_m"]))
    row("lockstep", "misses", lambda f: str(f["misses"]))
    row("lockstep_no_gcs", "real-time factor (no gcs, Zenoh on)", lambda f: f"{f['realtime_factor']:.1f}")
    row("realtime", "response p50 / p99 / max (ms)", lambda f: _fmt(f["response_ms"]), "p99 <= 1, max <= 5")
    row("realtime", "misses / slips", lambda f: f"{f['misses']} / {f['slips']}", "0")
    row("realtime", "release jitter p50 / p99 / max (ms)", lambda f: _fmt(f["release_jitter_ms"]))
    for stage in ("receive", "compute", "send", "after_command"):
        row("realtime", f"{stage} p50 / p99 / max (ms)", lambda f, s=stage: _fmt(f["stages_ms"][s]))
    row("realtime", "after-command work shed", lambda f: json.dumps(f["shed"]) if f["shed"] is not None else "-")
    row("realtime", "gotos (exit code, s)", lambda f: ", ".join(f"{g['exit_code']}/{g['seconds']}" for g in f["gotos"]),
        "0 each")
    if "realtime_no_warm_lead" in results:
        cold = results["realtime_no_warm_lead"]
        table.add_row("realtime_no_warm_lead", "response p50 / p99 / max (ms)", _fmt(cold["response_ms"]),
                      *("" for _ in range(len(flown) - 1)))
        table.add_row("realtime_no_warm_lead", "release jitter p50 / p99 / max (ms)", _fmt(cold["release_jitter_ms"]),
                      *("" for _ in range(len(flown) - 1)))
    Console().print(table)
    for name, value in results.get("ratios", {}).items():
        print(f"ratio {name}: {value}")


if __name__ == "__main__":
    sys.exit(main())
