"""Independent cvxpy (and direct Clarabel) formulations of the paper's OTS and MPC problems (test oracles only).

Written from the paper's equations in absolute coordinates, sharing nothing with the
controller but the model matrices and the limits.
"""

from __future__ import annotations

import functools

import clarabel
import cvxpy as cp
import numpy as np
import scipy.sparse as sp


def state_rows(x: cp.Expression, psi_lim: float, rel_lim: float, box: float, rate_lim: float) -> list:
    """The paper's state constraints on state vectors (rows of ``x``, absolute coordinates),
    and the tilt rate's own bound ``rate_lim`` (the box bounds it too)."""
    others = [0, 1, 3, 4, 5, 6, 7]
    if x.ndim == 1:
        return [cp.abs(x[2]) <= psi_lim, cp.abs(x[2] - x[3]) <= rel_lim, cp.abs(x[others]) <= box,
                cp.abs(x[6]) <= rate_lim]
    return [cp.abs(x[:, 2]) <= psi_lim, cp.abs(x[:, 2] - x[:, 3]) <= rel_lim, cp.abs(x[:, others]) <= box,
            cp.abs(x[:, 6]) <= rate_lim]


@functools.cache
def _horizon_problem(ad_bytes: bytes, bd_bytes: bytes, weights_bytes: bytes, n: int, m: int, horizon: int,
                     limits: tuple[float, ...], objective: str, terminal_constraint: bool,
                     move_weight: float) -> tuple[cp.Problem, dict[str, cp.Parameter], cp.Variable, cp.Variable]:
    """One parametrised problem per model, weights and limits, compiled once by cvxpy (it is DPP: the
    weights are constants, so no parameter multiplies another) and re-solved with new data."""
    ad = np.frombuffer(ad_bytes).reshape(n, n)
    bd = np.frombuffer(bd_bytes).reshape(n, m)
    weights = np.frombuffer(weights_bytes)
    q_half, r_half = weights[:n * n].reshape(n, n), weights[n * n:n * n + m * m].reshape(m, m)
    p_half = weights[n * n + m * m:].reshape(n, n)
    psi_lim, rel_lim, box, rate_lim, u_lim = limits
    par = {"x0": cp.Parameter(n), "affine": cp.Parameter(n), "x_ref": cp.Parameter(n), "u_ref": cp.Parameter(m),
           "gamma": cp.Parameter(nonneg=True), "last": cp.Parameter(m)}
    x = cp.Variable((horizon + 1, n))
    u = cp.Variable((horizon, m))
    cons = [x[0] == par["x0"], x[1:] == x[:-1] @ ad.T + u @ bd.T + np.ones((horizon, 1)) @ cp.reshape(
        par["affine"], (1, n), order="C"), cp.abs(u) <= u_lim, *state_rows(x[1:], psi_lim, rel_lim, box, rate_lim)]
    ones = np.ones((horizon, 1))
    e_x = x[:-1] - ones @ cp.reshape(par["x_ref"], (1, n), order="C")
    e_u = u - ones @ cp.reshape(par["u_ref"], (1, m), order="C")
    e_n = x[horizon] - par["x_ref"]
    terminal = cp.sum_squares(p_half @ e_n)
    if objective == "mpc":
        cost = 0.5 * (cp.sum_squares(e_x @ q_half) + cp.sum_squares(e_u @ r_half) + terminal
                      + move_weight * cp.sum_squares(u[0] - par["last"]))
        if terminal_constraint:
            cons.append(terminal <= par["gamma"])
    else:  # the terminal reach: the least terminal value any admissible input sequence gets
        cost = terminal
    return cp.Problem(cp.Minimize(cost), cons), par, x, u


def _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon, limits, objective,
                   terminal_constraint, tol, move_weight=0.0, last_input=None):
    n, m = ad.shape[0], bd.shape[1]
    weights = np.concatenate([_sqrt_psd(q).ravel(), _sqrt_psd(r).ravel(), _sqrt_psd(p).ravel()])
    prob, par, x, u = _horizon_problem(np.ascontiguousarray(ad, float).tobytes(),
                                       np.ascontiguousarray(bd, float).tobytes(), weights.tobytes(), n, m,
                                       horizon, tuple(float(v) for v in limits), objective, terminal_constraint,
                                       float(move_weight))
    par["x0"].value, par["affine"].value = np.asarray(x0, float), np.asarray(cd + d_hat, float)
    par["x_ref"].value, par["u_ref"].value = np.asarray(x_ref, float), np.asarray(u_ref, float)
    par["gamma"].value = float(gamma)
    par["last"].value = np.asarray(u_ref if last_input is None else last_input, float)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return prob, x.value, u.value


