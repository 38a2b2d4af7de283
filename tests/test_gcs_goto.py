"""`gcs goto` against the scripted autopilot on loopback, and its decision core alone."""

from __future__ import annotations

import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from fake_autopilot import FakeAutopilot, FakeVehicle, free_udp_port

from autopilot.wire import modes
from autopilot.wire.mavlink import mavlink2, new_mav
from autopilot.wire.modes import FlightMode
from gcs_cli.cli import main
from gcs_cli.exit_codes import ExitCode
from gcs_cli.goto import GotoOptions, GotoTracker

M = mavlink2
REPO = Path(__file__).resolve().parents[1]
FAST = ["--settle-s", "0.3", "--timeout", "10"]


def test_arrives_and_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot() as fa:
        code = main(["goto", "3", "-2", "--link", fa.endpoint, *FAST])
        assert fa.vehicle.reference == pytest.approx((3.0, -2.0))
        assert fa.vehicle.mode_changes == [FlightMode.OFFBOARD]
    out = capsys.readouterr().out
    assert code == ExitCode.OK
    assert "arrived at (3, -2) m" in out and "distance" in out  # plain progress lines, then arrival


def test_mode_command_is_retried_until_acknowledged() -> None:
    with FakeAutopilot(ignore_commands=1) as fa:
        assert main(["goto", "1", "1", "--link", fa.endpoint, *FAST]) == ExitCode.OK
        assert fa.commands_seen[:2] == [(M.MAV_CMD_DO_SET_MODE, 0), (M.MAV_CMD_DO_SET_MODE, 1)]


def test_refused_target_prints_the_reason_and_exits_3(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot() as fa:
        code = main(["goto", "12", "1", "--link", fa.endpoint, *FAST])
        assert fa.vehicle.reference == (0.0, 0.0) and fa.vehicle.mode is FlightMode.HOLD
    assert code == ExitCode.REFUSED
    assert "x = 12.0 m is outside |x| <= 10 m" in capsys.readouterr().err


def test_timeout_exits_4(capsys: pytest.CaptureFixture[str]) -> None:
    with FakeAutopilot(FakeVehicle(speed_m_s=0.2)) as fa:
        code = main(["goto", "5", "5", "--link", fa.endpoint, "--timeout", "1"])
    assert code == ExitCode.TIMED_OUT
    assert "timed out after 1 s" in capsys.readouterr().err


def test_no_vehicle_exits_5(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["goto", "1", "1", "--link", f"udpout:127.0.0.1:{free_udp_port()}", "--connect-timeout", "0.3"])
    assert code == ExitCode.NO_VEHICLE
    assert "no HEARTBEAT from system 1" in capsys.readouterr().err


def test_wrong_system_id_is_no_vehicle() -> None:
    with FakeAutopilot() as fa:
        assert main(["goto", "1", "1", "--link", fa.endpoint, "--instance", "1",
                     "--connect-timeout", "0.5"]) == ExitCode.NO_VEHICLE


@pytest.mark.parametrize("argv", [["goto", "nan", "1"], ["goto", "1"], ["goto", "1", "1", "--link", "udp:x:1"],
                                  ["goto", "1", "1", "--instance", "-1"], ["goto", "1", "1", "--tolerance", "0"]])
def test_bad_input_exits_2(argv: list[str]) -> None:
    assert main(argv) == ExitCode.USAGE


def test_stop_event_interrupts_in_process(capsys: pytest.CaptureFixture[str]) -> None:
    stop = threading.Event()
    with FakeAutopilot(FakeVehicle(speed_m_s=0.5)) as fa:
        waiter = threading.Thread(target=lambda: fa.vehicle.entered[FlightMode.OFFBOARD].wait(5.0) and stop.set())
        waiter.start()
        code = main(["goto", "5", "5", "--link", fa.endpoint], stop=stop)
        waiter.join(timeout=5.0)
    assert code == ExitCode.INTERRUPTED
    assert "setpoint stream stopped" in capsys.readouterr().err


def _read_until(proc: subprocess.Popen[bytes], needle: bytes, timeout_s: float) -> bytes:
    """stdout of ``proc`` until ``needle`` appears; fails after ``timeout_s``."""
    seen = b""
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while needle not in seen:
            left = deadline - time.monotonic()
            assert left > 0, f"no {needle!r} within {timeout_s} s; got {seen!r}"
            if sel.select(left):
                chunk = os.read(proc.stdout.fileno(), 4096)
                assert chunk, f"gcs exited before {needle!r}; got {seen!r}"
                seen += chunk
    return seen


def test_sigint_stops_streaming_and_the_vehicle_holds_the_target() -> None:
    with FakeAutopilot(FakeVehicle(speed_m_s=0.5)) as fa:
        proc = subprocess.Popen([sys.executable, "-m", "gcs_cli", "goto", "5", "5", "--link", fa.endpoint],
                                cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            _read_until(proc, b"mode OFFBOARD", timeout_s=10.0)
            proc.send_signal(signal.SIGINT)
            code = proc.wait(timeout=5.0)
            err = proc.stderr.read().decode()
        finally:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5.0)
        assert fa.vehicle.entered[FlightMode.HOLD].wait(timeout=2.0)  # the autopilot's stream-loss fallback
        assert fa.vehicle.reference == pytest.approx((5.0, 5.0))
    assert code == ExitCode.INTERRUPTED, err
    assert "interrupted" in err


# ---- the decision core, with hand-made messages and time --------------------------------
_MAV = new_mav(1, 1)


def _ack(result: int) -> mavlink2.MAVLink_message:
    return _MAV.command_ack_encode(M.MAV_CMD_DO_SET_MODE, result, 0, 0, 255, 190)


def _heartbeat(mode: FlightMode) -> mavlink2.MAVLink_message:
    return _MAV.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, modes.custom_mode(mode), 0)


