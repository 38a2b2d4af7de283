"""Independent cvxpy formulations of the paper's OTS and MPC problems (test oracles only).

Written from the paper's equations in absolute coordinates, sharing nothing with the
controller but the model matrices and the limits.
"""

from __future__ import annotations

import functools

import cvxpy as cp
import numpy as np


def state_rows(x: cp.Expression, psi_lim: float, rel_lim: float, box: float) -> list:
    """The paper's state constraints on state vectors (rows of ``x``, absolute coordinates)."""
    others = [0, 1, 3, 4, 5, 6, 7]
    if x.ndim == 1:
        return [cp.abs(x[2]) <= psi_lim, cp.abs(x[2] - x[3]) <= rel_lim, cp.abs(x[others]) <= box]
    return [cp.abs(x[:, 2]) <= psi_lim, cp.abs(x[:, 2] - x[:, 3]) <= rel_lim, cp.abs(x[:, others]) <= box]


@functools.cache
def _horizon_problem(ad_bytes: bytes, bd_bytes: bytes, n: int, m: int, horizon: int, limits: tuple[float, ...],
                     objective: str, terminal_constraint: bool) -> tuple[cp.Problem, dict[str, cp.Parameter],
                                                                         cp.Variable, cp.Variable]:
    """One parametrised problem per model and limits, compiled once by cvxpy and re-solved with new data."""
    ad = np.frombuffer(ad_bytes).reshape(n, n)
    bd = np.frombuffer(bd_bytes).reshape(n, m)
    psi_lim, rel_lim, box, u_lim = limits
    par = {"x0": cp.Parameter(n), "affine": cp.Parameter(n), "x_ref": cp.Parameter(n), "u_ref": cp.Parameter(m),
           "gamma": cp.Parameter(nonneg=True), "q_half": cp.Parameter((n, n)), "r_half": cp.Parameter((m, m)),
           "p_half": cp.Parameter((n, n))}
    x = cp.Variable((horizon + 1, n))
    u = cp.Variable((horizon, m))
    cons = [x[0] == par["x0"], x[1:] == x[:-1] @ ad.T + u @ bd.T + np.ones((horizon, 1)) @ cp.reshape(
        par["affine"], (1, n), order="C"), cp.abs(u) <= u_lim, *state_rows(x[1:], psi_lim, rel_lim, box)]
    ones = np.ones((horizon, 1))
    e_x = x[:-1] - ones @ cp.reshape(par["x_ref"], (1, n), order="C")
    e_u = u - ones @ cp.reshape(par["u_ref"], (1, m), order="C")
    e_n = x[horizon] - par["x_ref"]
    terminal = cp.sum_squares(par["p_half"] @ e_n)
    if objective == "mpc":
        cost = 0.5 * (cp.sum_squares(e_x @ par["q_half"]) + cp.sum_squares(e_u @ par["r_half"]) + terminal)
        if terminal_constraint:
            cons.append(terminal <= par["gamma"])
    else:  # the terminal reach: the least terminal value any admissible input sequence gets
        cost = terminal
    return cp.Problem(cp.Minimize(cost), cons), par, x, u


def _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon, limits, objective,
                   terminal_constraint, tol):
    n, m = ad.shape[0], bd.shape[1]
    prob, par, x, u = _horizon_problem(np.ascontiguousarray(ad, float).tobytes(),
                                       np.ascontiguousarray(bd, float).tobytes(), n, m, horizon,
                                       tuple(float(v) for v in limits), objective, terminal_constraint)
    par["x0"].value, par["affine"].value = np.asarray(x0, float), np.asarray(cd + d_hat, float)
    par["x_ref"].value, par["u_ref"].value = np.asarray(x_ref, float), np.asarray(u_ref, float)
    par["gamma"].value = float(gamma)
    par["q_half"].value, par["r_half"].value = _sqrt_psd(q), _sqrt_psd(r)
    par["p_half"].value = _sqrt_psd(p)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=tol, tol_gap_rel=tol, tol_feas=tol)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return None
    return prob, x.value, u.value


def _sqrt_psd(a: np.ndarray) -> np.ndarray:
    """S with S'S = a (a symmetric PSD), so a quadratic form is a sum of squares."""
    w, v = np.linalg.eigh((np.asarray(a, float) + np.asarray(a, float).T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def mpc_oracle(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon, *,
               psi_lim=np.pi / 6, rel_lim=np.pi / 6, box=10.0, u_lim=20.0,
               terminal_constraint=True):
    """First input (N), cost and terminal value of the MPC, solved by Clarabel via cvxpy.

    Returns ``None`` when the problem is infeasible.
    """
    solved = _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, u_ref, q, r, p, gamma, horizon,
                            (psi_lim, rel_lim, box, u_lim), "mpc", terminal_constraint, 1e-10)
    if solved is None:
        return None
    prob, x_val, u_val = solved
    e_val = x_val[horizon] - x_ref
    return u_val[0], float(prob.value), float(e_val @ p @ e_val)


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
    solved = _solve_horizon(ad, bd, cd, d_hat, x0, x_ref, np.zeros(m), np.eye(n), np.eye(m), p, 0.0, horizon,
                            (psi_lim, rel_lim, box, u_lim), "reach", False, 1e-9)
    return None if solved is None else float(solved[0].value)
