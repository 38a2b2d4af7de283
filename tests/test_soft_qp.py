"""The soft problem's interior point against an independent conic solve, and its deadline."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

import autopilot.core.soft_qp as soft_qp
from autopilot.core.mpc import RELAXED_ROW_QUADRATIC, RELAXED_ROW_WEIGHT
from autopilot.core.soft_qp import SoftQp, SoftQpStatus


def _problem(rng: np.random.Generator, n: int, m: int, reach: float):
    """A random soft problem: rows centred ``reach`` times their half-width away from what the
    middle of the input box gives (0: the rows can mostly be met; 10: most cannot)."""
    a = rng.normal(size=(n, n))
    hessian = a.T @ a + 0.1 * np.eye(n)
    f = rng.normal(size=n) * 10.0
    rows = rng.normal(size=(m, n))
    half_v = rng.uniform(1.0, 20.0, n)
    mid_v = rng.uniform(-5.0, 5.0, n)
    half_r = rng.uniform(0.1, 2.0, m)
    centre_r = rows @ mid_v + reach * half_r * rng.choice([-1.0, 1.0], m) * rng.uniform(0.5, 1.5, m)
    lower = np.concatenate([mid_v - half_v, centre_r - half_r])
    upper = np.concatenate([mid_v + half_v, centre_r + half_r])
    return hessian, f, rows, lower, upper


def _oracle(hessian, f, rows, lower, upper, weight, quadratic) -> float:
    n, m = f.size, rows.shape[0]
    v, t = cp.Variable(n), cp.Variable(m)
    cost = (0.5 * cp.quad_form(v, cp.psd_wrap(hessian)) + f @ v + weight * cp.sum(t)
            + 0.5 * quadratic * cp.sum_squares(t))
    rules = [rows @ v - t <= upper[n:], rows @ v + t >= lower[n:], t >= 0, v >= lower[:n], v <= upper[:n]]
    problem = cp.Problem(cp.Minimize(cost / quadratic), rules)  # scaled, or Clarabel fails at reach 1000
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == cp.OPTIMAL, problem.status
    return float(problem.value) * quadratic


def _objective(hessian, f, rows, lower, upper, weight, quadratic, v) -> float:
    n = f.size
    values = rows @ v
    t = np.maximum(np.maximum(values - upper[n:], lower[n:] - values), 0.0)
    return float(0.5 * v @ hessian @ v + f @ v + weight * t.sum() + 0.5 * quadratic * t @ t)


@pytest.mark.parametrize("reach", [0.0, 2.0, 10.0, 1000.0])
def test_the_optimum_is_the_conic_solvers(reach: float) -> None:
    rng = np.random.default_rng(int(reach) + 7)
    for _ in range(8):
        n, m = int(rng.integers(4, 24)), int(rng.integers(4, 60))
        problem = _problem(rng, n, m, reach)
        result = SoftQp(n, m, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC).solve(*problem)
        assert result.status is SoftQpStatus.OPTIMAL and result.steps <= 40
        lower, upper = problem[3], problem[4]
        assert np.all(result.v >= lower[:n] - 1e-9) and np.all(result.v <= upper[:n] + 1e-9)
        best = _oracle(*problem, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC)
        ours = _objective(*problem, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC, result.v)
        assert ours == pytest.approx(best, rel=1e-6)  # the oracle's own accuracy at these prices


def test_rows_that_can_be_met_are_met() -> None:
    """The L1 price is exact: where every row can be met and its multiplier stays below the
    price, the optimum meets every row (to the interior point's tolerance)."""
    rng = np.random.default_rng(11)
    n, m = 10, 20
    hessian, f, rows, lower, upper = _problem(rng, n, m, 0.0)
    mid = 0.5 * (lower[:n] + upper[:n])
    lower[n:], upper[n:] = rows @ mid - 1.0, rows @ mid + 1.0  # the middle of the box meets them all
    result = SoftQp(n, m, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC).solve(hessian, f, rows, lower, upper)
    values = rows @ result.v
    assert result.status is SoftQpStatus.OPTIMAL
    assert np.all(values <= upper[n:] + 1e-6) and np.all(values >= lower[n:] - 1e-6)


class _Clock:
    def __init__(self, tick_s: float) -> None:
        self.now_s, self.tick_s = 0.0, tick_s

    def __call__(self) -> float:
        self.now_s += self.tick_s
        return self.now_s


def test_the_solve_ends_before_a_step_would_cross_its_deadline() -> None:
    rng = np.random.default_rng(12)
    problem = _problem(rng, 20, 60, 1000.0)
    solver = SoftQp(20, 60, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC)
    full = solver.solve(*problem)
    assert full.status is SoftQpStatus.OPTIMAL and full.steps > 5
    for deadline_s in (0.0, 0.0035, 0.0105):
        clock = _Clock(1e-3)  # a step reads the clock twice: each takes 1 ms
        result = solver.solve(*problem, deadline_s=deadline_s, timer=clock)
        assert result.status is SoftQpStatus.TIME_LIMIT
        assert clock.now_s <= deadline_s + 1e-3  # the last read, before a step it did not take
        assert result.steps == max(0, round((deadline_s - 1e-3) / 2e-3))
    result = solver.solve(*problem, deadline_s=1.0, timer=_Clock(1e-3))
    assert result.status is SoftQpStatus.OPTIMAL and result.steps == full.steps
    np.testing.assert_array_equal(result.v, full.v)  # the clock changes when it stops, not how


def test_the_step_guard_ends_a_solve_that_cannot_converge(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(soft_qp, "TOLERANCE", 0.0)  # never met
    monkeypatch.setattr(soft_qp, "REDUCED_TOLERANCE", 0.0)
    rng = np.random.default_rng(13)
    problem = _problem(rng, 6, 8, 2.0)
    result = SoftQp(6, 8, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC).solve(*problem)
    assert result.status in (SoftQpStatus.NOT_CONVERGED, SoftQpStatus.NUMERICAL)
    assert np.all(np.isfinite(result.v))


def test_bad_set_up_is_refused_with_the_limit() -> None:
    with pytest.raises(ValueError, match="n >= 1"):
        SoftQp(0, 4, 1.0, 1.0)
    with pytest.raises(ValueError, match="quadratic > 0"):
        SoftQp(2, 4, 1.0, 0.0)
    rng = np.random.default_rng(14)
    problem = _problem(rng, 3, 4, 0.0)
    with pytest.raises(ValueError, match="timer"):
        SoftQp(3, 4, 1.0, 1.0).solve(*problem, deadline_s=1.0)


def test_an_absurd_problem_ends_numerical_without_a_warning() -> None:
    rng = np.random.default_rng(15)
    hessian, f, rows, lower, upper = _problem(rng, 5, 10, 0.0)
    lower[5:], upper[5:] = 1e300, 1.5e300  # finite, but near the float range
    with np.errstate(all="raise"):
        result = SoftQp(5, 10, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC).solve(hessian, f, rows, lower, upper)
    assert result.status is SoftQpStatus.NUMERICAL


def test_a_horizons_rows_give_the_dense_answer() -> None:
    """Rows of a horizon (stage k depending on the inputs of stages 0..k): the Gram product
    summed over groups of stages is the dense one."""
    rng = np.random.default_rng(16)
    stages, per_stage, inputs = 12, 3, 2
    hessian, f, rows, lower, upper = _problem(rng, stages * inputs, stages * per_stage, 10.0)
    for k in range(stages):
        rows[k * per_stage:(k + 1) * per_stage, (k + 1) * inputs:] = 0.0
    args = (hessian, f, rows, lower, upper)
    dense = SoftQp(stages * inputs, stages * per_stage, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC).solve(*args)
    staged = SoftQp(stages * inputs, stages * per_stage, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC,
                    stages=stages).solve(*args)
    assert dense.status is staged.status is SoftQpStatus.OPTIMAL and dense.steps == staged.steps
    np.testing.assert_allclose(staged.v, dense.v, rtol=0, atol=1e-9 * (1 + np.abs(dense.v).max()))
    with pytest.raises(ValueError, match="5 stages must divide"):
        SoftQp(24, 36, 1.0, 1.0, stages=5)
