"""``autopilot``: the flight software process. See ``autopilot --help``.

Exit codes: 0 after a clean stop (SIGINT, SIGTERM or ``--duration``), 2 for bad flags,
files, signing keys or endpoints (one line on stderr naming the problem).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import autopilot.ui.one_blas_thread  # noqa: F401  (first of the project's imports: before numpy loads)
from autopilot.core.controller import ControllerDesign, controller_design
from autopilot.core.fault_injection import TEST_HOOKS_ENV, parse_fault_spec, require_test_hooks
from autopilot.links.flight_log import FlightLog, TlogWriter
from autopilot.links.mcap_log import McapRecorder
from autopilot.links.telemetry import Telemetry, TelemetryError, make_config
from autopilot.links.transport import MavlinkLink, open_endpoint
from autopilot.loop.flight import FlightLoop, FlightOptions
from autopilot.params import ControllerConfig, ParameterError, VehicleParams, load_toml
from autopilot.ui.cli_edge import ArgumentParser, run
from autopilot.ui.report_view import print_report
from autopilot.wire import ports
from autopilot.wire.frames import Home
from autopilot.wire.signing import Signing, load_key
from autopilot.wire.zenoh_keys import default_endpoint, key

__all__ = ["DEFAULT_RT_PRIORITY", "main"]

DEFAULT_RT_PRIORITY = 20  # SCHED_FIFO priority asked for by default, as PX4 asks on Linux
DEFAULT_WARM_LEAD_MS = 1.0  # under SCHED_FIFO: the rehearsal and busy wait before each release


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="autopilot",
        description="Tethered-load drone autopilot: offset-free MPC at 10 Hz over MAVLink, telemetry on Zenoh.")
    p.add_argument("--instance", type=int, default=0,
                   help="vehicle instance i: system id 1+i and every default port offset by i")
    p.add_argument("--system-id", type=int, default=None, help="MAVLink system id (default: 1 + instance)")
    p.add_argument("--sim", default=None, help="simulator link (default: udpout:127.0.0.1:4560+i)")
    p.add_argument("--gcs", action="append", default=None, metavar="ENDPOINT",
                   help="ground-station link, repeatable; replaces the defaults udpin:127.0.0.1:18570+i (gcs), "
                        "udpout:127.0.0.1:14550 (QGroundControl, MAVProxy), udpout:127.0.0.1:14540+i (MAVSDK)")
    p.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing on every ground-station link: sign all frames, accept only frames "
                        "signed with this key (32 raw bytes or 64 hex characters; default: off)")
    p.add_argument("--sim-signing-key", type=Path, default=None, metavar="FILE",
                   help="MAVLink 2 signing on the simulator link (vehicle-sim --signing-key; default: off)")
    p.add_argument("--lockstep", action="store_true", help="follow simulated time (vehicle-sim --lockstep)")
    p.add_argument("--deadline-ms", type=float, default=None,
                   help="release-to-command deadline (default: the parameter file's, else 20)")
    p.add_argument("--params", type=Path, default=None,
                   help="TOML file with [vehicle] (the model's belief) and [controller] tables")
    p.add_argument("--report", type=Path, default=None, help="write the timing report here as JSON on exit")
    p.add_argument("--flight-log", type=Path, default=None,
                   help="record every cycle here as JSON lines (see autopilot.links.flight_log)")
    p.add_argument("--tlog", type=Path, default=None,
                   help="record the ground-station traffic here as a MAVLink .tlog (mavlogdump.py reads it): "
                        "each message once, as one ground station sees the vehicle")
    p.add_argument("--tlog-sim", type=Path, default=None, metavar="PATH",
                   help="record the simulator link here as a MAVLink .tlog")
    p.add_argument("--mcap", type=Path, default=None, metavar="PATH",
                   help="record the telemetry topics (state, truth, target, d_hat, plan, cycle, timing, events) "
                        "here as MCAP with JSON schemas, for Foxglove and PlotJuggler (truth needs Zenoh)")
    p.add_argument("--duration", type=float, default=None,
                   help="stop after this many seconds (simulated seconds in lockstep)")
    p.add_argument("--home", type=float, nargs=3, default=None, metavar=("LAT", "LON", "ALT"),
                   help="geodetic point of planar (0, 0) for GLOBAL_POSITION_INT (default: PX4 SITL's home)")
    p.add_argument("--stale-periods", type=int, default=3, help="no state for this many periods = stale")
    p.add_argument("--offboard-timeout-s", type=float, default=0.5,
                   help="OFFBOARD falls back to HOLD when setpoints stop for this long")
    p.add_argument("--zenoh-listen", default=None, help="Zenoh endpoint to listen on (default: tcp/127.0.0.1:7447+i)")
    p.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint (router or peer) to connect to, repeatable")
    p.add_argument("--zenoh-config", type=Path, default=None,
                   help="Zenoh JSON5 config file; replaces the loopback defaults (routers, TLS, access control)")
    p.add_argument("--no-zenoh", action="store_true", help="publish no telemetry")
    p.add_argument("--quiet", action="store_true", help="do not print the report on exit")
    p.add_argument("--rt-priority", type=int, default=DEFAULT_RT_PRIORITY, metavar="PRIO",
                   help="run the loop under SCHED_FIFO at this priority (1..99) when permitted (root or "
                        "CAP_SYS_NICE), so other processes cannot delay a release; 0 for the normal scheduler. "
                        "Refused by the system: one warning line and the normal scheduler")
    p.add_argument("--warm-lead-ms", type=float, default=DEFAULT_WARM_LEAD_MS, metavar="MS",
                   help="under SCHED_FIFO: wake this long before each release, rehearse the command path "
                        "(nothing sent or kept) and wait the rest busily, so the cycle starts on time with "
                        "warm caches; 0 to sleep until the release. Off under the normal scheduler, where a "
                        "busy wait competes with other processes for the CPU")
    p.add_argument("--inject-solver-faults", default=None, metavar="SPEC",
                   help=f"test hook, refused unless {TEST_HOOKS_ENV}=1: fail the MPC solve in planned cycles, "
                        "e.g. seed=3,count=100,max_streak=10 (see autopilot.core.fault_injection)")
    return p


@dataclass(frozen=True)
class _Links:
    """Where the loop's links go (pymavlink connection strings) and their signing keys."""

    sim_endpoint: str
    gcs_endpoints: tuple[str, ...]
    gcs_signing_key: bytes | None  # MAVLink 2 signing on every ground-station link
    sim_signing_key: bytes | None  # MAVLink 2 signing on the simulator link


