"""The MPC of paper section II, built once, solved per cycle in deviation coordinates.

The problem (the design record, with the measurements behind it, is ``docs/mpc-solver.md``).
With ``e = x - x_ref``, ``v = u - u_ref`` about the current target (which satisfies the
offset-free steady-state equations, so ``e+ = Ad e + Bd v`` exactly) and the violation
``t_{k,i} = max(0, |H (x_ref + e_k)|_i - h_limit_i)`` of state row ``i`` at stage ``k``::

    min  sum_k 0.5 (e_k'Q e_k + v_k'R v_k) + 0.5 e_N'P e_N + 0.5 w |v_0 - p|^2
         + sum_{k,i} (RELAXED_ROW_WEIGHT t_{k,i} + 0.5 RELAXED_ROW_QUADRATIC t_{k,i}^2)
    s.t. e_0 = x0 - x_ref,  e_{k+1} = Ad e_k + Bd v_k  (k = 0..N-1, rows at k = 1..N),
         |u_ref + v_k| <= u_limit_n                     (inputs hard),
         e_N'P e_N <= gamma   when some input sequence meets every state row and reaches it

where ``p = u_prev - u_ref`` is the command in force until this one acts (``last_input_n``)
and ``w`` the configuration's ``move_weight`` (0 by default, the paper's cost; with it the
linear cost gains ``-w p`` on ``v_0``). It is feasible from every finite ``x0`` (the input
box is not empty). The L1 price is exact: when the state rows can be met, its solution
meets them, as long as no row multiplier of the hard problem exceeds ``RELAXED_ROW_WEIGHT``
(checked on every hard solution; a larger one sends the cycle to the soft QP). Paths,
cheapest first:

1. ``lqr_unconstrained``: the unconstrained optimum with terminal cost ``P`` is the LQR law
   at every stage, ``e_k = (Ad - Bd K)^k e_0`` (with a move weight, the unconstrained optimum
   of that cost instead, affine in ``e0`` and ``p``). One product with a precomputed matrix
   (two with a move weight) gives the plan and every constrained quantity; if all limits and
   the ellipsoid hold, it is the optimum (exactly, by convexity).
Before any QP, an interval bound proves rows out of reach: over the input box, row ``i``
at stage ``k`` of ``S V`` lies within ``S_k,i V_mid +- |S_k,i| u_limit_n``; when that
interval misses the row's bounds, no input sequence meets the row (so the hard QP is
infeasible and is skipped). Rule for states the problem cannot help: when some row is out
of reach at *every* stage 1..N (e.g. 500 m up climbing at 50 m/s, beyond what the thrust
can undo in the horizon), no QP is solved; the solution is unusable with status
``unrecoverable: <row>`` and the controller applies its safe command (next input of the
previous plan, else the saturated LQR law): finite, within the limits, in microseconds.

2. ``qp``: the condensed QP in ``V = [v_0 .. v_{N-1}]`` (2N variables) with the state rows
   hard: ``[e_1 .. e_N] = Phi e0 + Gamma V``, cost ``0.5 V'H V + (F e0)'V``, the input
   limits as simple bounds and the 9 state rows of each stage as ``S V`` within bounds that
   move with ``e0`` and ``x_ref``; one call of DAQP (dual active set, exact to machine
   precision). If it meets the ellipsoid it is the optimum.
3. ``socp``: otherwise the ellipsoid binds. Its optimum is that of the hard QP with
   ``mu 0.5 e_N'P e_N`` added, for the multiplier ``mu >= 0`` at which ``e_N'P e_N =
   gamma``; the multiplier search (:meth:`MpcSolver._terminal_search`) finds it. On a
   fixed working set the weighted QP is an equality-constrained one, ``L'e_N = (I + mu
   G)^{-1} r_W`` (``P = L L'``, ``G`` 8 x 8), and ``mu`` is the root of a scalar secular
   equation; a working set whose solution there meets every constraint with multipliers of
   the right sign satisfies the problem's optimality conditions, so that solution is the
   optimum, exactly. DAQP supplies the working sets: the reach QP first, then the weighted
   QP at the candidate multiplier (within a bracket the weighted solves keep). Clarabel, on
   the sparse problem with the cone ``|L'e_N| <= sqrt(gamma)`` (built once, a cycle
   updates ``b``), decides only when six working sets give no verified answer.
4. ``qp_relaxed``: the same problem where path 2 or 3 cannot give its optimum:

   * state rows infeasible (the interval proof, else DAQP's) or a row multiplier above
     the L1 price: the QP with the state rows soft (linear weight ``RELAXED_ROW_WEIGHT``,
     quadratic ``RELAXED_ROW_QUADRATIC``); no ellipsoid (it is out of reach within the
     rows); ``relaxed = Relaxed.STATE_LIMITS``. DAQP's soft rows solve it, except where the
     interval proof puts ``INTERIOR_POINT_ROWS`` rows or more out of reach (far outside the
     box): there the interior point of :mod:`autopilot.core.soft_qp` does, in a few tens of
     Newton steps where DAQP would change its working set one row at a time, thousands of
     times.
   * rows feasible but the ellipsoid out of reach within them: the hard QP solution,
     every limit met; ``relaxed = Relaxed.TERMINAL_SET``. Unreachability is proven by a
     Lagrangian lower bound on ``min e_N'P e_N`` over the limits
     (:meth:`MpcSolver.reach_bound`; valid for any multipliers, which every weighted QP of
     the multiplier search supplies, the first being the reach QP, weight ``_REACH_WEIGHT``,
     warm-started from the hard QP's working set): when it exceeds ``gamma (1 +
     TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR``; else, should the search end
     undecided, by Clarabel's proof of primal infeasibility.

Every applied solution of paths 2-4 is verified: solver status optimal, finite, inputs
clipped to the limits, states re-rolled exactly from the clipped inputs, every state row
within ``STATE_TOLERANCE`` of its limit and ``e_N'P e_N <= gamma (1 +
TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR``, except the one check a ``qp_relaxed``
solution names as relaxed. A solution that fails is reported as unusable, never applied.
Every status is a member of :class:`~autopilot.core.outcome.MpcStatus`, the solver's code
(DAQP's exit flag, Clarabel's status) or the row out of reach included.

One budget: ``time_limit_s`` is shared by every iterative stage (hard QP, the weighted QPs of
the multiplier search, SOCP, soft QP). Each gets only the time left, passed as DAQP's
``time_limit`` (checked every 32 iterations), Clarabel's, or the interior point's deadline
(checked before every step); the time is checked again before each stage starts, and a stage
that finds it spent is not started (status ``time_limit_reached``); ``SOLVER_OVERRUN_S`` of
each DAQP or Clarabel limit is kept back for their coarse clocks (``INTERIOR_POINT_KEEP_S``
of the interior point's). No stage ends on an iteration count short of ``_QP_ITER_LIMIT``,
which only guards against cycling (the interior point's ``MAX_STEPS`` likewise). The
closed-form path 1 always runs.

Design choice, measured on this 2-core machine on the stress flight (rest at (-9, -9) to
(5, 5), N = 40, 150 cycles on the nonlinear model; ``benchmarks/controller_step.py``,
controller timed alone, median of 3 runs):

=========================================  =======  ========  ==========  ===========  ======
constrained path                           p99 ms   fallback  max |psi -  settle s     QP
                                                    cycles    theta| rad  (5 cm)       iters
=========================================  =======  ========  ==========  ===========  ======
Clarabel SOCP, else previous plan            5.1      30        1.17        8.9         ~11
DAQP QP + SOCP, relax states only            5.2      29        1.17        8.5         <= 46
DAQP QP + SOCP, relax states and terminal    6.0       2        0.44        7.2         <= 46
same, reach-bound proof before the SOCP      0.82      2        0.44        7.2         <= 46
=========================================  =======  ========  ==========  ===========  ======

(OSQP 1.1.3 was measured before and rejected: at eps 1e-3 its re-rolled solutions broke
the state limits in 13 of 24 constrained cycles, at 1e-4 it needed up to 21.9 ms.) Once
the truth swings further than the model allows, every plan that insists on the terminal
set is infeasible, the previous plan runs open loop and the swing grows to 1.17 rad for
~17 cycles; relaxing only what is infeasible keeps |psi - theta| within its pi/6 limit
throughout. The terminal set is out of reach in 2 cycles (2 and 6; true minimum of
``e_N'P e_N`` 126 and 79 against gamma 7.3 and 3.7): Clarabel needs 11-12 iterations,
4-9 ms, to prove that. Options for the proof on those two cycles (ms of the proof alone,
this machine, which is noisy to +-50 %; bound / true minimum):

=================================================  ========  ========  ===========
unreachability proof                               cycle 2   cycle 6   bound / min
=================================================  ========  ========  ===========
Clarabel SOCP, primal infeasibility (qdldl, faer)  4.5       4.3       exact
input box only (DAQP)                              0.05      0.05      0, useless
DAQP min e_N'P e_N + 1e-8 |v|^2, cold (option a)   3-11      3-11      ~1
DAQP reach QP, w = 1e4, cold                       2.1       2.0       0.41, 0.62
DAQP reach QP, w = 1e4, warm-started (chosen)      0.6       1.8       0.41, 0.62
DAQP reach QP, w = 1e6, warm-started               1.2       2.1       0.99, 1.00
=================================================  ========  ========  ===========

The bound only has to exceed gamma, so ``w = 1e4`` (fewest iterations) is used; on random
states (test) its bound is 0.8-0.96 of the true minimum when that is >= 10 and 0 for minima
of about 2 or less, where Clarabel still decides (the pre-check then adds its time).
Re-using the previous cycle's proof does not apply here (the two cycles are not
consecutive), and Clarabel's settings change its time little (12 iterations either way).
All other constrained cycles take 0.2-0.4 ms.

DAQP warm start, linear-model loop over the same flight (total / largest iterations): cold
start 244 / 40, the previous working set (DAQP's default on ``update``) 304 / 46, the
previous working set shifted one stage 292 / 44; cold start is used (and makes every
solve independent of history). Soft-row price, state-relaxed QP against the hard QP on the
feasible cycles: 1e2 differs by 1.8e-4 N, 1e3 by 3.5e-4 N, 1e5 by 1e-13 N (the state-row
multipliers exceed 1e3), so 1e5; it is solved only when the hard QP is infeasible.

Full cycle (median of 3 repeats of ``benchmarks/controller_step.py``): nominal p50
0.054 ms, p99 0.096 ms (all closed form; baseline cvxpy rebuild p99 337 ms, ratio 3500);
stress p50 0.052 ms, p99 0.82 ms, max 2.4 ms (cycle 6, the reach QP's 300 iterations;
ratio p99 420). Timed right after the baseline solve instead, our cycle takes p50
0.34-0.35 ms (stress p99 1.17 ms): the cvxpy build evicts our matrices and code from the
caches (touching a 64 MB array before each step gave 0.28 ms; disabling the garbage
collector changes nothing), which is nearer what a loop that shares its core sees.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import clarabel
import daqp
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from autopilot.core.model import N_INPUTS, N_STATES, ConstraintSet, DiscreteModel
from autopilot.core.outcome import MpcStatus, Relaxed, Source
from autopilot.core.soft_qp import SoftQp, SoftQpStatus
from autopilot.core.targets import Target
from autopilot.core.terminal_set import TerminalSet
from autopilot.params import ControllerConfig

__all__ = [
    "RELAXED_ROW_QUADRATIC",
    "RELAXED_ROW_WEIGHT",
    "SOLVER_OVERRUN_S",
    "STATE_TOLERANCE",
    "TERMINAL_ABS_FLOOR",
    "TERMINAL_REL_TOLERANCE",
    "INTERIOR_POINT_KEEP_S",
    "INTERIOR_POINT_ROWS",
    "MpcMatrices",
    "MpcSolution",
    "MpcSolver",
    "interval_out_of_reach",
    "mpc_matrices",
    "price_soft_rows",
    "soft_penalty",
]

STATE_TOLERANCE = 1e-4  # largest accepted violation of a state row, in the row's unit
TERMINAL_REL_TOLERANCE = 1e-6  # accepted relative excess of e_N'P e_N over gamma
TERMINAL_ABS_FLOOR = 1e-9  # absolute slack, so that gamma = 0 stays checkable
# Kept back from each stage's limit for what a stage runs past it: DAQP reads its clock every 32
# iterations and Clarabel every iteration, and an iteration costs more as the working set grows,
# most far outside the box (docs/mpc-solver.md measures it and this keep against 4 ms).
SOLVER_OVERRUN_S = 0.008
RELAXED_ROW_WEIGHT = 1e5  # L1 price of a state-row violation, cost units per row unit
RELAXED_ROW_QUADRATIC = 1e6  # quadratic price 0.5 q t^2 of a violation t, per row unit^2
_ACTIVE_REL = 1e-4  # a terminal point this close to the boundary counts as active
_REACH_WEIGHT = 1e4  # weight of 0.5 e_N'P e_N added to the MPC cost in the reach QP
_ROUNDING_REL = 1e-12  # relative allowance for rounding in the evaluated reach bound
_QP_ITER_LIMIT = 100_000  # DAQP working-set changes per solve: a guard, the budget ends solves
_TERMINAL_ROUNDS = 6  # working sets the multiplier search tries before Clarabel decides
_MAX_WEIGHT = 1e7  # largest weight of the multiplier search (DAQP fails at 1e8 here; the bound is tight)
_KKT_TOLERANCE = 1e-8  # accepted violation of a constraint (its unit) or wrong-signed multiplier share
_SECULAR_REL = 1e-12  # relative width at which the bracket of the terminal multiplier is final
_NULL_REL = 1e-12  # an eigenvalue of G this small against the largest: a direction no terminal weight moves
_PRIMAL_STEPS = 6  # KKT solves the multiplier search may spend on one of its later working sets
_ON_SET_REL = 1e-9  # a weighted QP's optimum this close inside the ellipsoid's boundary is path 3's
# Rows the interval proof puts out of reach from which the soft QP goes to the interior point
# instead of DAQP: each is violated at the optimum, and DAQP adds them to its working set one at a
# time (docs/mpc-solver.md measures DAQP on both sides of the threshold).
INTERIOR_POINT_ROWS = 20
# Kept back from the interior point's deadline for the checks after it (it reads its clock
# before every step and stops when the next one would end past the deadline).
INTERIOR_POINT_KEEP_S = 0.001

(_posv,) = scipy.linalg.get_lapack_funcs(("posv",), (np.zeros(1),))
_CLARABEL_OK = (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
_CLARABEL_INFEASIBLE = (clarabel.SolverStatus.PrimalInfeasible,
                        clarabel.SolverStatus.AlmostPrimalInfeasible)
_CLARABEL_FAILURES = {
    clarabel.SolverStatus.MaxIterations: MpcStatus.SOCP_MAX_ITERATIONS,
    clarabel.SolverStatus.MaxTime: MpcStatus.SOCP_MAX_TIME,
    clarabel.SolverStatus.NumericalError: MpcStatus.SOCP_NUMERICAL_ERROR,
    clarabel.SolverStatus.InsufficientProgress: MpcStatus.SOCP_INSUFFICIENT_PROGRESS,
    clarabel.SolverStatus.DualInfeasible: MpcStatus.SOCP_DUAL_INFEASIBLE,
    clarabel.SolverStatus.AlmostDualInfeasible: MpcStatus.SOCP_ALMOST_DUAL_INFEASIBLE,
    clarabel.SolverStatus.Unsolved: MpcStatus.SOCP_UNSOLVED,
    clarabel.SolverStatus.CallbackTerminated: MpcStatus.SOCP_CALLBACK_TERMINATED,
}
_DAQP_OPTIMAL, _DAQP_SOFT_OPTIMAL, _DAQP_INFEASIBLE, _DAQP_TIME_LIMIT = 1, 2, -1, -7
_DAQP_SOFT = 8  # sense flag: the row may be violated at the price of its slack weights
_DAQP_ACTIVE_UPPER, _DAQP_ACTIVE_LOWER = 1, 3  # sense flags of a warm-start working set
# Unusable exits of the hard QP (infeasible goes on to the soft QP) and of the soft QP.
_QP_FAILURES = {-2: MpcStatus.QP_CYCLING, -3: MpcStatus.QP_UNBOUNDED, -4: MpcStatus.QP_ITERATION_LIMIT,
                -5: MpcStatus.QP_NONCONVEX, -6: MpcStatus.QP_OVERDETERMINED_INITIAL,
                -8: MpcStatus.QP_UNSUPPORTED}
_QP_RELAXED_FAILURES = {
    -1: MpcStatus.QP_RELAXED_INFEASIBLE, -2: MpcStatus.QP_RELAXED_CYCLING, -3: MpcStatus.QP_RELAXED_UNBOUNDED,
    -4: MpcStatus.QP_RELAXED_ITERATION_LIMIT, -5: MpcStatus.QP_RELAXED_NONCONVEX,
    -6: MpcStatus.QP_RELAXED_OVERDETERMINED_INITIAL, -8: MpcStatus.QP_RELAXED_UNSUPPORTED}
_SOFT_QP_FAILURES = {SoftQpStatus.TIME_LIMIT: MpcStatus.TIME_LIMIT_REACHED,
                     SoftQpStatus.NOT_CONVERGED: MpcStatus.QP_RELAXED_NOT_CONVERGED,
                     SoftQpStatus.NUMERICAL: MpcStatus.QP_RELAXED_NUMERICAL}


class _SocpEnd(Enum):
    """How the SOCP stage ended when it gives no solution of its own."""

    PRIMAL_INFEASIBLE = "the terminal set is out of reach within the limits (proven)"
    ROW_PRICE = "a state-row multiplier above the L1 price: the soft QP is solved instead"
    UNDECIDED = "the multiplier search found no verified working set: Clarabel decides"
    TIME_LIMIT = "the budget was spent"


class _Checked(NamedTuple):
    """A solver's inputs after clipping, the exact re-roll and the limit checks."""

    e_all: np.ndarray  # ((N+1) 8,) state deviations
    v: np.ndarray  # (2N,) input deviations, N
    cost: float
    terminal: float  # e_N'P e_N
    state_ok: bool  # every state row within STATE_TOLERANCE of its limit
    terminal_ok: bool  # e_N inside the terminal set (with its tolerances)


