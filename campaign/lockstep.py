"""Cross-check: fly a campaign flight as the three-process lockstep SITL and compare it with the in-process flight.

``vehicle-sim --lockstep`` and ``autopilot --lockstep`` are started on fresh loopback ports;
a scripted ground station puts the autopilot in OFFBOARD with the flight's target before
the simulator exists, so the flight starts at simulated time 0 with it (as the process
tests do). Lockstep can only reproduce what does not depend on wall time, so a flight
qualifies (:func:`lockstep_flight_spec`) when it starts at rest with one target at 0 s and
has no link delay or loss; it is then flown in-process with state units at the control
rate (lockstep emits one per period, so the noise generator is drawn the same number of
times). Both sides' truth is compared at every state unit (``vehicle-sim --log``).
Every process is killed by pid when the flight ends.
"""

from __future__ import annotations

import dataclasses
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from autopilot.core.outcome import MpcStatus, Source
from autopilot.links.flight_log import read_flight_log
from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.wire.mavlink import mavlink2 as M
from campaign.closed_loop import Flight, outcome
from campaign.spec import FlightSpec, TargetSpec

__all__ = ["CrossCheckError", "cross_check", "lockstep_flight_spec", "fly_lockstep"]

_POSITION_ONLY = 0b0000_1101_1111_1000  # SET_POSITION_TARGET_LOCAL_NED type_mask: x, y, z only
_ROOT = Path(__file__).resolve().parent.parent


class CrossCheckError(RuntimeError):
    """The lockstep SITL could not fly the flight (a program failed or did not answer in time)."""


def lockstep_flight_spec(spec: FlightSpec) -> FlightSpec:
    """``spec`` reduced to what lockstep reproduces: at rest, its first target at 0 s, no link faults, 10 Hz units.

    The target is rounded to float32, as the ground station's setpoint carries it.
    """
    xy = tuple(float(np.float32(v)) for v in spec.targets[0].xy_m)
    return dataclasses.replace(
        spec, start=(spec.start[0], spec.start[1], *([0.0] * 6)),
        targets=(TargetSpec(0.0, xy),), delay_up_s=0.0, delay_down_s=0.0, drop_up=0.0,
        drop_down=0.0, state_rate_hz=1.0 / spec.controller.dt_s)


def _port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml(table: str, values: dict[str, Any]) -> str:
    lines = [f"[{table}]"]
    for name, value in values.items():
        if isinstance(value, tuple):
            lines.append(f"{name} = [{', '.join(repr(float(v)) for v in value)}]")
        elif isinstance(value, bool):
            lines.append(f"{name} = {'true' if value else 'false'}")
        else:
            lines.append(f"{name} = {value!r}")
    return "\n".join(lines) + "\n"


def _wait_for(link: MavlinkLink, predicate: Any, timeout_s: float, tick: Any = None) -> Any:
    """The first message satisfying ``predicate`` within ``timeout_s``; ``tick()`` every 0.2 s."""
    deadline = time.monotonic() + timeout_s
    next_tick = 0.0
    while (now := time.monotonic()) < deadline:
        if tick is not None and now >= next_tick:
            tick()
            next_tick = now + 0.2
        ready, _, _ = select.select([link.fileno()], [], [], min(deadline, next_tick if tick else deadline) - now)
        if ready:
            for rec in link.poll():
                if predicate(rec.msg):
                    return rec.msg
    return None


