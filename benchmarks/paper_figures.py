"""The paper's experiments (Figs. 2-5) in one run: PNGs and a JSON of the numbers beside the paper's.

Usage: ``python benchmarks/paper_figures.py [--out DIR] [--json PATH] [--samples N] [--quick] [--workers N]``
(``make figures``). Every closed loop is in-process: the controller with the paper's
estimator, target and tuning (preset ``"paper"``) at 0.1 s on the nonlinear truth
(``vehicle_sim.dynamics.simulate``, RK4 at 1 ms), from rest at (0, 0).

* Fig. 4 (fig4_weights.png): tuned Q, R of the paper against identity weights, step to
  (5, 5); settle time = first time after which the position error stays below 5 cm.
* Fig. 5 (fig5_lqr.png): our MPC against unconstrained LQR, step to (2, 2), 20 s, nominal
  and with a model mismatch (true load mass +50 %, 1 N wind along +x). LQR about two
  targets: the paper's (its OTS with gravity entered as ``-g dt`` on vy only, solved once)
  and the exact hover target (ZOH of the affine model).
* Fig. 3 (fig3_lyapunov.png): ``V_f(e+) - V_f(e)`` against ``-l(e, v)`` along a closed loop
  in deviation coordinates ``e = x - x_ref``, ``v = u - u_ref``, step to (9, 9), with the controller's own
  pair ``V_f = 0.5 e'P e`` and ``l = 0.5 (e'Q e + v'R v)`` (the paper writes ``V_f = x'P x``
  beside a stage cost with 0.5; with that mix equation (4) would be off by a factor 2).
  On the linear model inside the terminal set ``V_f(e+) - V_f(e) = -l(e, -K e)`` exactly.
* Fig. 2 (fig2_admissible.png): the admissible set X_N over x-y rest states (other states
  0, target (0, 0)) by Algorithm 3, each sample checked by ``Controller.is_admissible``,
  for the paper's N = 40 and for N = 20 (where the set is smaller than the state box),
  with the terminal ellipse's x-y section and projection. Speed against the paper's way:
  a cvxpy problem built per sample and solved by SCS, on a subset of the same samples;
  both run on a ``multiprocessing.Pool`` of ``--workers`` (2; 1 runs them in this process).
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cvxpy as cp
import numpy as np
import scipy.linalg
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from autopilot.core.controller import Controller  # noqa: E402
from autopilot.core.model import constraint_set, discretise, linearise  # noqa: E402
from autopilot.core.terminal_set import terminal_set  # noqa: E402
from autopilot.params import ControllerConfig, VehicleParams  # noqa: E402
from vehicle_sim.dynamics import simulate  # noqa: E402

DT_S = 0.1
SETTLE_TOLERANCE_M = 0.05
POOL_WORKERS = 2  # the default of --workers
SEED = 7
MISMATCH_LOAD_MASS_KG = 0.15  # paper load 0.1 kg, +50 %
MISMATCH_WIND_N = (1.0, 0.0)

PAPER = {
    "fig2": "X_N estimated by sampling x-y rest states (figure only, no numbers)",
    "fig3": "V_f(x+) - V_f(x) meets -l(x, u) once the state is in X_f; offset before",
    "fig4": "tuned Q, R respond faster than identity weights (figure only, no numbers)",
    "fig5": "unconstrained LQR: steady-state error around 0.5 m; MPC converges to the reference",
}

Policy = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A closed loop sampled every ``DT_S``: ``state`` (n+1, 8) and applied ``u_n`` (n, 2), N."""

    time_s: np.ndarray
    state: np.ndarray
    u_n: np.ndarray

    def error_m(self, reference_m: tuple[float, float]) -> np.ndarray:
        """Distance (m) of the drone from ``reference_m`` at every sample."""
        return np.hypot(self.state[:, 0] - reference_m[0], self.state[:, 1] - reference_m[1])