@dataclass(eq=False)
class MpcSolution:
    """One MPC solve (read-only; not frozen, as :class:`~autopilot.core.controller.StepResult`).
    ``usable`` is False when no path gave a verified solution.

    Plans are absolute (state units, N); when unusable they hold the LQR rollout, for
    inspection only.
    """

    usable: bool
    source: Source | None  # LQR_UNCONSTRAINED, QP, SOCP or QP_RELAXED; None when unusable
    status: MpcStatus
    relaxed: Relaxed | None  # what a QP_RELAXED solution gave up, else None
    x_plan: np.ndarray  # (N+1, 8)
    u_plan_n: np.ndarray  # (N, 2)
    terminal_active: bool
    iterations: int  # of the solvers together: working-set changes, Clarabel iterations, Newton steps
    cost: float  # the problem's objective, violation price included; NaN when unusable


@dataclass(frozen=True, eq=False)
class MpcMatrices:
    """The matrices an :class:`MpcSolver` is built from: they depend only on the model, the
    limits, the terminal set and the tuning, so :func:`mpc_matrices` computes them once and
    any number of solvers can share them: a solver only reads them (each has its own buffers
    and solver workspaces)."""

    horizon: int
    lqr: np.ndarray  # [e_all; v_all; c_all] = lqr e0 + lqr_move p (path 1, the unconstrained optimum)
    lqr_move: np.ndarray  # its part from p, the last command's deviation (zero without a move weight)
    verify: np.ndarray  # [e_all; c_all] = verify [e0; v] (the exact re-roll)
    q_weights: np.ndarray  # (8N,) stage weights of the reported cost
    r_weights: np.ndarray  # (2N,)
    hessian: np.ndarray  # (2N, 2N) of the condensed QP
    rows: np.ndarray  # (9N, 2N) state rows S of the condensed QP
    constraints: np.ndarray  # (2N + 9N, 2N): C = [I; S], DAQP's order (bounds, then rows)
    constraints_hinv: np.ndarray  # C H^-1, for the working-set KKT systems of path 3
    constraints_gram: np.ndarray  # C H^-1 C'
    hinv_reach: np.ndarray  # H^-1 M', (2N, 8), with L'e_N = reach_r0 e0 + M v
    constraints_reach: np.ndarray  # C H^-1 M'
    qp_e0: np.ndarray  # [F; free rows] e0: linear cost and row offsets
    move_weight: float  # of 0.5 |v_0 - p|^2 in the cost; the linear cost gains -move_weight p on v_0
    reach_r0: np.ndarray  # L'e_N = reach_r0 e0 + reach_m v
    reach_m: np.ndarray
    reach_f: np.ndarray  # linear cost of the reach QP per e0
    reach_hessian: np.ndarray
    rows_t: np.ndarray  # rows.T, contiguous
    rows_u: np.ndarray  # rows summed per input over the stages
    rows_radius: np.ndarray  # |S| u_limit_n
    socp_p: sp.csc_matrix  # upper triangle of the SOCP cost
    socp_a: sp.csc_matrix  # SOCP rows, Clarabel's A
    n_box: int  # box rows of the SOCP