def _options(args: argparse.Namespace) -> tuple[FlightOptions, _Links, VehicleParams, ControllerConfig]:
    model, config = load_toml(args.params) if args.params else (VehicleParams(), ControllerConfig())
    if args.deadline_ms is not None:
        config = config.with_changes(deadline_s=args.deadline_ms * 1e-3)
    if args.instance < 0 or args.instance > 100:
        raise ParameterError(f"--instance {args.instance} is outside 0..100")
    system_id = args.system_id if args.system_id is not None else ports.system_id(args.instance)
    if not 1 <= system_id <= 255:
        raise ParameterError(f"--system-id {system_id} is outside 1..255")
    if args.stale_periods < 1:
        raise ParameterError(f"--stale-periods {args.stale_periods} must be at least 1")
    if not args.offboard_timeout_s > 0:
        raise ParameterError(f"--offboard-timeout-s {args.offboard_timeout_s} must be > 0")
    if args.duration is not None and not args.duration > 0:
        raise ParameterError(f"--duration {args.duration} must be > 0")
    gcs = tuple(args.gcs) if args.gcs else (ports.gcs_server(args.instance), ports.qgc(args.instance),
                                            ports.offboard_api(args.instance))
    options = FlightOptions(
        system_id=system_id, lockstep=args.lockstep, stale_periods=args.stale_periods,
        offboard_timeout_s=args.offboard_timeout_s, duration_s=args.duration,
        home=Home(*args.home) if args.home else Home())
    links = _Links(sim_endpoint=args.sim or ports.sim_autopilot_side(args.instance), gcs_endpoints=gcs,
                   gcs_signing_key=load_key(args.signing_key) if args.signing_key else None,
                   sim_signing_key=load_key(args.sim_signing_key) if args.sim_signing_key else None)
    return options, links, model, config


def _open_links(links: _Links, options: FlightOptions,
                sim_recorder: Callable[[bytes], None] | None) -> tuple[MavlinkLink, list[MavlinkLink]]:
    """The simulator link and the ground-station links; every one opened, or none (EndpointError).

    ``sim_recorder`` records the simulator link (``--tlog-sim``); the ground-station traffic
    is recorded once by the loop's ground link (``--tlog``), not per link.
    """
    opened: list[MavlinkLink] = []
    sim_key, gcs_key = links.sim_signing_key, links.gcs_signing_key
    try:
        opened.append(MavlinkLink(open_endpoint(links.sim_endpoint), options.system_id, options.component_id,
                                  recorder=sim_recorder, signing=Signing(sim_key) if sim_key is not None else None))
        for i, endpoint in enumerate(links.gcs_endpoints):
            opened.append(MavlinkLink(open_endpoint(endpoint), options.system_id, options.component_id,
                                      signing=Signing(gcs_key, link_id=i + 1) if gcs_key is not None else None))
    except BaseException:
        for link in opened:
            link.close()
        raise
    return opened[0], opened[1:]


def _realtime_priority(priority: int) -> tuple[str, bool]:
    """Ask for SCHED_FIFO at ``priority`` (0: do not); what the banner says of the scheduler, and whether granted."""
    if not 0 <= priority <= 99:
        raise ParameterError(f"--rt-priority {priority} is outside 0..99 (0: the normal scheduler)")
    if priority == 0:
        return "normal scheduler", False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        print(f"autopilot: warning: SCHED_FIFO {priority} refused ({exc}); running under the normal scheduler "
              "(run as root or grant CAP_SYS_NICE for real-time scheduling)", file=sys.stderr, flush=True)
        return "normal scheduler (SCHED_FIFO refused)", False
    return f"SCHED_FIFO {priority}", True


