"""Render ``docs/benchmarks.md``, and the README's "Where it stands", from the benchmarks' own JSON in ``docs/data/``.

Usage: ``python benchmarks/render_docs.py [--check]``. Each benchmark writes its figures with
``--json docs/data/NAME.json`` (the command is in :data:`BENCHMARKS`); this script turns them into
the one table readers see, and the README's summary of the envelope into the text between its
:data:`README_BLOCK` markers, so a figure is written down in exactly one place and cannot drift
from its measurement. ``--check`` exits 1 when either is not what the data renders to (the
test suite checks both).
"""

from __future__ import annotations

import argparse
import json
import sys
import textwrap
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "docs" / "data"
OUT = ROOT / "docs" / "benchmarks.md"
README = ROOT / "README.md"

Data = dict[str, Any]


@dataclass(frozen=True)
class Row:
    figure: str
    value: Callable[[Data], str]
    target: str = ""


@dataclass(frozen=True)
class Benchmark:
    name: str  # docs/data/NAME.json
    command: str
    what: str
    rows: tuple[Row, ...] | Callable[[Data], tuple[Row, ...]]  # fixed, or one per item of the data


def _step(scenario: str) -> tuple[Row, ...]:
    def s(d: Data) -> Data:
        return d[scenario]  # type: ignore[no-any-return]
    return (
        Row(f"{scenario}: ours p50 / p99 / max",
            lambda d: f"{s(d)['ours']['p50_ms']:.3f} / {s(d)['ours']['p99_ms']:.3f} / {s(d)['ours']['max_ms']:.2f} ms",
            "p99 <= 0.2 ms" if scenario == "nominal" else "p99 <= 1.0 ms"),
        Row(f"{scenario}: baseline p99, ratio p99",
            lambda d: f"{s(d)['baseline']['p99_ms']:.0f} ms, x{s(d)['ratio_p99']:.0f}", ">= 100"),
        Row(f"{scenario}: fallbacks, max abs(psi - theta), settle (5 cm)",
            lambda d: f"{s(d)['fallbacks']}, {s(d)['max_abs_psi_minus_theta_rad']:.2f} rad, "
                      f"{s(d)['settle_s']} s"),
    )


def _campaign_where(d: Data) -> str:
    w = d["where_time_goes"]
    return (f"{w['modelled_wire_s']:.2f} / {w['real_bytes_s']:.2f} s (x{w['real_over_modelled']:.2f}); "
            f"{w['set_up_s']:.2f}, {w['integration_s']:.2f}, {w['controller_s']:.2f}, {w['other_s']:.2f} s")


def _p(row: Data | None) -> str:
    return "-" if row is None else f"{row['p50']:.2f} / {row['p99']:.2f} / {row['max']:.1f} ms"


def _both(get: Callable[[Data], str]) -> Callable[[Data], str]:
    """Ours, and the baseline's when the run flew one."""
    return lambda d: get(d) + (f" (baseline {get(d['baseline'])})" if "baseline" in d else "")


_SITL_ROWS = (
    Row("lockstep 60 s, a ground station attached, Zenoh on: real-time factor",
        _both(lambda d: f"{d['lockstep']['realtime_factor']:.1f}"), ">= 100"),
    Row("lockstep, no ground station, Zenoh on: real-time factor",
        _both(lambda d: f"{d['lockstep_no_gcs']['realtime_factor']:.1f}")),
    Row("lockstep: state to command p50 / p99 / max", _both(lambda d: _p(d["lockstep"]["state_to_command_ms"]))),
    Row("real time 60 s, three ground-station links: response p50 / p99 / max",
        _both(lambda d: _p(d["realtime"]["response_ms"])), "p99 <= 1 ms, max <= 5 ms"),
    Row("real time: misses (slips)", _both(lambda d: f"{d['realtime']['misses']} ({d['realtime']['slips']})"), "0"),
    Row("real time: release jitter p50 / p99 / max", _both(lambda d: _p(d["realtime"]["release_jitter_ms"]))),
    Row("real time, no warm lead (--warm-lead-ms 0): response p50 / p99 / max",
        lambda d: _p(d["realtime_no_warm_lead"]["response_ms"])),
    Row("real time, no warm lead: release jitter p50 / p99 / max",
        lambda d: _p(d["realtime_no_warm_lead"]["release_jitter_ms"])),
    *(Row(f"real time: {stage} p50 / p99 / max", lambda d, s=stage: _p(d["realtime"]["stages_ms"][s]))
      for stage in ("receive", "compute", "send", "after_command")),
    Row("real time: after-command work shed, by task",
        lambda d: ", ".join(f"{k} {v}" for k, v in (d["realtime"]["shed"] or {}).items()) or "none"),
)

