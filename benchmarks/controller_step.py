"""Full controller cycle vs a per-step cvxpy rebuild (as the paper's code does), closed loop.

Usage: ``python benchmarks/controller_step.py [--json PATH]``. Two flights on the nonlinear
model, 150 cycles each: nominal (rest at (0, 0) to (5, 5)) and stress (rest at (-9, -9)).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cvxpy as cp
import numpy as np
from rich.console import Console
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from autopilot.controller import Controller  # noqa: E402
from autopilot.params import ControllerConfig, VehicleParams  # noqa: E402
from vehicle_sim.dynamics import simulate  # noqa: E402

STEPS = 150


def _baseline(ctl: Controller, x0: np.ndarray) -> float:
    """Build and solve the MPC as one cvxpy problem (Clarabel), as the paper's code does; s."""
    t0 = time.perf_counter()
    m = ctl._model  # noqa: SLF001  (benchmark reuses the matrices, not the solver)
    x_ref, u_ref = ctl.target
    cfg, n = ctl._config, ctl._config.horizon  # noqa: SLF001
    x = cp.Variable((n + 1, 8))
    u = cp.Variable((n, 2))
    q, r = np.diag(cfg.q_diag), np.diag(cfg.r_diag)
    cons = [x[0] == x0]
    cost = 0
    for k in range(n):
        cons += [x[k + 1] == m.ad @ x[k] + m.bd @ u[k] + m.cd + ctl.d_hat,
                 cp.abs(x[k + 1, 2]) <= cfg.psi_limit_rad,
                 cp.abs(x[k + 1, 2] - x[k + 1, 3]) <= cfg.relative_angle_limit_rad,
                 cp.abs(x[k + 1, [0, 1, 3, 4, 5, 6, 7]]) <= cfg.state_limit,
                 cp.abs(u[k]) <= cfg.input_limit_n]
        cost += 0.5 * (cp.quad_form(x[k] - x_ref, q) + cp.quad_form(u[k] - u_ref, r))
    p = ctl._terminal.p  # noqa: SLF001
    cost += 0.5 * cp.quad_form(x[n] - x_ref, p)
    cons.append(cp.quad_form(x[n] - x_ref, p) <= ctl.gamma)
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL)
    return time.perf_counter() - t0


def _stats(times_s: list[float]) -> dict[str, float]:
    ms = np.array(times_s) * 1e3
    return {f"p{q}_ms": float(np.percentile(ms, q)) for q in (50, 95, 99)} | {"max_ms": float(ms.max())}


def run(start: tuple[float, float]) -> dict:
    params = VehicleParams()
    ctl = Controller(params, ControllerConfig())
    ctl.set_reference((5.0, 5.0))
    x = np.zeros(8)
    x[:2] = start
    ours, base, settle_s = [], [], None
    terminal_steps = fallbacks = 0
    for k in range(STEPS):
        base.append(_baseline(ctl, x))
        result = ctl.step(x)
        ours.append(result.total_s)
        terminal_steps += result.terminal_active
        fallbacks += result.fallback is not None
        x = simulate(x, result.u_n, params, 0.1)
        err = float(np.linalg.norm(x[:2] - 5.0))
        if err < 0.05 and settle_s is None:
            settle_s = (k + 1) * 0.1
        elif err >= 0.05:
            settle_s = None
    o, b = _stats(ours), _stats(base)
    return {"ours": o, "baseline": b, "ratio_p50": b["p50_ms"] / o["p50_ms"],
            "ratio_p99": b["p99_ms"] / o["p99_ms"], "terminal_active_steps": terminal_steps,
            "fallbacks": fallbacks, "settle_s": settle_s,
            "final_error_m": float(np.linalg.norm(x[:2] - 5.0))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    args = parser.parse_args(argv)
    report = {"nominal": run((0.0, 0.0)), "stress": run((-9.0, -9.0))}
    table = Table(title="controller cycle, ms (150 closed-loop steps each)")
    for col in ("scenario", "ours p50", "ours p99", "ours max", "base p50", "base p99",
                "ratio p99", "fallbacks", "settle s", "final err m"):
        table.add_column(col)
    for name, r in report.items():
        table.add_row(name, f"{r['ours']['p50_ms']:.3f}", f"{r['ours']['p99_ms']:.3f}",
                      f"{r['ours']['max_ms']:.3f}", f"{r['baseline']['p50_ms']:.1f}",
                      f"{r['baseline']['p99_ms']:.1f}", f"{r['ratio_p99']:.0f}",
                      str(r["fallbacks"]), str(r["settle_s"]), f"{r['final_error_m']:.4f}")
    Console().print(table)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