def mpc_matrices(model: DiscreteModel, limits: ConstraintSet, terminal: TerminalSet,
                 config: ControllerConfig) -> MpcMatrices:
    """Every matrix of the MPC for one model, constraint set, terminal set and tuning."""
    n, m, horizon = N_STATES, N_INPUTS, config.horizon
    h = limits.h
    n_h = h.shape[0]
    n_e, n_v = (horizon + 1) * n, horizon * m

    # Path 1: LQR rollout e_k = (Ad - Bd K)^k e0 -> [e_all; v_all; c_all] = G e0.
    cl_powers = _powers(terminal.closed_loop, horizon)
    lqr_v = -np.einsum("ij,kjl->kil", terminal.k, cl_powers[:horizon])
    lqr_c = np.concatenate([np.einsum("ij,kjl->kil", h, cl_powers[1:]), lqr_v], axis=1)
    lqr = np.vstack([cl_powers.reshape(n_e, n), lqr_v.reshape(n_v, n),
                     lqr_c.reshape(horizon * (n_h + m), n)])

    # Exact re-roll [e_all; c_all] = W [e0; v]: e_all = Phi e0 + Gamma v.
    a_powers = _powers(model.ad, horizon)
    t_blocks = np.zeros((horizon + 1, n, horizon, m))
    for i in range(1, horizon + 1):
        for j in range(i):
            t_blocks[i, :, j, :] = a_powers[i - 1 - j] @ model.bd
    t_e = t_blocks.reshape(n_e, n_v)
    c_free = np.zeros((horizon, n_h + m, n))
    c_free[:, :n_h, :] = np.einsum("ij,kjl->kil", h, a_powers[1:])
    t_c = np.zeros((horizon, n_h + m, n_v))
    t_c[:, :n_h, :] = np.einsum("ij,kjl->kil", h, t_e[n:].reshape(horizon, n, n_v))
    t_c[:, n_h:, :] = np.eye(n_v).reshape(horizon, m, n_v)
    verify = np.block([[a_powers.reshape(n_e, n), t_e],
                       [c_free.reshape(horizon * (n_h + m), n), t_c.reshape(horizon * (n_h + m), n_v)]])

    # Reported cost 0.5 (sum_k e_k'Q e_k + v_k'R v_k + e_N'P e_N).
    q_diag, r_diag = np.asarray(config.q_diag), np.asarray(config.r_diag)
    r_weights = np.tile(r_diag, horizon)

    # Path 2: condensed QP in v. With e_1..e_N = Phi e0 + Gamma v, the cost is
    # 0.5 v'H v + (F e0)'v + const and the state rows are S v within bounds that move
    # with e0 and x_ref; the input limits are DAQP's simple bounds.
    phi, gamma_mat = a_powers[1:].reshape(horizon * n, n), t_e[n:]
    weights = np.tile(q_diag, (horizon, 1))
    q_bar = sp.block_diag([sp.diags(weights[:-1].ravel()), terminal.p]).toarray()
    # The move weight prices the first input's change from the last command, 0.5 w |v_0 - p|^2.
    move_weight = float(config.move_weight)
    hessian = gamma_mat.T @ q_bar @ gamma_mat + np.diag(r_weights)
    hessian[:m, :m] += move_weight * np.eye(m)
    rows = t_c[:, :n_h, :].reshape(horizon * n_h, n_v)
    qp_e0 = np.vstack([gamma_mat.T @ q_bar @ phi, c_free[:, :n_h, :].reshape(-1, n)])
    hessian = 0.5 * (hessian + hessian.T)

    # Reach bound: L'e_N = R0 e0 + M v. The reach QP (the MPC cost plus
    # _REACH_WEIGHT 0.5 e_N'P e_N, the same rows) supplies the multipliers of the bound.
    reach_r0 = terminal.p_sqrt_t @ a_powers[horizon]
    reach_m = terminal.p_sqrt_t @ t_e[-n:]
    reach_hessian = hessian + _REACH_WEIGHT * reach_m.T @ reach_m
    # Path 3's working-set systems: C = [I; S], the QP's constraints in DAQP's order.
    constraints = np.vstack([np.eye(n_v), rows])
    hinv = scipy.linalg.cho_solve(scipy.linalg.cho_factor(hessian), np.eye(n_v))
    constraints_hinv = constraints @ hinv
    hinv_reach = hinv @ reach_m.T

    # Path 1 with a move weight: the unconstrained optimum v = -H^-1 (F e0 - w E_0' p) is no longer
    # the LQR law; its plan and rows, re-rolled by ``verify``, for e0 and for p.
    lqr_move = np.zeros((lqr.shape[0], m))
    if move_weight > 0.0:
        v_e0 = -hinv @ qp_e0[:n_v]
        v_p = move_weight * hinv[:, :m]
        rolled_e0 = verify @ np.vstack([np.eye(n), v_e0])
        rolled_p = verify[:, n:] @ v_p
        lqr = np.vstack([rolled_e0[:n_e], v_e0, rolled_e0[n_e:]])
        lqr_move = np.vstack([rolled_p[:n_e], v_p, rolled_p[n_e:]])

    # Path 3: z = [e_0 .. e_N, v_0 .. v_{N-1}]; rows: dynamics with e_0 = e0, then the
    # box rows H e_k (k = 1..N) and v_k, each within [lo, hi].
    eye_n = sp.eye(horizon, format="csc")
    r_socp = r_weights.copy()
    r_socp[:m] += move_weight
    p_qp = sp.block_diag([sp.kron(eye_n, sp.diags(q_diag)), sp.csc_matrix(terminal.p),
                          sp.diags(r_socp)], format="csc")
    a_dyn = sp.hstack([sp.eye(n_e) - sp.kron(sp.eye(horizon + 1, k=-1), model.ad),
                       -sp.kron(sp.vstack([sp.csc_matrix((1, horizon)), eye_n]), model.bd)])
    a_box = sp.vstack([
        sp.hstack([sp.csc_matrix((horizon * n_h, n)), sp.kron(eye_n, h),
                   sp.csc_matrix((horizon * n_h, n_v))]),
        sp.hstack([sp.csc_matrix((n_v, n_e)), sp.eye(n_v)]),
    ])
    # Clarabel form A z + s = b: zero cone (dynamics), nonnegative cone (hi - box,
    # box - lo), second-order cone ([sqrt(gamma); L' e_N]).
    a_cone = sp.hstack([sp.csc_matrix((n + 1, n_e - n)),
                        sp.vstack([sp.csc_matrix((1, n)), -sp.csc_matrix(terminal.p_sqrt_t)]),
                        sp.csc_matrix((n + 1, n_v))])
    return MpcMatrices(
        horizon=horizon, lqr=lqr, lqr_move=lqr_move, verify=verify, q_weights=np.tile(q_diag, horizon),
        r_weights=r_weights,
        hessian=hessian, rows=rows, constraints=constraints, constraints_hinv=constraints_hinv,
        constraints_gram=constraints_hinv @ constraints.T, hinv_reach=hinv_reach,
        constraints_reach=constraints_hinv @ reach_m.T, qp_e0=qp_e0, move_weight=move_weight,
        reach_r0=reach_r0, reach_m=reach_m,
        reach_f=qp_e0[:n_v] + _REACH_WEIGHT * reach_m.T @ reach_r0, reach_hessian=reach_hessian,
        rows_t=np.ascontiguousarray(rows.T), rows_u=rows @ np.kron(np.ones((horizon, 1)), np.eye(m)),
        rows_radius=np.abs(rows) @ np.full(n_v, limits.u_limit_n),
        socp_p=sp.triu(p_qp, format="csc"), socp_a=sp.vstack([a_dyn, a_box, -a_box, a_cone], format="csc"),
        n_box=a_box.shape[0])