def _position(x_m: float, y_m: float, speed_m_s: float = 0.0) -> mavlink2.MAVLink_message:
    return _MAV.local_position_ned_encode(0, x_m, 0.0, -y_m, speed_m_s, 0.0, 0.0)


def _accepted_tracker() -> GotoTracker:
    tracker = GotoTracker(GotoOptions((1.0, 2.0), settle_s=0.5), start_s=0.0)
    for t in (0.0, 0.1, 0.2):
        tracker.setpoint_sent(t)
    assert tracker.mode_due(0.2)
    tracker.mode_command.sent, tracker.mode_command.next_s = 1, 1.2
    tracker.on_message(_ack(M.MAV_RESULT_ACCEPTED), 0.25)
    return tracker


def test_arrival_needs_the_settle_time_at_low_speed() -> None:
    tracker = _accepted_tracker()
    tracker.on_message(_position(1.05, 2.0, speed_m_s=0.3), 0.3)  # inside the radius but moving
    tracker.on_message(_position(1.05, 2.0, speed_m_s=0.01), 0.4)
    assert tracker.verdict(0.8) is None
    assert tracker.verdict(0.9).code is ExitCode.OK
    tracker.on_message(_position(1.5, 2.0), 1.0)  # drifted out: the settle clock restarts
    assert tracker.verdict(1.4) is None


def test_leaving_offboard_after_acceptance_is_vehicle_lost() -> None:
    tracker = _accepted_tracker()
    tracker.on_message(_heartbeat(FlightMode.OFFBOARD), 0.3)
    assert tracker.verdict(0.3) is None
    tracker.on_message(_heartbeat(FlightMode.HOLD), 0.4)
    assert tracker.verdict(0.4).code is ExitCode.VEHICLE_LOST


def test_silent_vehicle_is_lost_and_denial_without_reason_is_refused() -> None:
    tracker = _accepted_tracker()
    assert tracker.verdict(3.1).code is ExitCode.VEHICLE_LOST
    denied = GotoTracker(GotoOptions((1.0, 2.0)), start_s=0.0)
    denied.mode_command.sent = 1
    denied.on_message(_ack(M.MAV_RESULT_DENIED), 0.3)
    assert denied.verdict(0.5) is None  # waiting for the STATUSTEXT that gives the reason
    assert "no reason given" in denied.verdict(0.8).message