def _wcet() -> tuple[Row, ...]:
    def times(d: Data) -> str:
        return f"{d['p50_ms']:.2f} / {d['p99_ms']:.2f} / {d['max_ms']:.1f} ms"

    def spent(d: Data) -> str:
        return str(d.get("fallback_statuses", {}).get("time_limit_reached", 0))
    return (
        Row("ours: p50 / p99 / max", lambda d: times(d["ours"]), "p99 <= 2 ms, max <= 10 ms"),
        Row("ours: thread CPU p50 / p99 / max", lambda d: times(d["ours"]["cpu"])),
        Row("ours: over the deadline, non-finite, out of limits",
            lambda d: f"{d['ours']['over_deadline']}, {d['ours']['nonfinite']}, {d['ours']['out_of_limit']}",
            "0, 0, 0"),
        Row("cycles whose budget ran out (fallback time_limit_reached): ours; baseline",
            lambda d: f"{spent(d['ours'])}; {spent(d['baseline'])}", "0"),
        Row("trees: this one, the baseline",
            lambda d: f"{d.get('commit', '-')}, {d.get('baseline_commit', '-')}"),
        Row("baseline: p50 / p99 / max", lambda d: times(d["baseline"])),
        Row("baseline: over the deadline, non-finite",
            lambda d: f"{d['baseline']['over_deadline']}, {d['baseline']['nonfinite']}"),
    )


def _counts(run: Data | None) -> str:
    if run is None:
        return "-"
    return " / ".join(str(run[k]) for k in ("arrived", "refused", "timed_out", "limit_violations", "left_box", "lost"))


def _changes(c: Data) -> str:
    def flights(key: str) -> str:
        listed = c[f"{key}_flights"][:10]
        return f" ({', '.join(map(str, listed))}{', ...' if c[key] > len(listed) else ''})" if listed else ""
    return (f"{c['bad_only_in_baseline']}{flights('bad_only_in_baseline')} / {c['bad_only_here']}"
            f"{flights('bad_only_here')} / {c['bad_in_both']}")


