"""Worst-case controller cycle: cold single cycles from seeded states of every kind.

Usage: ``python benchmarks/controller_wcet.py [--json PATH] [--states N] [--baseline TREE]``.
Each cycle starts cold: the controller forgets its last state and its plan before every
step, so no solve is warm-started from a neighbouring state and the fallback is the
saturated LQR law. A cycle is ``Controller.step(state)`` with the configuration's
deadline (20 ms) passed as its budget (both trees), timed by the controller's own timer;
its thread CPU time and the 1-minute load average before and after the run are reported
too (on a shared machine the gap between wall and CPU time is time spent preempted). As in
the flight loop, the objects made at set-up are frozen out of the garbage collector and the
collector is paused during each cycle (it ran up to 3.4 ms inside cycles otherwise). The
states, equal numbers of each class, drawn from one seed:

* ``inside``: within every state limit;
* ``just_outside``: one row 0.2-4 m (m/s, rad/s) or 0.02-0.4 rad past its limit;
* ``far``: up to 1 km from the origin and 100 m/s, rates up to 100 rad/s (the plausibility
  bounds of the simulator link);
* ``angles``: psi and/or psi - theta past their limits, up to pi;
* ``swinging``: in the box with the load swinging (|theta| up to 1.5 rad, |theta_dot| up
  to 6 rad/s).

``--baseline TREE`` runs the same script with the same seed against the ``autopilot``
package of another checkout (a ``git worktree`` of main), in a subprocess, and reports it
side by side.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

# One BLAS thread, as the autopilot program runs the controller (autopilot/ui/one_blas_thread.py);
# set before numpy loads OpenBLAS, and passed on to the baseline's subprocess.
for _name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402
from machine import RunConditions, tree_commit  # noqa: E402 - benchmarks/machine.py

CLASSES = ("inside", "just_outside", "far", "angles", "swinging")
SEED = 14
# The default's limits, fixed here rather than read from the tree measured, so that the
# baseline checkout flies the same states (|psi_dot|: the tilt-rate limit, 2 rad/s).
_LIMITS = np.array([10.0, 10.0, math.pi / 6, 10.0, 10.0, 10.0, 2.0, 10.0])
_FALLBACKS = ("lqr_fallback", "previous_plan")


def seeded_states(count: int, seed: int = SEED) -> list[tuple[str, np.ndarray]]:
    """``count`` states (class name, state (8,)) in equal shares of :data:`CLASSES`."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        kind = CLASSES[i % len(CLASSES)]
        x = rng.uniform(-0.9, 0.9, 8) * _LIMITS
        x[3] = x[2] + rng.uniform(-0.45, 0.45)
        if kind == "just_outside":
            row = int(rng.integers(0, 9))
            sign = rng.choice([-1.0, 1.0])
            if row in (2, 8):
                over = rng.uniform(0.02, 0.4)
                if row == 2:
                    x[2] = sign * (math.pi / 6 + over)
                    x[3] = x[2] + rng.uniform(-0.4, 0.4)
                else:
                    x[3] = x[2] - sign * (math.pi / 6 + over)
            else:
                x[row] = sign * (_LIMITS[row] + rng.uniform(0.2, 4.0))
        elif kind == "far":
            x[:2] = rng.uniform(-1.0, 1.0, 2) * 1000.0 / math.sqrt(2.0)
            x[4:6] = rng.uniform(-1.0, 1.0, 2) * 100.0 / math.sqrt(2.0)
            x[2:4] = rng.uniform(-math.pi, math.pi, 2)
            x[6:8] = rng.uniform(-100.0, 100.0, 2)
        elif kind == "angles":
            x[2] = rng.uniform(-math.pi, math.pi)
            x[3] = x[2] + rng.uniform(-math.pi, math.pi)
        elif kind == "swinging":
            x[2] = rng.uniform(-0.5, 0.5)
            x[3] = rng.uniform(-1.5, 1.5)
            x[7] = rng.uniform(-6.0, 6.0)
        out.append((kind, x))
    return out