class MpcSolver:
    """The MPC for one model, tuning and constraint set; :meth:`solve` once per cycle.

    ``matrices`` (from :func:`mpc_matrices` for the same arguments) skips computing them.
    A solve keeps nothing for the next (it writes scratch buffers only and returns arrays of
    its own), so controllers in one thread may share a solver: a design cell holds one.
    """

    def __init__(self, model: DiscreteModel, limits: ConstraintSet, terminal: TerminalSet,
                 config: ControllerConfig, timer: Callable[[], float] = time.perf_counter,
                 matrices: MpcMatrices | None = None) -> None:
        if matrices is None:
            matrices = mpc_matrices(model, limits, terminal, config)
        elif matrices.horizon != config.horizon:
            raise ValueError(f"matrices for horizon {matrices.horizon}, config has {config.horizon}")
        n, m, horizon = N_STATES, N_INPUTS, config.horizon
        n_h = limits.h.shape[0]
        self.horizon = horizon
        self._timer = timer
        self._terminal = terminal
        self._h = limits.h
        self._n_h = n_h
        self._n_e = n_e = (horizon + 1) * n
        self._n_v = n_v = horizon * m
        # Per-stage constrained rows c_k = [H e_{k+1}; v_k] (k = 0..N-1) lie within
        # centre +- half_width, the centre shifting with the target.
        self._half_width = np.concatenate([limits.h_limit, np.full(m, limits.u_limit_n)])
        self._centre = np.zeros(n_h + m)
        self._lqr, self._lqr_move, self._verify = matrices.lqr, matrices.lqr_move, matrices.verify
        self._move_weight = matrices.move_weight
        self._move_p = np.zeros(m)  # the last command's deviation from the target's trim input
        self._e0_v = np.zeros(n + n_v)
        self._q_weights, self._r_weights = matrices.q_weights, matrices.r_weights

        self._qp_e0 = matrices.qp_e0
        self._qp_upper = np.zeros(n_v + horizon * n_h)
        self._qp_lower = np.zeros(n_v + horizon * n_h)
        self._qp_f = np.zeros(n_v)
        self._hi_v = self._qp_upper[:n_v].reshape(horizon, m)
        self._lo_v = self._qp_lower[:n_v].reshape(horizon, m)
        self._hi_h = self._qp_upper[n_v:].reshape(horizon, n_h)
        self._lo_h = self._qp_lower[n_v:].reshape(horizon, n_h)
        self._sense_hard = np.zeros(self._qp_upper.size, dtype=np.int32)
        sense_soft = self._sense_hard.copy()
        sense_soft[n_v:] = _DAQP_SOFT
        self._sense_soft = sense_soft
        self._qp_hard = daqp.Model()
        self._qp_soft = daqp.Model()
        self._qp_time_limit = {self._qp_hard: 0.0, self._qp_soft: 0.0}
        # Each DAQP model gets its own copies, so no solver can touch the shared matrices.
        for qp, sense in ((self._qp_hard, self._sense_hard), (self._qp_soft, sense_soft)):
            qp.setup(matrices.hessian.copy(), self._qp_f, matrices.rows.copy(), np.ones(self._qp_upper.size),
                     -np.ones(self._qp_upper.size), sense)
            qp.settings = {"iter_limit": _QP_ITER_LIMIT, "time_limit": 0.0}
        price_soft_rows(self._qp_soft, self._qp_upper.size)
        self._rows = np.ascontiguousarray(matrices.rows)
        self._soft_interior = SoftQp(n_v, horizon * n_h, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC, stages=horizon)

        self._reach_r0, self._reach_m, self._reach_f = matrices.reach_r0, matrices.reach_m, matrices.reach_f
        self._rows_t = matrices.rows_t
        # Interval bound of S v over the input box: centre S_u (-u_ref), radius |S| u_limit.
        self._rows_u, self._rows_radius = matrices.rows_u, matrices.rows_radius
        # The status naming each row (a row without a member fails here, at set-up).
        self._unrecoverable = tuple(MpcStatus(f"unrecoverable: {name}") for name in limits.names)
        self._reach_sense = self._sense_hard.copy()
        self._qp_reach = daqp.Model()
        self._qp_reach.setup(0.5 * (matrices.reach_hessian + matrices.reach_hessian.T), self._qp_f,
                             matrices.rows.copy(), np.ones(self._qp_upper.size), -np.ones(self._qp_upper.size),
                             self._reach_sense)
        self._qp_reach.settings = {"iter_limit": _QP_ITER_LIMIT, "time_limit": 0.0}
        self._qp_time_limit[self._qp_reach] = 0.0
        self._reach_f_e0 = np.zeros(n_v)
        # Path 3's multiplier search: the hard QP with mu 0.5 |L'e_N|^2 added, for any mu.
        self._hessian = matrices.hessian
        self._reach_gram = matrices.reach_m.T @ matrices.reach_m
        self._constraints, self._constraints_hinv = matrices.constraints, matrices.constraints_hinv
        self._hinv = matrices.constraints_hinv[:n_v]  # the first rows of C are I
        self._constraints_gram, self._constraints_reach = matrices.constraints_gram, matrices.constraints_reach
        self._free = np.zeros((n_v, n + 1))  # H^-1 [-f, -M']
        self._free[:, 1:] = -matrices.hinv_reach
        self._weighted_sense = self._sense_hard.copy()
        self._qp_weighted = daqp.Model()
        self._qp_weighted.setup(matrices.hessian.copy(), self._qp_f, matrices.rows.copy(),
                                np.ones(self._qp_upper.size), -np.ones(self._qp_upper.size),
                                self._weighted_sense)
        self._qp_weighted.settings = {"iter_limit": _QP_ITER_LIMIT, "time_limit": 0.0}
        self._qp_time_limit[self._qp_weighted] = 0.0
        self._weighted_f = np.zeros(n_v)

        self._socp_a, self._socp_p = matrices.socp_a, matrices.socp_p
        self._socp_cones = [clarabel.ZeroConeT(n_e), clarabel.NonnegativeConeT(2 * matrices.n_box),
                            clarabel.SecondOrderConeT(n + 1)]
        self._b = np.zeros(n_e + 2 * matrices.n_box + n + 1)
        self._socp_settings = clarabel.DefaultSettings()
        self._socp_settings.verbose = False
        self._socp_settings.presolve_enable = False  # keeps the rows fixed, so b can be updated
        self._socp_q = np.zeros(n_e + n_v)  # the SOCP's linear cost: the move weight's on v_0
        self._socp = clarabel.DefaultSolver(self._socp_p, self._socp_q.copy(), self._socp_a,
                                            self._b, self._socp_cones, self._socp_settings)

    def solve(self, x0: np.ndarray, target: Target, gamma: float,
              time_limit_s: float | None = None, closed_form: bool = True,
              relaxed: bool = False, start_s: float | None = None,
              timer: Callable[[], float] | None = None, closed_form_only: bool = False,
              last_input_n: np.ndarray | None = None) -> MpcSolution:
        """The optimal plan from the finite state ``x0`` towards ``target``.

        Parameters
        ----------
        x0 : (8,) state, state units.
        target : steady state and trim input (the deviation origin).
        gamma : terminal-set size, ``>= 0``.
        time_limit_s : time the iterative solvers may use together (s); ``None`` for no
            limit, ``<= 0`` for none at all (then only the closed-form path can succeed).
        closed_form : try path 1 first; ``False`` starts at the QP (for checking one path
            against the other).
        relaxed : go straight to the state-relaxed QP (for checking that it equals the hard
            QP when that is feasible).
        start_s : the injected timer's reading the budget counts from; ``None`` for now.
        timer : the clock of the budget from this call on (``None``: the one it had); the
            controllers sharing one solver each pass their own.
        closed_form_only : path 1 only; where it does not hold, answer ``deferred`` (unusable)
            without a QP (the controller then re-plans on the nonlinear model).
        last_input_n : (2,) the command in force until this one acts, N, which the move weight
            prices the first input's change from; ``None``: the target's trim input.
        """
        if timer is not None:
            self._timer = timer
        if start_s is None:
            start_s = self._timer()
        n, horizon, n_h = N_STATES, self.horizon, self._n_h
        x_ref = target.x_ref
        e0 = x0 - x_ref
        centre = self._set_centre(target)
        terminal_bound = gamma * (1.0 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR

        move_p = self._move_p
        if last_input_n is None or self._move_weight == 0.0:
            move_p[:] = 0.0
        else:
            np.subtract(last_input_n, target.u_ref, out=move_p)
        lqr = self._lqr @ e0
        if self._move_weight > 0.0:
            lqr += self._lqr_move @ move_p
        n_e, n_v = self._n_e, self._n_v
        rows = lqr[n_e + n_v:].reshape(horizon, n_h + N_INPUTS)
        e_all, v_all = lqr[:n_e], lqr[n_e:n_e + n_v]
        if closed_form and not relaxed and (np.abs(rows - centre) <= self._half_width).all():
            terminal = self._terminal_value(e_all[-n:])
            if terminal <= terminal_bound:
                if self._move_weight == 0.0:  # the LQR law: its cost is the terminal weight's
                    cost = 0.5 * float(e0 @ self._terminal.p @ e0)
                else:
                    cost = self._plan_cost(e_all[:-n], v_all, terminal)
                return self._accept_lqr(e_all, v_all, target, cost)
        if closed_form_only:
            return self._unusable(MpcStatus.DEFERRED, e_all, v_all, target, 0)

        self._set_qp_vectors(e0)
        iterations = 0
        out_of_reach = self._rows_out_of_reach(target)
        if out_of_reach is not None and out_of_reach.all(axis=0).any():
            row = int(np.flatnonzero(out_of_reach.all(axis=0))[0])
            return self._unusable(self._unrecoverable[row], e_all, v_all, target, 0)
        if not relaxed and out_of_reach is None:
            flag, v, used, lam = self._solve_qp(self._qp_hard, self._sense_hard, self._qp_f,
                                                start_s, time_limit_s)
            iterations += used
            if flag == _DAQP_OPTIMAL and np.abs(lam[n_v:]).max(initial=0.0) > RELAXED_ROW_WEIGHT:
                flag = _DAQP_INFEASIBLE  # the soft problem's optimum breaks a row: solve it
            if flag != _DAQP_INFEASIBLE:
                if flag != _DAQP_OPTIMAL:
                    status = _qp_status(flag, _QP_FAILURES, MpcStatus.QP_UNKNOWN_EXIT)
                    return self._unusable(status, e_all, v_all, target, iterations)
                checked = self._check(v, e0, terminal_bound)
                if checked is None or not checked.state_ok:
                    status = (MpcStatus.QP_NON_FINITE_SOLUTION if checked is None
                              else MpcStatus.QP_STATE_LIMIT_VIOLATED)
                    return self._unusable(status, e_all, v_all, target, iterations)
                if checked.terminal_ok:
                    return self._accept(Source.QP, MpcStatus.SOLVED, None, checked, target, gamma,
                                        iterations)
                search, iterations = self._terminal_search(e0, gamma, terminal_bound, target, lam,
                                                           start_s, time_limit_s, iterations)
                if isinstance(search, MpcSolution):
                    return search
                if search is _SocpEnd.PRIMAL_INFEASIBLE:
                    return self._accept(Source.QP_RELAXED, MpcStatus.TERMINAL_SET_RELAXED,
                                        Relaxed.TERMINAL_SET, checked, target, gamma, iterations)
                if search is _SocpEnd.TIME_LIMIT:
                    return self._unusable(MpcStatus.TIME_LIMIT_REACHED, e_all, v_all, target, iterations)
                socp, iterations = self._terminal_socp(e0, gamma, terminal_bound, target, start_s,
                                                       time_limit_s, iterations, e_all, v_all)
                if socp is _SocpEnd.PRIMAL_INFEASIBLE:
                    return self._accept(Source.QP_RELAXED, MpcStatus.TERMINAL_SET_RELAXED,
                                        Relaxed.TERMINAL_SET, checked, target, gamma, iterations)
                if isinstance(socp, MpcSolution):
                    return socp

        if out_of_reach is not None and np.count_nonzero(out_of_reach) >= INTERIOR_POINT_ROWS:
            deadline_s = (None if time_limit_s is None
                          else start_s + time_limit_s - INTERIOR_POINT_KEEP_S)
            soft = self._soft_interior.solve(self._hessian, self._qp_f, self._rows, self._qp_lower,
                                             self._qp_upper, deadline_s, self._timer)
            iterations += soft.steps
            if soft.status is not SoftQpStatus.OPTIMAL:
                return self._unusable(_SOFT_QP_FAILURES[soft.status], e_all, v_all, target, iterations)
            v, rows_met = soft.v, False  # rows out of reach: the optimum breaks them
        else:
            flag, v, used, _ = self._solve_qp(self._qp_soft, self._sense_soft, self._qp_f, start_s,
                                              time_limit_s)
            iterations += used
            if flag not in (_DAQP_OPTIMAL, _DAQP_SOFT_OPTIMAL):
                status = _qp_status(flag, _QP_RELAXED_FAILURES, MpcStatus.QP_RELAXED_UNKNOWN_EXIT)
                return self._unusable(status, e_all, v_all, target, iterations)
            rows_met = flag == _DAQP_OPTIMAL
        checked = self._check(v, e0, terminal_bound)
        if checked is None:
            return self._unusable(MpcStatus.QP_RELAXED_NON_FINITE_SOLUTION, e_all, v_all, target,
                                  iterations)
        if relaxed and rows_met and checked.terminal_ok:
            return self._accept(Source.QP_RELAXED, MpcStatus.SOLVED, None, checked, target, gamma,
                                iterations)
        status = (MpcStatus.STATE_LIMITS_RELAXED if checked.terminal_ok
                  else MpcStatus.STATE_LIMITS_AND_TERMINAL_SET_RELAXED)
        return self._accept(Source.QP_RELAXED, status, Relaxed.STATE_LIMITS, checked, target, gamma,
                            iterations)

    def rows_out_of_reach(self, x0: np.ndarray, target: Target) -> np.ndarray:
        """Which state rows (N, 9; stage k+1 in row k) no input sequence within the limits
        can meet from ``x0``, proven by the interval of each row over the input box."""
        self._set_centre(target)
        self._move_p[:] = 0.0
        self._set_qp_vectors(np.asarray(x0, dtype=float) - target.x_ref)
        out = self._rows_out_of_reach(target)
        return np.zeros((self.horizon, self._n_h), dtype=bool) if out is None else out

    def _rows_out_of_reach(self, target: Target) -> np.ndarray | None:
        """Which state rows (N, 9) no input sequence within the limits can meet, by the
        interval of ``S v`` over the input box; ``None`` when none is proven so."""
        n_v = self._n_v
        out = interval_out_of_reach(self._rows_u @ -target.u_ref, self._rows_radius,
                                    self._qp_lower[n_v:], self._qp_upper[n_v:])
        return out.reshape(self.horizon, self._n_h) if out.any() else None

    def rollout(self, x0: np.ndarray, u_plan_n: np.ndarray, target: Target) -> np.ndarray:
        """States (N+1, 8) from ``x0`` under the inputs ``u_plan_n`` (N, 2), N, by the linear model."""
        e0_v = self._e0_v
        e0_v[:N_STATES] = x0 - target.x_ref
        e0_v[N_STATES:] = (u_plan_n - target.u_ref).ravel()
        e_all = self._verify[:self._n_e] @ e0_v
        x_plan: np.ndarray = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        return x_plan

    def _set_centre(self, target: Target) -> np.ndarray:
        """Centre of the per-stage rows ``[H e_{k+1}; v_k]`` for ``target`` (stored, returned)."""
        centre, n_h = self._centre, self._n_h
        np.matmul(self._h, target.x_ref, out=centre[:n_h])
        centre[n_h:] = target.u_ref
        np.negative(centre, out=centre)
        return centre

    def _set_qp_vectors(self, e0: np.ndarray) -> None:
        """Linear cost and row bounds of the condensed QPs for ``e0``, the current centre and
        the last command's deviation."""
        n_v, n_h, centre, half = self._n_v, self._n_h, self._centre, self._half_width
        y = self._qp_e0 @ e0
        self._qp_f[:] = y[:n_v]
        if self._move_weight > 0.0:
            self._qp_f[:N_INPUTS] -= self._move_weight * self._move_p
        free = y[n_v:].reshape(self.horizon, n_h)
        np.subtract(centre[:n_h] + half[:n_h], free, out=self._hi_h)
        np.subtract(centre[:n_h] - half[:n_h], free, out=self._lo_h)
        self._hi_v[:] = centre[n_h:] + half[n_h:]
        self._lo_v[:] = centre[n_h:] - half[n_h:]

    def _solve_qp(self, qp: daqp.Model, sense: np.ndarray, f: np.ndarray, start_s: float,
                  time_limit_s: float | None) -> tuple[int, np.ndarray, int, np.ndarray]:
        """One DAQP solve with linear cost ``f`` and the current bounds from the working set
        ``sense``: exit flag, v, iterations and the multipliers (one per row, > 0 at an
        active upper bound)."""
        if time_limit_s is None:
            limit_s = 0.0  # DAQP: no limit
        else:
            limit_s = time_limit_s - (self._timer() - start_s) - SOLVER_OVERRUN_S
            if limit_s <= 0.0:
                return _DAQP_TIME_LIMIT, self._qp_f, 0, self._qp_f
        if self._qp_time_limit[qp] != limit_s:
            qp.settings = {"time_limit": limit_s}
            self._qp_time_limit[qp] = limit_s
        qp.update(f=f, bupper=self._qp_upper, blower=self._qp_lower, sense=sense)
        v, _, flag, info = qp.solve()
        return int(flag), v, int(info["iterations"]), info["lam"]

    def reach_bound(self, x0: np.ndarray, target: Target,
                    time_limit_s: float | None = None) -> float:
        """A rigorous lower bound on ``min e_N'P e_N`` over the input sequences that meet
        every limit from ``x0`` (cold-started reach QP); ``0.0`` when none is found."""
        start_s = self._timer()
        e0 = np.asarray(x0, dtype=float) - target.x_ref
        self._set_centre(target)
        self._move_p[:] = 0.0
        self._set_qp_vectors(e0)
        return self._reach_bound(e0, np.zeros(self._qp_upper.size), start_s, time_limit_s)[0]

    def _reach_bound(self, e0: np.ndarray, warm_lam: np.ndarray, start_s: float,
                     time_limit_s: float | None) -> tuple[float, int]:
        """Lower bound on ``min e_N'P e_N`` over the current limits, and the QP iterations.

        With ``r = L'e_N = r0 + M v``, any ``y`` and row multipliers ``mu`` give, for every
        ``v`` in the input box with ``lo <= S v <= hi``::

            |r|^2 >= y'r - |y|^2/4 >= y'r0 - |y|^2/4 - mu+'hi + mu-'lo + (M'y + S'mu)'v

        and the last term is bounded below over the box in closed form; maximising over the
        scale of ``(y, mu)`` gives ``max(a, 0)^2 / |y|^2``. The bound holds for any
        ``(y, mu)``, so it is rigorous whatever the solver returns; the reach QP, warm-started
        from the working set of ``warm_lam``, makes it tight.
        """
        flag, v, used, lam = self._solve_reach(e0, warm_lam, start_s, time_limit_s)
        if flag != _DAQP_OPTIMAL:
            return 0.0, used
        return self._bound(self._reach_r0 @ e0, v, lam, _REACH_WEIGHT), used

    def _solve_reach(self, e0: np.ndarray, warm_lam: np.ndarray, start_s: float,
                     time_limit_s: float | None) -> tuple[int, np.ndarray, int, np.ndarray]:
        """The reach QP (weight ``_REACH_WEIGHT``, built once), warm-started from ``warm_lam``'s working set."""
        np.matmul(self._reach_f, e0, out=self._reach_f_e0)
        if self._move_weight > 0.0:
            self._reach_f_e0[:N_INPUTS] -= self._move_weight * self._move_p
        return self._solve_qp(self._qp_reach, _warm_sense(self._reach_sense, warm_lam), self._reach_f_e0,
                              start_s, time_limit_s)

    def _bound(self, r0: np.ndarray, v: np.ndarray, lam: np.ndarray, weight: float) -> float:
        """The lower bound of :meth:`_reach_bound` from the solution ``v`` and multipliers
        ``lam`` of the hard QP with ``weight 0.5 |L'e_N|^2`` added, ``r0 = L'A^N e0``."""
        return self._dual_bound(r0, 2.0 * (r0 + self._reach_m @ v), (2.0 / weight) * lam[self._n_v:])

    def _limit_bound(self, lam: np.ndarray, r0: np.ndarray) -> float:
        """The lower bound of :meth:`_reach_bound` where the weighted QP on the working set of
        ``lam`` goes as its weight grows without end; 0.0 when that proves nothing (the working
        set's rows dependent, or its limit no dual point with a positive bound).

        On the working set, ``L'e_N`` tends to ``r``, its part in the directions of ``G``'s null
        space (what no weight moves), and the rows' multipliers scaled by ``2 / weight`` (as
        :meth:`_bound` scales them) tend to ``2 Lambda_1 r``, ``Lambda_1`` their slope in ``w``.
        Where the search has pushed the weight as far as DAQP goes and ``e_N`` still leaves the
        ellipsoid, this limit is the dual point the finite weights only approach.
        """
        active = np.flatnonzero(lam)
        pieces = self._working_set_terminal(active, lam[active] > 0.0, r0)
        if pieces is None:
            return 0.0
        _, multipliers, g, basis, coords = pieces
        r = basis @ np.where(g <= _NULL_REL * g.max(initial=0.0), coords, 0.0)
        rows = np.zeros(lam.size)
        rows[active] = 2.0 * (multipliers[:, 1:] @ r)
        return self._dual_bound(r0, 2.0 * r, rows[self._n_v:])

    def _dual_bound(self, r0: np.ndarray, y: np.ndarray, mu: np.ndarray) -> float:
        """The lower bound of :meth:`_reach_bound` at ``(y, mu)``, ``mu`` one per state row."""
        n_v = self._n_v
        mu_hi, mu_lo = np.maximum(mu, 0.0), np.maximum(-mu, 0.0)
        hi_h, lo_h = self._qp_upper[n_v:], self._qp_lower[n_v:]
        hi_v, lo_v = self._qp_upper[:n_v], self._qp_lower[:n_v]
        c = self._reach_m.T @ y + self._rows_t @ mu
        box = np.minimum(c * lo_v, c * hi_v)
        terms = (float(y @ r0), float(mu_lo @ lo_h - mu_hi @ hi_h), float(box.sum()))
        scale = (abs(terms[0]) + float(mu_lo @ np.abs(lo_h) + mu_hi @ np.abs(hi_h))
                 + float(np.abs(box).sum()))
        a = sum(terms) - _ROUNDING_REL * scale
        yy = float(y @ y)
        return a * a / yy if a > 0.0 and yy > 0.0 else 0.0

    def _terminal_search(self, e0: np.ndarray, gamma: float, terminal_bound: float, target: Target,
                         lam: np.ndarray, start_s: float, time_limit_s: float | None,
                         iterations: int) -> tuple[MpcSolution | _SocpEnd, int]:
        """Path 3 by its multiplier, from the hard QP's multipliers ``lam``; with the iterations so far.

        The optimum of the terminal-constrained problem is the optimum of the hard QP with
        ``mu 0.5 |L'e_N|^2`` added, for the multiplier ``mu >= 0`` at which it meets
        ``|L'e_N|^2 = gamma``. On a fixed working set that QP is an equality-constrained one,
        its solution affine in ``w = mu L'e_N`` and ``L'e_N = (I + mu G)^{-1} r_W`` (``G``
        positive semidefinite, 8 x 8), so ``mu`` is the root of a scalar secular equation
        (:func:`_secular_root`). A working set whose solution at its root meets every
        constraint with multipliers of the right sign satisfies the optimality conditions of
        the problem: that is the optimum, exactly. Otherwise DAQP re-solves the weighted QP
        (first at ``_REACH_WEIGHT``, whose multipliers also give :meth:`_bound`; then at the
        candidate ``mu``) and its working set is tried next; any of those solves whose bound
        exceeds ``gamma`` proves the terminal set out of reach. After ``_TERMINAL_ROUNDS``
        working sets, or at the largest weight, the last working set's limit of infinite weight
        (:meth:`_limit_bound`) may still prove it; otherwise Clarabel decides.
        """
        r0 = self._reach_r0 @ e0
        mu_low, mu_high = 0.0, math.inf  # bracket of the multiplier: the hard QP leaves the set
        for round_ in range(_TERMINAL_ROUNDS):
            candidate = self._working_set_candidate(lam, r0, gamma, 1 if round_ < 2 else _PRIMAL_STEPS)
            if candidate is not None and candidate[2]:
                checked = self._check(candidate[1], e0, terminal_bound)
                if checked is not None and checked.state_ok and checked.terminal_ok:
                    return self._accept(Source.SOCP, MpcStatus.SOLVED, None, checked, target, gamma,
                                        iterations), iterations
            if round_ == 0:
                weight = _REACH_WEIGHT
            elif candidate is not None and mu_low < candidate[0] < mu_high:
                weight = candidate[0]
            elif math.isinf(mu_high):
                weight = 100.0 * mu_low
            else:
                weight = math.sqrt(mu_low * mu_high) if mu_low > 0.0 else 0.01 * mu_high
            weight = min(weight, _MAX_WEIGHT)
            if weight <= mu_low:
                break  # the largest weight leaves the set and proves nothing
            if weight == _REACH_WEIGHT:
                flag, v, used, lam_next = self._solve_reach(e0, lam, start_s, time_limit_s)
            else:
                flag, v, used, lam_next = self._solve_weighted(weight, r0, lam, start_s, time_limit_s)
            iterations += used
            if flag == _DAQP_TIME_LIMIT:
                return _SocpEnd.TIME_LIMIT, iterations
            if flag != _DAQP_OPTIMAL:
                break
            if self._bound(r0, v, lam_next, weight) > terminal_bound:
                return _SocpEnd.PRIMAL_INFEASIBLE, iterations
            terminal = self._terminal_value_of(r0, v)
            if gamma * (1.0 - _ON_SET_REL) <= terminal <= terminal_bound:
                # The weighted QP's optimum minimises the MPC cost over every plan that meets
                # the limits and ends within |L'e_N|^2 <= terminal: on the set, to tolerance.
                checked = self._check(v, e0, terminal_bound)
                if checked is not None and checked.state_ok and checked.terminal_ok:
                    return self._accept(Source.SOCP, MpcStatus.SOLVED, None, checked, target, gamma,
                                        iterations), iterations
            if terminal > gamma:
                mu_low = weight
            else:
                mu_high = weight
            lam = lam_next
        if self._limit_bound(lam, r0) > terminal_bound:
            return _SocpEnd.PRIMAL_INFEASIBLE, iterations
        return _SocpEnd.UNDECIDED, iterations

    def _solve_weighted(self, weight: float, r0: np.ndarray, lam: np.ndarray, start_s: float,
                        time_limit_s: float | None) -> tuple[int, np.ndarray, int, np.ndarray]:
        """The hard QP with ``weight 0.5 |L'e_N|^2`` added, warm-started from ``lam``'s working set."""
        qp = self._qp_weighted
        qp.update(H=self._hessian + weight * self._reach_gram)
        np.matmul(self._reach_m.T, r0, out=self._weighted_f)
        self._weighted_f *= weight
        self._weighted_f += self._qp_f
        return self._solve_qp(qp, _warm_sense(self._weighted_sense, lam), self._weighted_f, start_s,
                              time_limit_s)

    def _working_set_candidate(self, lam: np.ndarray, r0: np.ndarray, gamma: float,
                               steps: int = 1) -> tuple[float, np.ndarray, bool] | None:
        """The terminal multiplier and plan ``v`` from the working set of ``lam`` (its nonzero
        entries, each at the bound of its sign), and whether they satisfy the optimality
        conditions; ``None`` when no multiplier reaches the ellipsoid on it (or its rows are
        dependent).

        A working set that fails is corrected, up to ``steps - 1`` times, as a primal
        active-set method would: the most violated constraint joins it, else the constraint
        with the most wrong-signed multiplier leaves; each try is one small KKT solve, a
        fraction of a DAQP re-solve with a new Hessian. The search corrects only the working
        sets of weighted QPs solved at a candidate multiplier (near the optimum's, they lack
        a few constraints); those of the hard and the reach QP are too far off for it."""
        active = np.flatnonzero(lam)
        side = lam[active] > 0.0
        best: tuple[float, np.ndarray, bool] | None = None
        for _ in range(steps):
            solved = self._on_working_set(active, side, r0, gamma)
            if solved is None:
                return best
            mu, v, lam_w = solved
            signed = np.where(side, lam_w, -lam_w)
            wrong = signed < -_KKT_TOLERANCE * (1.0 + np.abs(lam_w).max(initial=0.0))
            values = self._constraints @ v
            excess = np.maximum(values - self._qp_upper, self._qp_lower - values)
            violated = excess > _KKT_TOLERANCE
            if not (wrong.any() or violated.any()):
                return mu, v, True
            best = (mu, v, False)
            if violated.any():
                joining = int(np.argmax(excess))
                active = np.append(active, joining)
                side = np.append(side, values[joining] > self._qp_upper[joining])
            else:
                leaving = int(np.argmin(signed))
                active, side = np.delete(active, leaving), np.delete(side, leaving)
        return best

    def _on_working_set(self, active: np.ndarray, side: np.ndarray, r0: np.ndarray,
                        gamma: float) -> tuple[float, np.ndarray, np.ndarray] | None:
        """Multiplier, plan and working-set multipliers of the weighted QP with the constraints
        ``active`` held at their bounds (upper where ``side``), at the multiplier that puts
        ``e_N`` on the ellipsoid; ``None`` when none does or the rows are dependent."""
        pieces = self._working_set_terminal(active, side, r0)
        if pieces is None:
            return None
        plan, multipliers, g, basis, coords = pieces
        mu = _secular_root(g, coords * coords, gamma)
        if mu is None:
            return None
        w = mu * (basis @ (coords / (1.0 + mu * g)))
        return mu, plan[:, 0] + plan[:, 1:] @ w, multipliers[:, 0] + multipliers[:, 1:] @ w

    def _working_set_terminal(self, active: np.ndarray, side: np.ndarray, r0: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The weighted QP on the working set ``active`` (upper bounds where ``side``), affine in
        ``w = mu L'e_N``: plan ``[v_0, V_1]`` and multipliers ``[Lambda_0, Lambda_1]`` (``v_0 + V_1 w``,
        ``Lambda_0 + Lambda_1 w``), and ``G = -M V_1`` as eigenvalues ``g`` (clipped at 0), its
        eigenvectors and the coordinates of ``r_W = r0 + M v_0`` in them; ``None`` when the
        rows are dependent."""
        free = self._free  # the solution with no constraint active: H^-1 [-f, -M']
        free[:, 0] = self._hinv @ -self._qp_f
        if active.size:
            # H V + C_W' Lambda = [-f, -M'], C_W V = [b_W, 0]: Lambda from the Schur complement.
            rhs = np.empty((active.size, free.shape[1]))
            np.matmul(self._constraints_hinv[active], -self._qp_f, out=rhs[:, 0])
            rhs[:, 1:] = -self._constraints_reach[active]
            rhs[:, 0] -= np.where(side, self._qp_upper[active], self._qp_lower[active])
            _, multipliers, info = _posv(self._constraints_gram[np.ix_(active, active)], rhs, lower=1)
            if info != 0:
                return None  # dependent rows
            plan = free - self._constraints_hinv[active].T @ multipliers
        else:
            multipliers, plan = np.zeros((0, free.shape[1])), free
        r_w = r0 + self._reach_m @ plan[:, 0]
        g_mat = -self._reach_m @ plan[:, 1:]
        g, basis = np.linalg.eigh(0.5 * (g_mat + g_mat.T))
        return plan, multipliers, np.maximum(g, 0.0), basis, basis.T @ r_w

    def _terminal_socp(self, e0: np.ndarray, gamma: float, terminal_bound: float, target: Target,
                       start_s: float, time_limit_s: float | None, iterations: int,
                       e_all: np.ndarray, v_all: np.ndarray) -> tuple[MpcSolution | _SocpEnd, int]:
        """Path 3, when the QP optimum leaves the terminal ellipsoid; with the iterations so far."""
        remaining_s = (None if time_limit_s is None
                       else time_limit_s - (self._timer() - start_s) - SOLVER_OVERRUN_S)
        if remaining_s is not None and remaining_s <= 0.0:
            return self._unusable(MpcStatus.TIME_LIMIT_REACHED, e_all, v_all, target,
                                  iterations), iterations
        solution = self._solve_socp(e0, gamma, remaining_s)
        iterations += int(solution.iterations)
        if solution.status in _CLARABEL_INFEASIBLE:
            return _SocpEnd.PRIMAL_INFEASIBLE, iterations
        if solution.status not in _CLARABEL_OK:
            status = _CLARABEL_FAILURES.get(solution.status, MpcStatus.SOCP_UNKNOWN_STATUS)
            return self._unusable(status, e_all, v_all, target, iterations), iterations
        n_rows = self.horizon * self._n_h
        n_box = n_rows + self._n_v
        z = np.asarray(solution.z)[self._n_e:self._n_e + 2 * n_box]
        if max(z[:n_rows].max(), z[n_box:n_box + n_rows].max()) > RELAXED_ROW_WEIGHT:
            return _SocpEnd.ROW_PRICE, iterations
        checked = self._check(np.asarray(solution.x)[self._n_e:], e0, terminal_bound)
        if checked is None or not checked.state_ok or not checked.terminal_ok:
            status = (MpcStatus.SOCP_NON_FINITE_SOLUTION if checked is None
                      else MpcStatus.SOCP_STATE_LIMIT_VIOLATED if not checked.state_ok
                      else MpcStatus.SOCP_OUTSIDE_TERMINAL_SET)
            return self._unusable(status, e_all, v_all, target, iterations), iterations
        return self._accept(Source.SOCP, MpcStatus.SOLVED, None, checked, target, gamma,
                            iterations), iterations

    def _terminal_value_of(self, r0: np.ndarray, v: np.ndarray) -> float:
        """``e_N'P e_N`` of the input deviations ``v`` (unclipped), ``r0 = L'A^N e0``."""
        r = r0 + self._reach_m @ v
        return float(r @ r)

    def _terminal_value(self, e_n: np.ndarray) -> float:
        r = self._terminal.p_sqrt_t @ e_n
        return float(r @ r)

    def _check(self, v: np.ndarray, e0: np.ndarray, terminal_bound: float) -> _Checked | None:
        """Clip the inputs to their limits, re-roll the states exactly and check the state
        rows and the terminal set; ``None`` for a non-finite solution."""
        if not np.all(np.isfinite(v)):
            return None
        n, m, horizon, n_h = N_STATES, N_INPUTS, self.horizon, self._n_h
        e0_v = self._e0_v
        e0_v[:n] = e0
        np.clip(v.reshape(horizon, m), self._lo_v, self._hi_v, out=e0_v[n:].reshape(horizon, m))
        y = self._verify @ e0_v
        e_all = y[:self._n_e]
        rows = y[self._n_e:].reshape(horizon, n_h + m)[:, :n_h]
        state_ok = bool(np.all(np.abs(rows - self._centre[:n_h])
                               <= self._half_width[:n_h] + STATE_TOLERANCE))
        e_n = e_all[-n:]
        terminal = self._terminal_value(e_n)
        v_clipped = e0_v[n:].copy()
        violation = np.maximum(np.abs(rows - self._centre[:n_h]) - self._half_width[:n_h], 0.0)
        cost = self._plan_cost(e_all[:-n], v_clipped, terminal) + soft_penalty(violation)
        return _Checked(e_all, v_clipped, cost, terminal, state_ok, terminal <= terminal_bound)

    def _plan_cost(self, e_stages: np.ndarray, v: np.ndarray, terminal: float) -> float:
        """The MPC's cost of a plan (no soft-row penalty): stage deviations ``e_stages`` (stages
        0..N-1), input deviations ``v``, ``terminal`` = ``e_N'P e_N``, and the first move."""
        cost = 0.5 * (float(self._q_weights @ (e_stages * e_stages)) + float(self._r_weights @ (v * v)) + terminal)
        if self._move_weight > 0.0:
            move = v[:N_INPUTS] - self._move_p
            cost += 0.5 * self._move_weight * float(move @ move)
        return cost

    def _accept(self, source: Source, status: MpcStatus, relaxed: Relaxed | None, checked: _Checked,
                target: Target, gamma: float, iterations: int) -> MpcSolution:
        x_plan = checked.e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = checked.v.reshape(self.horizon, N_INPUTS) + target.u_ref
        active = checked.terminal_ok and (
            checked.terminal >= gamma * (1.0 - _ACTIVE_REL) - TERMINAL_ABS_FLOOR)
        return MpcSolution(True, source, status, relaxed, x_plan, u_plan, bool(active),
                           iterations, checked.cost)

    def _accept_lqr(self, e_all: np.ndarray, v_all: np.ndarray, target: Target,
                    cost: float) -> MpcSolution:
        x_plan = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = v_all.reshape(self.horizon, N_INPUTS) + target.u_ref
        return MpcSolution(True, Source.LQR_UNCONSTRAINED, MpcStatus.SOLVED, None, x_plan, u_plan,
                           False, 0, cost)

    def _unusable(self, status: MpcStatus, e_all: np.ndarray, v_all: np.ndarray, target: Target,
                  iterations: int) -> MpcSolution:
        x_plan = e_all.reshape(self.horizon + 1, N_STATES) + target.x_ref
        u_plan = v_all.reshape(self.horizon, N_INPUTS) + target.u_ref
        return MpcSolution(False, None, status, None, x_plan, u_plan, False, iterations, float("nan"))

    def _solve_socp(self, e0: np.ndarray, gamma: float,
                    time_limit_s: float | None) -> clarabel.DefaultSolution:
        n, n_e, n_h, horizon = N_STATES, self._n_e, self._n_h, self.horizon
        b = self._b
        b[:n_e] = 0.0
        b[:n] = e0
        centre, half = self._centre, self._half_width
        n_box = horizon * (n_h + N_INPUTS)
        b[n_e:n_e + n_box] = np.concatenate([np.tile(centre[:n_h] + half[:n_h], horizon),
                                             np.tile(centre[n_h:] + half[n_h:], horizon)])
        b[n_e + n_box:n_e + 2 * n_box] = np.concatenate([np.tile(half[:n_h] - centre[:n_h], horizon),
                                                         np.tile(half[n_h:] - centre[n_h:], horizon)])
        b[n_e + 2 * n_box] = np.sqrt(gamma)
        limit_s = float("inf") if time_limit_s is None else time_limit_s
        if self._move_weight > 0.0:
            q = self._socp_q
            q[n_e:n_e + N_INPUTS] = -self._move_weight * self._move_p
            self._socp.update(q=q, b=b)
        else:
            self._socp.update(b=b)
        if self._socp_settings.time_limit != limit_s:
            self._socp_settings.time_limit = limit_s
            self._socp.update(settings=self._socp_settings)
        return self._socp.solve()