def _envelope() -> tuple[Row, ...]:
    def seed_rows(seed: str) -> tuple[Row, ...]:
        def run(d: Data, name: str) -> Data | None:
            return d["seeds"].get(seed, {}).get(name)  # type: ignore[no-any-return]

        def timing(r: Data | None) -> str:
            if r is None:
                return "-"
            which = r.get("overrun_flights")  # recorded since 2026-12-24
            flights = f": {', '.join(map(str, which))}" if which else ""
            return f"{r['deadline_overruns']} ({r['flights_with_overruns']}{flights}), {r['compute_max_ms']:.1f} ms"

        def over(r: Data | None) -> str:
            return "-" if r is None or "over_angle_limit" not in r else str(r["over_angle_limit"])  # since 2026-12-24

        def settle(r: Data | None) -> str:
            s = None if r is None else r["settle_s"]
            return "-" if s is None or s["p50"] is None else f"{s['p50']:.1f} / {s['p95']:.1f} s"
        return (
            Row(f"seed {seed}: arrived / refused / timed out / over a limit / left box / lost",
                lambda d: f"{_counts(run(d, 'ours'))} (baseline {_counts(run(d, 'baseline'))})",
                "lost, left box, over a limit: 0; arrived: 99 % of the admissible"),
            Row(f"seed {seed}: over an angle limit, whatever the verdict",
                lambda d: f"{over(run(d, 'ours'))} (baseline {over(run(d, 'baseline'))})", "0"),
            Row(f"seed {seed}: flights bad only in the baseline / only here / in both",
                lambda d: _changes(d["seeds"][seed]["changes"]) if "changes" in d["seeds"].get(seed, {}) else "-"),
            Row(f"seed {seed}: cycles over the deadline (flights), slowest cycle's CPU",
                lambda d: f"{timing(run(d, 'ours'))} (baseline {timing(run(d, 'baseline'))})", "0"),
            Row(f"seed {seed}: settle p50 / p95 of the arrived",
                lambda d: f"{settle(run(d, 'ours'))} (baseline {settle(run(d, 'baseline'))})"),
        )
    return (Row("trees: this one, the baseline", lambda d: f"{d['commit']}, {d.get('baseline_commit', '-')}"),
            Row("flights per seed", lambda d: str(d["flights"])),
            *(row for seed in _ENVELOPE_SEEDS for row in seed_rows(seed)))


_ENVELOPE_SEEDS = ("0", "1", "3", "7", "11")  # benchmarks/envelope.py's SEEDS


_FEASIBILITY_FLIGHTS = ("0:174", "0:919", "0:1008", "1:252", "1:1139", "1:1637", "1:1739",
                        "0:714", "0:185", "0:681", "0:1380", "0:1485")

_UNSEEN_BAD_FLIGHTS = ("3:134", "3:745", "7:745", "7:1421")  # bad on the seeds no tuning looked at
_SWING_FLIGHTS = ("0:174", "0:919", "0:1276", "1:1139", "1:1637")  # the envelope's bad flights at 2 rad/s
_SWING_DEGREES = (35, 30)  # the swing bounds of the feasibility_swing_DEG files


def _feasibility(d: Data) -> tuple[Row, ...]:
    """One row per flight of ``campaign feasible --json``."""
    def text(f: Data) -> str:
        def angle(r: Data) -> str:
            if not r["found"]:
                return "none found"
            worst = max(r["replay_max_psi_deg"], r["replay_max_psi_minus_theta_deg"])
            return f"{worst:.1f}" + ("" if r["flyable"] else f" ({r['replay_verdict']})")
        hold = f["tolerated_hold_s"]
        flown = f"the controller {_flown(f['controller'])}; " if "controller" in f else ""  # since 2026-12-25
        return (f"{f['wind_n']:.2f} N, gusts {f['gust_std_n']:.2f} N; {flown}{angle(f['instant'])}; "
                f"{f['round_trip_s'] * 1e3:.0f} ms: {angle(f['holds'][0])}; "
                + ("-" if hold is None else f"{hold:.1f} s"))
    return tuple(Row(f"flight {f['seed']}:{f['flight']}", lambda _d, f=f: text(f)) for f in d["flights"])


def _flown(c: Data) -> str:
    """The controller's own flight of a yardstick row: its verdict, the limit it broke and by how
    much, its largest angle and the load's largest swing (degrees)."""
    broke = f" ({c['limit']} +{c['limit_excess_deg']:.1f})" if c["limit"] else ""
    worst = max(c["max_psi_deg"], c["max_psi_minus_theta_deg"])
    return f"{c['verdict']}{broke}, {worst:.1f}, swing {c['max_swing_deg']:.1f}"


BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark("controller_step",
              "python benchmarks/controller_step.py --repeats 3 --json docs/data/controller_step.json",
              "the full cycle (estimator, OTS, gamma, MPC) of the default (robust) preset over 150 closed-loop "
              "steps on the nonlinear model; the baseline rebuilds a cvxpy problem every step and solves it with "
              "Clarabel, as the paper's code does; median of 3 repeats",
              _step("nominal") + _step("stress")),
    Benchmark("controller_wcet",
              "python benchmarks/controller_wcet.py --baseline MAIN_CHECKOUT --json docs/data/controller_wcet.json",
              "cold single cycles from 10,000 seeded states (inside the box, just outside, up to 1 km and 100 m/s, "
              "angles past their limits, swinging load), each with the 20 ms deadline as its budget and the "
              "garbage collector paused, as in the flight loop; the baseline is the same script run on a checkout "
              "of main",
              _wcet()),
    Benchmark("envelope",
              "python benchmarks/envelope.py --baseline MAIN_CHECKOUT --json docs/data/envelope.json",
              "the declared envelope (`campaigns/envelope.toml`, the README's Campaigns section) flown in-process "
              "by `campaign run` for seeds 0, 1, 3, 7 and 11 (the tuning was measured on 0 and 1; 3, 7 and 11 were "
              "first flown after it, on 2026-12-25), by the baseline checkout and then by this tree, the same "
              "flights in both; a flight is bad when it is over an angle limit by more than 1 degree, out of the "
              "box or lost, judged on the truth at every 1 ms step; compute is the controller thread's CPU time",
              _envelope()),
    Benchmark("sim_speed", "python benchmarks/sim_speed.py --json docs/data/sim_speed.json",
              "the simulator alone",
              (Row("dynamics alone (1 ms RK4): simulated s per wall s", lambda d: f"{d['dynamics_rtf']:.0f}", ">= 500"),
               Row("lockstep over UDP, scripted peer answering at once", lambda d: f"{d['lockstep_rtf']:.0f}",
                   ">= 100"))),
    Benchmark("cli_startup", "python benchmarks/cli_startup.py --baseline DIR --json docs/data/cli_startup.json",
              "wall time of `gcs status --help`, this tree against DIR, a checkout from before matplotlib and "
              "psutil moved to extras, run alternately",
              (Row("ours / baseline, median", lambda d: f"{d['ours_median_s']:.2f} / {d['baseline_median_s']:.2f} s "
                   f"(median of {d['runs']})"),
               Row("ratio baseline / ours", lambda d: f"x{d['ratio_baseline_over_ours']:.2f}"))),
    Benchmark("campaign_speed", "python benchmarks/campaign_speed.py --json docs/data/campaign_speed.json",
              "200 flights of 20 s from campaigns/envelope.toml in-process on a local Dask cluster (one worker "
              "per core) against the first of them (`--lockstep-sample`, 5 by default; the count is in the "
              "cross-check row) flown one at a time as the three-process lockstep SITL (as far as lockstep can "
              "fly them: at rest, the first target, no link faults), each also cross-checked in-process",
              (Row("in-process flights/s (with the cluster's start)",
                   lambda d: f"{d['flights_per_s']:.2f} ({d['flights_per_s_with_startup']:.2f}) on {d['workers']} "
                             "workers", ">= 10"),
               Row("lockstep SITL flights/s, ratio", lambda d: f"{d['lockstep_flights_per_s']:.3f}, x{d['ratio']:.1f}",
                   ">= 10"),
               Row("cross-check: same verdict / final within 1 mm / every command bit-identical",
                   lambda d: f"{d['crosscheck']['same_verdict']} / {d['crosscheck']['final_within_1mm']} / "
                             f"{d['crosscheck']['bit_identical']} of {d['crosscheck']['flights']}", "all"),
               Row("one flight: modelled wire / real bytes; set-up, integration, controller, the rest",
                   _campaign_where),
               Row("results file, 200 rows: Parquet / Feather / CSV / JSON lines (KB; write / read ms)",
                   lambda d: " / ".join(f"{d['formats'][k]['bytes'] / 1e3:.0f} ({d['formats'][k]['write_s'] * 1e3:.0f}"
                                        f" / {d['formats'][k]['read_s'] * 1e3:.0f})"
                                        for k in ("parquet", "feather", "csv", "jsonl"))))),
    Benchmark("feasibility", "python -m campaign feasible campaigns/envelope.toml " + " ".join(_FEASIBILITY_FLIGHTS)
              + " --json docs/data/feasibility.json",
              "could any controller have kept these envelope flights within every limit? Optimal control on the "
              "truth with its mean wind known (IPOPT through CasADi; the module docstring of "
              "`campaign/feasibility.py` states the problem), each trajectory found flown again on the simulator "
              "and judged by the campaign's verdict. The first seven were the envelope's bad flights (out of the "
              "box or over an angle limit) when this benchmark was first run, with an earlier controller (the "
              "controller column says what this tree's controller makes of them); the last five are flights of "
              "seed 0 with 4 N or more of wind that the "
              "controller flew within every limit, the five that start nearest a wall on the downwind side of "
              "either axis. Per flight: "
              "wind and gusts; the controller's own flight (`campaign run`'s verdict, the limit it broke and by "
              "how many degrees, its largest angle and the load's largest swing from the vertical, degrees); "
              "the largest angle (degrees) of the least-angle trajectory with no reaction time; "
              "the same after the flight's loop round trip of failsafe flight; the longest such hold after which "
              "a flyable trajectory is still found (one period at a time)",
              _feasibility),
    Benchmark("feasibility_tilt_rate", "python -m campaign feasible campaigns/envelope.toml "
              + " ".join(_FEASIBILITY_FLIGHTS + ("0:1276",))
              + " --controller-tilt-rate --json docs/data/feasibility_tilt_rate.json",
              "the same flights, and 0:1276 (over the tilt limit with the 2 rad/s tilt-rate limit), with "
              "|psi_dot| bounded by the controller's own `tilt_rate_limit_rad_s` as well (the default's 2 rad/s), "
              "on the trajectory and on its replay: a flyable answer is one that the controller's limits allow",
              _feasibility),
    Benchmark("feasibility_forward_thrust", "python -m campaign feasible campaigns/envelope.toml "
              + " ".join(_FEASIBILITY_FLIGHTS + ("0:1276",) + _UNSEEN_BAD_FLIGHTS)
              + " --controller-tilt-rate --thrust-floor 0 --json docs/data/feasibility_forward_thrust.json",
              "the flights of `feasibility_tilt_rate`, and the bad flights of the seeds first flown on 2026-12-25 "
              "(3:134, 3:745, 7:745, 7:1421), with no reverse thrust as well (each thrust >= 0 N). With "
              "reverse thrust a trajectory may flip its thrust's sign and dive to hold the tilt (flight 0:174's "
              "from the controller's own state at 0.38 s: -16.8 N on one thruster, a 5 m dive at up to 10 m/s), "
              "which a controller linearised about a trim does not find",
              _feasibility),
    *(Benchmark(f"feasibility_swing_{deg}", "python -m campaign feasible campaigns/envelope.toml "
                + " ".join(_SWING_FLIGHTS) + f" --controller-tilt-rate --thrust-floor 0 --swing-limit-deg {deg}"
                + f" --json docs/data/feasibility_swing_{deg}.json",
                f"the envelope's five bad flights of `feasibility_forward_thrust` with the load's swing from the "
                f"vertical bounded as well, |theta| <= {deg} degrees, on the trajectory and on its replay",
                _feasibility) for deg in _SWING_DEGREES),
    Benchmark("soak", "python benchmarks/soak.py --minutes 10 --json docs/data/soak.json",
              "vehicle-sim and the autopilot in real time for 10 minutes, a new random target in |x|, |y| <= 5 m "
              "every 10 s, while a busy loop spins on the last core (the autopilot under SCHED_FIFO, as it asks "
              "by default)",
              (Row("deadline misses (overruns, slips), cycles",
                   lambda d: f"{d['misses']} ({d['overruns']}, {d['slips']}), {d['cycles']}", "0"),
               Row("targets reached within 0.1 m (worst final error); OFFBOARD drops",
                   lambda d: f"{d['targets_reached']} of {d['targets']} ({d['final_error_m_max']:.3f} m); "
                             f"{d['offboard_drops']}"),
               Row("compute p99 / max; response p99 / max",
                   lambda d: f"{d['compute_ms']['p99']:.2f} / {d['compute_ms']['max']:.2f} ms; "
                             f"{d['response_ms']['p99']:.2f} / {d['response_ms']['max']:.2f} ms"),
               Row("autopilot RSS growth after the first window", lambda d: f"{d['rss_growth_mb']:+.1f} MB"))),
    Benchmark("retune", "python benchmarks/retune.py --baseline MAIN_CHECKOUT --json docs/data/retune.json",
              "vehicle-sim and the autopilot in real time (SCHED_FIFO 20) hold (3, 2) m while `gcs param set` "
              "changes MPC_Q_X 12 times, 4 s apart, each to a value not flown before; two flights of each tree, "
              "interleaved; the baseline is a checkout of main",
              (Row("trees: this one, the baseline", lambda d: f"{d['ours']['commit']}, {d['baseline']['commit']}"),
               Row("deadline misses (overruns, slips), cycles: ours; baseline",
                   lambda d: "; ".join(f"{r['misses']} ({r['overruns']}, {r['slips']}), {r['cycles']}"
                                       for r in (d["ours"], d["baseline"])), "0"),
               Row("response max: ours; baseline", lambda d: f"{d['ours']['response_max_ms']:.2f}; "
                   f"{d['baseline']['response_max_ms']:.2f} ms"),
               Row("changes acknowledged; switches to the new controller (T median, max: s after set)",
                   lambda d: f"{d['ours']['changes']}; {d['ours']['switches']} ({d['ours']['in_force_s_median']:.2f}, "
                             f"{d['ours']['in_force_s_max']:.2f})"),
               Row("after-command work max: ours; baseline", lambda d: f"{d['ours']['after_command_max_ms']:.1f}; "
                   f"{d['baseline']['after_command_max_ms']:.1f} ms"),
               Row("autopilot RSS after the goto, at the end: ours; baseline",
                   lambda d: "; ".join(", ".join(f"{f['rss_mb'][0]:.0f} -> {f['rss_mb'][1]:.0f}" for f in r["flights"])
                                       + " MB" for r in (d["ours"], d["baseline"]))))),
    Benchmark("sitl_flight", "python benchmarks/sitl_flight.py --baseline /tmp/speed-base --json "
              "docs/data/sitl_flight.json",
              "the three programs as processes, flying (5, 5), (-5, 8), (0, 0); the baseline is the tree before "
              "command-first (`git worktree add /tmp/speed-base 870ef0d`), flown interleaved with ours; both "
              "autopilots under SCHED_FIFO 20; lockstep factors are the median of 3 flights",
              _SITL_ROWS),
)


