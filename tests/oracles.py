"""Independent cvxpy formulations of the paper's OTS and MPC problems (test oracles only).

Written from the paper's equations in absolute coordinates, sharing nothing with the
controller but the model matrices and the limits.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np


def state_rows(x: cp.Expression, psi_lim: float, rel_lim: float, box: float) -> list:
    """The paper's state constraints on one state vector (absolute coordinates)."""
    others = [0, 1, 3, 4, 5, 6, 7]
    return [cp.abs(x[2]) <= psi_lim, cp.abs(x[2] - x[3]) <= rel_lim, cp.abs(x[others]) <= box]


def mpc_oracle(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon, *,
               psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, u_lim=20.0,
               terminal_constraint=True):
    """First input (N), cost and terminal value of the MPC, solved by Clarabel via cvxpy.

    Returns ``None`` when the problem is infeasible.
    """
    n, m = ad.shape[0], bd.shape[1]
    x = cp.Variable((horizon + 1, n))
    u = cp.Variable((horizon, m))
    cons = [x[0] == x0]
    cost = 0
    for k in range(horizon):
        cons.append(x[k + 1] == ad @ x[k] + bd @ u[k] + cd + d_hat)
        cons += state_rows(x[k + 1], psi_lim, rel_lim, box)
        cons.append(cp.abs(u[k]) <= u_lim)
        cost += 0.5 * (cp.quad_form(x[k] - x_ref, q) + cp.quad_form(u[k] - u_ref, r))
    e_n = x[horizon] - x_ref
    cost += 0.5 * cp.quad_form(e_n, p)
    if terminal_constraint:
        cons.append(cp.quad_form(e_n, p) <= gamma)
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    e_val = x.value[horizon] - x_ref
    return u.value[0], float(prob.value), float(e_val @ p @ e_val)


def ots_oracle(ad, bd, cd, c_out, d_hat, y_ref, *, psi_lim=np.pi / 6, rel_lim=np.pi / 6,
               box=10.0, u_lim=20.0):
    """The paper's OTS QP (II-E) with the disturbance estimate; ``None`` if infeasible."""
    n, m = ad.shape[0], bd.shape[1]
    x = cp.Variable(n)
    u = cp.Variable(m)
    cons = [(np.eye(n) - ad) @ x - bd @ u == cd + d_hat, c_out @ x == y_ref,
            *state_rows(x, psi_lim, rel_lim, box), cp.abs(u) <= u_lim]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.sum_squares(u)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return x.value, u.value


def terminal_reach_oracle(ad, bd, cd, d_hat, x0, x_ref, p, horizon, *, psi_lim=np.pi / 6,
                          rel_lim=np.pi / 6, box=10.0, u_lim=20.0):
    """``min (x_N - x_ref)'P (x_N - x_ref)`` over input sequences meeting every limit from
    ``x0``, solved by Clarabel via cvxpy; ``None`` when no sequence meets the limits."""
    n, m = ad.shape[0], bd.shape[1]
    x = cp.Variable((horizon + 1, n))
    u = cp.Variable((horizon, m))
    cons = [x[0] == x0]
    for k in range(horizon):
        cons.append(x[k + 1] == ad @ x[k] + bd @ u[k] + cd + d_hat)
        cons += state_rows(x[k + 1], psi_lim, rel_lim, box)
        cons.append(cp.abs(u[k]) <= u_lim)
    prob = cp.Problem(cp.Minimize(cp.quad_form(x[horizon] - x_ref, p)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-9, tol_gap_rel=1e-9, tol_feas=1e-9)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return float(prob.value)



class SoftMpcOracle:
    """The MPC with soft state rows (price ``row_weight t + 0.5 row_quadratic t^2`` per
    violation ``t``), hard inputs and no terminal constraint, built once in cvxpy with the
    start, the target and the disturbance as parameters; solved by Clarabel."""

    def __init__(self, ad, bd, cd, q, r, p, horizon, row_weight, row_quadratic, *,
                 psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, u_lim=20.0):
        n, m = ad.shape[0], bd.shape[1]
        self.x0, self.d_hat = cp.Parameter(n), cp.Parameter(n)
        self.x_ref, self.u_ref = cp.Parameter(n), cp.Parameter(m)
        x = cp.Variable((horizon + 1, n))
        u = cp.Variable((horizon, m))
        self.t = cp.Variable((horizon, 9), nonneg=True)
        others = [0, 1, 3, 4, 5, 6, 7]
        limits = np.array([psi_lim, rel_lim] + [box] * len(others))
        cons = [x[0] == self.x0]
        cost = 0
        for k in range(horizon):
            row = cp.hstack([x[k + 1, 2], x[k + 1, 2] - x[k + 1, 3], x[k + 1, others]])
            cons += [x[k + 1] == ad @ x[k] + bd @ u[k] + cd + self.d_hat,
                     cp.abs(row) <= limits + self.t[k], cp.abs(u[k]) <= u_lim]
            cost += 0.5 * (cp.quad_form(x[k] - self.x_ref, q) + cp.quad_form(u[k] - self.u_ref, r))
        cost += (0.5 * cp.quad_form(x[horizon] - self.x_ref, p) + row_weight * cp.sum(self.t)
                 + 0.5 * row_quadratic * cp.sum_squares(self.t))
        self.problem = cp.Problem(cp.Minimize(cost), cons)

    def solve(self, x0, x_ref, u_ref, d_hat) -> tuple[float, float]:
        """Optimal cost and the largest violation of the optimum (row units)."""
        self.x0.value, self.x_ref.value, self.u_ref.value, self.d_hat.value = x0, x_ref, u_ref, d_hat
        self.problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10,
                           tol_feas=1e-10)
        assert self.problem.status in ("optimal", "optimal_inaccurate"), self.problem.status
        return float(self.problem.value), float(self.t.value.max())
