"""The MPC of paper section II, built once, solved per cycle in deviation coordinates.

Problem, with ``e = x - x_ref`` and ``v = u - u_ref`` about the current target (which
satisfies the offset-free steady-state equations, so ``e+ = Ad e + Bd v`` exactly)::

    min  sum_k 0.5 (e_k'Q e_k + v_k'R v_k) + 0.5 e_N'P e_N
    s.t. e_0 = x0 - x_ref,  e_{k+1} = Ad e_k + Bd v_k,
         |H (x_ref + e_k)| <= h_limit  (k = 1..N),  |u_ref + v_k| <= u_limit_n,
         e_N'P e_N <= gamma

The cost has no linear term, so a cycle changes only the constraint bounds. Three paths,
tried in order, each exact when it applies:

1. ``lqr_unconstrained``: the unconstrained optimum with terminal cost ``P`` is the LQR law
   at every stage, ``e_k = (Ad - Bd K)^k e_0``. One product with a precomputed stacked
   matrix gives the whole plan and every constrained quantity; if all limits and the
   ellipsoid hold, it is the constrained optimum.
2. ``qp``: the sparse QP (states and inputs as variables) without the ellipsoid, OSQP set up
   once, bounds updated, warm-started with the shifted previous plan. If the terminal
   point of the verified solution is inside the ellipsoid, the QP optimum is the optimum.
3. ``socp``: the same problem with the ellipsoid as the second-order cone
   ``|L'e_N| <= sqrt(gamma)`` (``P = L L'``), Clarabel, data built once and updated.

Every solution from paths 2 and 3 is verified before use: status solved (or solved
inaccurate), finite, inputs clipped to the limits, states re-rolled exactly from the
clipped inputs, every state row within ``STATE_TOLERANCE`` of its limit, and the terminal
point within ``e_N'P e_N <= gamma (1 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR``.
A solution that fails is reported as unusable, never applied.

Measured (2-core machine, ``python benchmarks/controller_step.py``, full controller cycle,
medians of repeated runs; see the report of the benchmark for the current figures)::

    scenario  p50 ms  p99 ms   (filled in from the benchmark run)

The time limit (s) bounds the iterative solvers; the closed-form path 1 always runs
(tens of microseconds). The SOCP gets whatever the QP left.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import clarabel
import numpy as np
import osqp
import scipy.sparse as sp

from autopilot.model import N_INPUTS, N_STATES, ConstraintSet, DiscreteModel
from autopilot.params import ControllerConfig
from autopilot.targets import Target
from autopilot.terminal_set import TerminalSet

__all__ = [
    "STATE_TOLERANCE",
    "TERMINAL_ABS_FLOOR",
    "TERMINAL_REL_TOLERANCE",
    "MpcSolution",
    "MpcSolver",
]

STATE_TOLERANCE = 1e-4  # largest accepted violation of a state row, in the row's unit
TERMINAL_REL_TOLERANCE = 1e-6  # accepted relative excess of e_N'P e_N over gamma
TERMINAL_ABS_FLOOR = 1e-9  # absolute slack, so that gamma = 0 stays checkable

_OSQP_SETTINGS = dict(
    eps_abs=1e-6, eps_rel=1e-6, max_iter=4000, polishing=True, verbose=False,
    warm_starting=True, check_termination=10,
)
_OSQP_OK = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
_CLARABEL_OK = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


@dataclass(frozen=True, eq=False)
class MpcSolution:
    """One MPC solve. ``usable`` is False when no path gave a verified solution.

    Plans are absolute (state units, N); when unusable they hold the LQR rollout, for
    inspection only.
    """

    usable: bool
    source: str  # "lqr_unconstrained", "qp" or "socp"
    status: str
    x_plan: np.ndarray  # (N+1, 8)
    u_plan_n: np.ndarray  # (N, 2)
    terminal_active: bool
    iterations: int
    cost: float


class MpcSolver:
    """The MPC for one model, tuning and constraint set; :meth:`solve` once per cycle."""

    def __init__(self, model: DiscreteModel, limits: ConstraintSet, terminal: TerminalSet,
                 config: ControllerConfig, timer: Callable[[], float] = time.perf_counter) -> None:
        n, m, horizon = N_STATES, N_INPUTS, config.horizon
        h = limits.h
        n_h = h.shape[0]
        self.horizon = horizon
        self._timer = timer
        self._terminal = terminal
        self._h = h
        self._n_h = n_h
        self._n_e = n_e = (horizon + 1) * n
        self._n_v = n_v = horizon * m
        # Per-stage constrained rows c_k = [H e_{k+1}; v_k] (k = 0..N-1) lie within
        # centre +- half_width, the centre shifting with the target.
        self._half_width = np.concatenate([limits.h_limit, np.full(m, limits.u_limit_n)])
        self._centre = np.zeros(n_h + m)

        # Path 1: LQR rollout e_k = (Ad - Bd K)^k e0 -> [e_all; v_all; c_all] = G e0.
        cl_powers = _powers(terminal.closed_loop, horizon)
        lqr_v = -np.einsum("ij,kjl->kil", terminal.k, cl_powers[:horizon])
        lqr_c = np.concatenate([np.einsum("ij,kjl->kil", h, cl_powers[1:]), lqr_v], axis=1)
        self._lqr = np.vstack([cl_powers.reshape(n_e, n), lqr_v.reshape(n_v, n),
                               lqr_c.reshape(horizon * (n_h + m), n)])

        # Verification of a solver's inputs: [e_all; c_all] = W [e0; v] (exact re-roll).
        a_powers = _powers(model.ad, horizon)
        t_e = np.zeros((horizon + 1, n, horizon, m))
        for i in range(1, horizon + 1):
            for j in range(i):
                t_e[i, :, j, :] = a_powers[i - 1 - j] @ model.bd
        t_e = t_e.reshape(n_e, n_v)
        c_free = np.zeros((horizon, n_h + m, n))
        c_free[:, :n_h, :] = np.einsum("ij,kjl->kil", h, a_powers[1:])
        t_c = np.zeros((horizon, n_h + m, n_v))
        t_c[:, :n_h, :] = np.einsum("ij,kjl->kil", h, t_e[n:].reshape(horizon, n, n_v))
        t_c[:, n_h:, :] = np.eye(n_v).reshape(horizon, m, n_v)
        self._verify = np.block([[a_powers.reshape(n_e, n), t_e],
                                 [c_free.reshape(horizon * (n_h + m), n),
                                  t_c.reshape(horizon * (n_h + m), n_v)]])
        self._e0_v = np.zeros(n + n_v)

        # Reported cost 0.5 (sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N).
        self._q_weights = np.tile(np.asarray(config.q_diag), horizon)
        self._r_weights = np.tile(np.asarray(config.r_diag), horizon)

        # Path 2: sparse QP over z = [e_0 .. e_N, v_0 .. v_{N-1}], rows: dynamics (with
        # e_0 = e0), H e_k for k = 1..N, v_k.
        eye_n = sp.eye(horizon, format="csc")
        p_qp = sp.block_diag([sp.kron(eye_n, sp.diags(np.asarray(config.q_diag))),
                              sp.csc_matrix(terminal.p),
                              sp.kron(eye_n, sp.diags(np.asarray(config.r_diag)))], format="csc")
        p_qp = sp.triu(p_qp, format="csc")
        a_dyn = sp.hstack([sp.eye(n_e) - sp.kron(sp.eye(horizon + 1, k=-1), model.ad),
                           -sp.kron(sp.vstack([sp.csc_matrix((1, horizon)), eye_n]), model.bd)])
        a_box = sp.vstack([
            sp.hstack([sp.csc_matrix((horizon * n_h, n)), sp.kron(eye_n, h),
                       sp.csc_matrix((horizon * n_h, n_v))]),
            sp.hstack([sp.csc_matrix((n_v, n_e)), sp.eye(n_v)]),
        ])
        a_qp = sp.vstack([a_dyn, a_box], format="csc")
        n_rows = a_qp.shape[0]
        self._lo = np.zeros(n_rows)
        self._hi = np.zeros(n_rows)
        self._lo_h = self._lo[n_e:n_e + horizon * n_h].reshape(horizon, n_h)
        self._hi_h = self._hi[n_e:n_e + horizon * n_h].reshape(horizon, n_h)
        self._lo_v = self._lo[n_e + horizon * n_h:].reshape(horizon, m)
        self._hi_v = self._hi[n_e + horizon * n_h:].reshape(horizon, m)
        self._qp = osqp.OSQP()
        self._qp.setup(p_qp, np.zeros(n_e + n_v), a_qp, self._lo, self._hi, **_OSQP_SETTINGS)
        self._qp_time_limit_s = 0.0  # OSQP's "no limit"

        # Path 3: the same problem plus the cone, Clarabel (built on first use).
        self._socp_data = (p_qp, a_dyn.tocsc(), a_box.tocsc())
        self._socp: clarabel.DefaultSolver | None = None
        self._socp_settings: clarabel.DefaultSettings | None = None

        # Warm start: the previous plan (absolute), shifted one stage.
        self._shift_e = np.concatenate([np.arange(n, n_e), np.arange(n_e - n, n_e)])
        self._shift_v = np.concatenate([np.arange(m, n_v), np.arange(n_v - m, n_v)])
        self._plan_x: np.ndarray | None = None
        self._plan_u: np.ndarray | None = None
        self._warm = np.zeros(n_e + n_v)

    def solve(self, x0: np.ndarray, target: Target, gamma: float,
              time_limit_s: float | None = None) -> MpcSolution:
        """The optimal plan from the finite state ``x0`` towards ``target``.

        Parameters
        ----------
        x0 : (8,) state, state units.
        target : steady state and trim input (the deviation origin).
        gamma : terminal-set size, ``>= 0``.
        time_limit_s : time the iterative solvers may use (s); ``None`` for no limit,
            ``<= 0`` for none at all (then only the closed-form path can succeed).
        """
        start_s = self._timer()
        n, m, horizon, n_h = N_STATES, N_INPUTS, self.horizon, self._n_h
        x_ref, u_ref = target.x_ref, target.u_ref
        e0 = x0 - x_ref
        centre = self._centre
        np.matmul(self._h, x_ref, out=centre[:n_h])
        centre[n_h:] = u_ref
        np.negative(centre, out=centre)
        terminal_bound = gamma * (1.0 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR

        lqr = self._lqr @ e0
        n_e, n_v = self._n_e, self._n_v
        rows = lqr[n_e + n_v:].reshape(horizon, n_h + m)
        e_all, v_all = lqr[:n_e], lqr[n_e:n_e + n_v]
        if (np.all(np.abs(rows - centre) <= self._half_width)
                and self._terminal_value(e_all[-n:]) <= terminal_bound):
            cost = 0.5 * float(e0 @ self._terminal.p @ e0)
            return self._accept("lqr_unconstrained", "solved", e_all, v_all, target, False, 0, cost)

        if time_limit_s is not None and time_limit_s <= 0.0:
            return self._unusable("time_limit_reached", e_all, v_all, target, 0)

        lo, hi = self._lo, self._hi
        lo[:n] = e0
        hi[:n] = e0
        np.add(centre[:n_h], -self._half_width[:n_h], out=self._lo_h)
        np.add(centre[:n_h], self._half_width[:n_h], out=self._hi_h)
        np.add(centre[n_h:], -self._half_width[n_h:], out=self._lo_v)
        np.add(centre[n_h:], self._half_width[n_h:], out=self._hi_v)
        self._qp.update(l=lo, u=hi)
        if self._plan_x is not None:
            warm = self._warm
            warm[:n_e] = self._plan_x[self._shift_e]
            warm[:n_e].reshape(horizon + 1, n)[:] -= x_ref
            warm[:n] = e0
            warm[n_e:] = self._plan_u[self._shift_v]
            warm[n_e:].reshape(horizon, m)[:] -= u_ref
            self._qp.warm_start(x=warm)
        self._set_qp_time_limit(time_limit_s)
        result = self._qp.solve(raise_error=False)
        iterations = int(result.info.iter)
        if result.info.status_val not in _OSQP_OK:
            return self._unusable(f"qp_{result.info.status}", e_all, v_all, target, iterations)
        checked = self._check(result.x[n_e:], e0, terminal_bound)
        if isinstance(checked, str):
            if checked != "outside_terminal_set":
                return self._unusable(f"qp_{checked}", e_all, v_all, target, iterations)
        else:
            e_qp, v_qp, cost = checked
            return self._accept("qp", "solved", e_qp, v_qp, target, False, iterations, cost)

        remaining_s = None if time_limit_s is None else time_limit_s - (self._timer() - start_s)
        if remaining_s is not None and remaining_s <= 0.0:
            return self._unusable("time_limit_reached", e_all, v_all, target, iterations)
        solution = self._solve_socp(gamma, remaining_s)
        iterations += int(solution.iterations)
        if solution.status not in _CLARABEL_OK:
            return self._unusable(f"socp_{solution.status}", e_all, v_all, target, iterations)
        checked = self._check(np.asarray(solution.x)[n_e:], e0, terminal_bound)
        if isinstance(checked, str):
            return self._unusable(f"socp_{checked}", e_all, v_all, target, iterations)
        e_s, v_s, cost = checked
        return self._accept("socp", "solved", e_s, v_s, target, True, iterations, cost)

    def _terminal_value(self, e_n: np.ndarray) -> float:
        r = self._terminal.p_sqrt_t @ e_n
        return float(r @ r)

    def _check(self, v: np.ndarray, e0: np.ndarray,
               terminal_bound: float) -> tuple[np.ndarray, np.ndarray, float] | str:
        """Clip the inputs, re-roll the states exactly and check every limit."""
        if not np.all(np.isfinite(v)):
            return "non_finite_solution"
        n, m, horizon, n_h = N_STATES, N_INPUTS, self.horizon, self._n_h
        e0_v = self._e0_v
        e0_v[:n] = e0
        np.clip(v.reshape(horizon, m), self._lo_v, self._hi_v, out=e0_v[n:].reshape(horizon, m))
        y = self._verify @ e0_v
        e_all = y[:self._n_e]
        rows = y[self._n_e:].reshape(horizon, n_h + m)[:, :n_h]
        if not np.all(np.abs(rows - self._centre[:n_h]) <= self._half_width[:n_h] + STATE_TOLERANCE):
            return "state_limit_violated"
        e_n = e_all[-n:]
        terminal = self._terminal_value(e_n)
        if terminal > terminal_bound:
            return "outside_terminal_set"
        v_clipped = e0_v[n:].copy()
        e_stages = e_all[:-n]
        cost = 0.5 * (float(self._q_weights @ (e_stages * e_stages))
                      + float(self._r_weights @ (v_clipped * v_clipped))
                      + float(e_n @ self._terminal.p @ e_n))
        return e_all, v_clipped, cost

    def _accept(self, source: str, status: str, e_all: np.ndarray, v_all: np.ndarray,
                target: Target, terminal_active: bool, iterations: int, cost: float) -> MpcSolution:
        x_plan = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = v_all.reshape(self.horizon, N_INPUTS) + target.u_ref
        self._plan_x = x_plan.reshape(-1)
        self._plan_u = u_plan.reshape(-1)
        return MpcSolution(True, source, status, x_plan, u_plan, terminal_active, iterations, cost)

    def _unusable(self, status: str, e_all: np.ndarray, v_all: np.ndarray, target: Target,
                  iterations: int) -> MpcSolution:
        x_plan = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = v_all.reshape(self.horizon, N_INPUTS) + target.u_ref
        return MpcSolution(False, "", status, x_plan, u_plan, False, iterations, float("nan"))

    def _set_qp_time_limit(self, time_limit_s: float | None) -> None:
        value = 0.0 if time_limit_s is None else float(time_limit_s)
        if value != self._qp_time_limit_s:
            self._qp.update_settings(time_limit=value)
            self._qp_time_limit_s = value

    def _solve_socp(self, gamma: float, time_limit_s: float | None) -> clarabel.DefaultSolution:
        n = N_STATES
        b = np.concatenate([self._lo[:self._n_e], self._hi[self._n_e:], -self._lo[self._n_e:],
                            [np.sqrt(gamma)], np.zeros(n)])
        limit_s = float("inf") if time_limit_s is None else time_limit_s
        if self._socp is None:
            p_qp, a_dyn, a_box = self._socp_data
            a_cone = sp.hstack([sp.csc_matrix((n + 1, self._n_e - n)),
                                sp.vstack([sp.csc_matrix((1, n)),
                                           -sp.csc_matrix(self._terminal.p_sqrt_t)]),
                                sp.csc_matrix((n + 1, self._n_v))])
            a_all = sp.vstack([a_dyn, a_box, -a_box, a_cone], format="csc")
            cones = [clarabel.ZeroConeT(a_dyn.shape[0]), clarabel.NonnegativeConeT(2 * a_box.shape[0]),
                     clarabel.SecondOrderConeT(n + 1)]
            settings = clarabel.DefaultSettings()
            settings.verbose = False
            settings.presolve_enable = False
            settings.time_limit = limit_s
            self._socp = clarabel.DefaultSolver(p_qp, np.zeros(self._n_e + self._n_v), a_all, b,
                                                cones, settings)
            self._socp_settings = settings
        else:
            self._socp.update(b=b)
            if self._socp_settings.time_limit != limit_s:
                self._socp_settings.time_limit = limit_s
                self._socp.update(settings=self._socp_settings)
        return self._socp.solve()


def _powers(a: np.ndarray, horizon: int) -> np.ndarray:
    """``[I, a, a^2, ..., a^horizon]`` stacked, shape (horizon + 1, n, n)."""
    out = np.empty((horizon + 1,) + a.shape)
    out[0] = np.eye(a.shape[0])
    for i in range(horizon):
        out[i + 1] = a @ out[i]
    return out