def _warm_lead_s(lead_ms: float, period_s: float) -> float:
    """``--warm-lead-ms`` in seconds, checked against its limit (a tenth of the control period)."""
    if not 0.0 <= lead_ms <= period_s * 1e3 / 10:
        raise ParameterError(f"--warm-lead-ms {lead_ms:g} is outside 0..{period_s * 1e3 / 10:g} ms "
                             "(a tenth of the control period)")
    return lead_ms * 1e-3


def _design_line(design: ControllerDesign, made_s: float) -> str:
    """What the banner says of the controller's design cells."""
    tilts = design.tilts_rad
    if len(tilts) == 1:
        return "design: hover linearisation"
    step_deg = math.degrees(tilts[1] - tilts[0])
    return (f"design: {len(tilts)} cells, every {step_deg:g} deg of trim tilt to {math.degrees(tilts[-1]):g}, "
            f"made in {made_s:.1f} s")


def _telemetry(args: argparse.Namespace, system_id: int) -> Telemetry | None:
    if args.no_zenoh:
        return None
    listen = [args.zenoh_listen or default_endpoint(args.instance)]
    conf = make_config(listen=listen, connect=args.zenoh_connect, config_file=args.zenoh_config, mode="router")
    try:
        return Telemetry(conf, system_id, "autopilot")
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError, e.g. the port is taken
        raise TelemetryError(f"cannot open Zenoh session listening on {listen[0]}: {exc}") from exc


def _record_truth(telemetry: Telemetry, mcap: McapRecorder) -> Any:
    """Record the simulator's ``truth`` topic, stamped with its own simulated time; bad payloads are skipped."""
    def on_sample(sample: Any) -> None:
        data = bytes(sample.payload.to_bytes())
        try:
            time_s = float(json.loads(data)["time_s"])
        except (ValueError, KeyError, TypeError):
            return
        mcap.record("truth", data, time_s)

    return telemetry.session.declare_subscriber(key(telemetry.system_id, "truth"), on_sample)


def main(argv: list[str] | None = None) -> int:
    return run("autopilot", lambda: _main(argv))


def _main(argv: list[str] | None) -> int:
    args = _parser().parse_args(argv)
    telemetry = flight_log = tlog = tlog_sim = mcap = None
    try:
        options, links, model, config = _options(args)
        warm_lead_s = _warm_lead_s(args.warm_lead_ms, config.dt_s)
        scheduler, granted = _realtime_priority(args.rt_priority)
        if granted and not options.lockstep and warm_lead_s > 0.0:
            options = dataclasses.replace(options, warm_lead_s=warm_lead_s)
            scheduler += f", warm lead {warm_lead_s * 1e3:g} ms"
        fault_plan = None
        if args.inject_solver_faults is not None:
            require_test_hooks(os.environ)
            fault_plan = parse_fault_spec(args.inject_solver_faults)
        flight_log = FlightLog(args.flight_log, model, config) if args.flight_log else None
        tlog = TlogWriter(args.tlog) if args.tlog else None
        tlog_sim = TlogWriter(args.tlog_sim) if args.tlog_sim else None
        telemetry = _telemetry(args, options.system_id)
        mcap = McapRecorder(args.mcap, options.system_id, {"model": dataclasses.asdict(model),
                                                           "controller": dataclasses.asdict(config)}) \
            if args.mcap else None
        truth_subscriber = _record_truth(telemetry, mcap) if mcap is not None and telemetry is not None else None
        design_s = time.perf_counter()
        design = controller_design(model, config)
        design.prepare()  # every cell before the links open: no cycle makes one
        design_s = time.perf_counter() - design_s
        sim_link, gcs_links = _open_links(links, options, tlog_sim)
        loop = FlightLoop(options, model, config, sim_link=sim_link, gcs_links=gcs_links, telemetry=telemetry,
                          flight_log=flight_log, fault_plan=fault_plan, recorder=mcap.record if mcap else None,
                          gcs_recorder=tlog)
    except BaseException:
        for resource in (telemetry, mcap, flight_log, tlog, tlog_sim):
            if resource is not None:
                resource.close()
        raise
    stop = {"requested": False}

    def _request_stop(signum: int, frame: Any) -> None:
        del signum, frame
        stop["requested"] = True

    signal.signal(signal.SIGINT, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)
    sims = "lockstep" if options.lockstep else "real time"
    print(f"autopilot[{options.system_id}]: {sims}, sim {links.sim_endpoint}, "
          f"gcs {', '.join(links.gcs_endpoints)}; signing: gcs {'on' if links.gcs_signing_key else 'off'}, "
          f"sim {'on' if links.sim_signing_key else 'off'}; {scheduler}; {_design_line(design, design_s)}",
          file=sys.stderr, flush=True)
    try:
        report = loop.run(lambda: stop["requested"])
    finally:
        loop.close()
        if truth_subscriber is not None:
            truth_subscriber.undeclare()
        for resource in (telemetry, mcap, flight_log, tlog, tlog_sim):
            if resource is not None:
                resource.close()
    if args.report is not None:
        args.report.write_text(json.dumps(report, indent=2, allow_nan=False, default=str) + "\n")
    if not args.quiet:
        print_report(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