def _sqrt_psd(a: np.ndarray) -> np.ndarray:
    """S with S'S = a (a symmetric PSD), so a quadratic form is a sum of squares."""
    w, v = np.linalg.eigh((np.asarray(a, float) + np.asarray(a, float).T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def mpc_oracle(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon, *,
               psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, rate_lim=2.0, u_lim=20.0,
               terminal_constraint=True, move_weight=0.0, last_input=None):
    """First input (N), cost and terminal value of the MPC, solved by Clarabel via cvxpy; with
    ``move_weight`` w the cost has ``0.5 w |u_0 - last_input|^2`` too (``last_input`` None: ``u_ref``).

    Returns ``None`` when the problem is infeasible.
    """
    solved = _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon,
                            (psi_lim, rel_lim, box, rate_lim, u_lim), "mpc", terminal_constraint, 1e-10,
                            move_weight, last_input)
    if solved is None:
        return None
    prob, x_val, u_val = solved
    e_val = x_val[horizon] - x_ref
    return u_val[0], float(prob.value), float(e_val @ p @ e_val)


def ots_oracle(ad, bd, cd, c_out, d_hat, y_ref, *, psi_lim=np.pi / 6, rel_lim=np.pi / 6,
               box=10.0, rate_lim=2.0, u_lim=20.0):
    """The paper's OTS QP (II-E) with the disturbance estimate; ``None`` if infeasible."""
    n, m = ad.shape[0], bd.shape[1]
    x = cp.Variable(n)
    u = cp.Variable(m)
    cons = [(np.eye(n) - ad) @ x - bd @ u == cd + d_hat, c_out @ x == y_ref,
            *state_rows(x, psi_lim, rel_lim, box, rate_lim), cp.abs(u) <= u_lim]
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) + cp.sum_squares(u)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return x.value, u.value


def terminal_reach_oracle(ad, bd, cd, d_hat, x0, x_ref, p, horizon, *, psi_lim=np.pi / 6,
                          rel_lim=np.pi / 6, box=10.0, rate_lim=2.0, u_lim=20.0):
    """``min (x_N - x_ref)'P (x_N - x_ref)`` over input sequences meeting every limit from
    ``x0``, solved by Clarabel via cvxpy; ``None`` when no sequence meets the limits."""
    n, m = ad.shape[0], bd.shape[1]
    solved = _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, np.zeros(m), np.eye(n), np.eye(m), p, 0.0, horizon,
                            (psi_lim, rel_lim, box, rate_lim, u_lim), "reach", False, 1e-9)
    return None if solved is None else float(solved[0].value)


class SoftMpcOracle:
    """The MPC with soft state rows (price ``row_weight t + 0.5 row_quadratic t^2`` per
    violation ``t``), hard inputs and no terminal constraint, in absolute coordinates with
    explicit states, inputs and slacks; solved by Clarabel directly (the sparse matrices
    are assembled once, each solve sets the start, the target and the disturbance)."""

    def __init__(self, ad, bd, cd, q, r, p, horizon, row_weight, row_quadratic, *,
                 psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, rate_lim=2.0, u_lim=20.0, move_weight=0.0):
        n, m = ad.shape[0], bd.shape[1]
        rows = np.zeros((9, n))
        rows[0, 2], rows[1, 2], rows[1, 3] = 1.0, 1.0, -1.0  # psi, psi - theta
        for j, state in enumerate([0, 1, 3, 4, 5, 6, 7]):
            rows[2 + j, state] = 1.0
        limits = np.array([psi_lim, rel_lim] + [box] * 7)
        limits[2 + 5] = min(box, rate_lim)  # psi_dot (state 6): its own bound and the box, one row
        n_x, n_u, n_t = (horizon + 1) * n, horizon * m, horizon * 9
        self._horizon, self._n_x, self._n_u = horizon, n_x, n_u
        self._q, self._r, self._p, self._w = q, r, p, row_weight
        stage_q = sp.kron(sp.eye(horizon), sp.csc_matrix(q))
        self._move = move_weight  # 0.5 w |u_0 - last|^2
        input_hess = sp.kron(sp.eye(horizon), sp.csc_matrix(r)).tolil()
        input_hess[:m, :m] += move_weight * np.eye(m)
        hess = sp.block_diag([stage_q, sp.csc_matrix(p), input_hess.tocsc(),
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

    def solve(self, x0, x_ref, u_ref, d_hat, last_input=None) -> tuple[float, float]:
        """Optimal cost and the largest violation of the optimum (row units); ``last_input``
        the command the move weight prices the first input's change from (None: ``u_ref``)."""
        horizon = self._horizon
        last = np.asarray(u_ref if last_input is None else last_input, float)
        b_dyn = np.concatenate([x0, np.tile(self._cd + d_hat, horizon)])
        q_x = np.concatenate([np.tile(-self._q @ x_ref, horizon), -self._p @ x_ref])
        q_u = np.tile(-self._r @ u_ref, horizon)
        q_u[:last.size] -= self._move * last
        lin = np.concatenate([q_x, q_u, np.full(horizon * 9, self._w)])
        const = 0.5 * (horizon * x_ref @ self._q @ x_ref + x_ref @ self._p @ x_ref
                       + horizon * u_ref @ self._r @ u_ref + self._move * last @ last)
        solver = clarabel.DefaultSolver(self._hess, lin, self._a,
                                        np.concatenate([b_dyn, self._b_ineq]), self._cones,
                                        self._settings)
        sol = solver.solve()
        assert str(sol.status) == "Solved", sol.status
        t = np.asarray(sol.x)[self._n_x + self._n_u:]
        return float(sol.obj_val) + float(const), float(t.max())