def fly_lockstep(spec: FlightSpec, workdir: Path, timeout_s: float = 120.0) -> tuple[np.ndarray, float]:
    """Fly ``spec`` (see :func:`lockstep_flight_spec`) as three processes; returns (truth per unit, wall s).

    The truth array has the 8 states of every emitted unit (rows at ``k * dt``, k = 0, 1, ...);
    the autopilot's flight log is left in ``workdir / "flight.jsonl"``.
    """
    if spec.state_rate_hz * spec.controller.dt_s != 1.0 or spec.delay_up_s or spec.delay_down_s \
            or spec.drop_up or spec.drop_down or len(spec.targets) != 1 or any(spec.start[2:]):
        raise CrossCheckError("lockstep reproduces only lockstep_flight_spec() flights")
    sim_port, gcs_port = _port(), _port()
    (workdir / "truth.toml").write_text(_toml("vehicle", dataclasses.asdict(spec.truth)))
    (workdir / "belief.toml").write_text(_toml("vehicle", dataclasses.asdict(spec.belief))
                                         + _toml("controller", dataclasses.asdict(spec.controller)))
    log = workdir / "truth.csv"
    started: list[subprocess.Popen[bytes]] = []

    def start(name: str, *args: str) -> subprocess.Popen[bytes]:
        with (workdir / f"{name}.err").open("wb") as err:
            proc = subprocess.Popen([sys.executable, "-m", *args], cwd=_ROOT, stdout=subprocess.DEVNULL,
                                    stderr=err, stdin=subprocess.DEVNULL)
        started.append(proc)
        return proc

    gs = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{gcs_port}"), 255, 190)
    t0 = time.monotonic()
    try:
        ap = start("autopilot", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs",
                   f"udpin:127.0.0.1:{gcs_port}", "--lockstep", "--no-zenoh", "--params",
                   str(workdir / "belief.toml"), "--flight-log", str(workdir / "flight.jsonl"))
        heartbeat = _wait_for(gs, lambda m: m.get_type() == "HEARTBEAT", 20.0,
                              tick=lambda: gs.send(gs.mav.heartbeat_encode(6, 8, 0, 0, 0)))
        if heartbeat is None:
            raise CrossCheckError(f"no heartbeat from the autopilot: {(workdir / 'autopilot.err').read_text()}")
        x, y = spec.targets[0].xy_m

        def ask() -> None:
            gs.send(gs.mav.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, _POSITION_ONLY,
                                                                 x, 0.0, -y, 0, 0, 0, 0, 0, 0, 0, 0))
            gs.send(gs.mav.command_long_encode(1, 1, M.MAV_CMD_DO_SET_MODE, 0, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                                               6, 0, 0, 0, 0, 0))

        ack = _wait_for(gs, lambda m: m.get_type() == "COMMAND_ACK" and m.command == M.MAV_CMD_DO_SET_MODE, 10.0,
                        tick=ask)
        if ack is None or ack.result != M.MAV_RESULT_ACCEPTED:
            raise CrossCheckError(f"target ({x}, {y}) not accepted by the autopilot (ACK {ack})")
        noise = [repr(v) for v in spec.noise]
        sim = start("vehicle-sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--lockstep",
                    "--no-zenoh", "--params", str(workdir / "truth.toml"), "--seed", str(spec.seed),
                    "--start", repr(spec.start[0]), repr(spec.start[1]),
                    "--wind-n", repr(spec.wind_n[0]), repr(spec.wind_n[1]), "--gust-std-n", repr(spec.gust_std_n),
                    "--gust-tau-s", repr(spec.gust_tau_s), "--noise-std", *noise,
                    "--thruster-tau-s", repr(spec.thruster_tau_s), "--step-s", repr(spec.step_s),
                    "--control-period-s", repr(spec.controller.dt_s), "--duration", repr(spec.duration_s),
                    "--log", str(log))
        try:
            code = sim.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired as exc:
            raise CrossCheckError(f"vehicle-sim did not finish within {timeout_s} s") from exc
        if code != 0:
            raise CrossCheckError(f"vehicle-sim exited {code}: {(workdir / 'vehicle-sim.err').read_text()}")
        wall_s = time.monotonic() - t0
        ap.send_signal(signal.SIGINT)
        ap.wait(timeout=15)
    finally:
        gs.close()
        for proc in started:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
    rows = np.loadtxt(log, delimiter=",", skiprows=1, ndmin=2)
    return rows[:, 1:9], wall_s


def cross_check(spec: FlightSpec, workdir: Path | None = None) -> dict[str, Any]:
    """Fly :func:`lockstep_flight_spec` of ``spec`` both ways and compare.

    Returns both verdicts (the process side's from its truth at every unit, which is all
    its log has; ``in_process_verdict_sampled`` is ours judged the same way), the final and
    the largest truth difference, and the first cycle whose commands differ with each
    side's solve path and status there: that is where a difference comes from.
    """
    flight = lockstep_flight_spec(spec)
    with tempfile.TemporaryDirectory(prefix="campaign-lockstep-") as tmp:
        where = Path(workdir or tmp)
        process_truth, wall_s = fly_lockstep(flight, where)
        _, cycles = read_flight_log(where / "flight.jsonl")
    inproc = Flight(flight)
    row = inproc.run()
    trace = np.frombuffer(inproc.sim.trace, dtype=float).reshape(-1, 8)
    ours = trace[::round(flight.controller.dt_s / flight.step_s)]
    n = min(ours.shape[0], process_truth.shape[0])
    diff_m = np.hypot(ours[:n, 0] - process_truth[:n, 0], ours[:n, 1] - process_truth[:n, 1])
    sampled = dataclasses.replace(flight, step_s=flight.controller.dt_s)
    u_process = np.asarray(cycles["u_n"], dtype=float)
    results = inproc.recorder.results
    u_ours = np.array([r.u_n for r in results])
    m = min(len(u_process), len(u_ours))
    differing = np.flatnonzero(np.any(u_process[:m] != u_ours[:m], axis=1))
    first: dict[str, Any] | None = None
    if differing.size:
        k = int(differing[0])
        mine = results[k]
        first = {"cycle": k, "process_source": Source(cycles["source"][k]),
                 "process_status": MpcStatus(cycles["status"][k]),
                 "in_process_source": mine.source, "in_process_status": mine.status}
    return {"flight": spec.index, "verdict": row["verdict"],
            "process_verdict": outcome(sampled, process_truth[:n], results, 0, row["refusal"])["verdict"],
            "in_process_verdict_sampled": outcome(sampled, ours[:n], results, 0, row["refusal"])["verdict"],
            "final_diff_m": float(diff_m[n - 1]), "max_diff_m": float(np.max(diff_m)), "units": n,
            "cycles": m, "identical_cycles": m - int(differing.size), "first_difference": first,
            "lockstep_wall_s": wall_s}
