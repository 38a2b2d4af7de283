"""``gcs``: the ground-station command line of tethered-sitl.

Commands (vehicle instance ``i`` = ``--instance``, default 0)::

    gcs goto X Y        fly to planar (X, Y) m (x = north, y = up) in OFFBOARD; live progress
    gcs hold            switch to HOLD (PX4 AUTO/LOITER) at the current position
    gcs status          one snapshot: link, mode, position, load angle, target, health,
                        controller state (--json for scripts)
    gcs param list      every tunable parameter (--json)
    gcs param set N V   set parameter N to V; a refusal prints the autopilot's reason
    gcs mission upload FILE   upload a QGroundControl .plan mission (waypoints, RTL)
    gcs mission start   fly the uploaded mission (MAV_CMD_MISSION_START; --first N)
    gcs monitor         live Zenoh telemetry: state, target, d_hat, solve time, misses, who is alive
    gcs foxglove        live Foxglove view (WebSocket, --port 8765): scene and timing series, from Zenoh
    gcs timing          the deadline report from Zenoh, or --file REPORT.json (autopilot --report)
    gcs plot LOG        PNG figures of a flight log (autopilot --flight-log) into --out DIR
    gcs animate LOG OUT an animation of a flight log, OUT.gif (or .mp4 when ffmpeg exists)

MAVLink commands (goto, hold, status, param, mission) take ``--link ENDPOINT`` (default
``udpout:127.0.0.1:18570+i``, the autopilot's ground-station server), ``--system-id``
(default 1+i), ``--connect-timeout S`` (default 5) and ``--signing-key FILE`` (MAVLink 2
signing with the autopilot's key; off by default). Zenoh commands (monitor, foxglove, timing)
take ``--zenoh-connect ENDPOINT`` (repeatable; default ``tcp/127.0.0.1:7447+i``, the
autopilot's session) or ``--zenoh-config FILE`` (a Zenoh JSON5 config, e.g. for a router on
another host), and ``--system-id``.

``goto`` arrives when the vehicle is within ``--tolerance`` (default 0.1 m) of the target
and slower than ``--settle-speed`` (default 0.05 m/s) for ``--settle-s`` (default 0.5 s),
with OFFBOARD accepted; it gives up after ``--timeout`` (default 60 s). Ctrl-C stops the
setpoint stream; the autopilot then falls back to HOLD at its last accepted target.

Exit codes (:class:`gcs_cli.exit_codes.ExitCode`):

===  ==================================================================================
0    done: arrived, mode set, parameter set, report shown, figures written; ``monitor``
     after Ctrl-C too
2    usage: bad flags, arguments, files (a missing or malformed flight log) or endpoints
3    refused by the autopilot (its STATUSTEXT reason is printed)
4    timed out: no arrival within ``--timeout``, no COMMAND_ACK / PARAM_VALUE after
     retries, status or parameter list incomplete, no timing report within ``--wait``
5    no vehicle: no HEARTBEAT from the system id within ``--connect-timeout``
6    vehicle lost during ``goto``: heartbeats stopped, or it left OFFBOARD
130  interrupted (Ctrl-C)
===  ==================================================================================

Errors are one line on stderr, ``gcs <command>: <message>``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import math
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

from rich.console import Console

from autopilot.params import ControllerConfig, ParameterError, VehicleParams, load_toml
from autopilot.ui.cli_edge import ArgumentParser, run
from autopilot.wire import ports
from autopilot.wire.signing import Signing, load_key
from autopilot.wire.zenoh_keys import default_endpoint
from gcs_cli import goto, hold, mission, monitor, params, status, timing
from gcs_cli.exit_codes import ExitCode, UsageError
from gcs_cli.link import VehicleLink
from gcs_cli.zenoh_link import open_telemetry

__all__ = ["build_parser", "main"]

MAX_INSTANCE = 100


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _positive(text: str) -> float:
    value = _finite(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def _non_negative(text: str) -> float:
    value = _finite(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def _identity_flags() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--instance", type=int, default=0,
                   help="vehicle instance i: system id 1+i and every default port offset by i (default 0)")
    p.add_argument("--system-id", type=int, default=None, help="MAVLink system id (default 1+i)")
    return p


def _mavlink_flags() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False, parents=[_identity_flags()])
    p.add_argument("--link", default=None, metavar="ENDPOINT",
                   help="MAVLink endpoint of the autopilot (default udpout:127.0.0.1:18570+i)")
    p.add_argument("--connect-timeout", type=_positive, default=5.0, metavar="S",
                   help="give up when no HEARTBEAT comes within S seconds (default 5)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing (the autopilot's --signing-key): sign every frame, accept only "
                        "signed ones; 32 raw bytes or 64 hex characters (default: off)")
    return p


def _zenoh_flags() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False, parents=[_identity_flags()])
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, repeatable (default tcp/127.0.0.1:7447+i)")
    p.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                   help="Zenoh JSON5 config file; replaces the loopback defaults")
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="gcs", description="Ground station for the tethered-load drone.",
                                     epilog="Exit codes: 0 ok, 2 usage, 3 refused, 4 timed out, 5 no vehicle, "
                                            "6 vehicle lost, 130 interrupted.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    mav, zen = _mavlink_flags(), _zenoh_flags()

    p = sub.add_parser("goto", parents=[mav], help="fly to planar (X, Y) m in OFFBOARD")
    p.add_argument("x_m", type=_finite, metavar="X", help="north, m")
    p.add_argument("y_m", type=_finite, metavar="Y", help="up, m")
    p.add_argument("--tolerance", type=_positive, default=0.1, metavar="M", help="arrival radius, m (default 0.1)")
    p.add_argument("--settle-speed", type=_positive, default=0.05, metavar="M_S",
                   help="arrived only below this speed, m/s (default 0.05)")
    p.add_argument("--settle-s", type=_non_negative, default=0.5, metavar="S",
                   help="how long it must stay within the tolerance below that speed, s (default 0.5)")
    p.add_argument("--timeout", type=_positive, default=60.0, metavar="S", help="give up after S s (default 60)")

    sub.add_parser("hold", parents=[mav], help="switch to HOLD at the current position")

    p = sub.add_parser("status", parents=[mav], help="one status snapshot")
    p.add_argument("--wait", type=_positive, default=3.0, metavar="S",
                   help="collect for at most S s (default 3)")
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("param", help="list or set parameters")
    psub = p.add_subparsers(dest="param_command", required=True, metavar="ACTION")
    pl = psub.add_parser("list", parents=[mav], help="list every parameter")
    pl.add_argument("--wait", type=_positive, default=3.0, metavar="S", help="collect for at most S s (default 3)")
    pl.add_argument("--json", action="store_true", help="print JSON")
    ps = psub.add_parser("set", parents=[mav], help="set one parameter")
    ps.add_argument("name", metavar="NAME")
    ps.add_argument("value", type=_finite, metavar="VALUE")

    p = sub.add_parser("mission", help="upload or start a mission")
    msub = p.add_subparsers(dest="mission_command", required=True, metavar="ACTION")
    mu = msub.add_parser("upload", parents=[mav], help="upload a QGroundControl .plan file")
    mu.add_argument("plan", type=Path, metavar="FILE", help="QGroundControl plan (JSON)")
    ms = msub.add_parser("start", parents=[mav], help="fly the uploaded mission")
    ms.add_argument("--first", type=int, default=0, metavar="N", help="start at item N (default 0)")

    p = sub.add_parser("monitor", parents=[zen], help="live telemetry from Zenoh")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S s")

    p = sub.add_parser("foxglove", parents=[zen], help="serve a live Foxglove view (WebSocket) bridged from Zenoh")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8765, help="WebSocket port (default 8765; 0 picks a free one)")
    p.add_argument("--params", type=Path, default=None, metavar="FILE",
                   help="the autopilot's parameter file, for the arm and tether lengths and the box (default: "
                        "the defaults)")
    p.add_argument("--duration", type=_positive, default=None, metavar="S", help="stop after S s")

    p = sub.add_parser("timing", parents=[zen], help="the deadline report")
    p.add_argument("--file", type=Path, default=None, metavar="REPORT",
                   help="read the report from this JSON file (autopilot --report) instead of Zenoh")
    p.add_argument("--wait", type=_positive, default=3.0, metavar="S",
                   help="wait at most S s for a report on Zenoh (default 3)")
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("plot", help="PNG figures of a flight log")
    p.add_argument("log", type=Path, metavar="LOG", help="flight log (autopilot --flight-log)")
    p.add_argument("--out", type=Path, default=Path("."), metavar="DIR",
                   help="folder for the PNG files (default: the current folder)")

    p = sub.add_parser("animate", help="an animation of a flight log")
    p.add_argument("log", type=Path, metavar="LOG", help="flight log (autopilot --flight-log)")
    p.add_argument("out", type=Path, metavar="OUT", help="output file, .gif (or .mp4 when ffmpeg exists)")
    p.add_argument("--fps", type=_positive, default=10.0, metavar="FPS",
                   help="frames per simulated second, played in real time (default 10)")
    return parser


def _system_id(args: argparse.Namespace) -> int:
    if not 0 <= args.instance <= MAX_INSTANCE:
        raise UsageError(f"--instance {args.instance} is outside 0..{MAX_INSTANCE}")
    system_id = ports.system_id(args.instance) if args.system_id is None else args.system_id
    if not 1 <= system_id <= 255:
        raise UsageError(f"--system-id {system_id} is outside 1..255")
    return system_id


def _load_params(path: Path | None) -> tuple[VehicleParams, ControllerConfig]:
    if path is None:
        return VehicleParams(), ControllerConfig()
    try:
        return load_toml(path)
    except ParameterError as exc:
        raise UsageError(str(exc)) from exc


def _optional(module: str, extra: str) -> ModuleType:
    """Import a command's module whose dependencies are an extra, only when that command runs."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        raise UsageError(f"needs the {exc.name} package: pip install 'tethered-sitl[{extra}]'") from exc


