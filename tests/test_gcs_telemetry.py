"""`gcs timing` (file and Zenoh) and `gcs monitor` against a scripted Zenoh publisher."""

from __future__ import annotations

import json
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from autopilot.core.outcome import MpcStatus, Source
from autopilot.links.telemetry import Telemetry, make_config
from autopilot.loop.deadline import CycleRecord, TimingMonitor
from gcs_cli.cli import main
from gcs_cli.exit_codes import ExitCode
from gcs_cli.monitor import MonitorView


def _report() -> dict:
    monitor = TimingMonitor(period_s=0.1, deadline_s=0.02)
    for i, response_s in enumerate((0.004, 0.006, 0.012, 0.025)):
        monitor.record(CycleRecord(release_jitter_s=1e-4, state_age_s=0.01, estimator_s=1e-4, ots_s=5e-4,
                                   mpc_s=response_s * 0.8, compute_s=response_s * 0.9, response_s=response_s,
                                   iterations=10 + i, solver_status=MpcStatus.SOLVED, source=Source.QP, fallback=None))
    return monitor.report(system_id=1, mode="realtime")


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_timing_from_file_prints_tables_and_histogram(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "report.json"
    path.write_text(json.dumps(_report()))
    assert main(["timing", "--file", str(path)]) == ExitCode.OK
    out = capsys.readouterr().out
    assert "Timing report" in out and "response-time histogram" in out and "20-30 ms" in out
    assert main(["timing", "--file", str(path), "--json"]) == ExitCode.OK
    assert json.loads(capsys.readouterr().out)["misses"] == 1


@pytest.mark.parametrize("content,problem", [(None, "cannot read"), ("{", "not JSON"),
                                             ('{"cycles": 1}', "missing period_ms")])
def test_timing_file_problems_are_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                               content: str | None, problem: str) -> None:
    path = tmp_path / "report.json"
    if content is not None:
        path.write_text(content)
    assert main(["timing", "--file", str(path)]) == ExitCode.USAGE
    assert problem in capsys.readouterr().err


class _Publisher:
    """A stand-in autopilot session: listens on loopback and publishes every 50 ms until stopped."""

    def __init__(self) -> None:
        self.endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
        self.telemetry = Telemetry(make_config(listen=[self.endpoint]), 1, "autopilot")
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        report = _report()
        while not self.stop.wait(0.05):  # the publishing rate, not a synchronisation
            self.telemetry.publish("state", {"time_s": 1.0, "x_m": 1.25, "y_m": -0.5, "theta_rad": 0.0123,
                                             "vx_m_s": 0.0, "vy_m_s": 0.0, "mode": "OFFBOARD", "stale": False})
            self.telemetry.publish("target", {"reference_x_m": 5.0, "reference_y_m": 5.0, "gamma": 1.5,
                                              "mode": "OFFBOARD"})
            self.telemetry.publish("d_hat", {"d_hat": [0.0] * 4 + [0.125, -0.25, 0.0, 0.0]})
            self.telemetry.publish("cycle", {"mpc_ms": 3.25, "response_ms": 4.0, "status": "solved",
                                             "fallback": None})
            self.telemetry.publish("timing", report)


@pytest.fixture
def publisher() -> Iterator[_Publisher]:
    pub = _Publisher()
    pub.thread.start()
    try:
        yield pub
    finally:
        pub.stop.set()
        pub.thread.join(timeout=5.0)
        pub.telemetry.close()


def test_timing_live_from_zenoh(publisher: _Publisher, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["timing", "--json", "--zenoh-connect", publisher.endpoint, "--wait", "5"]) == ExitCode.OK
    assert json.loads(capsys.readouterr().out)["cycles"] == 4


def test_timing_without_publisher_times_out(capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
    assert main(["timing", "--zenoh-connect", endpoint, "--wait", "0.3"]) == ExitCode.TIMED_OUT
    assert "no timing report" in capsys.readouterr().err


def test_monitor_shows_state_target_and_who_is_alive(publisher: _Publisher,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["monitor", "--zenoh-connect", publisher.endpoint, "--duration", "1.5"]) == ExitCode.OK
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert "alive autopilot, gcs-" in last
    assert "x 1.250 m, y -0.500 m" in last and "x 5.000 m, y 5.000 m" in last and "MPC 3.25 ms" in last
    assert "misses 1 in 4 cycles" in last


def test_monitor_view_counts_bad_samples_and_tracks_tokens() -> None:
    view = MonitorView(3)
    view.on_sample("tethered/3/state", b"not json", 0.0)
    view.on_sample("tethered/3/events", b'{"text": "target accepted"}', 0.0)
    view.on_alive("tethered/3/alive/vehicle-sim", True)
    view.on_alive("tethered/3/alive/autopilot", True)
    view.on_alive("tethered/3/alive/autopilot", False)
    rows = dict(view.rows(1.0))
    assert view.bad_samples == 1 and rows["alive"] == "vehicle-sim" and rows["events"] == "target accepted"
    assert rows["state"].startswith("x - m") and "never" in rows["state"]
