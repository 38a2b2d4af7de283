"""Parameter changes in flight: does any cycle wait for the new controller's set-up?

Usage: ``python benchmarks/retune.py [--baseline TREE] [--changes 12] [--every-s 4]
[--rounds 2] [--rt-priority 20] [--json PATH]``

Each flight starts ``vehicle-sim`` and the ``autopilot`` in real time (SCHED_FIFO
``--rt-priority``) on fresh loopback ports, flies ``gcs goto 3 2``, and while the vehicle
holds there sets ``MPC_Q_X`` by ``gcs param set`` ``--changes`` times, ``--every-s`` apart,
to 1.05, 1.1, 1.15 and on (a change of the MPC's tuning, each to a value not flown before,
so each needs a design of its own: 29 cells of the default). Figures per tree, from the
autopilot's own report and its stderr: deadline misses (overruns, slips), response and
release-jitter max, the after-command work max, the changes acknowledged, the switches to a
new controller reported (``parameters in force, T s after they were set``; changes closer
together than a design takes are in force together, one switch) and T (the baseline may
not report them: then None), and the autopilot's resident memory after the goto and at the
end. Each flight ends once the last change is in force (15 s at most). ``--baseline TREE`` flies the same flights
with another checkout's programs (for example ``git worktree add /tmp/base 7255f03``),
interleaved with ours, ``--rounds`` times each; the figures are the sums of misses and the
max of the maxima over the rounds. Every process is killed by pid at the end.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import psutil
from machine import RunConditions, tree_commit  # benchmarks/machine.py
from sitl_flight import Procs, free_port, stop_program  # benchmarks/sitl_flight.py

ROOT = Path(__file__).resolve().parents[1]
IN_FORCE = re.compile(r"parameters in force, ([0-9.]+) s after they were set")


def flight(workdir: Path, tree: Path, changes: int, every_s: float, rt_priority: int) -> dict[str, Any]:
    """One flight of ``tree``'s programs with ``changes`` parameter changes while it holds (3, 2) m."""
    sim_port, gcs_port = free_port(), free_port()
    report = workdir / "report.json"
    report.unlink(missing_ok=True)
    gcs = ["--link", f"udpout:127.0.0.1:{gcs_port}", "--connect-timeout", "20"]
    with Procs(workdir, tree) as procs:
        sim = procs.start("sim", "vehicle_sim", "--link", f"udpin:127.0.0.1:{sim_port}", "--no-zenoh")
        ap = procs.start("ap", "autopilot", "--sim", f"udpout:127.0.0.1:{sim_port}", "--gcs",
                         f"udpin:127.0.0.1:{gcs_port}", "--no-zenoh", "--report", str(report), "--quiet",
                         "--rt-priority", str(rt_priority))
        goto = procs.start("goto", "gcs_cli", "goto", "3", "2", *gcs).wait(timeout=90)
        rss_mb = [psutil.Process(ap.pid).memory_info().rss / 1e6]
        err, acknowledged, acked_at = workdir / "ap.err", 0, 0
        for k in range(changes):
            start = time.monotonic()
            value = f"{1.0 + 0.05 * (k + 1):g}"
            acknowledged += procs.start(f"param-{k}", "gcs_cli", "param", "set", "MPC_Q_X", value,
                                        *gcs).wait(timeout=30) == 0
            acked_at = len(err.read_text())  # what the autopilot had said when the change was acknowledged
            time.sleep(max(0.0, every_s - (time.monotonic() - start)))  # the schedule of changes
        # Until the last change is in force: a switch reported after its acknowledgement (15 s at
        # most; only in a tree that reports switches at all).
        until = time.monotonic() + 15.0
        while IN_FORCE.search(err.read_text()) and not IN_FORCE.search(err.read_text(), acked_at) \
                and time.monotonic() < until:
            time.sleep(0.2)
        rss_mb.append(psutil.Process(ap.pid).memory_info().rss / 1e6)
        stop_program(ap)
        stop_program(sim)
    rep = json.loads(report.read_text())
    in_force = [float(s) for s in IN_FORCE.findall(err.read_text())]
    return {"goto_exit": goto, "cycles": rep["cycles"], "misses": rep["misses"], "overruns": rep["overruns"],
            "slips": rep["slips"], "response_max_ms": rep["response"]["max"],
            "release_jitter_max_ms": rep["release_jitter"]["max"],
            "after_command_max_ms": (rep.get("after_command") or {}).get("max"),
            "acknowledged": acknowledged, "switches": len(in_force),
            "in_force_s_median": statistics.median(in_force) if in_force else None,
            "in_force_s_max": max(in_force) if in_force else None,
            "rss_mb": [round(v, 1) for v in rss_mb]}


def _summary(flights: list[dict[str, Any]]) -> dict[str, Any]:
    def worst(key: str) -> float | None:
        values = [f[key] for f in flights if f[key] is not None]
        return max(values) if values else None
    return {"flights": flights, "changes": sum(f["acknowledged"] for f in flights),
            "switches": sum(f["switches"] for f in flights),
            **{k: sum(f[k] for f in flights) for k in ("cycles", "misses", "overruns", "slips")},
            **{k: worst(k) for k in ("response_max_ms", "release_jitter_max_ms", "after_command_max_ms",
                                     "in_force_s_max")},
            "in_force_s_median": statistics.median(v) if (v := [f["in_force_s_median"] for f in flights
                                                              if f["in_force_s_median"] is not None]) else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, default=None, help="also fly this checkout's programs, interleaved")
    parser.add_argument("--changes", type=int, default=12, help="parameter changes per flight (default 12)")
    parser.add_argument("--every-s", type=float, default=4.0, help="seconds between changes (default 4)")
    parser.add_argument("--rounds", type=int, default=2, help="flights of each tree (default 2)")
    parser.add_argument("--rt-priority", type=int, default=20, choices=range(1, 100), metavar="1..99")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args(argv)
    conditions = RunConditions()
    trees = {"ours": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline is not None else {})}
    flown: dict[str, list[dict[str, Any]]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory(prefix="retune-bench-") as tmp:
        for _ in range(args.rounds):
            for name, tree in trees.items():
                flown[name].append(flight(Path(tmp), tree, args.changes, args.every_s, args.rt_priority))
    results: dict[str, Any] = {name: {"commit": tree_commit(trees[name]), **_summary(f)} for name, f in flown.items()}
    for name, r in results.items():
        print(f"{name:>8}: {r['changes']} changes acknowledged, {r['switches']} switches reported "
              f"(median {r['in_force_s_median']} s, max {r['in_force_s_max']} s); misses {r['misses']} "
              f"(overruns {r['overruns']}, slips {r['slips']}) in {r['cycles']} cycles; response max "
              f"{r['response_max_ms']:.2f} ms, release jitter max {r['release_jitter_max_ms']:.2f} ms, "
              f"after-command max {r['after_command_max_ms']} ms; autopilot RSS after the goto and at the "
              f"end (MB): {', '.join(str(f['rss_mb']) for f in r['flights'])}")
    if args.json is not None:
        results["conditions"] = conditions.finish()
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
