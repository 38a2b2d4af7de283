"""Independent cvxpy (and direct Clarabel) formulations of the paper's OTS and MPC problems (test oracles only).

Written from the paper's equations in absolute coordinates, sharing nothing with the
controller but the model matrices and the limits.
"""

from __future__ import annotations

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp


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
    violation ``t``), hard inputs and no terminal constraint, in absolute coordinates with
    explicit states, inputs and slacks; solved by Clarabel directly (the sparse matrices
    are assembled once, each solve sets the start, the target and the disturbance)."""

    def __init__(self, ad, bd, cd, q, r, p, horizon, row_weight, row_quadratic, *,
                 psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, u_lim=20.0):
        n, m = ad.shape[0], bd.shape[1]
        rows = np.zeros((9, n))
        rows[0, 2], rows[1, 2], rows[1, 3] = 1.0, 1.0, -1.0  # psi, psi - theta
        for j, state in enumerate([0, 1, 3, 4, 5, 6, 7]):
            rows[2 + j, state] = 1.0
        limits = np.array([psi_lim, rel_lim] + [box] * 7)
        n_x, n_u, n_t = (horizon + 1) * n, horizon * m, horizon * 9
        self._horizon, self._n_x, self._n_u = horizon, n_x, n_u
        self._q, self._r, self._p, self._w = q, r, p, row_weight
        stage_q = sp.kron(sp.eye(horizon), sp.csc_matrix(q))
        hess = sp.block_diag([stage_q, sp.csc_matrix(p), sp.kron(sp.eye(horizon), sp.csc_matrix(r)),
                              row_quadratic * sp.eye(n_t)], format="csc")
        self._hess = sp.triu(hess, format="csc")
        # Zero cone: x_0 = x0 and x_{k+1} - Ad x_k - Bd u_k = cd + d_hat.
        shift = sp.eye(horizon + 1, k=-1, format="csc")
        dyn = sp.hstack([sp.eye(n_x) - sp.kron(shift, sp.csc_matrix(ad)),
                         -sp.kron(sp.vstack([sp.csc_matrix((1, horizon)), sp.eye(horizon)]),
                                  sp.csc_matrix(bd)),
                         sp.csc_matrix((n_x, n_t))])
        # Nonnegative cone: +-rows x_k - t_k <= limits (k = 1..N), -t <= 0, +-u <= u_lim.
        pick = sp.hstack([sp.csc_matrix((horizon, 1)), sp.eye(horizon)])
        rows_x = sp.kron(pick, sp.csc_matrix(rows))
        zeros_u = sp.csc_matrix((n_t, n_u))
        ineq = sp.vstack([
            sp.hstack([rows_x, zeros_u, -sp.eye(n_t)]),
            sp.hstack([-rows_x, zeros_u, -sp.eye(n_t)]),
            sp.hstack([sp.csc_matrix((n_t, n_x + n_u)), -sp.eye(n_t)]),
            sp.hstack([sp.csc_matrix((n_u, n_x)), sp.eye(n_u), sp.csc_matrix((n_u, n_t))]),
            sp.hstack([sp.csc_matrix((n_u, n_x)), -sp.eye(n_u), sp.csc_matrix((n_u, n_t))]),
        ])
        self._a = sp.vstack([dyn, ineq], format="csc")
        self._b_ineq = np.concatenate([np.tile(limits, horizon), np.tile(limits, horizon),
                                       np.zeros(n_t), np.full(2 * n_u, u_lim)])
        self._cd = cd
        self._cones = [clarabel.ZeroConeT(n_x), clarabel.NonnegativeConeT(ineq.shape[0])]
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas"):
            setattr(self._settings, name, 1e-10)

    def solve(self, x0, x_ref, u_ref, d_hat) -> tuple[float, float]:
        """Optimal cost and the largest violation of the optimum (row units)."""
        horizon = self._horizon
        b_dyn = np.concatenate([x0, np.tile(self._cd + d_hat, horizon)])
        q_x = np.concatenate([np.tile(-self._q @ x_ref, horizon), -self._p @ x_ref])
        lin = np.concatenate([q_x, np.tile(-self._r @ u_ref, horizon),
                              np.full(horizon * 9, self._w)])
        const = 0.5 * (horizon * x_ref @ self._q @ x_ref + x_ref @ self._p @ x_ref
                       + horizon * u_ref @ self._r @ u_ref)
        solver = clarabel.DefaultSolver(self._hess, lin, self._a,
                                        np.concatenate([b_dyn, self._b_ineq]), self._cones,
                                        self._settings)
        sol = solver.solve()
        assert str(sol.status) == "Solved", sol.status
        t = np.asarray(sol.x)[self._n_x + self._n_u:]
        return float(sol.obj_val) + float(const), float(t.max())
