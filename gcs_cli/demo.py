"""``python -m gcs_cli.demo`` (``make demo``): fly the simulated vehicle to (5, 5), then show the timing report.

Starts ``vehicle-sim`` (real time) and ``autopilot --report PATH --mcap PATH`` for instance ``i`` as
child processes on their default ports, runs ``gcs goto 5 5`` in this process, then stops
the autopilot with SIGINT (it prints its timing report and writes the report and the MCAP
recording of the flight, which Foxglove opens) and the simulator.
Every wait is bounded; a child still running at the end is killed by its pid.

Exit code: that of ``gcs goto`` (see :mod:`gcs_cli.cli`); 2 for bad flags.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
from pathlib import Path

from gcs_cli import cli
from gcs_cli.exit_codes import ExitCode

__all__ = ["main"]

TARGET_M = ("5", "5")
STOP_WAIT_S = 10.0  # for each child to exit after SIGINT
KILL_WAIT_S = 5.0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m gcs_cli.demo", description=__doc__.splitlines()[0])
    p.add_argument("--instance", type=int, default=0, help="vehicle instance (offsets ports and ids; default 0)")
    p.add_argument("--report", type=Path, default=Path("out/demo-report.json"),
                   help="where the autopilot writes its timing report (default out/demo-report.json)")
    p.add_argument("--mcap", type=Path, default=Path("out/demo.mcap"),
                   help="where the autopilot records the flight as MCAP (default out/demo.mcap)")
    p.add_argument("--connect-timeout", type=float, default=30.0,
                   help="seconds to wait for the autopilot's first HEARTBEAT; it builds its QP first (default 30)")
    p.add_argument("--timeout", type=float, default=60.0, help="goto gives up after this many seconds (default 60)")
    return p


def _stop(proc: subprocess.Popen[bytes], name: str) -> None:
    """SIGINT ``proc`` and wait for it, bounded; report how it ended."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=STOP_WAIT_S)
        except subprocess.TimeoutExpired:
            print(f"demo: {name} (pid {proc.pid}) ignored SIGINT for {STOP_WAIT_S:g} s", file=sys.stderr)
            return
    if proc.returncode != 0:
        print(f"demo: {name} exited with code {proc.returncode}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.mcap.parent.mkdir(parents=True, exist_ok=True)
    instance = str(args.instance)
    children: list[tuple[str, subprocess.Popen[bytes]]] = []
    try:
        children.append(("vehicle-sim", subprocess.Popen([sys.executable, "-m", "vehicle_sim", "--instance",
                                                          instance])))
        children.append(("autopilot", subprocess.Popen([sys.executable, "-m", "autopilot", "--instance", instance,
                                                        "--report", str(args.report), "--mcap",
                                                        str(args.mcap)])))
        code = cli.main(["goto", *TARGET_M, "--instance", instance, "--connect-timeout", str(args.connect_timeout),
                         "--timeout", str(args.timeout)])
        for name, proc in reversed(children):  # the autopilot first: its report, then the simulator
            _stop(proc, name)
        if code == ExitCode.OK and args.report.exists():
            print(f"demo: arrived; timing report written to {args.report}, MCAP recording to {args.mcap}")
        return code
    finally:
        for name, proc in children:
            if proc.poll() is None:
                print(f"demo: killing {name} (pid {proc.pid})", file=sys.stderr)
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=KILL_WAIT_S)


if __name__ == "__main__":
    sys.exit(main())
