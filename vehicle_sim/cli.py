"""``vehicle-sim``: the truth vehicle on the simulator link (see :mod:`vehicle_sim.runner` for the link).

Exit codes: 0 after the duration or a clean stop (SIGINT/SIGTERM), printing a one-line
summary on stdout (ending with the ignored commands and the rejected frames by reason, as
JSON); 2 for a bad flag, parameter file, endpoint or setting, with a one-line
message on stderr. Warnings (failsafe engaged, commands resumed) go to stderr.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from contextlib import ExitStack

import numpy as np

from autopilot.links.telemetry import Telemetry, make_config
from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.params import VehicleParams, load_toml
from autopilot.ui.cli_edge import ArgumentParser, run
from autopilot.wire import ports
from autopilot.wire.signing import Signing, load_key
from autopilot.wire.zenoh_keys import default_endpoint
from vehicle_sim.disturbances import StateNoise, Wind
from vehicle_sim.link_faults import FaultyChannel, LinkFaults
from vehicle_sim.runner import COMPONENT_ID, Runner, RunnerConfig
from vehicle_sim.sim import DEFAULT_STEP_S, Simulator, SimulatorError
from vehicle_sim.trajectory_log import TrajectoryLog

__all__ = ["build_parser", "main"]

PROG = "vehicle-sim"


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog=PROG,
                       description="Simulate the tethered-load drone and serve it to the autopilot over MAVLink.")
    link = p.add_argument_group("link")
    link.add_argument("--instance", type=int, default=0, metavar="I",
                      help="vehicle instance: offsets the default port (4560+I), system id (1+I) and Zenoh endpoint")
    link.add_argument("--link", default=None, metavar="ENDPOINT",
                      help="simulator link endpoint (default: udpin:127.0.0.1:4560+I)")
    link.add_argument("--system-id", type=int, default=None,
                      help=f"MAVLink system id (default: 1+I); component id is {COMPONENT_ID}")
    link.add_argument("--signing-key", metavar="FILE", default=None,
                      help="MAVLink 2 signing: sign every frame, accept only frames signed with this key "
                           "(32 raw bytes or 64 hex characters; the autopilot's --sim-signing-key; default: off)")
    link.add_argument("--lockstep", action="store_true",
                      help="advance only when the autopilot answers each state unit (deterministic, fast; "
                           "default: real time)")
    link.add_argument("--rate-hz", type=float, default=50.0, help="real-time mode: state units per second")
    link.add_argument("--control-period-s", type=float, default=0.1,
                      help="lockstep: simulated time advanced per answered unit")
    link.add_argument("--resend-interval-s", type=float, default=0.05,
                      help="lockstep: re-send an unanswered unit after this much wall time")
    link.add_argument("--failsafe-timeout-s", type=float, default=0.5,
                      help="failsafe after this long without a command (simulated time; wall time in lockstep)")
    model = p.add_argument_group("model")
    model.add_argument("--params", metavar="FILE",
                       help="TOML file whose [vehicle] table is the truth (default: paper values)")
    model.add_argument("--step-s", type=float, default=DEFAULT_STEP_S, help="RK4 integration step (s)")
    model.add_argument("--thruster-tau-s", type=float, default=0.0,
                       help="first-order thruster lag time constant (s); 0 = no lag")
    model.add_argument("--start", type=float, nargs=2, default=[0.0, 0.0], metavar=("X", "Y"),
                       help="start position (m), level and at rest")
    model.add_argument("--duration", type=float, default=None, metavar="S",
                       help="stop after S simulated seconds (default: run until SIGINT/SIGTERM)")
    dist = p.add_argument_group("disturbances (all off by default)")
    dist.add_argument("--seed", type=int, default=0, help="seed of every random disturbance")
    dist.add_argument("--wind-n", type=float, nargs=2, default=[0.0, 0.0], metavar=("FX", "FY"),
                      help="constant external force (N, x horizontal, y up)")
    dist.add_argument("--gust-std-n", type=float, default=0.0,
                      help="std of the Gauss-Markov gust force, each axis (N)")
    dist.add_argument("--gust-tau-s", type=float, default=2.0, help="gust correlation time (s)")
    dist.add_argument("--noise-std", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0],
                      metavar=("POS_M", "ANGLE_RAD", "VEL_M_S", "RATE_RAD_S"),
                      help="std of the noise on emitted states, per group")
    dist.add_argument("--drop-up", type=float, default=0.0,
                      help="probability of losing each autopilot -> simulator packet")
    dist.add_argument("--drop-down", type=float, default=0.0,
                      help="probability of losing each simulator -> autopilot packet")
    dist.add_argument("--delay-up-ms", type=float, default=0.0, help="added delay, autopilot -> simulator (ms)")
    dist.add_argument("--delay-down-ms", type=float, default=0.0, help="added delay, simulator -> autopilot (ms)")
    out = p.add_argument_group("output")
    out.add_argument("--log", metavar="PATH",
                     help="trajectory log: CSV, one row per emitted state unit (default: none)")
    out.add_argument("--no-zenoh", action="store_true", help="do not publish the truth on Zenoh (default: publish)")
    out.add_argument("--zenoh-connect", metavar="ENDPOINT", default=None,
                     help="Zenoh endpoint to connect to (default: tcp/127.0.0.1:7447+I)")
    out.add_argument("--zenoh-config", metavar="FILE", default=None,
                     help="Zenoh JSON5 config file (replaces the loopback defaults)")
    out.add_argument("--truth-rate-hz", type=float, default=20.0,
                     help="most truth publications per wall second")
    return p


def _stderr(line: str) -> None:
    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    return run(PROG, lambda: _run(build_parser().parse_args(argv)))


def _run(args: argparse.Namespace) -> int:
    if args.instance < 0:
        raise SimulatorError(f"--instance {args.instance} must be >= 0")
    system_id = ports.system_id(args.instance) if args.system_id is None else args.system_id
    if not 1 <= system_id <= 255:
        raise SimulatorError(f"--system-id {system_id} must lie in 1..255")
    if args.truth_rate_hz <= 0.0:
        raise SimulatorError(f"--truth-rate-hz {args.truth_rate_hz} must be > 0")
    truth = load_toml(args.params)[0] if args.params else VehicleParams()
    config = RunnerConfig(
        lockstep=args.lockstep, rate_hz=args.rate_hz, control_period_s=args.control_period_s,
        failsafe_timeout_s=args.failsafe_timeout_s, resend_interval_s=args.resend_interval_s,
        truth_period_s=1.0 / args.truth_rate_hz, duration_s=args.duration,
    )
    gust_rng, noise_rng, up_rng, down_rng = (np.random.default_rng(s)
                                             for s in np.random.SeedSequence(args.seed).spawn(4))
    sim = Simulator(truth, (args.start[0], args.start[1], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), gust_rng,
                    step_s=args.step_s, thruster_tau_s=args.thruster_tau_s,
                    wind=Wind(tuple(args.wind_n), args.gust_std_n, args.gust_tau_s))  # type: ignore[arg-type]
    noise = StateNoise(*args.noise_std)
    up = FaultyChannel(LinkFaults(args.drop_up, args.delay_up_ms * 1e-3), up_rng)
    down = FaultyChannel(LinkFaults(args.drop_down, args.delay_down_ms * 1e-3), down_rng)
    endpoint = args.link or ports.sim_vehicle_side(args.instance)
    with ExitStack() as stack:
        signing = Signing(load_key(args.signing_key)) if args.signing_key else None
        link = MavlinkLink(open_endpoint(endpoint), system_id, COMPONENT_ID, signing=signing)
        stack.callback(link.close)
        log = None
        if args.log:
            try:
                log = stack.enter_context(TrajectoryLog(args.log))
            except OSError as exc:
                raise SimulatorError(f"cannot write log {args.log}: {exc.strerror}") from exc
        telemetry = None
        if not args.no_zenoh:
            telemetry = stack.enter_context(_open_telemetry(args, system_id))
        runner = Runner(sim, link, config, noise=noise, noise_rng=noise_rng, up=up, down=down,
                        telemetry=telemetry, log=log, report=_stderr)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: runner.stop())
        mode = "lockstep" if args.lockstep else f"real time, {args.rate_hz:g} Hz"
        _stderr(f"serving {endpoint} as system {system_id} component {COMPONENT_ID} ({mode}, "
                f"signing {'on' if signing else 'off'})")
        stats = runner.run()
    print(f"{PROG}: {stats.summary()}; ignored commands {json.dumps(stats.ignored, sort_keys=True)}; "
          f"rejected frames {json.dumps(link.rejected, sort_keys=True)}", flush=True)
    return 0


def _open_telemetry(args: argparse.Namespace, system_id: int) -> Telemetry:
    try:
        config = make_config(connect=[args.zenoh_connect or default_endpoint(args.instance)],
                             config_file=args.zenoh_config)
        return Telemetry(config, system_id, PROG)
    except Exception as exc:  # noqa: BLE001 - zenoh raises its own ZError for bad endpoints and configs
        raise SimulatorError(f"cannot open the Zenoh session: {exc}") from exc
