"""autopilot's command line: bad flags and files give one line naming the problem, and exit 2."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.procs import ROOT


@pytest.mark.parametrize("args,words", [
    (["--rt-priority", "100"], "--rt-priority 100 is outside 0..99"),
    (["--warm-lead-ms", "20"], "--warm-lead-ms 20 is outside 0..10 ms"),
    (["--bogus"], "unrecognized arguments: --bogus"),
    (["--instance", "-1"], "--instance -1 is outside 0..100"),
    (["--deadline-ms", "150"], "must be below the period"),
    (["--params", "/nonexistent/params.toml"], "cannot read parameter file"),
    (["--sim", "udp:127.0.0.1:1"], "must look like udpin:HOST:PORT"),
    (["--zenoh-config", "/nonexistent.json5"], "cannot load Zenoh config"),
])
def test_bad_flags_exit_2_with_one_line(args: list[str], words: str) -> None:
    run = subprocess.run([sys.executable, "-m", "autopilot", "--no-zenoh", *args] if "--zenoh-config" not in args
                         else [sys.executable, "-m", "autopilot", *args],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], run.stderr


def test_unknown_parameter_key_in_a_file_is_refused(tmp_path: Path) -> None:
    params = tmp_path / "p.toml"
    params.write_text("[controller]\nhorizon = 40\nhorizn = 41\n")
    run = subprocess.run([sys.executable, "-m", "autopilot", "--no-zenoh", "--params", str(params)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "unknown ControllerConfig key(s) horizn" in run.stderr, run.stderr


def _threads_at_banner(env_extra: dict[str, str]) -> int:
    """Threads of an ``autopilot --no-zenoh`` process once its banner is out (the loop is flying)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    proc = subprocess.Popen([sys.executable, "-m", "autopilot", "--no-zenoh", "--rt-priority", "0", "--duration", "5",
                             "--sim", "udpout:127.0.0.1:9"], cwd=ROOT, env={**env, **env_extra},
                            stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        assert proc.stderr.readline(), "no banner"  # bounded: --duration 5 ends the process
        return len(os.listdir(f"/proc/{proc.pid}/task"))
    finally:
        proc.kill()
        proc.wait(timeout=30)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="counts threads in /proc")
def test_the_autopilot_runs_one_blas_thread_unless_told_otherwise() -> None:
    assert _threads_at_banner({"OPENBLAS_NUM_THREADS": "2"}) > _threads_at_banner({})
