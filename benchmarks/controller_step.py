"""Full controller cycle vs a per-step cvxpy rebuild (as the paper's code does), closed loop.

Usage: ``python benchmarks/controller_step.py [--json PATH] [--repeats N] [--preset NAME]``
(``ControllerConfig`` preset, default ``robust``; ``paper`` is the paper's tuning). Two flights on
the nonlinear model, 150 cycles each: nominal (rest at (0, 0) to (5, 5)) and stress (rest at
(-9, -9)). Each repeat flies every scenario twice over the same (deterministic) closed loop:
once timing the controller alone (``ours``), once solving the baseline right before each
step (``baseline``, and ``ours_interleaved``: our cycle measured right after it).
Reported times are medians over the repeats of each statistic.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
# One BLAS thread, as the autopilot program runs the controller; before numpy loads OpenBLAS.
# isort: off
import autopilot.ui.one_blas_thread  # noqa: E402, F401
# isort: on

import cvxpy as cp  # noqa: E402
import numpy as np  # noqa: E402
from machine import RunConditions  # noqa: E402 - benchmarks/machine.py
from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from autopilot.core.controller import Controller  # noqa: E402
from autopilot.params import ControllerConfig, VehicleParams  # noqa: E402
from vehicle_sim.dynamics import simulate  # noqa: E402

STEPS = 150
SUBSTEPS = 10  # truth sampled every 10 ms for the largest |psi - theta|
REFERENCE_M = (5.0, 5.0)
SCENARIOS = {"nominal": (0.0, 0.0), "stress": (-9.0, -9.0)}


def _baseline(ctl: Controller, x0: np.ndarray) -> float:
    """Build and solve the MPC from ``x0`` (with the controller's target, ``d_hat`` and gamma
    before its step) as one cvxpy problem (Clarabel), as the paper's code does; s."""
    t0 = time.perf_counter()
    m, cfg = ctl.model, ctl.config
    x_ref, u_ref = ctl.target
    n = cfg.horizon
    x = cp.Variable((n + 1, 8))
    u = cp.Variable((n, 2))
    q, r = np.diag(cfg.q_diag), np.diag(cfg.r_diag)
    cons = [x[0] == x0]
    cost = 0
    for k in range(n):
        cons += [x[k + 1] == m.ad @ x[k] + m.bd @ u[k] + m.cd + ctl.d_hat,
                 cp.abs(x[k + 1, 2]) <= cfg.psi_limit_rad - cfg.angle_margin_rad,
                 cp.abs(x[k + 1, 2] - x[k + 1, 3]) <= cfg.relative_angle_limit_rad - cfg.angle_margin_rad,
                 cp.abs(x[k + 1, [0, 1]]) <= cfg.state_limit - cfg.position_margin_m,
                 cp.abs(x[k + 1, [3, 4, 5, 6, 7]]) <= cfg.state_limit,
                 cp.abs(u[k]) <= cfg.input_limit_n]
        cost += 0.5 * (cp.quad_form(x[k] - x_ref, q) + cp.quad_form(u[k] - u_ref, r))
    p = ctl.terminal.p
    cost += 0.5 * cp.quad_form(x[n] - x_ref, p)
    cons.append(cp.quad_form(x[n] - x_ref, p) <= ctl.gamma)
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL)
    return time.perf_counter() - t0


def _stats(times_s: list[float]) -> dict[str, float]:
    ms = np.array(times_s) * 1e3
    return {f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 95, 99)} | {"max_ms": float(ms.max())}