def conditions(c: Data) -> str:
    """The sentence under a benchmark's table, from the ``conditions`` its JSON records (benchmarks/machine.py)."""
    text = f"Measured {c['date']} on {c['cores']} cores of {c['cpu']}"
    if c["steal_s"] is None:
        return text + "; the system does not count stolen time."
    return (text + f"; the host took {c['steal_s']:.1f} of the run's {c['wall_s'] * c['cores']:.0f} CPU-seconds "
            f"({c['steal_share']:.1%} steal); 1-minute load average {c['loadavg_1min'][0]:.1f} before, "
            f"{c['loadavg_1min'][1]:.1f} after.")


_BAD = ("limit_violated", "left_box", "lost")
README_BLOCK = ("<!-- where-it-stands: generated by benchmarks/render_docs.py from docs/data; do not edit -->",
                "<!-- /where-it-stands -->")


def _span(values: list[float], unit: str, digits: int = 1) -> str:
    lo, hi = min(values), max(values)
    return f"{lo:.{digits}f}{unit}" if f"{lo:.{digits}f}" == f"{hi:.{digits}f}" else \
        f"{lo:.{digits}f} to {hi:.{digits}f}{unit}"


def _holds(flights: list[Data]) -> str:
    """The tolerated holds of yardstick rows: their span, and the flights with none."""
    found = [f["tolerated_hold_s"] for f in flights if f["tolerated_hold_s"] is not None]
    none = [f"{f['seed']}:{f['flight']}" for f in flights if f["tolerated_hold_s"] is None]
    text = f"tolerating {_span(found, ' s')} of failsafe flight at the start" if found else ""
    if none:
        text += ("; " if text else "") + f"none found for {', '.join(none)} after its loop round trip"
    return text