def fly(policy: Policy, truth: VehicleParams, duration_s: float,
        force_n: tuple[float, float] = (0.0, 0.0),
        plant: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> Trajectory:
    """Closed loop from rest at (0, 0); the plant is the nonlinear truth unless ``plant`` is given."""
    steps = int(round(duration_s / DT_S))
    x = np.zeros(8)
    states, inputs = [x], []
    for _ in range(steps):
        u = np.asarray(policy(x), dtype=float)
        x = simulate(x, u, truth, DT_S, 1e-3, force_n) if plant is None else plant(x, u)
        states.append(x)
        inputs.append(u)
    return Trajectory(np.arange(steps + 1) * DT_S, np.array(states), np.array(inputs))


def settle_time_s(traj: Trajectory, reference_m: tuple[float, float]) -> float | None:
    """First time (s) after which the error stays below ``SETTLE_TOLERANCE_M``; None if it never does."""
    outside = np.flatnonzero(traj.error_m(reference_m) >= SETTLE_TOLERANCE_M)
    if outside.size == 0:
        return 0.0
    if outside[-1] == traj.time_s.size - 1:
        return None
    return round(float(traj.time_s[outside[-1] + 1]), 6)


def mpc_policy(ctl: Controller) -> Policy:
    return lambda x: ctl.step(x).u_n


def lqr_policy(k: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> Policy:
    """Unconstrained LQR ``u = u_ref - K (x - x_ref)`` (the plant saturates the thrusts)."""
    return lambda x: u_ref - k @ (x - x_ref)


def paper_target(params: VehicleParams, y_ref_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """The paper's OTS target: ``(I - Ad) x - Bd u = d_gravity``, ``C x = y_ref``.

    ``Ad, Bd`` from the matrix exponential of the continuous ``A, B`` without the affine
    term, and ``d_gravity = -g dt`` on vy only (design.md point 2). Its fixed point has
    ``vy = -g dt / 2``.
    """
    lin = linearise(params)
    aug = np.zeros((10, 10))
    aug[:8, :8], aug[:8, 8:] = lin.a, lin.b
    phi = scipy.linalg.expm(aug * DT_S)
    d_gravity = np.zeros(8)
    d_gravity[5] = -params.gravity_m_s2 * DT_S
    lhs = np.zeros((10, 10))
    lhs[:8, :8], lhs[:8, 8:], lhs[8:, :8] = np.eye(8) - phi[:8, :8], -phi[:8, 8:], lin.c_out
    z = np.linalg.solve(lhs, np.concatenate([d_gravity, y_ref_m]))
    return z[:8], z[8:]


def _figure(rows: int, cols: int, size_in: tuple[float, float]) -> tuple[Figure, np.ndarray]:
    fig = Figure(figsize=size_in, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(rows, cols, squeeze=False)


# --- Fig. 4 ---------------------------------------------------------------------------------
def fig4(out: Path, duration_s: float) -> dict:
    params, reference = VehicleParams(), (5.0, 5.0)
    weights = {"tuned": ControllerConfig.preset("paper"),
               "identity": ControllerConfig.preset("paper", q_diag=(1.0,) * 8, r_diag=(1.0, 1.0))}
    fig, axes = _figure(3, 1, (8.0, 8.0))
    result = {"reference_m": reference, "tolerance_m": SETTLE_TOLERANCE_M}
    for name, config in weights.items():
        ctl = Controller(params, config)
        ctl.set_reference(reference)
        traj = fly(mpc_policy(ctl), params, duration_s)
        settle = settle_time_s(traj, reference)
        result[name] = {"q_diag": config.q_diag, "r_diag": config.r_diag, "settle_s": settle,
                        "max_abs_psi_rad": float(np.max(np.abs(traj.state[:, 2]))),
                        "max_abs_theta_rad": float(np.max(np.abs(traj.state[:, 3])))}
        label = f"{name} (settles {settle:.1f} s)" if settle is not None else f"{name} (not settled)"
        axes[0, 0].plot(traj.time_s, traj.state[:, 0], label=label)
        axes[1, 0].plot(traj.time_s, traj.state[:, 1], label=label)
        axes[2, 0].plot(traj.time_s, traj.state[:, 3], label=label)
    for ax, ylabel in zip(axes[:, 0], ("x (m)", "y (m)", "theta (rad)"), strict=False):
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
    axes[2, 0].set_xlabel("time (s)")
    fig.suptitle("Fig. 4: MPC step (0, 0) -> (5, 5), tuned against identity Q, R")
    fig.savefig(out / "fig4_weights.png", dpi=100)
    return result


# --- Fig. 5 ---------------------------------------------------------------------------------
def fig5(out: Path, duration_s: float) -> dict:
    belief, reference = VehicleParams(), (2.0, 2.0)
    config = ControllerConfig.preset("paper")
    k = terminal_set(discretise(linearise(belief), DT_S), constraint_set(config), config).k
    x_paper, u_paper = paper_target(belief, reference)
    exact = Controller(belief, config)
    exact.set_reference(reference)
    x_exact, u_exact = exact.target
    cases = {"nominal": (belief, (0.0, 0.0)),
             "mismatch": (belief.with_changes(load_mass_kg=MISMATCH_LOAD_MASS_KG), MISMATCH_WIND_N)}
    fig, axes = _figure(2, 2, (11.0, 7.0))
    offsets: dict[str, dict[str, dict[str, float]]] = {}
    for col, (case, (truth, force)) in enumerate(cases.items()):
        ctl = Controller(belief, config)
        ctl.set_reference(reference)
        policies = {"mpc": mpc_policy(ctl), "lqr_paper_target": lqr_policy(k, x_paper, u_paper),
                    "lqr_exact_target": lqr_policy(k, x_exact, u_exact)}
        offsets[case] = {}
        for name, policy in policies.items():
            traj = fly(policy, truth, duration_s, force)
            ex, ey = traj.state[-1, 0] - reference[0], traj.state[-1, 1] - reference[1]
            offsets[case][name] = {"x_m": float(ex), "y_m": float(ey), "norm_m": float(math.hypot(ex, ey))}
            for row in range(2):
                axes[row, col].plot(traj.time_s, traj.state[:, row],
                                    label=f"{name}: offset {offsets[case][name]['norm_m']:.3f} m")
        for row, label in enumerate(("x (m)", "y (m)")):
            ax = axes[row, col]
            ax.axhline(reference[row], color="k", linestyle="--", linewidth=1.0)
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
            ax.legend(loc="lower right", fontsize=8)
        axes[0, col].set_title(case if case == "nominal" else
                               f"mismatch: load {MISMATCH_LOAD_MASS_KG} kg, wind {MISMATCH_WIND_N[0]:g} N")
        axes[1, col].set_xlabel("time (s)")
    fig.suptitle("Fig. 5: step to (2, 2): offset-free MPC against unconstrained LQR")
    fig.savefig(out / "fig5_lqr.png", dpi=100)
    # Steady state of the LQR about the paper's target on the true nominal plant: at rest
    # (vy = 0) with hover thrust, so K (x - x_paper) = 0 with e_vy = -x_paper[5].
    e_vy = -x_paper[5]
    predicted = np.linalg.solve(k[:, :2], -k[:, 5] * e_vy)
    return {"reference_m": reference, "duration_s": duration_s, "offsets_at_end_m": offsets,
            "paper_target_vy_m_s": float(x_paper[5]), "exact_target_vy_m_s": float(x_exact[5]),
            "paper_target_offset_predicted_m": {"x_m": float(predicted[0]), "y_m": float(predicted[1])},
            "mismatch": {"load_mass_kg": MISMATCH_LOAD_MASS_KG, "wind_n": MISMATCH_WIND_N}}


def fig5_explanation(r: dict) -> str:
    """The text block that says where the paper's ~0.5 m LQR offset comes from."""
    o, p = r["offsets_at_end_m"], r["paper_target_offset_predicted_m"]
    return (
        "Where the paper's 0.5 m LQR offset comes from. The paper's LQR regulates to a target "
        "from its OTS, solved once, with gravity entered as -g dt on vy alone. The fixed point of "
        "that model needs vy = -g dt / 2 = "
        f"{r['paper_target_vy_m_s']:.3f} m/s (the model's y gains dt vy + dt^2 (u1 + u2) / (2 m) "
        "per period, and the vy row forces u1 + u2 = m g). A vehicle at rest has vy = 0, so the "
        "law u_ref - K (x - x_ref) sees a constant velocity error of "
        f"{-r['paper_target_vy_m_s']:.2f} m/s and balances it with a position error: "
        f"K (x - x_ref) = 0 predicts a hover {-p['y_m']:.3f} m below the reference, and the flight "
        f"on the nonlinear model ends {-o['nominal']['lqr_paper_target']['y_m']:.3f} m below it after "
        f"{r['duration_s']:g} s (the paper reads \"around 0.5 m\" off its Fig. 5). "
        "The offset is an artefact of that target, not a lack of "
        "disturbance rejection: LQR about the exact hover target (ZOH of the affine model) ends "
        f"{o['nominal']['lqr_exact_target']['norm_m']:.1e} m from the reference. With a real "
        f"mismatch (load {r['mismatch']['load_mass_kg']} kg instead of 0.1 kg, "
        f"{r['mismatch']['wind_n'][0]:g} N wind) the exact-target LQR is off by "
        f"{o['mismatch']['lqr_exact_target']['norm_m']:.3f} m, the paper-target LQR by "
        f"{o['mismatch']['lqr_paper_target']['norm_m']:.3f} m, and the MPC, which re-solves the "
        "target every cycle with the disturbance estimate, by "
        f"{o['mismatch']['mpc']['norm_m']:.1e} m."
    )


# --- Fig. 3 ---------------------------------------------------------------------------------
def _lyapunov(traj: Trajectory, ctl: Controller, p: np.ndarray, q: np.ndarray,
              r: np.ndarray) -> dict[str, np.ndarray]:
    x_ref, u_ref = ctl.target
    e = traj.state - x_ref
    v = traj.u_n - u_ref
    vf = 0.5 * np.einsum("ki,ij,kj->k", e, p, e)
    stage = 0.5 * (np.einsum("ki,ij,kj->k", e[:-1], q, e[:-1]) + np.einsum("ki,ij,kj->k", v, r, v))
    return {"dv": vf[1:] - vf[:-1], "minus_l": -stage, "inside": 2.0 * vf[:-1] <= ctl.gamma}


def fig3(out: Path, duration_s: float, samples: int) -> dict:
    params, config, reference = VehicleParams(), ControllerConfig.preset("paper"), (9.0, 9.0)
    model = discretise(linearise(params), DT_S)
    term = terminal_set(model, constraint_set(config), config)
    q, r = np.diag(config.q_diag), np.diag(config.r_diag)
    plants = {"linear model": lambda x, u: model.ad @ x + model.bd @ u + model.cd, "nonlinear truth": None}
    fig, axes = _figure(2, 1, (8.0, 7.0))
    result: dict = {"pair": "V_f = 0.5 e'P e, l = 0.5 (e'Q e + v'R v), e = x - x_ref, v = u - u_ref",
                    "paper_pair_note": "with the paper's V_f = e'P e beside l with 0.5 the difference is "
                                       "-2 l, an offset that vanishes only as both go to 0",
                    "reference_m": reference}
    for ax, (name, plant) in zip(axes[:, 0], plants.items(), strict=False):
        ctl = Controller(params, config)
        ctl.set_reference(reference)
        traj = fly(mpc_policy(ctl), params, duration_s, plant=plant)
        lyap = _lyapunov(traj, ctl, term.p, q, r)
        residual = lyap["dv"] - lyap["minus_l"]
        inside = lyap["inside"]
        first_inside = int(np.argmax(inside)) if inside.any() else None
        result[name.replace(" ", "_")] = {
            "first_step_in_terminal_set": first_inside,
            "max_residual_inside": float(np.max(residual[inside])) if inside.any() else None,
            "max_residual_outside": float(np.max(residual[~inside])) if (~inside).any() else None}
        t = traj.time_s[:-1]
        ax.plot(t, lyap["dv"], label="V_f(e+) - V_f(e)")
        ax.plot(t, lyap["minus_l"], linestyle="--", label="-l(e, v)")
        ax.plot(t, 2.0 * lyap["dv"], linestyle=":", color="0.4", label="paper's V_f = e'P e: its difference")
        if first_inside is not None:
            ax.axvline(t[first_inside], color="g", linewidth=1.0, label="enters X_f")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.set_title(f"{name} (max residual inside X_f: "
                     f"{result[name.replace(' ', '_')]['max_residual_inside']:.1e})", fontsize=9)
        ax.set_ylabel("cost per step")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
    axes[1, 0].set_xlabel("time (s)")
    fig.suptitle("Fig. 3: Lyapunov decrease along the closed loop, step to (9, 9)")
    fig.savefig(out / "fig3_lyapunov.png", dpi=100)
    # The identity itself at random points of X_f (any target: it is a property of P, K).
    x_ref, u_ref = Controller(params, config).target
    gamma = term.gamma(x_ref, u_ref)
    rng = np.random.default_rng(SEED)
    directions = rng.normal(size=(samples, 8))
    radii = rng.uniform(0.0, 1.0, samples)[:, None]
    e = directions / np.sqrt(np.einsum("ki,ij,kj->k", directions, term.p, directions))[:, None]
    e *= np.sqrt(gamma) * radii  # e'P e = gamma r^2 <= gamma
    e_next = e @ term.closed_loop.T
    v = -e @ term.k.T
    dv = 0.5 * (np.einsum("ki,ij,kj->k", e_next, term.p, e_next) - np.einsum("ki,ij,kj->k", e, term.p, e))
    stage = 0.5 * (np.einsum("ki,ij,kj->k", e, q, e) + np.einsum("ki,ij,kj->k", v, r, v))
    result["sampled_in_terminal_set"] = {"samples": samples, "max_residual": float(np.max(dv + stage)),
                                         "max_abs_residual": float(np.max(np.abs(dv + stage)))}
    return result


# --- Fig. 2 ---------------------------------------------------------------------------------
_worker: dict = {}


def _init_ours(horizon: int) -> None:
    _worker["controller"] = Controller(VehicleParams(), ControllerConfig.preset("paper", horizon=horizon))


def _ours(xy: tuple[float, float]) -> bool:
    return bool(_worker["controller"].is_admissible(np.array([xy[0], xy[1], 0, 0, 0, 0, 0, 0], dtype=float)))


def _init_baseline(horizon: int) -> None:
    params, config = VehicleParams(), ControllerConfig.preset("paper", horizon=horizon)
    model = discretise(linearise(params), DT_S)
    limits = constraint_set(config)
    term = terminal_set(model, limits, config)
    ctl = Controller(params, config)
    _worker.update(config=config, model=model, limits=limits, p=term.p, target=ctl.target, gamma=ctl.gamma)


def _baseline(xy: tuple[float, float]) -> bool:
    """Build the MPC problem as one cvxpy problem and solve it with SCS (the paper's way)."""
    w = _worker
    config, m, lim, p = w["config"], w["model"], w["limits"], w["p"]
    (x_ref, u_ref), n = w["target"], config.horizon
    x0 = np.array([xy[0], xy[1], 0, 0, 0, 0, 0, 0], dtype=float)
    if np.any(np.abs(lim.h @ x0) > lim.h_limit):
        return False
    x, u = cp.Variable((n + 1, 8)), cp.Variable((n, 2))
    q, r = np.diag(config.q_diag), np.diag(config.r_diag)
    cons, cost = [x[0] == x0], 0
    for k in range(n):
        cons += [x[k + 1] == m.ad @ x[k] + m.bd @ u[k] + m.cd,
                 cp.abs(lim.h @ x[k + 1]) <= lim.h_limit, cp.abs(u[k]) <= lim.u_limit_n]
        cost += 0.5 * (cp.quad_form(x[k] - x_ref, q) + cp.quad_form(u[k] - u_ref, r))
    cons.append(cp.quad_form(x[n] - x_ref, p) <= w["gamma"])
    problem = cp.Problem(cp.Minimize(cost + 0.5 * cp.quad_form(x[n] - x_ref, p)), cons)
    problem.solve(solver=cp.SCS)
    return problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE)


def _pool_map(init: Callable[[int], None], check: Callable[[tuple[float, float]], bool], horizon: int,
              points: list[tuple[float, float]], workers: int) -> tuple[list[bool], float]:
    """Answers and wall time (s) of ``check`` over ``points`` on a warmed pool of ``workers``
    (``1``: in this process, no pool)."""
    if workers == 1:
        init(horizon)
        check(points[0])  # built and warm, as the pool's workers are
        t0 = time.perf_counter()
        answers = [check(xy) for xy in points]
        return answers, time.perf_counter() - t0
    with multiprocessing.Pool(workers, initializer=init, initargs=(horizon,)) as pool:
        pool.map(check, points[:workers], chunksize=1)  # every worker built and warm
        t0 = time.perf_counter()
        answers = pool.map(check, points, chunksize=max(1, len(points) // (8 * workers)))
        return answers, time.perf_counter() - t0


def _ellipse(m2: np.ndarray, level: float) -> np.ndarray:
    """Points (200, 2) of ``{z : z'M z = level}`` for a 2x2 positive definite ``M``."""
    vals, vecs = np.linalg.eigh(m2)
    angle = np.linspace(0.0, 2.0 * np.pi, 200)
    return (vecs @ (np.sqrt(level / vals)[:, None] * np.vstack([np.cos(angle), np.sin(angle)]))).T


def fig2(out: Path, samples: int, baseline_samples: int, workers: int = POOL_WORKERS) -> dict:
    params, limit = VehicleParams(), ControllerConfig.preset("paper").state_limit
    rng = np.random.default_rng(SEED)
    points = [tuple(map(float, xy)) for xy in rng.uniform(-limit, limit, (samples, 2))]
    fig, axes = _figure(1, 2, (12.0, 6.0))
    result: dict = {"target_m": (0.0, 0.0), "samples": samples, "pool_workers": workers,
                    "cpu_count": os.cpu_count(), "horizons": {}}
    for ax, horizon in zip(axes[0], (40, 20), strict=False):
        config = ControllerConfig.preset("paper", horizon=horizon)
        answers, wall_s = _pool_map(_init_ours, _ours, horizon, points, workers)
        ok = np.array(answers)
        xy = np.array(points)
        ctl = Controller(params, config)
        term = terminal_set(discretise(linearise(params), DT_S), constraint_set(config), config)
        section = _ellipse(term.p[:2, :2], ctl.gamma)
        projection = _ellipse(np.linalg.inv(np.linalg.inv(term.p)[:2, :2]), ctl.gamma)
        entry = {"admissible_fraction": float(ok.mean()), "ours_samples_per_s": samples / wall_s,
                 "gamma": ctl.gamma, "terminal_xy_section_semi_axes_m":
                     sorted(float(v) for v in np.sqrt(ctl.gamma / np.linalg.eigvalsh(term.p[:2, :2])))}
        if horizon == 40:
            subset = points[:baseline_samples]
            base_answers, base_wall_s = _pool_map(_init_baseline, _baseline, horizon, subset, workers)
            entry["baseline"] = {
                "method": "cvxpy problem built per sample, solved by SCS",
                "samples": len(subset), "samples_per_s": len(subset) / base_wall_s,
                "agreement": float(np.mean(np.array(base_answers) == ok[:len(subset)]))}
            entry["speedup"] = entry["ours_samples_per_s"] / entry["baseline"]["samples_per_s"]
        result["horizons"][str(horizon)] = entry
        ax.scatter(xy[ok, 0], xy[ok, 1], s=6, color="tab:blue", label="admissible")
        ax.scatter(xy[~ok, 0], xy[~ok, 1], s=6, color="tab:red", label="not admissible")
        ax.plot(section[:, 0], section[:, 1], color="g", linewidth=2, label="X_f, x-y section")
        ax.plot(projection[:, 0], projection[:, 1], color="g", linestyle="--", label="X_f, x-y projection")
        ax.plot([0.0], [0.0], "k+", markersize=14, markeredgewidth=2)
        ax.set_xlim(-limit * 1.05, limit * 1.05)
        ax.set_ylim(-limit * 1.05, limit * 1.05)
        ax.set_aspect("equal")
        ax.set_xlabel("x0 (m)")
        ax.set_ylabel("y0 (m)")
        ax.set_title(f"N = {horizon}: {ok.mean():.0%} of {samples} rest states admissible", fontsize=10)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Fig. 2: admissible set X_N by sampling (Algorithm 3), target (0, 0)")
    fig.savefig(out / "fig2_admissible.png", dpi=100)
    return result


def run(out: Path, samples: int, quick: bool, workers: int = POOL_WORKERS) -> dict:
    """Every figure into ``out``; returns the numbers (the JSON document)."""
    out.mkdir(parents=True, exist_ok=True)
    baseline_samples = max(workers, samples // 20)
    report = {"quick": quick, "paper": PAPER,
              "fig4": fig4(out, 10.0 if quick else 20.0),
              "fig5": fig5(out, 20.0),
              "fig3": fig3(out, 8.0 if quick else 15.0, samples),
              "fig2": fig2(out, samples, baseline_samples, workers)}
    report["fig5_explanation"] = fig5_explanation(report["fig5"])
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/figures"), help="folder for the PNGs")
    parser.add_argument("--json", type=Path, default=None, help="the numbers (default OUT/paper_figures.json)")
    parser.add_argument("--samples", type=int, default=None,
                        help="Fig. 2 samples (default 2000, 100 with --quick); the SCS baseline checks 1/20")
    parser.add_argument("--quick", action="store_true", help="fewer samples and shorter flights")
    parser.add_argument("--workers", type=int, default=POOL_WORKERS,
                        help=f"processes for Fig. 2's samples, ours and the baseline alike (default {POOL_WORKERS}; "
                             "1: in this process)")
    args = parser.parse_args(argv)
    samples = args.samples if args.samples is not None else (100 if args.quick else 2000)
    if args.workers < 1:
        parser.error(f"--workers must be >= 1, not {args.workers}")
    if samples < args.workers:
        parser.error(f"--samples must be >= --workers ({args.workers})")
    report = run(args.out, samples, args.quick, args.workers)
    path = args.json or args.out / "paper_figures.json"
    path.write_text(json.dumps(report, indent=2))
    f4, f5, f3, f2 = report["fig4"], report["fig5"]["offsets_at_end_m"], report["fig3"], report["fig2"]
    n40 = f2["horizons"]["40"]
    print(f"Fig. 4  settle (5 cm): tuned {f4['tuned']['settle_s']} s, identity {f4['identity']['settle_s']} s"
          f"   [paper: {PAPER['fig4']}]")
    for case, rows in f5.items():
        print(f"Fig. 5  {case:8s} offset at 20 s: " + ", ".join(f"{k} {v['norm_m']:.3g} m" for k, v in rows.items())
              + f"   [paper: {PAPER['fig5']}]")
    print(f"Fig. 3  max (dV + l) inside X_f: linear {f3['linear_model']['max_residual_inside']:.1e}, "
          f"sampled {f3['sampled_in_terminal_set']['max_residual']:.1e}, "
          f"nonlinear {f3['nonlinear_truth']['max_residual_inside']:.1e}   [paper: {PAPER['fig3']}]")
    print(f"Fig. 2  N=40 admissible {n40['admissible_fraction']:.0%}, N=20 "
          f"{f2['horizons']['20']['admissible_fraction']:.0%}; ours {n40['ours_samples_per_s']:.0f} samples/s, "
          f"SCS baseline {n40['baseline']['samples_per_s']:.2f} samples/s (both on {f2['pool_workers']} workers), "
          f"x{n40['speedup']:.0f}, agreement {n40['baseline']['agreement']:.0%}")
    print()
    print(report["fig5_explanation"])
    print(f"\nwrote {args.out}/fig[2-5]_*.png and {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