def _stats(times_s: list[float]) -> dict[str, float]:
    ms = np.asarray(times_s) * 1e3
    return {"p50_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def measure(count: int) -> dict:
    """Run the cold cycles with the ``autopilot`` package on ``sys.path``; the figures."""
    from autopilot.core.controller import Controller
    from autopilot.params import ControllerConfig, VehicleParams

    config = ControllerConfig()
    ctl = Controller(VehicleParams(), config)
    if hasattr(ctl, "design"):  # a tree with design cells (a baseline may predate them): all made first
        ctl.design.prepare()
    u_limit = config.input_limit_n
    per_class: dict[str, list[float]] = {k: [] for k in CLASSES}
    cpu_s: list[float] = []
    load_before = os.getloadavg()[0]
    sources: dict[str, Counter] = {k: Counter() for k in CLASSES}
    statuses: Counter = Counter()
    over, nonfinite, out_of_limit = 0, 0, 0
    states = seeded_states(count)
    ctl.step(states[0][1])  # first call: imports and caches warmed, not counted
    gc.freeze()  # as the flight loop does after its set-up (autopilot/loop/flight.py)
    for kind, x in states:
        ctl.forget_last_state()
        ctl._plan_x = ctl._plan_u = None  # cold: no previous plan to fall back on
        gc.disable()  # the flight loop's cycle runs with the collector paused
        cpu_start_s = time.thread_time()
        result = ctl.step(x, time_limit_s=config.deadline_s)
        cpu_s.append(time.thread_time() - cpu_start_s)
        gc.enable()
        per_class[kind].append(result.total_s)
        sources[kind][result.source.value] += 1
        if result.source.value in _FALLBACKS:
            statuses[result.status] += 1
        over += result.total_s > config.deadline_s
        nonfinite += not bool(np.all(np.isfinite(result.u_n)))
        out_of_limit += not bool(np.all(np.abs(result.u_n) <= u_limit))
    all_times = [t for k in CLASSES for t in per_class[k]]
    return {
        **_stats(all_times), "states": count, "deadline_ms": config.deadline_s * 1e3,
        "over_deadline": int(over), "nonfinite": int(nonfinite), "out_of_limit": int(out_of_limit),
        "fallback_statuses": dict(statuses),
        "cpu": _stats(cpu_s), "loadavg_1min": [load_before, os.getloadavg()[0]],
        "classes": {k: {**_stats(per_class[k]), "count": len(per_class[k]),
                        "sources": dict(sources[k])} for k in CLASSES},
    }


def _run_tree(tree: Path, count: int) -> dict:
    """This script, run with ``tree`` first on ``sys.path``; its figures."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "wcet.json"
        env = {**os.environ, "PYTHONPATH": str(tree)}
        subprocess.run([sys.executable, __file__, "--states", str(count), "--json", str(out),
                        "--tree", str(tree)], check=True, cwd=tree, env=env)
        return json.loads(out.read_text())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the figures here")
    parser.add_argument("--states", type=int, default=10_000, help="cold cycles (default 10000)")
    parser.add_argument("--baseline", type=Path, help="checkout to run side by side (main)")
    parser.add_argument("--tree", type=Path, help=argparse.SUPPRESS)  # set for a subprocess run
    args = parser.parse_args(argv)
    if args.states < len(CLASSES):
        print(f"controller_wcet: --states {args.states} is below {len(CLASSES)} (one per class)",
              file=sys.stderr)
        return 2
    if args.tree is None:
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    conditions = RunConditions()
    figures = {"ours": measure(args.states)}
    if args.baseline is not None:
        figures["baseline"] = _run_tree(args.baseline.resolve(), args.states)
    if args.tree is not None:
        figures = figures["ours"]
    else:
        for name, fig in figures.items():
            print(f"{name}: p50 {fig['p50_ms']:.3f} ms, p99 {fig['p99_ms']:.3f} ms, "
                  f"max {fig['max_ms']:.3f} ms, over deadline {fig['over_deadline']}, "
                  f"non-finite {fig['nonfinite']}, fallbacks {fig['fallback_statuses']}")
            cpu = fig.get("cpu")
            if cpu is not None:  # an older tree's JSON may lack it
                print(f"  thread CPU p50 {cpu['p50_ms']:.3f} p99 {cpu['p99_ms']:.3f} max "
                      f"{cpu['max_ms']:.3f} ms; load average {fig['loadavg_1min']}")
            for kind, c in fig["classes"].items():
                print(f"  {kind:13s} p50 {c['p50_ms']:.3f} p99 {c['p99_ms']:.3f} "
                      f"max {c['max_ms']:.3f} ms  {c['sources']}")
    if args.json is not None:
        if args.tree is None:
            figures["commit"] = tree_commit(Path(__file__).resolve().parents[1])
            if args.baseline is not None:
                figures["baseline_commit"] = tree_commit(args.baseline.resolve())
            figures["conditions"] = conditions.finish()
        args.json.write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