def _broken(c: Data) -> str:
    """What the controller's flight of a yardstick row broke, in words."""
    if c["verdict"] == "limit_violated":
        return f"{c['limit']}, by {c['limit_excess_deg']:.1f} degrees"
    return {"left_box": "out of the box", "lost": "lost"}[c["verdict"]]


def where_it_stands(data_dir: Path = DATA) -> str:
    """The README's paragraph on where the declared envelope and the worst-case cycle stand, from
    ``envelope.json``, the yardstick's files (``feasibility_forward_thrust.json``,
    ``feasibility_swing_*.json``) and ``controller_wcet.json``."""
    text = _envelope_stands(data_dir)
    path = data_dir / "controller_wcet.json"
    if not path.exists():
        return text
    wcet = json.loads(path.read_text())
    ours = wcet["ours"]
    spent = ours.get("fallback_statuses", {}).get("time_limit_reached", 0)
    return text + (f" Cold single cycles from {ours['states']} states of every kind (run of "
                   f"{wcet['conditions']['date'][:10]}, tree {wcet.get('commit', '-')}): p99 {ours['p99_ms']:.1f} ms "
                   f"and the longest {ours['max_ms']:.1f} ms, against targets of 2 and 10 ms; {spent} ran out of "
                   f"the budget and {ours['over_deadline']} ran past the deadline.")


