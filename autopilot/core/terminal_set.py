"""Terminal ingredients of the MPC: LQR gain, terminal cost and the exact ellipsoid size.

Stage cost ``0.5 (e'Q e + v'R v)`` on deviations ``e = x - x_ref``, ``v = u - u_ref``;
terminal cost ``0.5 e'P e`` with ``P`` the DARE solution of ``(Ad, Bd, Q, R)``. With
this pair the unconstrained finite-horizon MPC is the LQR law ``v = -K e`` at every stage.

Terminal set ``{e : e'P e <= gamma}``. The largest ``a'e`` over that ellipsoid is
``sqrt(gamma a'P^-1 a)``, so the largest admissible size for the current target is::

    gamma* = min_i (b_i - a_i'z_ref)^2 / (a_i'P^-1 a_i)

over every row that must hold under ``u = u_ref - K e``: each state row (``+-h_j``, margin
from ``x_ref``) and each input row (``-K_j`` for the upper limit, ``+K_j`` for the lower,
margin from ``u_ref``, hence not symmetric about zero thrust). A margin ``<= 0`` (target on
or over a limit) gives ``gamma = 0``. The weights ``a_i'P^-1 a_i`` are computed once, so a
new target costs one small matrix-vector product. The paper's code instead tried the 2^8
corners of a box around the ellipsoid with a symmetric input margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from autopilot.core.model import ConstraintSet, DiscreteModel
from autopilot.params import ControllerConfig

__all__ = ["TerminalSet", "terminal_set"]


@dataclass(frozen=True, eq=False)
class TerminalSet:
    """LQR gain ``k`` (``v = -k e``), DARE solution ``p`` and the rows that size ``gamma``.

    ``row_matrix @ e <= row_offset + row_sign @ [x_ref, u_ref]`` are the constraints in
    deviation form (see :meth:`margins`); ``row_weight[i] = a_i' P^-1 a_i``.
    """

    p: np.ndarray  # (8, 8)
    k: np.ndarray  # (2, 8)
    p_sqrt_t: np.ndarray  # (8, 8) upper-triangular L' with P = L L', so e'P e = |L' e|^2
    closed_loop: np.ndarray  # (8, 8), Ad - Bd K
    row_matrix: np.ndarray  # (22, 8)
    row_offset: np.ndarray  # (22,)
    row_target: np.ndarray  # (22, 10): margin = row_offset - row_target @ [x_ref, u_ref]
    row_weight: np.ndarray  # (22,)
    row_names: tuple[str, ...]

    def margins(self, xu_ref: np.ndarray) -> np.ndarray:
        """Slack ``b_i - a_i'z_ref`` of every row at the target ``z_ref = [x_ref, u_ref]`` (10,)
        (unit of the row)."""
        slack: np.ndarray = self.row_offset - self.row_target @ xu_ref
        return slack

    def gamma(self, x_ref: np.ndarray, u_ref: np.ndarray) -> float:
        """Exact largest ``gamma`` such that the ellipsoid and ``u_ref - K e`` meet every limit."""
        return self.gamma_at(np.concatenate((x_ref, u_ref)))

    def gamma_at(self, xu_ref: np.ndarray) -> float:
        """:meth:`gamma` for the target ``[x_ref, u_ref]`` (10,) in one array."""
        margin: list[float] = self.margins(xu_ref).tolist()
        if not all(m > 0.0 for m in margin):
            return 0.0
        weight: list[float] = self.row_weight.tolist()
        return min(m * m / w for m, w in zip(margin, weight, strict=True))


def terminal_set(model: DiscreteModel, limits: ConstraintSet, config: ControllerConfig) -> TerminalSet:
    """DARE, LQR gain and row data for ``gamma`` from the tuning in ``config``."""
    q = np.diag(config.q_diag)
    r = np.diag(config.r_diag)
    ad, bd = model.ad, model.bd
    p = scipy.linalg.solve_discrete_are(ad, bd, q, r)
    p = 0.5 * (p + p.T)
    k = np.linalg.solve(r + bd.T @ p @ bd, bd.T @ p @ ad)
    h = limits.h
    n_h, n_u = h.shape[0], k.shape[0]
    # State rows +h e <= lim - h x_ref, -h e <= lim + h x_ref; input rows with u = u_ref - K e:
    # -K e <= u_lim - u_ref, +K e <= u_lim + u_ref.
    row_matrix = np.vstack([h, -h, -k, k])
    row_offset = np.concatenate([limits.h_limit, limits.h_limit, np.full(2 * n_u, limits.u_limit_n)])
    row_target = np.zeros((2 * n_h + 2 * n_u, h.shape[1] + n_u))
    row_target[:n_h, :8] = h
    row_target[n_h:2 * n_h, :8] = -h
    row_target[2 * n_h:2 * n_h + n_u, 8:] = np.eye(n_u)
    row_target[2 * n_h + n_u:, 8:] = -np.eye(n_u)
    p_inv = np.linalg.inv(p)
    row_weight = np.einsum("ij,jk,ik->i", row_matrix, p_inv, row_matrix)
    names = ([f"{n} <= +limit" for n in limits.names] + [f"{n} >= -limit" for n in limits.names]
             + [f"u{j + 1} <= +limit" for j in range(n_u)] + [f"u{j + 1} >= -limit" for j in range(n_u)])
    return TerminalSet(
        p=p,
        k=k,
        p_sqrt_t=np.linalg.cholesky(p).T,
        closed_loop=ad - bd @ k,
        row_matrix=row_matrix,
        row_offset=row_offset,
        row_target=row_target,
        row_weight=row_weight,
        row_names=tuple(names),
    )
