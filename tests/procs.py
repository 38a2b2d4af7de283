"""Test support: start the real programs, wait on sockets with bounded timeouts, kill by pid.

Nothing here sleeps to synchronise: every wait is a ``select`` or a poll with a deadline,
and every process started is killed (SIGKILL by pid) when the ``with`` block ends.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from autopilot.links.flight_log import read_flight_log
from autopilot.links.transport import MavlinkLink, Received, open_endpoint
from autopilot.wire.mavlink import mavlink2 as M
from autopilot.wire.setpoints import encode_position_setpoint
from autopilot.wire.signing import Signing

ROOT = Path(__file__).resolve().parent.parent


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A loopback port that was free a moment ago (UDP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Ports:
    """One vehicle's endpoints, on fresh ports, for the three programs."""

    sim: int = field(default_factory=free_port)
    gcs: int = field(default_factory=free_port)
    zenoh: int = field(default_factory=lambda: free_port(socket.SOCK_STREAM))

    @property
    def zenoh_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh}"

    def sim_args(self) -> list[str]:
        return ["--link", f"udpin:127.0.0.1:{self.sim}", "--zenoh-connect", self.zenoh_endpoint]

    def autopilot_args(self) -> list[str]:
        return ["--sim", f"udpout:127.0.0.1:{self.sim}", "--gcs", f"udpin:127.0.0.1:{self.gcs}",
                "--zenoh-listen", self.zenoh_endpoint]

    def gcs_args(self) -> list[str]:
        """For the gcs commands that speak MAVLink (goto, hold, status, param)."""
        return ["--link", f"udpout:127.0.0.1:{self.gcs}"]


class Program:
    """A started program; its stdout and stderr go to files under ``workdir``."""

    def __init__(self, name: str, args: list[str], workdir: Path) -> None:
        self.name = name
        self.stdout_path = workdir / f"{name}.out"
        self.stderr_path = workdir / f"{name}.err"
        with self.stdout_path.open("wb") as out, self.stderr_path.open("wb") as err:
            self.popen = subprocess.Popen([sys.executable, "-m", *args], cwd=ROOT, stdout=out, stderr=err,
                                          stdin=subprocess.DEVNULL)
        self.pid = self.popen.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors="replace")

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def signal(self, signum: int) -> None:
        if self.popen.poll() is None:
            os.kill(self.pid, signum)

    def wait(self, timeout_s: float) -> int:
        """Exit code; raises ``subprocess.TimeoutExpired`` if it is still running."""
        return self.popen.wait(timeout=timeout_s)

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGINT, then wait (bounded) for a clean exit; SIGKILL by pid if it does not come."""
        self.signal(signal.SIGINT)
        try:
            return self.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.kill()
            raise

    def kill(self) -> None:
        if self.popen.poll() is None:
            os.kill(self.pid, signal.SIGKILL)
            self.popen.wait(timeout=5)


@contextlib.contextmanager
def programs(workdir: Path) -> Iterator[Callable[..., Program]]:
    """``start(name, *args)`` starts ``python -m args...``; all are killed by pid on exit."""
    started: list[Program] = []

    def start(name: str, *args: str) -> Program:
        prog = Program(name, list(args), workdir)
        started.append(prog)
        return prog

    try:
        yield start
    finally:
        for prog in started:
            prog.kill()


class GroundStation:
    """A scripted pymavlink ground station on the autopilot's udpin server port."""

    def __init__(self, port: int, system_id: int = 255, component_id: int = 190,
                 signing: Signing | None = None) -> None:
        self.link = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), system_id, component_id,
                                signing=signing)
        self.mav = self.link.mav
        self.seen: list[Received] = []
        self._unread: list[Received] = []  # polled but not yet offered to a predicate

    def send(self, msg) -> None:  # noqa: ANN001 - any pymavlink message
        self.link.send(msg)

    def wait_for(self, predicate: Callable[[Received], bool], timeout_s: float,
                 tick: Callable[[], None] | None = None, tick_s: float = 0.1) -> Received | None:
        """The first message satisfying ``predicate`` within ``timeout_s``; ``tick`` runs every ``tick_s``."""
        deadline = time.monotonic() + timeout_s
        next_tick = 0.0
        while self._unread:
            rec = self._unread.pop(0)
            if predicate(rec):
                return rec
        while (now := time.monotonic()) < deadline:
            if tick is not None and now >= next_tick:
                tick()
                next_tick = now + tick_s
            wait = min(deadline - now, max(0.0, next_tick - now) if tick is not None else deadline - now)
            ready, _, _ = select.select([self.link.fileno()], [], [], wait)
            if ready:
                batch = self.link.poll()
                self.seen.extend(batch)
                for i, rec in enumerate(batch):
                    if predicate(rec):
                        self._unread.extend(batch[i + 1:])
                        return rec
        return None

    def heartbeat(self, system_id: int = 1, timeout_s: float = 10.0) -> Received | None:
        """The vehicle's first HEARTBEAT, sending ours every 0.5 s so the autopilot learns this station."""
        return self.wait_for(lambda r: r.msg.get_type() == "HEARTBEAT" and r.msg.get_srcSystem() == system_id,
                             timeout_s, tick=lambda: self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 0)), tick_s=0.5)

    def setpoint(self, x_m: float, y_m: float, system_id: int = 1):  # noqa: ANN201 - a pymavlink message
        """A position-only SET_POSITION_TARGET_LOCAL_NED for planar (x, y-up)."""
        return encode_position_setpoint(self.mav, x_m, y_m, target_system=system_id)

    def offboard(self, system_id: int = 1):  # noqa: ANN201 - a pymavlink message
        """COMMAND_LONG DO_SET_MODE to PX4 OFFBOARD."""
        return self.mav.command_long_encode(system_id, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)

    def goto(self, x_m: float, y_m: float, system_id: int = 1, timeout_s: float = 5.0) -> Received | None:
        """Stream the setpoint (north x, up y) and ask for OFFBOARD; returns the COMMAND_ACK (or None).

        The stream stops with the ACK, so the autopilot then falls back to HOLD at that setpoint.
        """
        self.send(self.setpoint(x_m, y_m, system_id))
        return self.wait_for(lambda r: r.msg.get_type() == "COMMAND_ACK" and r.msg.command == M.MAV_CMD_DO_SET_MODE,
                             timeout_s, tick=lambda: (self.send(self.setpoint(x_m, y_m, system_id)),
                                                      self.send(self.offboard(system_id))))

    def close(self) -> None:
        self.link.close()


def lockstep_flight(workdir: Path, target_m: tuple[float, float], duration_s: float,
                    *autopilot_args: str) -> tuple[dict, dict]:
    """Fly ``target_m`` in lockstep for ``duration_s`` simulated seconds; returns (report, flight-log columns).

    The autopilot starts first and is put in OFFBOARD before the simulator exists, so the
    flight starts at simulated time 0 with that target.
    """
    ports, report, flight = Ports(), workdir / "report.json", workdir / "flight.jsonl"
    with programs(workdir) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--lockstep", "--no-zenoh",
                   "--report", str(report), "--flight-log", str(flight), *autopilot_args)
        gs = GroundStation(ports.gcs)
        try:
            assert gs.heartbeat() is not None, ap.stderr()
            ack = gs.goto(*target_m)
            assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--lockstep", "--no-zenoh",
                        "--duration", f"{duration_s:.1f}")
            assert sim.wait(timeout_s=120) == 0, sim.stderr()
        finally:
            gs.close()
        assert ap.stop() == 0, ap.stderr()
    return json.loads(report.read_text()), read_flight_log(flight)[1]