def _envelope_stands(data_dir: Path) -> str:
    """The envelope's part of :func:`where_it_stands`."""
    def load(name: str) -> Data | None:
        path = data_dir / f"{name}.json"
        return json.loads(path.read_text()) if path.exists() else None

    envelope = load("envelope")
    if envelope is None:
        return "**Where it stands.** The envelope benchmark has not been run in this revision."
    runs = [entry["ours"] for entry in envelope["seeds"].values()]
    total = sum(r["flights"] for r in runs)
    admissible = total - sum(r["refused"] for r in runs)
    arrived = sum(r["arrived"] for r in runs)
    names = list(envelope["seeds"])
    seeds = names[0] if len(names) == 1 else f"{', '.join(names[:-1])} and {names[-1]}"
    text = (f"**Where it stands.** On the declared envelope (seeds {seeds}, {total} flights; run of "
            f"{envelope['conditions']['date'][:10]}, tree {envelope['commit']}) {sum(r['lost'] for r in runs)} "
            f"flights are lost and {sum(r['left_box'] for r in runs)} leave the box, and "
            f"{sum(r['over_angle_limit'] for r in runs)} break an angle limit by more than the verdict's 1 degree. "
            f"{arrived} of the {admissible} flights with an admissible target arrive "
            f"({arrived / admissible:.0%}). {sum(r['deadline_overruns'] for r in runs)} cycles run past the "
            f"deadline on that run's host; the slowest takes {max(r['compute_max_ms'] for r in runs):.1f} ms.")
    forward = load("feasibility_forward_thrust")
    if forward is None or not all("controller" in f for f in forward["flights"]):
        return text
    bad = [f for f in forward["flights"] if f["controller"]["verdict"] in _BAD]
    if all("bad_flights" in r for r in runs):  # recorded since 2026-12-25
        in_run = [(int(seed), b["flight"]) for seed, entry in envelope["seeds"].items()
                  for b in entry["ours"]["bad_flights"]]
        followed = {(f["seed"], f["flight"]) for f in forward["flights"]}
        missing = [f"{seed}:{flight}" for seed, flight in in_run if (seed, flight) not in followed]
        if in_run:
            text += (f" The yardstick follows {len(in_run) - len(missing)} of the run's {len(in_run)} bad flights"
                     + (f", not {', '.join(missing)}." if missing else "."))
    if not bad:
        return text + " The controller flies every flight the yardstick follows within its limits."
    names = ", ".join(f"{f['seed']}:{f['flight']} ({_broken(f['controller'])})" for f in bad)
    text += (f" Of the flights the yardstick follows, the controller breaks a limit on {len(bad)}: {names}, "
             f"in {_span([f['wind_n'] for f in bad], ' N', 2)} of wind with "
             f"{_span([1e3 * f['round_trip_s'] for f in bad], ' ms', 0)} of link delay both ways together; its "
             f"flights of them swing the load to {_span([f['controller']['max_swing_deg'] for f in bad], ' degrees')} "
             "from the vertical. With the controller's tilt rate and no reverse thrust (`--controller-tilt-rate "
             "--thrust-floor 0`), `campaign feasible` finds trajectories on the truth within every limit, "
             f"{_holds(bad)}.")
    wanted = {(f["seed"], f["flight"]) for f in bad}
    for deg in _SWING_DEGREES:
        swing = load(f"feasibility_swing_{deg}")
        if swing is None:
            continue
        rows = [f for f in swing["flights"] if (f["seed"], f["flight"]) in wanted]
        if rows:
            text += f" With the load kept within {deg} degrees of the vertical as well, it finds them {_holds(rows)}."
    return text


