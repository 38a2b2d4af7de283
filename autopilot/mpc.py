"""The MPC of paper section II, built once, solved per cycle in deviation coordinates.

Problem, with ``e = x - x_ref`` and ``v = u - u_ref`` about the current target (which
satisfies the offset-free steady-state equations, so ``e+ = Ad e + Bd v`` exactly)::

    min  sum_k 0.5 (e_k'Q e_k + v_k'R v_k) + 0.5 e_N'P e_N
    s.t. e_0 = x0 - x_ref,  e_{k+1} = Ad e_k + Bd v_k,
         |H (x_ref + e_k)| <= h_limit  (k = 1..N),  |u_ref + v_k| <= u_limit_n,
         e_N'P e_N <= gamma

The cost has no linear term, so a cycle changes only the constraint bounds. Two paths:

1. ``lqr_unconstrained``: the unconstrained optimum with terminal cost ``P`` is the LQR law
   at every stage, ``e_k = (Ad - Bd K)^k e_0``. One product with a precomputed stacked
   matrix gives the whole plan and every constrained quantity; if all limits and the
   ellipsoid hold, it is the constrained optimum (exactly, by convexity).
2. ``socp``: the sparse problem (states and inputs as variables) with the ellipsoid as the
   second-order cone ``|L'e_N| <= sqrt(gamma)`` (``P = L L'``), solved by Clarabel's
   interior-point method. The solver is built once; a cycle updates the vector ``b``.

Every solution of path 2 is verified before use: status solved (or almost solved),
finite, inputs clipped to the limits, states re-rolled exactly from the clipped inputs,
every state row within ``STATE_TOLERANCE`` of its limit, and the terminal point within
``e_N'P e_N <= gamma (1 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR``. A solution that
fails is reported as unusable, never applied.

Design choice, measured on this 2-core machine over the 24 constrained cycles of the
stress flight (rest at (-9, -9) to (5, 5), N = 40; the other 126 take path 1 in
~0.03 ms):

=====================================================  =======  =======  ==========
iterative path (per constrained cycle)                  p50 ms   max ms   unusable
=====================================================  =======  =======  ==========
OSQP 1.1.3 sparse QP, eps 1e-3, polish, warm start        1.6      5.8     13 / 24
OSQP 1.1.3 sparse QP, eps 1e-4, polish, warm start        4.3     21.9      4 / 24
Clarabel 0.11 SOCP (ellipsoid included), default tol      3.3      4.8      0 / 24
=====================================================  =======  =======  ==========

OSQP needs hundreds of ADMM iterations on this problem (the terminal weight ``P`` is
large against ``R``), and at a tolerance that converges quickly its solutions break the
state limits by more than ``STATE_TOLERANCE`` once re-rolled. The interior-point solve
takes about 11 iterations, is accurate to ~1e-8 and includes the cone, so one solver
covers both the QP and the SOCP case.

Full cycle (``python benchmarks/controller_step.py``, interleaved with the cvxpy baseline,
one run): nominal p50 0.43 ms, p99 0.67 ms (all closed form, baseline p99 364 ms); stress
p50 0.43 ms, p99 5.1 ms, 30 of 150 cycles fall back because the nonlinear plant leaves
the linear model's feasible set (the stress bar of 2 ms p99 is not met).

The time limit (s) bounds the conic solve; the closed-form path 1 always runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import clarabel
import numpy as np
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
_ACTIVE_REL = 1e-4  # a terminal point this close to the boundary counts as active

_CLARABEL_OK = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)


@dataclass(frozen=True, eq=False)
class MpcSolution:
    """One MPC solve. ``usable`` is False when no path gave a verified solution.

    Plans are absolute (state units, N); when unusable they hold the LQR rollout, for
    inspection only.
    """

    usable: bool
    source: str  # "lqr_unconstrained" or "socp"; "" when unusable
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

        # Path 2: z = [e_0 .. e_N, v_0 .. v_{N-1}]; rows: dynamics with e_0 = e0, then the
        # box rows H e_k (k = 1..N) and v_k, each within [lo, hi].
        eye_n = sp.eye(horizon, format="csc")
        p_qp = sp.block_diag([sp.kron(eye_n, sp.diags(np.asarray(config.q_diag))),
                              sp.csc_matrix(terminal.p),
                              sp.kron(eye_n, sp.diags(np.asarray(config.r_diag)))], format="csc")
        a_dyn = sp.hstack([sp.eye(n_e) - sp.kron(sp.eye(horizon + 1, k=-1), model.ad),
                           -sp.kron(sp.vstack([sp.csc_matrix((1, horizon)), eye_n]), model.bd)])
        a_box = sp.vstack([
            sp.hstack([sp.csc_matrix((horizon * n_h, n)), sp.kron(eye_n, h),
                       sp.csc_matrix((horizon * n_h, n_v))]),
            sp.hstack([sp.csc_matrix((n_v, n_e)), sp.eye(n_v)]),
        ])
        n_rows = n_e + a_box.shape[0]
        self._lo = np.zeros(n_rows)
        self._hi = np.zeros(n_rows)
        self._lo_h = self._lo[n_e:n_e + horizon * n_h].reshape(horizon, n_h)
        self._hi_h = self._hi[n_e:n_e + horizon * n_h].reshape(horizon, n_h)
        self._lo_v = self._lo[n_e + horizon * n_h:].reshape(horizon, m)
        self._hi_v = self._hi[n_e + horizon * n_h:].reshape(horizon, m)
        # Clarabel form A z + s = b: zero cone (dynamics), nonnegative cone (hi - box,
        # box - lo), second-order cone ([sqrt(gamma); L' e_N]).
        a_cone = sp.hstack([sp.csc_matrix((n + 1, n_e - n)),
                            sp.vstack([sp.csc_matrix((1, n)), -sp.csc_matrix(terminal.p_sqrt_t)]),
                            sp.csc_matrix((n + 1, n_v))])
        self._socp_a = sp.vstack([a_dyn, a_box, -a_box, a_cone], format="csc")
        self._socp_p = sp.triu(p_qp, format="csc")
        self._socp_cones = [clarabel.ZeroConeT(n_e), clarabel.NonnegativeConeT(2 * a_box.shape[0]),
                            clarabel.SecondOrderConeT(n + 1)]
        n_box = a_box.shape[0]
        self._b = np.zeros(n_e + 2 * n_box + n + 1)
        self._b_rows = (slice(0, n_e), slice(n_e, n_e + n_box), slice(n_e + n_box, n_e + 2 * n_box))
        self._socp: clarabel.DefaultSolver | None = None
        self._socp_settings = clarabel.DefaultSettings()
        self._socp_settings.verbose = False
        self._socp_settings.presolve_enable = False  # keeps the rows fixed, so b can be updated

    def solve(self, x0: np.ndarray, target: Target, gamma: float,
              time_limit_s: float | None = None, closed_form: bool = True) -> MpcSolution:
        """The optimal plan from the finite state ``x0`` towards ``target``.

        Parameters
        ----------
        x0 : (8,) state, state units.
        target : steady state and trim input (the deviation origin).
        gamma : terminal-set size, ``>= 0``.
        time_limit_s : time the iterative solvers may use (s); ``None`` for no limit,
            ``<= 0`` for none at all (then only the closed-form path can succeed).
        closed_form : try path 1 first; ``False`` forces the conic solve (for checking
            one path against the other).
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
        if (closed_form and np.all(np.abs(rows - centre) <= self._half_width)
                and self._terminal_value(e_all[-n:]) <= terminal_bound):
            cost = 0.5 * float(e0 @ self._terminal.p @ e0)
            return self._accept("lqr_unconstrained", "solved", e_all, v_all, target, False, 0, cost)

        if time_limit_s is not None and time_limit_s <= 0.0:
            return self._unusable("time_limit_reached", e_all, v_all, target, 0)

        lo = self._lo
        lo[:n] = e0
        np.add(centre[:n_h], -self._half_width[:n_h], out=self._lo_h)
        np.add(centre[:n_h], self._half_width[:n_h], out=self._hi_h)
        np.add(centre[n_h:], -self._half_width[n_h:], out=self._lo_v)
        np.add(centre[n_h:], self._half_width[n_h:], out=self._hi_v)
        remaining_s = None if time_limit_s is None else time_limit_s - (self._timer() - start_s)
        solution = self._solve_socp(gamma, remaining_s)
        iterations = int(solution.iterations)
        if solution.status not in _CLARABEL_OK:
            return self._unusable(f"socp_{solution.status}", e_all, v_all, target, iterations)
        checked = self._check(np.asarray(solution.x)[n_e:], e0, terminal_bound)
        if isinstance(checked, str):
            return self._unusable(f"socp_{checked}", e_all, v_all, target, iterations)
        e_s, v_s, cost = checked
        active = self._terminal_value(e_s[-n:]) >= gamma * (1.0 - _ACTIVE_REL) - TERMINAL_ABS_FLOOR
        return self._accept("socp", "solved", e_s, v_s, target, active, iterations, cost)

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
        return MpcSolution(True, source, status, x_plan, u_plan, terminal_active, iterations, cost)

    def _unusable(self, status: str, e_all: np.ndarray, v_all: np.ndarray, target: Target,
                  iterations: int) -> MpcSolution:
        x_plan = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = v_all.reshape(self.horizon, N_INPUTS) + target.u_ref
        return MpcSolution(False, "", status, x_plan, u_plan, False, iterations, float("nan"))

    def _solve_socp(self, gamma: float, time_limit_s: float | None) -> clarabel.DefaultSolution:
        b, n_e = self._b, self._n_e
        eq, up, down = self._b_rows
        b[eq] = self._lo[:n_e]
        b[up] = self._hi[n_e:]
        np.negative(self._lo[n_e:], out=b[down])
        b[down.stop] = np.sqrt(gamma)
        limit_s = float("inf") if time_limit_s is None else time_limit_s
        if self._socp is None:
            self._socp_settings.time_limit = limit_s
            self._socp = clarabel.DefaultSolver(self._socp_p, np.zeros(n_e + self._n_v), self._socp_a,
                                                b, self._socp_cones, self._socp_settings)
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
