"""Standard ground stations beside `gcs`: MAVSDK's offboard API flies it, MAVProxy sees it move."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from autopilot.wire import frames, modes
from tests.procs import ROOT, Ports, free_port, programs


def test_mavsdk_offboard_api_flies_the_vehicle(tmp_path: Path) -> None:
    ports, offboard_port = Ports(), free_port()
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh",
                   "--gcs", f"udpout:127.0.0.1:{offboard_port}")
        run = subprocess.run([sys.executable, str(ROOT / "tests/interop/mavsdk_offboard.py"),
                              f"udpin://127.0.0.1:{offboard_port}", "3", "-4"],
                             capture_output=True, text=True, timeout=90, cwd=tmp_path)
        assert run.returncode == 0, run.stdout + run.stderr + ap.stderr()
        assert "flight mode OFFBOARD" in run.stdout
        assert "arrived" in run.stdout
        assert ap.popen.poll() is None  # MAVSDK's chatter (message intervals, params...) broke nothing


def test_mavproxy_sees_the_vehicle_move_while_gcs_flies_it(tmp_path: Path) -> None:
    ports, qgc_port = Ports(), free_port()
    tlog = tmp_path / "mavproxy.tlog"
    with programs(tmp_path) as start:
        start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh")
        start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh",
              "--gcs", f"udpout:127.0.0.1:{qgc_port}")
        proxy = subprocess.Popen([sys.executable, str(Path(sys.executable).parent / "mavproxy.py"),
                                  f"--master=udpin:127.0.0.1:{qgc_port}", "--non-interactive",
                                  f"--logfile={tlog}", f"--state-basedir={tmp_path}"],
                                 cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT)
        try:
            goto = start("gcs", "gcs_cli", "goto", "2", "3", *ports.gcs_args())
            assert goto.wait(timeout_s=60) == 0, goto.stdout() + goto.stderr()
        finally:
            proxy.kill()
            out = proxy.communicate(timeout=10)[0].decode(errors="replace")
    assert "Detected vehicle 1:1" in out, out
    reader = mavutil.mavlink_connection(str(tlog))
    positions, offboard_seen = [], False
    while (msg := reader.recv_match(type=["LOCAL_POSITION_NED", "HEARTBEAT"])) is not None:
        if msg.get_type() == "LOCAL_POSITION_NED":
            positions.append((msg.x, -msg.z))
        elif msg.get_srcSystem() == 1:
            offboard_seen |= modes.mode_from_heartbeat(msg.custom_mode) is modes.FlightMode.OFFBOARD
    assert offboard_seen
    assert len(positions) > 20
    assert np.hypot(*np.subtract(positions[-1], (2.0, 3.0))) < 0.1
    assert np.hypot(*np.subtract(positions[0], (2.0, 3.0))) > 3.0


def test_mavsdk_mission_plugin_uploads_and_flies_a_mission(tmp_path: Path) -> None:
    ports, api_port = Ports(), free_port()
    home = frames.Home()
    with programs(tmp_path) as start:
        ap = start("autopilot", "autopilot", *ports.autopilot_args(), "--no-zenoh", "--lockstep",
                   "--gcs", f"udpout:127.0.0.1:{api_port}")
        sim = start("vehicle-sim", "vehicle_sim", *ports.sim_args(), "--no-zenoh", "--lockstep")
        run = subprocess.run([sys.executable, str(ROOT / "tests/interop/mavsdk_mission.py"),
                              f"udpin://127.0.0.1:{api_port}", str(home.lat_deg), str(home.lon_deg), str(home.alt_m),
                              "2", "2", "-1", "3"],
                             capture_output=True, text=True, timeout=120, cwd=tmp_path)
        assert run.returncode == 0, run.stdout + run.stderr + ap.stderr()
        assert "downloaded 2 items, same: True" in run.stdout
        assert "mission finished" in run.stdout
        assert "mission item 0 reached" in ap.stderr() and "mission item 1 reached" in ap.stderr()
        assert ap.stderr().index("mission item 0 reached") < ap.stderr().index("mission item 1 reached")
        assert sim.popen.poll() is None
