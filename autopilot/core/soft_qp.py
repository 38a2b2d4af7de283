"""The MPC's soft problem by a primal-dual interior point: a fixed, small number of Newton steps.

The problem (path 4 of :mod:`autopilot.core.mpc`, and the nonlinear replanner's) in the
condensed inputs ``v`` (n), with the state rows ``S v`` (m) soft and the inputs hard::

    min  0.5 v'H v + f'v + sum_j (w t_j + 0.5 q t_j^2)
    s.t. lo_v <= v <= hi_v,   t_j = distance of S_j v to [lo_j, hi_j]

With ``t`` as variables (``t >= 0``, ``S v - t <= hi``, ``-S v - t <= -lo``) it is a convex
QP of ``n + m`` variables and ``3 m + 2 n`` inequalities. Each Newton step of Mehrotra's
predictor-corrector method eliminates ``t`` and the inequalities' slacks and multipliers
(all diagonal), leaving one n x n system ``H + S' E S + D`` to factor, solved twice.

Why not an active-set method (docs/mpc-solver.md measures both): from a state far outside
the box most of the rows are violated or at their bounds at the optimum, and DAQP, which
changes its working set one row at a time, needs thousands of iterations there; the
interior point needs a few tens of steps from any state, each costing the same. Two choices
keep that count small and flat:

- the objective is scaled by ``1 / q``, so the multipliers of violated rows, ``w + q t``,
  become ``w / q + t``, of the order of the rows' own values, as the start assumes;
- the start is Mehrotra's (the least-squares point of the Newton system with unit slacks and
  multipliers, both then shifted to be positive) with the inputs at the middle of their box:
  started at the least-squares inputs, which lie against the box, the first steps were cut
  short by the input bounds.

The answer is the optimum to a relative duality gap and residuals of :data:`TOLERANCE`
(:data:`REDUCED_TOLERANCE` when rounding stops the steps before that). A
row the optimum meets is met to within about ``TOLERANCE`` times its scale, not exactly (an
interior point stays inside its inequalities); callers check rows with ``STATE_TOLERANCE``.
The clock is read before each step: the solve stops with ``time_limit`` when the next step
would end past the deadline, judged by the longest step so far, so the budget holds to
within a step's variation, a fraction of a millisecond.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.linalg

__all__ = ["MAX_STEPS", "REDUCED_TOLERANCE", "TOLERANCE", "SoftQp", "SoftQpResult", "SoftQpStatus"]

# LAPACK directly: scipy's cho_factor and cho_solve cost more in their wrappers than the
# 80 x 80 factorisation itself.
_potrf, _potrs = scipy.linalg.get_lapack_funcs(("potrf", "potrs"), (np.zeros(1),))
TOLERANCE = 1e-8  # relative duality gap and residuals at which the solve stops
# What an iterate must meet when the Newton system of the next step cannot be factored (near the
# optimum the ratios of multipliers to slacks span 25 orders of magnitude): a solve then ends
# optimal at this accuracy, else numerical.
REDUCED_TOLERANCE = 1e-6
MAX_STEPS = 60  # a guard: well over twice the most any problem of docs/mpc-solver.md took
_GRAM_GROUPS = 4  # groups of stages the Gram product is summed over (measured: 4 beats 2, 5 and 8)
_STEP_TO_BOUNDARY = 0.99  # fraction of the largest step that keeps every slack and multiplier positive


class SoftQpStatus(enum.Enum):
    """How a solve ended; only ``OPTIMAL`` carries a usable answer."""

    OPTIMAL = "optimal"
    TIME_LIMIT = "time_limit"
    NOT_CONVERGED = "not_converged"  # MAX_STEPS steps without meeting TOLERANCE
    NUMERICAL = "numerical"  # a Newton system could not be factored, or a step was not finite


@dataclass(frozen=True)
class SoftQpResult:
    """``v`` (n,) the inputs, within their box when ``OPTIMAL`` (the optimum, clipped to it:
    the iterate meets the box to the primal tolerance), else the last iterate; ``steps``
    Newton steps taken."""

    status: SoftQpStatus
    v: np.ndarray
    steps: int


class SoftQp:
    """Interior-point solver of the soft problem (module docstring) for ``n`` inputs and ``m``
    rows, the prices ``weight`` (w, per unit of violation) and ``quadratic`` (q); with
    ``stages`` > 1 the rows are a horizon's (block k of ``m / stages`` rows depends on the first
    ``(k + 1) n / stages`` inputs only, as the condensed MPC's are), which a solve exploits. Set up once;
    :meth:`solve` takes each problem's matrices and bounds and keeps nothing between solves."""

    def __init__(self, n: int, m: int, weight: float, quadratic: float, stages: int = 1) -> None:
        if n < 1 or m < 0:
            raise ValueError(f"soft QP needs n >= 1 inputs and m >= 0 rows, got n={n}, m={m}")
        if not (weight >= 0.0 and quadratic > 0.0):
            raise ValueError(f"soft-row prices need weight >= 0 and quadratic > 0, got {weight}, {quadratic}")
        if stages < 1 or n % stages or m % stages:
            raise ValueError(f"{stages} stages must divide both the {n} inputs and the {m} rows")
        self.n, self.m = n, m
        # A horizon's rows (``stages`` blocks of equal size, block k depending on the inputs of
        # stages 0..k only): the Gram product of the Newton system is summed over groups of
        # stages, each over the columns it can touch (about half the arithmetic of the dense one).
        groups = min(stages, _GRAM_GROUPS)
        row_edges = np.linspace(0, stages, groups + 1).round().astype(int)
        self._gram_groups = tuple((slice(int(a) * m // stages, int(b) * m // stages), int(b) * n // stages)
                                  for a, b in zip(row_edges[:-1], row_edges[1:], strict=True))
        self._scale = 1.0 / quadratic  # the objective's scale: the quadratic price becomes 1
        self._weight = weight * self._scale
        self._diagonal = np.diag_indices(n)
        size = 3 * m + 2 * n  # inequalities: upper rows, lower rows, t >= 0, upper inputs, lower inputs
        self._size = size
        self._s, self._lam = np.empty(size), np.empty(size)
        self._h = np.empty(size)  # G z <= h, z = (v, t)
        self._gz = np.empty(size)
        self._p = np.empty(size)  # primal residual G z + s - h
        # The blocks of the stacked vectors, in the order of ``size``.
        self._blocks = (slice(0, m), slice(m, 2 * m), slice(2 * m, 3 * m), slice(3 * m, 3 * m + n),
                        slice(3 * m + n, size))

    def solve(self, hessian: np.ndarray, f: np.ndarray, rows: np.ndarray, lower: np.ndarray,
              upper: np.ndarray, deadline_s: float | None = None,
              timer: Callable[[], float] | None = None) -> SoftQpResult:
        """The optimum of the soft problem.

        Parameters
        ----------
        hessian : (n, n) symmetric positive definite ``H``.
        f : (n,) linear cost.
        rows : (m, n) ``S``.
        lower, upper : (n + m,) bounds, the inputs' first and then the rows' (the layout of
            DAQP's simple bounds and rows); ``lower < upper`` for every row.
        deadline_s : the ``timer`` reading by which the solve must end; ``None`` for no limit.
        timer : the clock of ``deadline_s`` (seconds).
        """
        if deadline_s is not None and timer is None:
            raise ValueError("a soft-QP deadline needs the timer it is read on")
        # An absurd problem (values near the float range) overflows: it ends as NUMERICAL.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return self._solve(hessian, f, rows, lower, upper, deadline_s, timer)

    def _solve(self, hessian: np.ndarray, f: np.ndarray, rows: np.ndarray, lower: np.ndarray,
               upper: np.ndarray, deadline_s: float | None, timer: Callable[[], float] | None) -> SoftQpResult:
        n = self.n
        s, lam, h, gz, p = self._s, self._lam, self._h, self._gz, self._p
        scale, w = self._scale, self._weight
        hs = hessian * scale
        fs = f * scale
        lo_v, hi_v, lo_r, hi_r = lower[:n], upper[:n], lower[n:], upper[n:]
        b1, b2, b3, b4, b5 = self._blocks
        h[b1], h[b2], h[b3], h[b4], h[b5] = hi_r, -lo_r, 0.0, hi_v, -lo_v

        # Mehrotra's start, the inputs at the middle of their box (module docstring).
        v = 0.5 * (lo_v + hi_v)
        t = (lo_r - hi_r - w) / 4.0  # the least-squares t of the unit system (1 + 3 unit rows)
        self._stack_gz(rows @ v, v, t)
        np.subtract(h, gz, out=s)
        np.negative(s, out=lam)
        shift = -s.min(initial=0.0)
        if shift >= 0.0:
            s += 1.0 + shift
        shift = -lam.min(initial=0.0)
        if shift >= 0.0:
            lam += 1.0 + shift

        slowest_s = 0.0
        clock = timer if timer is not None else (lambda: 0.0)
        for step in range(MAX_STEPS + 1):
            started_s = clock()
            if deadline_s is not None and started_s + slowest_s > deadline_s:
                return SoftQpResult(SoftQpStatus.TIME_LIMIT, v, step)
            sv = rows @ v
            self._stack_gz(sv, v, t)
            np.add(gz, s, out=p)
            p -= h
            hv = hs @ v
            l1, l2, l3, l4, l5 = lam[b1], lam[b2], lam[b3], lam[b4], lam[b5]
            row_force = rows.T @ (l1 - l2)
            r_v = hv + fs + row_force + l4 - l5
            r_t = w + t - l1 - l2 - l3
            gap = float(s @ lam)
            cost = 0.5 * float(v @ hv) + float(fs @ v) + w * float(t.sum()) + 0.5 * float(t @ t)
            if not (math.isfinite(gap) and math.isfinite(cost)):
                return SoftQpResult(SoftQpStatus.NUMERICAL, v, step)
            residuals = _Residuals(gap, cost, scale, p, h, r_v, r_t, (hv, row_force, fs, l4, l5),
                                   scale + w + float(np.abs(t).max(initial=0.0)))
            if residuals.within(TOLERANCE):
                return SoftQpResult(SoftQpStatus.OPTIMAL, np.clip(v, lo_v, hi_v), step)
            if step == MAX_STEPS:
                break
            d = lam / s
            d1, d2, d3, d45 = d[b1], d[b2], d[b3], d[b4] + d[b5]
            t_diag = 1.0 + d1 + d2 + d3
            a = d2 - d1
            e = ((d1 + d2) * (1.0 + d3) + 4.0 * d1 * d2) / t_diag
            system = hs.copy()
            for group, columns in self._gram_groups:
                block = rows[group, :columns]
                system[:columns, :columns] += (block.T * e[group]) @ block
            system[self._diagonal] += d45
            factor, info = _potrf(system, lower=1, overwrite_a=1, clean=0)
            if info != 0:  # rounding near the optimum: the iterate may be good enough already
                if residuals.within(REDUCED_TOLERANCE):
                    return SoftQpResult(SoftQpStatus.OPTIMAL, np.clip(v, lo_v, hi_v), step)
                return SoftQpResult(SoftQpStatus.NUMERICAL, v, step)

            system_at = _Newton(rows, factor, a, t_diag, r_v, r_t, self._blocks)
            sl = s * lam
            dv, dt, ds, dl = self._newton(system_at, sl)
            a_p, a_d = _step(s, ds, 1.0), _step(lam, dl, 1.0)
            mu = gap / self._size
            mu_affine = float((s + a_p * ds) @ (lam + a_d * dl)) / self._size
            sigma = (mu_affine / mu) ** 3 if mu > 0.0 else 0.0
            dv, dt, ds, dl = self._newton(system_at, sl + ds * dl - sigma * mu)
            a_p, a_d = _step(s, ds, _STEP_TO_BOUNDARY), _step(lam, dl, _STEP_TO_BOUNDARY)
            if not (np.isfinite(dv).all() and np.isfinite(dl).all()):
                return SoftQpResult(SoftQpStatus.NUMERICAL, v, step)
            v = v + a_p * dv
            t = t + a_p * dt
            s += a_p * ds
            lam += a_d * dl
            slowest_s = max(slowest_s, clock() - started_s)
        return SoftQpResult(SoftQpStatus.NOT_CONVERGED, v, MAX_STEPS)

    def _newton(self, at: _Newton, rc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The Newton step ``(dv, dt, ds, dl)`` for the complementarity residual ``rc``: of
        ``P dz + G'dl = -r_d``, ``G dz + ds = -p``, ``Lam ds + S dl = -rc``, with ``ds``, ``dl``
        and then ``dt`` eliminated (all diagonal) and the factored n x n system solved."""
        s, lam, p = self._s, self._lam, self._p
        b1, b2, b3, b4, b5 = at.blocks
        g = (lam * p - rc) / s
        g1, g2, g3 = g[b1], g[b2], g[b3]
        bt = g1 + g2 + g3 - at.r_t
        bv = -at.r_v - at.rows.T @ (g1 - g2 + at.a * bt / at.t_diag) - g[b4] + g[b5]
        dv, _ = _potrs(at.factor, bv, lower=1)
        sdv = at.rows @ dv
        dt = (bt - at.a * sdv) / at.t_diag
        ds = -p - np.concatenate((sdv - dt, -sdv - dt, -dt, dv, -dv))
        dl = -(rc + lam * ds) / s
        return dv, dt, ds, dl

    def _stack_gz(self, sv: np.ndarray, v: np.ndarray, t: np.ndarray) -> None:
        """``G z`` for ``z = (v, t)``, ``sv = S v``, into the stacked buffer."""
        m, n, gz = self.m, self.n, self._gz
        np.subtract(sv, t, out=gz[:m])
        np.negative(sv, out=gz[m:2 * m])
        gz[m:2 * m] -= t
        np.negative(t, out=gz[2 * m:3 * m])
        gz[3 * m:3 * m + n] = v
        np.negative(v, out=gz[3 * m + n:])


class _Residuals(NamedTuple):
    """An iterate's duality gap, cost and residuals (the objective scaled), for the stopping test."""

    gap: float
    cost: float
    scale: float  # one unit of the unscaled cost
    primal: np.ndarray  # G z + s - h
    h: np.ndarray
    r_v: np.ndarray
    r_t: np.ndarray
    dual_terms: tuple[np.ndarray, ...]  # the terms the dual residuals sum
    dual_floor: float

    def within(self, tolerance: float) -> bool:
        """Gap, primal and dual residuals each within ``tolerance`` of its own scale (the
        cost, the bounds, the largest term of the dual residual), with a floor of one unit of
        the unscaled cost."""
        if self.gap > tolerance * max(self.scale, abs(self.cost)):
            return False
        if float(np.abs(self.primal).max()) > tolerance * (1.0 + float(np.abs(self.h).max())):
            return False
        largest = max(self.dual_floor, *(float(np.abs(term).max(initial=0.0)) for term in self.dual_terms))
        dual = max(float(np.abs(self.r_v).max()), float(np.abs(self.r_t).max(initial=0.0)))
        return dual <= tolerance * largest


class _Newton(NamedTuple):
    """What a Newton step of one iterate needs besides the stacked slacks and multipliers."""

    rows: np.ndarray  # S
    factor: np.ndarray  # lower Cholesky factor of H + S'E S + D (LAPACK's potrf, upper part untouched)
    a: np.ndarray  # d2 - d1: the coupling of v and t
    t_diag: np.ndarray  # the t block's diagonal
    r_v: np.ndarray  # dual residuals of v and t
    r_t: np.ndarray
    blocks: tuple[slice, slice, slice, slice, slice]


def _step(x: np.ndarray, dx: np.ndarray, fraction: float) -> float:
    """``fraction`` of the step along ``dx`` to the nearest boundary of ``x > 0``, at most 1."""
    shrink = float(-(dx / x).min(initial=0.0))  # 1 / the step to the nearest boundary
    return 1.0 if shrink <= 0.0 else min(1.0, fraction / shrink)
