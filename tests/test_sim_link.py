"""``python -m vehicle_sim`` against a scripted autopilot over real loopback UDP, in both modes.

Every wait is bounded; every process started here is killed by pid at the end.
"""

from __future__ import annotations

import json
import math
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.params import VehicleParams
from autopilot.wire.sim_link import StateAssembler, StateUnit, encode_actuator

REPO = Path(__file__).resolve().parents[1]
P = VehicleParams()
HOVER = P.hover_thrust_n


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimProcess:
    """One ``python -m vehicle_sim`` with its stdout and stderr in files."""

    def __init__(self, tmp: Path, name: str, port: int, *args: str, zenoh: bool = False) -> None:
        self.out, self.err = tmp / f"{name}.out", tmp / f"{name}.err"
        self.log = tmp / f"{name}.csv"
        cmd = [sys.executable, "-m", "vehicle_sim", "--link", f"udpin:127.0.0.1:{port}", "--log", str(self.log),
               *([] if zenoh else ["--no-zenoh"]), *args]
        with self.out.open("w") as out, self.err.open("w") as err:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err)

    def wait(self, timeout_s: float = 15.0) -> int:
        return self.proc.wait(timeout=timeout_s)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=5.0)

    def rows(self) -> list[dict[str, float]]:
        lines = self.log.read_text().splitlines()
        header = lines[0].split(",")
        return [dict(zip(header, map(float, line.split(",")), strict=False)) for line in lines[1:]]


@pytest.fixture
def start_sim(tmp_path: Path) -> Iterator[Callable[..., SimProcess]]:
    started: list[SimProcess] = []

    def start(name: str, port: int, *args: str, zenoh: bool = False) -> SimProcess:
        sim = SimProcess(tmp_path, name, port, *args, zenoh=zenoh)
        started.append(sim)
        return sim

    yield start
    for sim in started:
        sim.kill()


