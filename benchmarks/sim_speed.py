"""How fast the simulator runs: simulated seconds per wall second.

(a) ``dynamics_rtf``: the truth core alone (``Simulator.advance``, then the truth read) at the default RK4 step,
    hover command held, 10 Hz chunks. Target >= 500.
(b) ``lockstep_rtf``: ``python -m vehicle_sim --lockstep`` over real loopback UDP against a
    scripted peer that answers every state unit at once, 10 Hz control. Measured by the
    peer from the first unit to the last. Target >= 100.

Usage: ``python benchmarks/sim_speed.py [--json PATH] [--lockstep-duration-s S]``.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.params import VehicleParams
from autopilot.wire.sim_link import StateAssembler, encode_actuator
from vehicle_sim.sim import DEFAULT_STEP_S, Simulator

REPO = Path(__file__).resolve().parents[1]
TARGETS = {"dynamics_rtf": 500.0, "lockstep_rtf": 100.0}


def dynamics_rtf(sim_seconds: float = 20.0, repeats: int = 3) -> float:
    """Best of ``repeats`` runs of ``sim_seconds`` of simulated flight."""
    params = VehicleParams()
    best = 0.0
    for _ in range(repeats):
        sim = Simulator(params, (0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0), np.random.default_rng(0))
        sim.set_command((params.hover_thrust_n, params.hover_thrust_n + 0.01))
        start = time.perf_counter()
        for _ in range(round(sim_seconds / 0.1)):
            sim.advance(0.1)
            sim.sample()  # the truth read each chunk, as the runner reads it (integration waits until then)
        best = max(best, sim_seconds / (time.perf_counter() - start))
    return best


def lockstep_rtf(duration_s: float = 60.0) -> float:
    """Simulated seconds per wall second of a lockstep run answered at once by a scripted peer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    params = VehicleParams()
    hover = np.full(2, params.hover_thrust_n)
    proc = subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--lockstep", "--no-zenoh", "--duration",
                             str(duration_s), "--link", f"udpin:127.0.0.1:{port}"],
                            cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    link = MavlinkLink(open_endpoint(f"udpout:127.0.0.1:{port}"), 1, 1)
    assembler = StateAssembler()
    first: tuple[float, int] | None = None
    last: tuple[float, int] | None = None
    deadline = time.monotonic() + 30.0 + duration_s
    try:
        while time.monotonic() < deadline and (last is None or last[1] < duration_s * 1e6):
            ready, _, _ = select.select([link.fileno()], [], [], 0.1)
            if not ready:
                if proc.poll() is not None:
                    break
                link.send(link.mav.heartbeat_encode(2, 12, 0, 0, 4))  # registers us with the simulator
                continue
            for received in link.poll():
                unit = assembler.add(received.msg)
                if unit is None:
                    continue
                link.send(encode_actuator(link.mav, unit.time_usec, hover, params.thrust_limit_n, lockstep=True))
                last = (time.perf_counter(), unit.time_usec)
                first = first or last
    finally:
        link.close()
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10.0)
    if first is None or last is None or last[0] <= first[0]:
        raise RuntimeError("the lockstep simulator never answered")
    return (last[1] - first[1]) * 1e-6 / (last[0] - first[0])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON here")
    parser.add_argument("--lockstep-duration-s", type=float, default=60.0, help="simulated length of run (b)")
    args = parser.parse_args(argv)
    results = {"dynamics_rtf": dynamics_rtf(), "lockstep_rtf": lockstep_rtf(args.lockstep_duration_s)}
    print(f"{'measure':<14} {'sim s / wall s':>15} {'target':>8}  ok")
    for name, value in results.items():
        target = TARGETS[name]
        print(f"{name:<14} {value:>15.1f} {target:>8.0f}  {'yes' if value >= target else 'NO'}")
    print(f"(default RK4 step {DEFAULT_STEP_S * 1e3:g} ms; lockstep control period 0.1 s)")
    if args.json:
        Path(args.json).write_text(json.dumps({**results, "step_s": DEFAULT_STEP_S, "control_period_s": 0.1},
                                              indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