def fly(start: tuple[float, float], with_baseline: bool, preset: str) -> dict:
    """One closed-loop flight; times in s per cycle and the flight's outcome."""
    params = VehicleParams()
    ctl = Controller(params, ControllerConfig.preset(preset))
    ctl.design.prepare()  # every design cell made before the timed cycles
    ctl.set_reference(REFERENCE_M)
    x = np.zeros(8)
    x[:2] = start
    ours, base, states = [], [], []
    sources: Counter[str] = Counter()
    settle_s = None
    terminal_steps = fallbacks = 0
    worst_rel = abs(x[2] - x[3])
    for k in range(STEPS):
        states.append(x.copy())
        if with_baseline:
            base.append(_baseline(ctl, x))
        result = ctl.step(x)
        ours.append(result.total_s)
        sources[result.source.value] += 1
        terminal_steps += result.terminal_active
        fallbacks += result.fallback is not None
        for _ in range(SUBSTEPS):
            x = simulate(x, result.u_n, params, ctl.config.dt_s / SUBSTEPS)
            worst_rel = max(worst_rel, abs(x[2] - x[3]))
        err = float(np.linalg.norm(x[:2] - np.array(REFERENCE_M)))
        if err < 0.05 and settle_s is None:
            settle_s = round((k + 1) * ctl.config.dt_s, 6)
        elif err >= 0.05:
            settle_s = None
    return {"ours": ours, "baseline": base, "states": np.array(states),
            "sources": dict(sources), "terminal_active_steps": terminal_steps,
            "fallbacks": fallbacks, "settle_s": settle_s,
            "max_abs_psi_minus_theta_rad": float(worst_rel),
            "final_error_m": float(np.linalg.norm(x[:2] - np.array(REFERENCE_M)))}


def _median_stats(runs: list[list[float]]) -> dict[str, float]:
    per_run = [_stats(r) for r in runs]
    return {key: float(np.median([s[key] for s in per_run])) for key in per_run[0]}


def run(start: tuple[float, float], repeats: int, preset: str) -> dict:
    """Median figures of one scenario over ``repeats`` pairs of flights."""
    alone, interleaved = [], []
    for _ in range(repeats):
        alone.append(fly(start, with_baseline=False, preset=preset))
        interleaved.append(fly(start, with_baseline=True, preset=preset))
        if not np.array_equal(alone[-1]["states"], interleaved[-1]["states"]):
            raise RuntimeError("the closed loop differs between the two passes")
    o = _median_stats([r["ours"] for r in alone])
    oi = _median_stats([r["ours"] for r in interleaved])
    b = _median_stats([r["baseline"] for r in interleaved])
    first = alone[0]
    return {"ours": o, "ours_interleaved": oi, "baseline": b,
            "ratio_p50": b["p50_ms"] / o["p50_ms"], "ratio_p99": b["p99_ms"] / o["p99_ms"],
            "terminal_active_steps": first["terminal_active_steps"],
            "fallbacks": first["fallbacks"], "sources": first["sources"],
            "max_abs_psi_minus_theta_rad": first["max_abs_psi_minus_theta_rad"],
            "settle_s": first["settle_s"], "final_error_m": first["final_error_m"]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    parser.add_argument("--repeats", type=int, default=3, help="flights per scenario and pass")
    parser.add_argument("--preset", default="robust", help="ControllerConfig preset (robust, paper)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    ControllerConfig.preset(args.preset)  # an unknown name fails before any flight
    conditions = RunConditions()
    report = {name: run(start, args.repeats, args.preset) for name, start in SCENARIOS.items()}
    table = Table(title=f"controller cycle, ms, preset {args.preset} ({STEPS} closed-loop steps, "
                        f"median of {args.repeats})")
    for col in ("scenario", "ours p50", "ours p99", "ours max", "interl. p99", "base p50",
                "base p99", "ratio p99", "fallbacks", "max |psi-theta|", "settle s", "final err m"):
        table.add_column(col)
    for name, r in report.items():
        table.add_row(name, f"{r['ours']['p50_ms']:.3f}", f"{r['ours']['p99_ms']:.3f}",
                      f"{r['ours']['max_ms']:.3f}", f"{r['ours_interleaved']['p99_ms']:.3f}",
                      f"{r['baseline']['p50_ms']:.1f}", f"{r['baseline']['p99_ms']:.1f}",
                      f"{r['ratio_p99']:.0f}", str(r["fallbacks"]),
                      f"{r['max_abs_psi_minus_theta_rad']:.3f}", str(r["settle_s"]),
                      f"{r['final_error_m']:.4f}")
    Console().print(table)
    for name, r in report.items():
        Console().print(f"{name} sources: {r['sources']}")
    if args.json:
        report["conditions"] = conditions.finish()
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