class Peer:
    """A scripted autopilot: a ``udpout`` MAVLink client that assembles state units."""

    def __init__(self, port: int) -> None:
        self.link = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 1, 1)
        self.assembler = StateAssembler()
        self.sources: set[tuple[int, int, str]] = set()

    def close(self) -> None:
        self.link.close()

    def heartbeat(self) -> None:
        self.link.send(self.link.mav.heartbeat_encode(2, 12, 0, 0, 4))

    def next_unit(self, timeout_s: float = 5.0, keep_alive: bool = True) -> StateUnit | None:
        """The next complete state unit, sending a heartbeat every 0.1 s while none comes (registers us)."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            ready, _, _ = select.select([self.link.fileno()], [], [], min(left, 0.1))
            if not ready:
                if keep_alive:
                    self.heartbeat()
                continue
            for r in self.link.poll():
                self.sources.add((r.msg.get_srcSystem(), r.msg.get_srcComponent(), r.msg.get_type()))
                unit = self.assembler.add(r.msg)
                if unit is not None:
                    return unit
        return None

    def answer(self, unit: StateUnit, thrust_n: np.ndarray, lockstep: bool) -> None:
        self.link.send(encode_actuator(self.link.mav, unit.time_usec, thrust_n, P.thrust_limit_n, lockstep))


def _pd_law(unit: StateUnit) -> np.ndarray:
    """A deterministic, stabilising-enough answer: climb gently, level the body."""
    x = unit.state
    diff = 0.5 * P.inertia_kg_m2 * (-16.0 * x[2] - 8.0 * x[6])
    return np.array([HOVER + 0.2 - diff, HOVER + 0.2 + diff])


def _serve(peer: Peer, sim: SimProcess, law: Callable[[StateUnit], np.ndarray | None], lockstep: bool,
           timeout_s: float = 20.0) -> list[StateUnit]:
    """Answer units with ``law`` (None: stay silent) until the simulator exits; returns the units seen."""
    units: list[StateUnit] = []
    deadline = time.monotonic() + timeout_s
    while sim.proc.poll() is None and time.monotonic() < deadline:
        unit = peer.next_unit(timeout_s=0.5)
        if unit is None:
            continue
        units.append(unit)
        thrust = law(unit)
        if thrust is not None:
            peer.answer(unit, thrust, lockstep)
    return units


def test_real_time_round_trip(start_sim: Callable[..., SimProcess]) -> None:
    port = _free_port()
    sim = start_sim("rt", port, "--instance", "2", "--duration", "1.5")
    peer = Peer(port)
    try:
        units, walls = [], []
        while (unit := peer.next_unit(timeout_s=1.0)) is not None:
            units.append(unit)
            walls.append(time.monotonic())
            peer.answer(unit, np.array([HOVER + 0.5, HOVER + 0.5]), lockstep=False)
    finally:
        peer.close()
    assert sim.wait() == 0
    times = [u.time_usec for u in units]
    assert all(t % 20_000 == 0 for t in times) and times == sorted(set(times))
    assert len(units) > 50
    assert (times[-1] - times[0]) * 1e-6 / (walls[-1] - walls[0]) == pytest.approx(1.0, abs=0.1)  # wall clock
    assert {(3, 200, "HEARTBEAT"), (3, 200, "ODOMETRY")} <= peer.sources  # instance 2: system id 3
    rows = sim.rows()
    commanded = [r for r in rows if r["failsafe"] == 0.0]
    assert commanded and all(r["u1_n"] == pytest.approx(HOVER + 0.5, abs=1e-5) for r in commanded)
    assert rows[-1]["y_m"] > 0.1 and rows[-1]["time_usec"] == 1_500_000
    assert "commands received" in sim.out.read_text()


def test_lockstep_runs_with_the_same_seed_are_byte_identical(start_sim: Callable[..., SimProcess]) -> None:
    logs = []
    for run in range(2):
        port = _free_port()
        sim = start_sim(f"ls{run}", port, "--lockstep", "--duration", "3", "--seed", "11",
                        "--gust-std-n", "0.3", "--noise-std", "0.01", "0.01", "0.02", "0.02",
                        "--drop-down", "0.1", "--drop-up", "0.1")
        peer = Peer(port)
        try:
            units = _serve(peer, sim, _pd_law, lockstep=True)
        finally:
            peer.close()
        assert sim.wait() == 0
        seen = sorted({u.time_usec for u in units})  # the last unit may be lost: nobody re-sends it
        assert seen == [k * 100_000 for k in range(len(seen))] and len(seen) >= 30
        logs.append(sim.log.read_bytes())
    assert logs[0] == logs[1]
    rows = [line.split(",") for line in logs[0].decode().splitlines()[1:]]
    assert len(rows) == 31 and {r[-1] for r in rows[1:]} == {"0"}  # answered every period, no failsafe
    assert float(rows[-1][2]) != 0.0  # the vehicle moved


def test_real_time_failsafe_engages_within_its_timeout_then_clears(start_sim: Callable[..., SimProcess]) -> None:
    port = _free_port()
    sim = start_sim("fs", port, "--duration", "3")
    peer = Peer(port)
    hold = np.array([HOVER + 0.1, HOVER + 0.1])
    answered: list[int] = []

    def law(unit: StateUnit) -> np.ndarray | None:
        if 1_000_000 <= unit.time_usec < 2_000_000:
            return None  # silent for 1 s of simulated time
        answered.append(unit.time_usec)
        return hold

    try:
        _serve(peer, sim, law, lockstep=False)
    finally:
        peer.close()
    assert sim.wait() == 0
    rows = sim.rows()
    last_answered_s = max(t for t in answered if t < 1_000_000) * 1e-6
    engaged_s = min(r["time_usec"] for r in rows if r["time_usec"] > 0.5e6 and r["failsafe"] == 1.0) * 1e-6
    assert 0.5 <= engaged_s - last_answered_s <= 0.56
    assert all(r["failsafe"] == 0.0 for r in rows if r["time_usec"] >= 2.1e6)
    assert "1 failsafe engagement(s)" in sim.out.read_text()
    err = sim.err.read_text()
    assert "failsafe (attitude hold at hover thrust) engaged" in err and "resumed" in err


def test_lockstep_recovers_when_the_autopilot_dies_and_another_starts(start_sim: Callable[..., SimProcess]) -> None:
    port = _free_port()
    sim = start_sim("restart", port, "--lockstep", "--duration", "3")
    first = Peer(port)
    try:
        while (unit := first.next_unit()) is not None and unit.time_usec < 1_000_000:
            first.answer(unit, _pd_law(unit), lockstep=True)
        assert unit is not None
        silent_since = time.monotonic()
        # The dead autopilot's socket still receives: re-sends of the same unit, then fresh failsafe units.
        while (unit2 := first.next_unit(keep_alive=False)) is not None and unit2.time_usec == unit.time_usec:
            pass
        free_run_after_s = time.monotonic() - silent_since
    finally:
        first.close()
    assert unit2 is not None and unit2.time_usec == unit.time_usec + 100_000
    assert 0.5 <= free_run_after_s <= 0.5 + 0.1 + 0.15  # failsafe timeout, then one control period
    second = Peer(port)
    try:
        _serve(second, sim, _pd_law, lockstep=True)
    finally:
        second.close()
    assert sim.wait() == 0
    assert "1 failsafe engagement(s)" in sim.out.read_text()
    rows = sim.rows()
    assert rows[-1]["time_usec"] == 3_000_000 and rows[-1]["failsafe"] == 0.0
    assert any(r["failsafe"] == 1.0 for r in rows if r["time_usec"] > 1e6)


@pytest.mark.parametrize("sig,mode", [(signal.SIGINT, []), (signal.SIGTERM, ["--lockstep"])])
def test_signals_stop_cleanly_with_a_summary(start_sim: Callable[..., SimProcess], sig: int, mode: list[str]) -> None:
    port = _free_port()
    sim = start_sim("sig", port, *mode)
    peer = Peer(port)
    try:
        unit = peer.next_unit()
        assert unit is not None
        peer.answer(unit, np.array([HOVER, HOVER]), lockstep=bool(mode))
        assert peer.next_unit() is not None
    finally:
        peer.close()
    sim.proc.send_signal(sig)
    assert sim.wait(timeout_s=5.0) == 0
    summary = sim.out.read_text().strip().splitlines()
    assert len(summary) == 1 and "real-time factor" in summary[0] and "commands received" in summary[0]


def test_truth_is_published_on_zenoh(start_sim: Callable[..., SimProcess]) -> None:
    import queue

    import zenoh

    from autopilot.links.telemetry import make_config

    zport = _free_port(socket.SOCK_STREAM)
    got: queue.Queue[dict] = queue.Queue()
    with zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{zport}"])) as session:
        sub = session.declare_subscriber("tethered/1/truth",
                                         lambda s: got.put(json.loads(s.payload.to_string())))
        port = _free_port()
        sim = start_sim("zenoh", port, "--duration", "4", "--zenoh-connect", f"tcp/127.0.0.1:{zport}", zenoh=True)
        payload = got.get(timeout=10.0)
        sim.kill()
        sub.undeclare()
    assert {"x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s", "theta_dot_rad_s",
            "time_s", "failsafe", "load_x_m", "load_y_m"} <= set(payload)
    assert payload["failsafe"] is True and math.isclose(payload["load_y_m"], -P.tether_length_m)