def _run(args: argparse.Namespace, console: Console, stop: threading.Event) -> None:
    if args.command in ("plot", "animate"):  # matplotlib loads only for these
        plot = _optional("gcs_cli.plot", "plot")
    if args.command == "plot":
        for path in plot.plot_flight(plot.load_flight(args.log), args.out):
            console.print(str(path), soft_wrap=True, markup=False)
        return
    if args.command == "animate":
        frames = _optional("gcs_cli.animate", "plot").animate_flight(plot.load_flight(args.log), args.out, args.fps)
        console.print(f"{args.out} ({frames} frames at {args.fps:g} fps)", soft_wrap=True, markup=False)
        return
    system_id = _system_id(args)
    plan = mission.load_plan(args.plan) if args.command == "mission" and args.mission_command == "upload" else None
    if args.command in ("monitor", "timing", "foxglove"):
        if args.command == "timing" and args.file is not None:
            timing.show_report(timing.load_report(args.file), console, args.json)
            return
        connect = args.zenoh_connect or [default_endpoint(args.instance)]
        with open_telemetry(system_id, connect, args.zenoh_config) as telemetry:
            if args.command == "monitor":
                monitor.monitor(telemetry, console, args.duration, stop)
            elif args.command == "foxglove":
                model, config = _load_params(args.params)
                view = _optional("gcs_cli.foxglove_view", "foxglove")
                view.serve(telemetry, model, config, args.host, args.port, args.duration, stop,
                           lambda line: console.print(line, soft_wrap=True, markup=False))
            else:
                timing.show_report(timing.wait_report(telemetry, args.wait, stop), console, args.json)
        return
    signing = Signing(load_key(args.signing_key), link_id=1) if args.signing_key else None
    with VehicleLink(args.link or ports.gcs_client(args.instance), system_id, stop, signing=signing) as link:
        link.connect(args.connect_timeout)
        if args.command == "goto":
            options = goto.GotoOptions((args.x_m, args.y_m), tolerance_m=args.tolerance,
                                       settle_speed_m_s=args.settle_speed, settle_s=args.settle_s,
                                       timeout_s=args.timeout)
            console.print(goto.goto(link, options, console))
        elif args.command == "hold":
            hold.hold(link, console)
        elif args.command == "status":
            status.status(link, console, args.wait, args.json)
        elif args.command == "mission":
            if plan is not None:
                mission.upload(link, plan, console)
            else:
                mission.start(link, console, args.first)
        elif args.param_command == "list":
            params.param_list(link, console, args.wait, args.json)
        else:
            params.param_set(link, console, args.name, args.value)


@contextlib.contextmanager
def _sigint_sets(stop: threading.Event) -> Iterator[None]:
    """While inside, SIGINT sets ``stop`` (main thread only) instead of raising KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def main(argv: list[str] | None = None, *, stop: threading.Event | None = None) -> int:
    """Run one gcs command; returns its exit code. ``stop``, when set, interrupts it as SIGINT does."""
    return run("gcs", lambda: _command(build_parser().parse_args(argv), stop or threading.Event()))


def _command(args: argparse.Namespace, stop: threading.Event) -> int:
    name = f"{args.command} {args.param_command}" if args.command == "param" else \
        f"{args.command} {args.mission_command}" if args.command == "mission" else args.command
    console = Console(highlight=False)

    def body() -> int:
        with _sigint_sets(stop):
            _run(args, console, stop)
        return int(ExitCode.OK)
    return run(f"gcs {name}", body)


if __name__ == "__main__":
    sys.exit(main())
