"""The installed console scripts, run as a user runs them: vehicle-sim, autopilot, gcs goto 5 5."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
INSTANCE = "9"  # the documented offsets, so a SITL a developer runs on instance 0 is not disturbed


def _script(name: str) -> str:
    path = BIN / name
    assert path.exists(), f"console script {name} is not installed next to {sys.executable}"
    return str(path)


def test_console_scripts_fly_to_5_5_and_report(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    started: list[subprocess.Popen[bytes]] = []
    try:
        for args in ([_script("vehicle-sim"), "--instance", INSTANCE],
                     [_script("autopilot"), "--instance", INSTANCE, "--report", str(report)]):
            started.append(subprocess.Popen(args, cwd=tmp_path, stdin=subprocess.DEVNULL,
                                            stdout=subprocess.PIPE, stderr=subprocess.PIPE))
        goto = subprocess.run([_script("gcs"), "goto", "5", "5", "--instance", INSTANCE, "--connect-timeout", "20"],
                              cwd=tmp_path, capture_output=True, text=True, timeout=90)
        assert goto.returncode == 0, goto.stdout + goto.stderr
        assert "arrived at (5, 5)" in goto.stdout
        refused = subprocess.run([_script("gcs"), "goto", "12", "0", "--instance", INSTANCE],
                                 cwd=tmp_path, capture_output=True, text=True, timeout=60)
        assert refused.returncode == 3, refused.stdout + refused.stderr
        assert "x = 12 m at the target is outside |x| <= 9.9 m" in refused.stdout + refused.stderr
        autopilot = started[1]
        autopilot.send_signal(signal.SIGINT)
        out, err = autopilot.communicate(timeout=20)
        assert autopilot.returncode == 0, err.decode()
        assert "Timing report" in out.decode()
    finally:
        for proc in started:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
    rep = json.loads(report.read_text())
    assert rep["cycles"] > 30 and rep["deadline_ms"] == 20.0  # misses: tests/test_autopilot_sitl.py
    assert rep["setpoint_refusals"] == 0  # the refusal came from target selection, not decoding