def interval_out_of_reach(centre: np.ndarray, radius: np.ndarray, lower: np.ndarray,
                          upper: np.ndarray) -> np.ndarray:
    """Which rows no input in the box can bring within ``[lower, upper]``, each row's values over
    the box being ``centre +- radius`` (``S`` at the box's middle, ``|S|`` times its half-width);
    rounding is allowed for relative to the magnitudes."""
    slack = _ROUNDING_REL * (np.abs(lower) + np.abs(upper) + radius) + _ROUNDING_REL
    out: np.ndarray = (centre + radius < lower - slack) | (centre - radius > upper + slack)
    return out


def price_soft_rows(qp: daqp.Model, size: int) -> None:
    """Give DAQP's ``qp`` (``size`` bounds) the soft rows' prices: linear ``RELAXED_ROW_WEIGHT``
    and quadratic ``RELAXED_ROW_QUADRATIC``, on both sides of every row."""
    weight = np.full(size, RELAXED_ROW_WEIGHT)
    inverse_quadratic = np.full(size, 1.0 / RELAXED_ROW_QUADRATIC)
    qp.soft_weights(w_l=weight, w_u=weight, rho_l=inverse_quadratic, rho_u=inverse_quadratic)


def soft_penalty(violation: np.ndarray) -> float:
    """Price of the state-row violations ``violation`` (>= 0, row units) in the MPC cost."""
    return float(RELAXED_ROW_WEIGHT * violation.sum()
                 + 0.5 * RELAXED_ROW_QUADRATIC * (violation * violation).sum())


