"""The relaxed plan made again on the belief's nonlinear model (autopilot/core/replan.py)."""

from __future__ import annotations

import functools
from typing import Any

import cvxpy as cp
import numpy as np
import pytest

from autopilot.core.controller import Controller, Source
from autopilot.core.model import constraint_set, predict_batch, predict_floats
from autopilot.core.mpc import RELAXED_ROW_QUADRATIC, RELAXED_ROW_WEIGHT, MpcSolver
from autopilot.core.outcome import MpcStatus, Relaxed
from autopilot.core.replan import REPLAN_MIN_S, RK4_STEPS, NonlinearReplanner, linearise_along
from autopilot.core.targets import TrimTargetSelector
from autopilot.params import ControllerConfig, ParameterError, VehicleParams
from vehicle_sim.dynamics import simulate

PARAMS = VehicleParams()
# Short: the oracle below is a cvxpy problem per state; the first move priced (the default: 0).
CFG = ControllerConfig(horizon=10, move_weight=1.0)
LIMITS = constraint_set(CFG)
FORCE = (-3.5, 2.2)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def _state(rng: np.random.Generator) -> np.ndarray:
    """Tilted, moving and with the load swinging, some states past a row."""
    x = np.concatenate((rng.uniform(-9.5, 9.5, 2), rng.uniform(-0.6, 0.6, 2), rng.uniform(-3, 3, 2),
                        rng.uniform(-2, 2, 2)))
    return x


def test_predict_batch_is_predict_floats_column_by_column() -> None:
    rng = np.random.default_rng(3)
    x = np.stack([_state(rng) for _ in range(50)], axis=1)
    u = rng.uniform(-20, 20, (2, 50))
    before = x.copy()
    batch = predict_batch(PARAMS, x, u, 0.1, 2, FORCE)
    assert np.array_equal(x, before)  # the inputs are not touched
    for j in range(50):
        one = predict_floats(PARAMS, x[:, j].tolist(), float(u[0, j]), float(u[1, j]), 0.1, 2, *FORCE)
        assert batch[:, j].tolist() == list(one)


