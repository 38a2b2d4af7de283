"""Exact gamma against sampled ellipsoid points and a cvxpy maximiser; OTS against the paper's QP."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from oracles import ots_oracle

from autopilot.core.model import constraint_set, discretise, linearise
from autopilot.core.targets import TargetSelector
from autopilot.core.terminal_set import terminal_set
from autopilot.errors import ModelStructureError
from autopilot.params import ControllerConfig, VehicleParams

CFG = ControllerConfig()
MODEL = discretise(linearise(VehicleParams()), CFG.dt_s)
LIMITS = constraint_set(CFG)
TERMINAL = terminal_set(MODEL, LIMITS, CFG)
SELECTOR = TargetSelector(MODEL, LIMITS)


def _violations(e: np.ndarray, x_ref: np.ndarray, u_ref: np.ndarray) -> float:
    """Largest excess over any limit of x_ref + e and u_ref - K e (independent of the row data)."""
    x = x_ref + e[..., :]
    u = u_ref - e @ TERMINAL.k.T
    rows = x @ LIMITS.h.T
    return float(max(np.max(np.abs(rows) - LIMITS.h_limit), np.max(np.abs(u) - LIMITS.u_limit_n)))


@pytest.mark.parametrize("y_ref", [(0.0, 0.0), (5.0, 5.0), (-9.0, 9.5)])
def test_exact_gamma_is_tight(y_ref: tuple[float, float]) -> None:
    rng = np.random.default_rng(3)
    d_hat = rng.normal(scale=0.02, size=8)
    target = SELECTOR.solve(y_ref, d_hat).target
    gamma = TERMINAL.gamma(target.x_ref, target.u_ref)
    assert gamma > 0
    # Points on the ellipsoid e'Pe = gamma never violate a limit.
    z = rng.normal(size=(20000, 8))
    l_inv_t = np.linalg.inv(TERMINAL.p_sqrt_t)  # e = L'^-1 w, |w| = sqrt(gamma)
    e = (z / np.linalg.norm(z, axis=1, keepdims=True) * np.sqrt(gamma)) @ l_inv_t.T
    assert _violations(e, target.x_ref, target.u_ref) <= 1e-9
    # Slightly larger: the worst point of some row, found by cvxpy, violates that row.
    worst = -np.inf
    big = gamma * (1 + 1e-3)
    for a in np.vstack([LIMITS.h, -LIMITS.h, -TERMINAL.k, TERMINAL.k]):
        ev = cp.Variable(8)
        cp.Problem(cp.Maximize(a @ ev), [cp.quad_form(ev, TERMINAL.p) <= big]).solve(solver=cp.CLARABEL)
        worst = max(worst, _violations(ev.value[None, :], target.x_ref, target.u_ref))
    assert worst > 1e-6


def test_gamma_is_zero_on_a_limit() -> None:
    target = SELECTOR.solve((10.0, 0.0), np.zeros(8)).target
    assert TERMINAL.gamma(target.x_ref, target.u_ref) == 0.0


def test_lyapunov_decrease_in_terminal_set() -> None:
    """Paper eq. (4) with the 0.5 factors: V(e+) - V(e) = -l(e, -K e) on the linear model."""
    rng = np.random.default_rng(5)
    q, r, p, k = np.diag(CFG.q_diag), np.diag(CFG.r_diag), TERMINAL.p, TERMINAL.k
    for e in rng.normal(size=(50, 8)):
        e_next = MODEL.ad @ e - MODEL.bd @ (k @ e)
        dv = 0.5 * e_next @ p @ e_next - 0.5 * e @ p @ e
        stage = 0.5 * (e @ q @ e + (k @ e) @ r @ (k @ e))
        assert dv == pytest.approx(-stage, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("seed", range(10))
def test_ots_matches_paper_qp_with_random_disturbance(seed: int) -> None:
    rng = np.random.default_rng(seed)
    d_hat = rng.normal(scale=0.01, size=8)
    y_ref = tuple(rng.uniform(-9.5, 9.5, 2))
    ours = SELECTOR.solve(y_ref, d_hat)
    oracle = ots_oracle(MODEL.ad, MODEL.bd, MODEL.cd, MODEL.c_out, d_hat, np.array(y_ref))
    assert ours.admissible == (oracle is not None)
    if oracle is not None:
        np.testing.assert_allclose(ours.target.x_ref, oracle[0], atol=1e-6)
        np.testing.assert_allclose(ours.target.u_ref, oracle[1], atol=1e-6)


def test_ots_refuses_with_the_violated_limit() -> None:
    assert SELECTOR.solve((12.0, 0.0), np.zeros(8)).reason == "x = 12 m at the target is outside |x| <= 10 m"
    d_hat = np.zeros(8)
    d_hat[5] = -3.0  # a strong downward disturbance needs more than 20 N per thruster
    refusal = SELECTOR.solve((0.0, 0.0), d_hat)
    assert not refusal.admissible and "exceeds |u| <= 20 N" in refusal.reason
    assert ots_oracle(MODEL.ad, MODEL.bd, MODEL.cd, MODEL.c_out, d_hat, np.zeros(2)) is None
    assert not SELECTOR.solve((float("inf"), 0.0), np.zeros(8)).admissible


def test_singular_target_system_is_rejected() -> None:
    broken = type(MODEL)(ad=np.eye(8), bd=MODEL.bd, cd=MODEL.cd, c_out=MODEL.c_out, dt_s=0.1)
    with pytest.raises(ModelStructureError, match="singular"):
        TargetSelector(broken, LIMITS)