def _warm_sense(sense: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """``sense`` (hard rows) set to the working set of the multipliers ``lam``, in place."""
    sense[:] = 0
    sense[lam > 0.0] = _DAQP_ACTIVE_UPPER
    sense[lam < 0.0] = _DAQP_ACTIVE_LOWER
    return sense


def _secular_root(g: np.ndarray, a2: np.ndarray, gamma: float) -> float | None:
    """The ``mu >= 0`` with ``phi(mu) = sum_i a2_i / (1 + mu g_i)^2 = gamma`` (``g >= 0``),
    from the side where ``phi <= gamma``; ``0.0`` when ``phi(0) <= gamma``, ``None`` when
    ``phi`` stays above ``gamma`` (the ``a2`` of the ``g = 0`` directions alone reach it);
    ``0.0`` also when ``phi(0)`` exceeds ``gamma`` only by rounding.

    ``phi`` decreases; Newton's method on ``phi^(-1/2)`` (nearly affine in ``mu``: exactly
    so with one direction) within a bracket that bisection keeps shrinking when a step
    leaves it. Eight terms: plain floats are faster than arrays here."""
    pairs = [(float(gi), float(ai)) for gi, ai in zip(g, a2, strict=True)]
    if sum(a for _, a in pairs) <= gamma * (1.0 + _SECULAR_REL):
        return 0.0  # on the ellipsoid already, to rounding
    g_max = max(gi for gi, _ in pairs)
    if sum(a for gi, a in pairs if gi <= _NULL_REL * g_max) >= gamma * (1.0 - _SECULAR_REL):
        return None  # (to rounding: the root would be at infinity)
    target = gamma ** -0.5
    low, high, mu = 0.0, math.inf, 0.0
    for _ in range(200):
        value = slope = 0.0
        for gi, a in pairs:
            scale = 1.0 / (1.0 + mu * gi)
            term = a * scale * scale
            value += term
            slope -= 2.0 * term * gi * scale
        if value <= gamma:
            high = mu
            if value >= gamma * (1.0 - _SECULAR_REL):
                break
        else:
            low = mu
        if high < math.inf and high - low <= _SECULAR_REL * high:
            break
        # Newton on h = phi^(-1/2) - gamma^(-1/2), h' = -0.5 phi^(-3/2) phi'; nudged past a
        # stall just left of the root, bisected (or widened) when it leaves the bracket
        step = (target - value ** -0.5) / (-0.5 * value ** -1.5 * slope) if slope < 0.0 else math.inf
        mu = max(mu + step, low + _SECULAR_REL * max(low, 1.0 / g_max))
        if not low < mu < high:
            mu = 0.5 * (low + high) if high < math.inf else max(10.0 * low, 1.0 / gamma)
    return high if high < math.inf else None


def _qp_status(flag: int, failures: dict[int, MpcStatus], unknown: MpcStatus) -> MpcStatus:
    """Status of an unusable DAQP exit ``flag``: the time limit, else ``failures[flag]``, else
    ``unknown``."""
    if flag == _DAQP_TIME_LIMIT:
        return MpcStatus.TIME_LIMIT_REACHED
    return failures.get(flag, unknown)


def _powers(a: np.ndarray, horizon: int) -> np.ndarray:
    """``[I, a, a^2, ..., a^horizon]`` stacked, shape (horizon + 1, n, n)."""
    out = np.empty((horizon + 1,) + a.shape)
    out[0] = np.eye(a.shape[0])
    for i in range(horizon):
        out[i + 1] = a @ out[i]
    return out
