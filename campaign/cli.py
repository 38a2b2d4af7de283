"""``campaign``: fly thousands of seeded closed-loop flights, replay one, compare two result sets,
ask whether a flight could have been flown at all.

Exit codes: 0 done; 1 a replay differs from its row; 2 usage (bad flags, scenario file,
results); 130 interrupted (the finished flights are kept and a partial summary written).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from autopilot.ui.cli_edge import HelpFormatter
from campaign.results import TIMING_COLUMNS, ResultsError, load_meta, read_rows
from campaign.spec import SpecError, load_spec

if TYPE_CHECKING:
    from campaign.feasibility import Feasibility

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="campaign", formatter_class=HelpFormatter, description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", formatter_class=HelpFormatter, help="fly a scenario's flights",
                         description="Fly flights 0 .. N-1 of a scenario file on Dask and write the results.")
    run.add_argument("spec", type=Path, help="scenario file (TOML), e.g. campaigns/envelope.toml")
    run.add_argument("--flights", type=int, help="number of flights (default: the file's campaign.flights)")
    run.add_argument("--seed", type=int, help="campaign seed (default: the file's campaign.seed)")
    run.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    run.add_argument("--scheduler", help="an existing Dask scheduler, tcp://HOST:PORT, instead of a local cluster")
    run.add_argument("--out", type=Path, default=Path("campaign-out"), help="results directory")
    run.add_argument("--json", type=Path, help="also write the summary JSON here")
    run.add_argument("--resume", action="store_true", help="skip flights already in the results directory")
    run.add_argument("--no-figures", action="store_true", help="do not draw the figures")
    run.add_argument("--checkpoint-s", type=float, default=10.0, help="write the rows gathered so far this often")
    replay = sub.add_parser("replay", formatter_class=HelpFormatter, help="re-fly one flight, write its flight log",
                            description="Re-fly one flight of a results directory, write the flight log that "
                                        "`gcs plot` and `gcs animate` read, and check the outcome is its row.")
    replay.add_argument("results", type=Path, help="results directory of `campaign run`")
    replay.add_argument("flight", type=int, help="flight index (the `flight` column)")
    replay.add_argument("--log", type=Path, help="flight log to write (default: RESULTS/flight-ID.jsonl)")
    compare = sub.add_parser("compare", formatter_class=HelpFormatter, help="two result sets side by side",
                             description="Verdict counts and metrics of two results directories side by side, "
                                         "and the flights whose verdict differs.")
    compare.add_argument("a", type=Path)
    compare.add_argument("b", type=Path)
    feasible = sub.add_parser(
        "feasible", formatter_class=HelpFormatter, help="could any controller keep these flights within limits?",
        description="Solve each flight's optimal-control problem on the truth (mean wind known, no noise): the "
                    "least largest angle that keeps it in the box with no reaction time, then with the loop's "
                    "round trip and longer holds of failsafe flight at the start, one period more each time, "
                    "up to the first hold that no flyable trajectory survives. Each trajectory found is flown "
                    "again on the simulator and judged by the campaign's verdict. Needs CasADi "
                    "(pip install -e '.[study]').")
    feasible.add_argument("spec", type=Path, help="scenario file (TOML), e.g. campaigns/envelope.toml")
    feasible.add_argument("flights", nargs="+", help="flight indices, or SEED:INDEX for a flight of another seed")
    feasible.add_argument("--seed", type=int, help="campaign seed of bare indices (default: the file's)")
    feasible.add_argument("--longest-hold-s", type=float, default=1.5, help="the longest hold tried")
    feasible.add_argument("--thrust-floor", type=float, default=None, metavar="N",
                          help="bound each thrust from below too (N; 0 forbids reverse thrust; default: the thrust "
                               "limit's negative)")
    feasible.add_argument("--horizon-s", type=float, default=None,
                          help="the optimal-control horizon, time to come to rest (default 6 s; shorter solves faster)")
    feasible.add_argument("--controller-tilt-rate", action="store_true",
                          help="bound |psi_dot| by the scenario's controller.tilt_rate_limit_rad_s too (default: by "
                               "the state limit only, as any controller may tilt)")
    feasible.add_argument("--swing-limit-deg", type=float, default=None, metavar="DEG",
                          help="bound the load's swing from the vertical, |theta|, too (degrees; default: none)")
    feasible.add_argument("--json", type=Path, help="also write the figures as JSON here")
    return parser


def _positive(name: str, value: int | None) -> None:
    if value is not None and value <= 0:
        raise SpecError(f"{name} {value} must be >= 1")


def _run(args: argparse.Namespace) -> int:
    from campaign.engine import run_campaign

    spec = load_spec(args.spec)
    if args.seed is not None:
        spec = spec.with_seed(args.seed)
    _positive("--flights", args.flights)
    _positive("--workers", args.workers)
    if not (math.isfinite(args.checkpoint_s) and args.checkpoint_s > 0):
        raise SpecError(f"--checkpoint-s {args.checkpoint_s} must be > 0")
    if args.resume and (args.out / "campaign.json").exists():
        previous = load_meta(args.out)
        if previous.source != spec.source or previous.seed != spec.seed:
            raise SpecError(f"--resume: {args.out} holds another campaign (scenario or seed differs)")
    flights = args.flights if args.flights is not None else spec.flights
    tty = sys.stdout.isatty()

    def on_row(row: dict[str, Any]) -> None:
        if not tty:
            print(f"flight {row['flight']} {row['verdict']}", flush=True)

    outcome = run_campaign(spec, flights, args.out, workers=args.workers, scheduler=args.scheduler,
                           resume=args.resume, json_path=args.json, progress=tty,
                           checkpoint_s=args.checkpoint_s, on_row=on_row)
    s = outcome.summary
    if not args.no_figures and s["flights"]:
        try:
            import matplotlib  # noqa: F401 - the plot extra
        except ImportError:
            print("figures skipped: matplotlib is not installed (the plot extra)", file=sys.stderr)
        else:
            from campaign.figures import write_figures

            write_figures(read_rows(args.out), args.out / "figures", spec.name)
    print(f"{s['flights']} of {s['requested']} flights: arrived {s['arrived']}, refused {s['refused']}, "
          f"timed out {s['timed_out']}, limit violations {s['limit_violations']}, left box {s['left_box']}, "
          f"lost {s['lost']} (over an angle limit, any verdict: {s['over_angle_limit']}); "
          f"deadline overruns {s['deadline_overruns']}; {s['flights_per_s']:.2f} flights/s "
          f"on {s['workers']} workers; results in {args.out}", flush=True)
    if outcome.interrupted:
        print("interrupted: the finished flights are kept; `--resume` flies the rest", file=sys.stderr)
        return 130
    return 0


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


def _replay(args: argparse.Namespace) -> int:
    from campaign.closed_loop import fly

    spec = load_meta(args.results)
    rows = {int(r["flight"]): r for r in read_rows(args.results)}
    if args.flight not in rows:
        raise ResultsError(f"flight {args.flight} is not in {args.results} ({len(rows)} flights)")
    log = args.log or args.results / f"flight-{args.flight}.jsonl"
    row = fly(spec.flight(args.flight), flight_log=log)
    stored = rows[args.flight]
    differ = [k for k in stored if k not in TIMING_COLUMNS and not _same(stored[k], row.get(k))]
    print(f"flight {args.flight}: {row['verdict']}, final ({row['final_x_m']:.3f}, {row['final_y_m']:.3f}) m; "
          f"flight log {log}")
    if differ:
        for k in differ:
            print(f"  differs from its row: {k} = {row.get(k)!r}, row has {stored[k]!r}")
        return 1
    print("identical to its row (compute timings are measured anew)")
    return 0


def _compare(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from campaign.closed_loop import VERDICTS

    a, b = ({int(r["flight"]): r for r in read_rows(p)} for p in (args.a, args.b))
    table = Table(title="campaign compare")
    table.add_column("")
    table.add_column(str(args.a), justify="right")
    table.add_column(str(args.b), justify="right")
    table.add_row("flights", str(len(a)), str(len(b)))
    for verdict in VERDICTS:
        table.add_row(verdict, *(str(sum(1 for r in rows.values() if r["verdict"] == verdict)) for rows in (a, b)))

    def median(rows: dict[int, dict[str, Any]], key: str) -> str:
        import numpy as np

        values = [r[key] for r in rows.values() if r["verdict"] == "arrived" and math.isfinite(r[key])]
        return f"{np.median(values):.2f}" if values else "-"

    for key in ("settle_s", "overshoot_m", "max_psi_deg", "max_psi_minus_theta_deg"):
        table.add_row(f"{key} median (arrived)", median(a, key), median(b, key))
    for key in ("deadline_overruns", "fallbacks"):
        table.add_row(f"{key} total", *(str(int(sum(r[key] for r in rows.values()))) for rows in (a, b)))
    console = Console(highlight=False)
    console.print(table)
    changed = [i for i in sorted(set(a) & set(b)) if a[i]["verdict"] != b[i]["verdict"]]
    console.print(f"{len(changed)} of {len(set(a) & set(b))} shared flights changed verdict"
                  + (": " + ", ".join(f"{i} {a[i]['verdict']}->{b[i]['verdict']}" for i in changed[:20])
                     if changed else ""))
    return 0


def _flight_ids(names: list[str], seed: int) -> list[tuple[int, int]]:
    ids = []
    for name in names:
        seed_text, _, index_text = name.rpartition(":")
        try:
            ids.append((int(seed_text) if seed_text else seed, int(index_text)))
        except ValueError:
            raise SpecError(f"flight {name!r} must be an index or SEED:INDEX, e.g. 174 or 1:252") from None
        if ids[-1][1] < 0:
            raise SpecError(f"flight {name!r}: the index must be >= 0")
    return ids


def _feasible(args: argparse.Namespace) -> int:
    import json

    from campaign.feasibility import HORIZON_S, MARGIN, controller_flight, least_angle, tolerated_hold

    spec = load_spec(args.spec)
    ids = _flight_ids(args.flights, spec.seed if args.seed is None else args.seed)
    horizon_s = HORIZON_S if args.horizon_s is None else args.horizon_s
    if not (math.isfinite(horizon_s) and horizon_s > 0.0):
        raise SpecError(f"--horizon-s {horizon_s} must be a positive number of seconds")
    if not (math.isfinite(args.longest_hold_s) and 0.0 <= args.longest_hold_s < horizon_s):
        raise SpecError(f"--longest-hold-s {args.longest_hold_s} must lie in [0, {horizon_s:g}) s (the horizon)")
    swing = None if args.swing_limit_deg is None else math.radians(args.swing_limit_deg)
    if swing is not None and not (math.isfinite(swing) and MARGIN < swing <= math.pi):
        raise SpecError(f"--swing-limit-deg {args.swing_limit_deg} must lie in ({math.degrees(MARGIN):.2f}, 180] "
                        "degrees (above the solve's margin)")
    rows = []
    for seed, index in ids:
        flight = spec.with_seed(seed).flight(index)
        round_trip_s = flight.delay_up_s + flight.delay_down_s
        rate = flight.controller.tilt_rate_limit_rad_s if args.controller_tilt_rate else None
        options = {"horizon_s": horizon_s, "tilt_rate_rad_s": rate, "thrust_floor_n": args.thrust_floor,
                   "swing_limit_rad": swing}
        flown = controller_flight(flight)
        instant = least_angle(flight, **options)
        hold_s, sweep = tolerated_hold(flight, from_s=round_trip_s, to_s=args.longest_hold_s, **options)
        row = {"seed": seed, "flight": index, "wind_n": math.hypot(*flight.wind_n), "gust_std_n": flight.gust_std_n,
               "round_trip_s": round_trip_s, "tilt_rate_limit_rad_s": rate, "thrust_floor_n": args.thrust_floor,
               "swing_limit_deg": args.swing_limit_deg,
               "controller": {"verdict": flown["verdict"], "limit": flown["limit"],
                              "limit_excess_deg": flown["limit_excess"],
                              "max_psi_deg": flown["max_psi_deg"],
                              "max_psi_minus_theta_deg": flown["max_psi_minus_theta_deg"],
                              "max_tilt_rate_rad_s": flown["max_tilt_rate_rad_s"],
                              "max_swing_deg": math.degrees(flown["max_swing_rad"])},
               "instant": _solve_row(instant),
               "tolerated_hold_s": hold_s, "holds": [_solve_row(r) for r in sweep]}
        rows.append(row)
        at_round_trip = sweep[0]
        print(f"{seed}:{index}: wind {row['wind_n']:.2f} N; the controller {_flown_text(flown)}; "
              f"at once {_angle_text(instant)}; "
              f"after the round trip ({at_round_trip.hold_s:.1f} s) {_angle_text(at_round_trip)}; "
              f"flyable after a hold of up to {'-' if hold_s is None else f'{hold_s:.1f} s'}", flush=True)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"spec": str(args.spec), "horizon_s": horizon_s, "flights": rows}, indent=1)
                             + "\n")
    return 0


def _solve_row(result: Feasibility) -> dict[str, Any]:
    return {"hold_s": result.hold_s, "found": result.found, "status": result.status,
            "least_angle_deg": result.least_angle_deg, "least_command_n": result.least_command_n,
            "flyable": result.flyable,
            "replay_max_psi_deg": result.replay["max_psi_deg"],
            "replay_max_psi_minus_theta_deg": result.replay["max_psi_minus_theta_deg"],
            "replay_max_tilt_rate_rad_s": result.replay["max_tilt_rate_rad_s"],
            "replay_max_swing_deg": math.degrees(result.replay["max_swing_rad"]),
            "replay_verdict": result.replay["verdict"]}


def _flown_text(row: dict[str, Any]) -> str:
    worst = max(row["max_psi_deg"], row["max_psi_minus_theta_deg"])
    return f"{row['verdict']}, {worst:.1f} degrees, swing {math.degrees(row['max_swing_rad']):.1f}"


def _angle_text(result: Feasibility) -> str:
    if not result.found:
        return f"no trajectory found ({result.status})"
    replayed = result.replay
    worst = max(replayed["max_psi_deg"], replayed["max_psi_minus_theta_deg"])
    if result.flyable:
        return f"{worst:.1f} degrees (flyable)"
    judged = [replayed["verdict"]]  # the campaign's, then the solve's own limits the replay broke
    if not result.rate_kept:
        judged.append(f"tilt rate {replayed['max_tilt_rate_rad_s']:.2f} rad/s over {result.tilt_rate_rad_s:g}")
    if not result.swing_kept:
        judged.append(f"swing {math.degrees(replayed['max_swing_rad']):.1f} degrees over "
                      f"{math.degrees(result.swing_limit_rad):g}")
    return f"{worst:.1f} degrees ({', '.join(judged)})"


def main(argv: list[str] | None = None) -> int:
    """Run one campaign command; returns its exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    try:
        return {"run": _run, "replay": _replay, "compare": _compare, "feasible": _feasible}[args.command](args)
    except (SpecError, ResultsError) as exc:
        print(f"campaign {args.command}: {exc}", file=sys.stderr, flush=True)
        return 2
    except KeyboardInterrupt:
        print(f"campaign {args.command}: interrupted", file=sys.stderr, flush=True)
        return 130


if __name__ == "__main__":
    sys.exit(main())