def readme_with_block(readme: str, block: str) -> str:
    """``readme`` with the text between the :data:`README_BLOCK` markers replaced by ``block``,
    wrapped as the README is."""
    start, end = README_BLOCK
    block = textwrap.fill(block, width=92, break_long_words=False, break_on_hyphens=False)
    head, found, rest = readme.partition(start + "\n")
    _old, found_end, tail = rest.partition(end)
    if not found or not found_end:
        raise ValueError(f"README.md lacks the markers {start!r} and {end!r}")
    return head + start + "\n" + block + "\n" + end + tail


def render(data_dir: Path = DATA) -> str:
    """The Markdown of every benchmark whose data file exists, and the commands of those that do not."""
    lines = ["# Benchmark figures", "",
             "Generated by `python benchmarks/render_docs.py` from the JSON in `docs/data/`, which each command "
             "below writes; do not edit by hand. Figures are medians on the 2-core development machine, which is "
             "shared and noisy; each benchmark runs its baseline in the same run, side by side.", ""]
    missing = []
    for bench in BENCHMARKS:
        path = data_dir / f"{bench.name}.json"
        if not path.exists():
            missing.append(bench)
            continue
        data = json.loads(path.read_text())
        lines += [f"## {bench.name}", "", f"`{bench.command}`: {bench.what}.", "",
                  "| figure | value | target |", "| --- | --- | --- |"]
        rows = bench.rows(data) if callable(bench.rows) else bench.rows
        lines += [f"| {row.figure} | {row.value(data)} | {row.target} |" for row in rows]
        lines.append("")
        if "conditions" in data:
            lines += [conditions(data["conditions"]), ""]
    if missing:
        lines += ["## Not measured in this revision", ""]
        lines += [f"- {b.name}: `{b.command}`" for b in missing]
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="exit 1 if docs/benchmarks.md or the README's block is out of date")
    args = parser.parse_args(argv)
    pages = {OUT: render(), README: readme_with_block(README.read_text(), where_it_stands())}
    if args.check:
        stale = [path for path, text in pages.items() if not path.exists() or path.read_text() != text]
        for path in stale:
            print(f"{path.relative_to(ROOT)} is out of date: run python benchmarks/render_docs.py", file=sys.stderr)
        return 1 if stale else 0
    OUT.parent.mkdir(exist_ok=True)
    for path, text in pages.items():
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