def test_rollout_and_jacobians_match_the_simulator() -> None:
    """Against the simulator's 1 ms RK4 (another integrator and another code path): each period of
    the rollout to 5e-4 and its Jacobian, by central differences of the simulator, to 1e-3."""
    rng = np.random.default_rng(7)
    x0 = _state(rng)
    u_plan = rng.uniform(0.0, 12.0, (CFG.horizon, 2))
    xs, a, b = linearise_along(PARAMS, x0, u_plan, CFG.dt_s, FORCE)
    assert a.shape == (CFG.horizon, 8, 8) and b.shape == (CFG.horizon, 8, 2)

    def sim(x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return simulate(x, u, PARAMS, CFG.dt_s, force_n=FORCE)

    x = x0
    for k in range(CFG.horizon):
        x = sim(x, u_plan[k])
        np.testing.assert_allclose(xs[k + 1], x, atol=5e-4 * max(1.0, float(np.abs(x).max())))
        x = xs[k + 1]  # each period from the rollout's own state, so the errors do not add up
    for k in (0, CFG.horizon // 2, CFG.horizon - 1):
        h = 1e-5
        a_sim = np.stack([(sim(xs[k] + h * e, u_plan[k]) - sim(xs[k] - h * e, u_plan[k])) / (2 * h)
                          for e in np.eye(8)], axis=1)
        b_sim = np.stack([(sim(xs[k], u_plan[k] + h * e) - sim(xs[k], u_plan[k] - h * e)) / (2 * h)
                          for e in np.eye(2)], axis=1)
        np.testing.assert_allclose(a[k], a_sim, atol=1e-3)
        np.testing.assert_allclose(b[k], b_sim, atol=1e-3)


@functools.cache
def _oracle_problem(l_bytes: bytes) -> tuple[cp.Problem, dict[str, Any], cp.Variable]:
    """The soft problem on a time-varying linear model with the terminal weight ``L L'``
    (explicit states, inputs and slacks; cvxpy, compiled once: it is DPP, the model's matrices
    are parameters multiplying variables)."""
    l_t = np.frombuffer(l_bytes).reshape(8, 8)
    n_h, horizon = LIMITS.h.shape[0], CFG.horizon
    par: dict[str, Any] = {"a": [cp.Parameter((8, 8)) for _ in range(horizon)],
                           "b": [cp.Parameter((8, 2)) for _ in range(horizon)],
                           "c": cp.Parameter((horizon, 8)), "x0": cp.Parameter(8),
                           "x_ref": cp.Parameter(8), "u_ref": cp.Parameter(2), "last": cp.Parameter(2)}
    x = cp.Variable((horizon + 1, 8))
    u = cp.Variable((horizon, 2))
    t = cp.Variable((horizon, n_h), nonneg=True)
    cons = [x[0] == par["x0"], cp.abs(u) <= LIMITS.u_limit_n]
    for k in range(horizon):
        cons.append(x[k + 1] == par["a"][k] @ x[k] + par["b"][k] @ u[k] + par["c"][k])
        row = LIMITS.h @ x[k + 1]
        cons += [row <= LIMITS.h_limit + t[k], -row <= LIMITS.h_limit + t[k]]
    q, r = np.array(CFG.q_diag), np.array(CFG.r_diag)
    cost = 0
    for k in range(horizon):
        cost += 0.5 * (cp.sum(cp.multiply(q, cp.square(x[k] - par["x_ref"])))
                       + cp.sum(cp.multiply(r, cp.square(u[k] - par["u_ref"]))))
    cost += 0.5 * cp.sum_squares(l_t @ x[horizon] - l_t @ par["x_ref"])
    cost += 0.5 * CFG.move_weight * cp.sum_squares(u[0] - par["last"])  # the first move
    cost += RELAXED_ROW_WEIGHT * cp.sum(t) + 0.5 * RELAXED_ROW_QUADRATIC * cp.sum_squares(t)
    return cp.Problem(cp.Minimize(cost), cons), par, u


def _oracle(x0, u_plan, target, p_sqrt_t, last_input=None) -> tuple[float, np.ndarray]:
    """The soft problem on the model linearised along ``u_plan``, the first move from
    ``last_input`` (None: the trim input): optimal cost and inputs."""
    xs, a, b = linearise_along(PARAMS, x0, u_plan, CFG.dt_s, FORCE)
    problem, par, u = _oracle_problem(np.ascontiguousarray(p_sqrt_t).tobytes())
    for k in range(CFG.horizon):
        par["a"][k].value, par["b"][k].value = a[k], b[k]
    par["c"].value = xs[1:] - np.einsum("kij,kj->ki", a, xs[:-1]) - np.einsum("kij,kj->ki", b, u_plan)
    par["x0"].value, par["x_ref"].value, par["u_ref"].value = x0, target.x_ref, target.u_ref
    par["last"].value = target.u_ref if last_input is None else last_input
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert problem.status == "optimal"
    return float(problem.value), u.value


def test_the_replanned_plan_is_optimal_for_the_soft_problem_on_the_linearised_model() -> None:
    ctl = Controller(PARAMS, CFG)
    p_sqrt_t = ctl.design.hover.terminal.p_sqrt_t
    p = p_sqrt_t.T @ p_sqrt_t
    selector = TrimTargetSelector(PARAMS, LIMITS)
    replanner = NonlinearReplanner(PARAMS, CFG, LIMITS, FakeClock())
    rng = np.random.default_rng(11)
    violated = 0
    for _ in range(12):
        x0 = _state(rng)
        target = selector.tilt_capped(tuple(rng.uniform(-8, 8, 2)), np.array(FORCE)).target
        u_plan = rng.uniform(-5.0, 15.0, (CFG.horizon, 2))
        gamma = ctl.design.hover.terminal.gamma_at(target.xu_ref)
        last = rng.uniform(-5.0, 15.0, 2)
        plan = replanner.solve(x0, u_plan, target, gamma, FORCE, p_sqrt_t, None, 0.0, last)
        assert plan is not None and plan.source is Source.QP_NONLINEAR and plan.usable
        assert np.all(np.abs(plan.u_plan_n) <= LIMITS.u_limit_n)
        cost, u_opt = _oracle(x0, u_plan, target, p_sqrt_t, last)
        assert plan.cost == pytest.approx(cost, rel=1e-6)
        np.testing.assert_allclose(plan.u_plan_n, u_opt, atol=1e-4)
        # The status says what the plan gives up on its own prediction.
        rows = np.abs(plan.x_plan[1:] @ LIMITS.h.T) - LIMITS.h_limit
        e_n = plan.x_plan[-1] - target.x_ref
        inside = e_n @ p @ e_n <= gamma * (1 + 1e-6) + 1e-9
        if rows.max() > 1e-4:
            assert plan.relaxed is Relaxed.STATE_LIMITS
            assert plan.status is (MpcStatus.STATE_LIMITS_RELAXED if inside
                                   else MpcStatus.STATE_LIMITS_AND_TERMINAL_SET_RELAXED)
            violated += 1
        else:
            assert plan.status is (MpcStatus.SOLVED if inside else MpcStatus.TERMINAL_SET_RELAXED)
    assert 0 < violated < 12  # both kinds of plan were checked


def test_far_from_the_box_the_replanner_takes_the_interior_point_to_the_optimum() -> None:
    """Tens of metres out and fast: the interval proof puts many rows out of reach, so the soft
    QP goes to the interior point, as the MPC's path 4 does, and its plan is still the optimum."""
    ctl = Controller(PARAMS, CFG)
    p_sqrt_t = ctl.design.hover.terminal.p_sqrt_t
    selector = TrimTargetSelector(PARAMS, LIMITS)
    replanner = NonlinearReplanner(PARAMS, CFG, LIMITS, FakeClock())
    interior, solve = [], replanner._soft_interior.solve

    def spied(*args: Any, **kwargs: Any) -> Any:
        interior.append(1)
        return solve(*args, **kwargs)

    replanner._soft_interior.solve = spied  # type: ignore[method-assign]
    rng = np.random.default_rng(12)
    for _ in range(6):
        x0 = _state(rng)
        x0[:2] = rng.choice([-1.0, 1.0], 2) * rng.uniform(30.0, 80.0, 2)
        x0[4:6] = np.sign(x0[:2]) * rng.uniform(10.0, 20.0, 2)  # and moving further out
        target = selector.tilt_capped(tuple(rng.uniform(-8, 8, 2)), np.array(FORCE)).target
        u_plan = rng.uniform(-5.0, 15.0, (CFG.horizon, 2))
        gamma = ctl.design.hover.terminal.gamma_at(target.xu_ref)
        calls = len(interior)
        plan = replanner.solve(x0, u_plan, target, gamma, FORCE, p_sqrt_t, None, 0.0)
        assert len(interior) == calls + 1
        assert plan is not None and plan.usable and plan.relaxed is Relaxed.STATE_LIMITS
        cost, _ = _oracle(x0, u_plan, target, p_sqrt_t)
        assert plan.cost == pytest.approx(cost, rel=1e-6)


def test_the_replanner_starts_only_with_enough_of_the_budget_left_and_a_finite_rollout() -> None:
    clock = FakeClock()
    ctl = Controller(PARAMS, CFG)
    replanner = NonlinearReplanner(PARAMS, CFG, LIMITS, clock)
    x0 = np.array([9.0, 0.0, 0.1, 0.1, 2.0, 0.0, 0.0, 0.0])
    u_plan = np.full((CFG.horizon, 2), 6.0)
    target = TrimTargetSelector(PARAMS, LIMITS).solve((0.0, 0.0), np.zeros(2)).target
    args = (x0, u_plan, target, 0.0, (0.0, 0.0), ctl.design.hover.terminal.p_sqrt_t)
    absurd = np.array([1e300, 0.0, 0.0, 0.0, 1e300, 0.0, 0.0, 0.0])  # finite, but its rollout overflows
    with np.errstate(all="raise"):  # and no warning either
        assert replanner.solve(absurd, *args[1:], time_limit_s=None, start_s=0.0) is None
    clock.now = 1.0
    assert replanner.solve(*args, time_limit_s=0.020, start_s=1.0 - 0.020 + REPLAN_MIN_S / 2) is None
    assert replanner.solve(*args, time_limit_s=0.020, start_s=1.0) is not None
    assert replanner.solve(*args, time_limit_s=None, start_s=0.0) is not None


def test_the_controller_flies_a_relaxed_plan_made_again_and_the_paper_preset_does_not() -> None:
    """Fast towards the wall: the MPC relaxes its rows, and the replanned plan is applied."""
    x0 = np.array([9.0, 0.0, -0.2, -0.2, 4.0, 0.0, 0.0, 0.0])
    flown = {}
    for name, config in (("default", ControllerConfig()), ("off", ControllerConfig(nonlinear_replan=False)),
                         ("paper", ControllerConfig.preset("paper"))):
        ctl = Controller(PARAMS, config)
        ctl.set_reference((5.0, 0.0))
        result = ctl.step(x0)
        assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= config.input_limit_n)
        flown[name] = result.source
    assert flown["default"] is Source.QP_NONLINEAR
    assert flown["off"] is Source.QP_RELAXED
    assert flown["paper"] is not Source.QP_NONLINEAR
    assert ControllerConfig.preset("paper").nonlinear_replan is False


def test_after_a_replanned_cycle_that_gave_something_up_the_mpc_tries_its_closed_form_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Towards the wall at speed: the first cycle relaxes and re-plans; the next ones re-plan
    along the last plan shifted, with the MPC asked for its closed form only."""
    asked: list[bool] = []
    solve = MpcSolver.solve

    def recording(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        asked.append(kwargs.get("closed_form_only", False))
        return solve(self, *args, **kwargs)

    monkeypatch.setattr(MpcSolver, "solve", recording)
    ctl = Controller(PARAMS, ControllerConfig())
    ctl.set_reference((5.0, 0.0))
    x = np.array([9.0, 0.0, -0.2, -0.2, 4.0, 0.0, 0.0, 0.0])
    sources, deferred = [], []
    for _ in range(3):
        asked.clear()
        result = ctl.step(x)
        sources.append(result.source)
        deferred.append(asked[:1] == [True])
        x = simulate(x, result.u_n, PARAMS, 0.1)
    assert sources == [Source.QP_NONLINEAR] * 3
    assert deferred == [False, True, True]


def test_nonlinear_replan_must_be_a_bool() -> None:
    with pytest.raises(ParameterError, match="nonlinear_replan = 'yes' must be true or false"):
        ControllerConfig(nonlinear_replan="yes")  # type: ignore[arg-type]


def test_one_rk4_step_a_period_is_close_to_the_estimators_two() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        x = _state(rng).tolist()
        u1, u2 = rng.uniform(0, 15, 2)
        one = np.array(predict_floats(PARAMS, x, u1, u2, CFG.dt_s, RK4_STEPS, *FORCE))
        two = np.array(predict_floats(PARAMS, x, u1, u2, CFG.dt_s, 2, *FORCE))
        assert np.abs(one - two).max() < 2e-4 * max(1.0, float(np.abs(two).max()))
