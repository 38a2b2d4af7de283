"""A peer that dies (kill -9) and comes back: the survivors notice, hold on and recover.

Real time, real programs on fresh loopback ports; every wait is on Zenoh samples with a
deadline, and every process is killed by pid. Each test prints what it measured.
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path

from autopilot.links.telemetry import make_config
from autopilot.wire.mavlink import mavlink2 as M
from tests.procs import GroundStation, Ports, programs
from tests.zenoh_watch import Seen, Watch, event_has, topic_is

KILLS = 10
# Functional bounds only: each kill is reported and recovered within these waits. How fast (a killed
# simulator's closed port answers the next command with ICMP "port unreachable", so the autopilot
# normally knows within a period) moves with the machine's load; the tests print it, and the
# timeouts themselves are tested on a fake clock (tests/test_flight_loop.py, tests/test_sim_core.py).
FAILSAFE_S = 0.5  # vehicle-sim --failsafe-timeout-s default
ARRIVED_M = 0.1


def _closed_loop(s: Seen) -> bool:
    return s.topic == "cycle" and not s.data["source"].startswith("coast")


def _near(x_m: float, y_m: float, tol_m: float = ARRIVED_M):
    return lambda s: s.topic == "state" and math.hypot(s.data["x_m"] - x_m, s.data["y_m"] - y_m) <= tol_m


def _summary(name: str, values_s: list[float]) -> str:
    return f"{name} max {max(values_s) * 1e3:.0f} ms, median {statistics.median(values_s) * 1e3:.0f} ms"


def test_simulator_killed_ten_times_is_detected_and_control_resumes(tmp_path: Path) -> None:
    ports = Ports()
    detect, from_token, from_spawn = [], [], []
    with Watch(make_config(connect=[ports.zenoh_endpoint])) as watch, programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args())
        sim = start("vehicle-sim-0", "vehicle_sim", *ports.sim_args())
        assert watch.wait(_closed_loop, 20.0) is not None, ap.stderr()
        for i in range(1, KILLS + 1):
            mark = watch.mark()
            killed = time.monotonic()
            sim.kill()
            stale = watch.wait(event_has("state stale"), 2.0, mark)
            assert stale is not None, ap.stderr()
            detect.append(stale.t - killed)
            assert ap.popen.poll() is None, ap.stderr()

            mark = watch.mark()
            spawned = time.monotonic()
            sim = start(f"vehicle-sim-{i}", "vehicle_sim", *ports.sim_args())
            back = watch.wait(topic_is("alive/vehicle-sim"), 10.0, mark)  # declared before its first state unit
            restored = watch.wait(event_has("state restored"), 5.0, mark)
            assert back is not None and restored is not None, ap.stderr()
            control = watch.wait(lambda s, t_restored=restored.t: _closed_loop(s) and s.t >= t_restored, 2.0, mark)
            assert control is not None, ap.stderr()
            from_token.append(control.t - back.t)
            from_spawn.append(control.t - spawned)
        assert ap.popen.poll() is None, ap.stderr()
    print(f"\nsimulator killed {KILLS} times: stale {_summary('detected', detect)}; "
          f"closed loop again {_summary('after its token', from_token)} "
          f"({_summary('after its spawn', from_spawn)})")


def test_autopilot_killed_ten_times_trips_the_failsafe_and_the_restart_flies(tmp_path: Path) -> None:
    ports = Ports()
    engaged, cleared, arrived = [], [], []
    targets = [(0.3, 0.3), (0.0, 0.0)]
    with Watch(make_config(connect=[ports.zenoh_endpoint])) as watch, programs(tmp_path) as start:
        ap = start("autopilot-0", "autopilot", *ports.autopilot_args())
        start("vehicle-sim", "vehicle_sim", *ports.sim_args())
        assert watch.wait(lambda s: s.topic == "truth" and not s.data["failsafe"], 20.0) is not None, ap.stderr()
        for i in range(1, KILLS + 1):
            mark = watch.mark()
            killed = time.monotonic()
            ap.kill()
            on = watch.wait(lambda s: s.topic == "truth" and s.data["failsafe"], FAILSAFE_S + 1.0, mark)
            assert on is not None
            engaged.append(on.t - killed)

            mark = watch.mark()
            ap = start(f"autopilot-{i}", "autopilot", *ports.autopilot_args())
            spawned = time.monotonic()
            off = watch.wait(lambda s: s.topic == "truth" and not s.data["failsafe"], 10.0, mark)
            assert off is not None, ap.stderr()
            cleared.append(off.t - spawned)
            x_m, y_m = targets[i % 2]
            gs = GroundStation(ports.gcs)  # a fresh socket: no ACK of the previous autopilot waits in it
            try:
                ack = gs.goto(x_m, y_m)
                assert ack is not None and ack.msg.result == M.MAV_RESULT_ACCEPTED, ap.stderr()
            finally:
                gs.close()
            sent = time.monotonic()
            there = watch.wait(_near(x_m, y_m), 10.0, mark)
            assert there is not None, ap.stderr()
            arrived.append(there.t - sent)
    print(f"\nautopilot killed {KILLS} times: failsafe {_summary('engaged', engaged)}; "
          f"{_summary('cleared after the restart', cleared)}; {KILLS} gotos (0.42 m) "
          f"{_summary('arrived', arrived)}")


def test_killed_gcs_goto_leaves_the_vehicle_holding_its_target(tmp_path: Path) -> None:
    ports = Ports()
    with Watch(make_config(connect=[ports.zenoh_endpoint])) as watch, programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args())
        start("vehicle-sim", "vehicle_sim", *ports.sim_args())
        assert watch.wait(topic_is("state"), 20.0) is not None, ap.stderr()
        gcs = start("gcs", "gcs_cli", "goto", "5", "5", *ports.gcs_args())
        offboard = watch.wait(lambda s: s.topic == "state" and s.data["mode"] == "OFFBOARD", 10.0)
        assert offboard is not None, gcs.stdout() + gcs.stderr()
        underway = watch.wait(lambda s: s.topic == "state" and s.data["x_m"] >= 1.0, 10.0)
        assert underway is not None, ap.stderr()
        mark = watch.mark()
        killed = time.monotonic()
        gcs.kill()
        hold = watch.wait(lambda s: s.topic == "state" and s.data["mode"] == "HOLD", 2.0, mark)
        assert hold is not None, ap.stderr()
        there = watch.wait(lambda s: _near(5.0, 5.0)(s) and s.data["mode"] == "HOLD", 10.0, mark)
        assert there is not None, ap.stderr()
        target = watch.wait(topic_is("target"), 2.0, mark)
        assert target is not None and (target.data["reference_x_m"], target.data["reference_y_m"]) == (5.0, 5.0)
    print(f"\ngcs goto 5 5 killed at x = {underway.data['x_m']:.2f} m: HOLD after {(hold.t - killed) * 1e3:.0f} ms, "
          f"within {ARRIVED_M} m of (5, 5) after {there.t - killed:.1f} s")
