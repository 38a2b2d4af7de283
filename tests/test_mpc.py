"""MPC against the LQR law and against an independent cvxpy/Clarabel formulation."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from oracles import mpc_oracle, terminal_reach_oracle

from autopilot.core.model import constraint_set, discretise, linearise
from autopilot.core.mpc import (
    _DAQP_OPTIMAL,
    _MAX_WEIGHT,
    TERMINAL_ABS_FLOOR,
    TERMINAL_REL_TOLERANCE,
    MpcSolver,
    _secular_root,
)
from autopilot.core.targets import Target, TargetSelector
from autopilot.core.terminal_set import terminal_set
from autopilot.params import ControllerConfig, VehicleParams

MOVE_WEIGHT = 1.0  # the oracle tests price the first move (the default's weight is 0: off)


def _setup(horizon: int = 40, move_weight: float = MOVE_WEIGHT):
    cfg = ControllerConfig(horizon=horizon, move_weight=move_weight)
    model = discretise(linearise(VehicleParams()), cfg.dt_s)
    limits = constraint_set(cfg)
    terminal = terminal_set(model, limits, cfg)
    return cfg, model, terminal, MpcSolver(model, limits, terminal, cfg), TargetSelector(model, limits)


CFG, MODEL, TERMINAL, MPC, SELECTOR = _setup()
LIMITS = constraint_set(CFG)
Q, R = np.diag(CFG.q_diag), np.diag(CFG.r_diag)


def _last_input(rng: np.random.Generator, target: Target) -> np.ndarray:
    """A command in force for the move weight to price: up to 5 N off the target's trim input."""
    return np.clip(target.u_ref + rng.uniform(-5.0, 5.0, 2), -CFG.input_limit_n, CFG.input_limit_n)


@pytest.mark.parametrize("closed_form", [True, False])
def test_inactive_constraints_give_the_lqr_law_without_a_move_weight(closed_form: bool) -> None:
    _, _, terminal, mpc, selector = _setup(move_weight=0.0)
    target = selector.solve((1.0, 2.0), np.zeros(8)).target
    gamma = terminal.gamma(target.x_ref, target.u_ref)
    x0 = target.x_ref + np.array([0.3, -0.2, 0.02, -0.01, 0.1, 0.0, 0.0, 0.05])
    sol = mpc.solve(x0, target, gamma, closed_form=closed_form, last_input_n=target.u_ref + 3.0)
    assert sol.usable and sol.source == ("lqr_unconstrained" if closed_form else "qp")
    lqr = target.u_ref - terminal.k @ (x0 - target.x_ref)
    np.testing.assert_allclose(sol.u_plan_n[0], lqr, atol=1e-9)


@pytest.mark.parametrize("closed_form", [True, False])
def test_inactive_constraints_give_the_unconstrained_optimum_with_the_move_weight(closed_form: bool) -> None:
    """With the move weight the closed form is no longer the LQR law: it is the unconstrained
    optimum of the cost with the first move priced, as the QP and the oracle find it."""
    assert CFG.move_weight > 0.0
    target = SELECTOR.solve((1.0, 2.0), np.zeros(8)).target
    gamma = TERMINAL.gamma(target.x_ref, target.u_ref)
    x0 = target.x_ref + np.array([0.3, -0.2, 0.02, -0.01, 0.1, 0.0, 0.0, 0.05])
    last = target.u_ref + np.array([1.5, -2.0])
    sol = MPC.solve(x0, target, gamma, closed_form=closed_form, last_input_n=last)
    assert sol.usable and sol.source == ("lqr_unconstrained" if closed_form else "qp")
    oracle = mpc_oracle(MODEL.ad, MODEL.bd, MODEL.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                        Q, R, TERMINAL.p, gamma, CFG.horizon, move_weight=CFG.move_weight, last_input=last)
    np.testing.assert_allclose(sol.u_plan_n[0], oracle[0], atol=1e-6)
    assert sol.cost == pytest.approx(oracle[1], rel=1e-8)
    lqr = target.u_ref - TERMINAL.k @ (x0 - target.x_ref)
    assert np.abs(sol.u_plan_n[0] - lqr).max() > 1e-2  # the first move is priced: not the LQR law


def _state_rows_active(x_plan: np.ndarray) -> bool:
    rows = np.abs(x_plan[1:] @ LIMITS.h.T)
    return bool(np.any(rows >= LIMITS.h_limit - 1e-6))


def _random_states(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    scale = np.array([9.0, 9.0, 0.4, 0.4, 3.0, 3.0, 1.0, 1.0])
    return [rng.uniform(-1, 1, 8) * scale for _ in range(count)]


def _reach_cases(seed: int, draws: int) -> Iterator[tuple[np.ndarray, Target, float]]:
    """Random states across the box with a random admissible target, and the oracle's minimum
    of e_N'P e_N from each (those it solves)."""
    rng = np.random.default_rng(seed)
    scale = np.array([9.5, 9.5, 0.5, 0.5, 6.0, 6.0, 2.0, 2.0])
    for _ in range(draws):
        x0 = rng.uniform(-1, 1, 8) * scale
        target = SELECTOR.solve(tuple(rng.uniform(-9, 9, 2)), np.zeros(8)).target
        reach_min = terminal_reach_oracle(MODEL.ad, MODEL.bd, MODEL.cd, np.zeros(8), x0,
                                          target.x_ref, TERMINAL.p, CFG.horizon)
        if reach_min is not None:
            yield x0, target, reach_min


def test_agrees_with_cvxpy_on_random_states() -> None:
    rng = np.random.default_rng(11)
    compared = constrained = state_active = 0
    for x0 in _random_states(rng, 120):
        target = SELECTOR.solve(tuple(rng.uniform(-8, 8, 2)), np.zeros(8)).target
        gamma = TERMINAL.gamma(target.x_ref, target.u_ref)
        last = _last_input(rng, target)
        sol = MPC.solve(x0, target, gamma, last_input_n=last)
        oracle = mpc_oracle(MODEL.ad, MODEL.bd, MODEL.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                            Q, R, TERMINAL.p, gamma, CFG.horizon, move_weight=CFG.move_weight, last_input=last)
        if oracle is None:
            assert not sol.usable or sol.source == "qp_relaxed", sol.source
            continue
        assert sol.usable and sol.source != "qp_relaxed", sol.status
        u0, cost, _ = oracle
        np.testing.assert_allclose(sol.u_plan_n[0], u0, atol=1e-5)
        assert sol.cost == pytest.approx(cost, rel=1e-6)
        compared += 1
        constrained += sol.source == "qp"
        state_active += sol.source == "qp" and _state_rows_active(sol.x_plan)
        if compared >= 50 and constrained >= 10 and state_active >= 5:
            break
    assert compared >= 50 and constrained >= 10 and state_active >= 5


def test_active_terminal_set_at_short_horizon() -> None:
    cfg, model, terminal, mpc, selector = _setup(horizon=25)
    target = selector.solve((5.0, 5.0), np.zeros(8)).target
    gamma = terminal.gamma(target.x_ref, target.u_ref)
    active = 0
    for x_start in ([-3.0, -3.0], [0.0, 0.0], [-1.0, -1.0], [0.0, 2.0], [2.0, 2.0]):
        x0 = np.zeros(8)
        x0[:2] = x_start
        sol = mpc.solve(x0, target, gamma)  # no command in force: the trim input
        oracle = mpc_oracle(model.ad, model.bd, model.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                            np.diag(cfg.q_diag), np.diag(cfg.r_diag), terminal.p, gamma, cfg.horizon,
                            move_weight=cfg.move_weight)
        if oracle is None:  # 25 periods at the tilt-rate limit do not reach the ellipsoid from (-3, -3)
            assert sol.usable and sol.source == "qp_relaxed" and sol.relaxed == "terminal_set", sol.status
            continue
        assert sol.usable
        np.testing.assert_allclose(sol.u_plan_n[0], oracle[0], atol=2e-3)
        e_n = sol.x_plan[-1] - target.x_ref
        assert e_n @ terminal.p @ e_n <= gamma * (1 + 1e-6) + 1e-9
        active += sol.terminal_active and sol.source == "socp"
    assert active >= 2


def test_terminal_multiplier_search_gives_the_conic_optimum() -> None:
    """Where the QP optimum leaves the ellipsoid, the multiplier search's plan is the optimum
    of the terminal-constrained problem (an independent cvxpy solve with the ellipsoid as a
    quadratic constraint), on the ellipsoid, and found without Clarabel, the last resort."""
    cfg, model, terminal, mpc, selector = _setup(horizon=25)
    clarabel_calls = []
    solve_socp = mpc._solve_socp
    mpc._solve_socp = lambda *args: clarabel_calls.append(args) or solve_socp(*args)
    rng = np.random.default_rng(31)
    compared = 0
    for x0 in _random_states(rng, 400):
        target = selector.solve(tuple(rng.uniform(-8, 8, 2)), np.zeros(8)).target
        gamma = rng.uniform(0.02, 1.0) * terminal.gamma(target.x_ref, target.u_ref)
        last = _last_input(rng, target)
        sol = mpc.solve(x0, target, gamma, last_input_n=last)
        if sol.source != "socp":
            continue
        oracle = mpc_oracle(model.ad, model.bd, model.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                            np.diag(cfg.q_diag), np.diag(cfg.r_diag), terminal.p, gamma, cfg.horizon,
                            move_weight=cfg.move_weight, last_input=last)
        assert oracle is not None
        assert sol.cost == pytest.approx(oracle[1], rel=1e-6)
        np.testing.assert_allclose(sol.u_plan_n[0], oracle[0], atol=1e-4)
        e_n = sol.x_plan[-1] - target.x_ref
        assert e_n @ terminal.p @ e_n == pytest.approx(gamma, rel=1e-6)
        assert sol.terminal_active
        compared += 1
        if compared >= 20:
            break
    assert compared >= 20 and not clarabel_calls


@settings(max_examples=300, deadline=None)
@example(g=[0.0] * 7 + [1.0], a2=[1.0] * 5 + [1.2821881013672396, 1.43756319008736, 874.0], share=1.0)
@given(st.lists(st.floats(0.0, 1e6), min_size=8, max_size=8),
       st.lists(st.floats(1e-6, 1e3), min_size=8, max_size=8), st.floats(1e-8, 1.0))
def test_secular_root_is_the_root_from_the_feasible_side(g: list[float], a2: list[float],
                                                          share: float) -> None:
    g_arr, a2_arr = np.array(g), np.array(a2)
    gamma = share * float(a2_arr.sum())

    def phi(mu: float) -> float:
        return float(np.sum(a2_arr / (1.0 + mu * g_arr) ** 2))

    mu = _secular_root(g_arr, a2_arr, gamma)
    flat = float(a2_arr[g_arr <= 1e-12 * g_arr.max()].sum())
    if mu is None:
        assert flat >= gamma * (1 - 1e-12)
        return
    assert mu >= 0.0 and phi(mu) <= gamma * (1 + 1e-12)
    if mu > 0.0:
        assert phi(mu * (1 - 1e-9)) >= gamma * (1 - 1e-9)  # no smaller multiplier reaches it


def test_zero_time_limit_leaves_only_the_closed_form() -> None:
    target = SELECTOR.solve((5.0, 5.0), np.zeros(8)).target
    x0 = np.zeros(8)
    x0[:2] = -9.0
    sol = MPC.solve(x0, target, TERMINAL.gamma(target.x_ref, target.u_ref), time_limit_s=0.0)
    assert not sol.usable and sol.status == "time_limit_reached"


def _pendulum_swung(angle_rad: float) -> tuple[np.ndarray, object, float]:
    target = SELECTOR.solve((0.0, 0.0), np.zeros(8)).target
    x0 = target.x_ref.copy()
    x0[3] = -angle_rad  # psi - theta = angle_rad, over the pi/6 limit
    return x0, target, TERMINAL.gamma(target.x_ref, target.u_ref)


def test_infeasible_start_applies_the_state_relaxed_qp() -> None:
    x0, target, gamma = _pendulum_swung(0.9)
    assert mpc_oracle(MODEL.ad, MODEL.bd, MODEL.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                      Q, R, TERMINAL.p, gamma, CFG.horizon) is None
    sol = MPC.solve(x0, target, gamma)
    assert sol.usable and sol.source == "qp_relaxed" and sol.relaxed == "state_limits"
    assert sol.status.startswith("infeasible: state limits")
    assert np.all(np.isfinite(sol.u_plan_n)) and np.all(np.abs(sol.u_plan_n) <= CFG.input_limit_n)
    np.testing.assert_allclose(sol.x_plan, MPC.rollout(x0, sol.u_plan_n, target), atol=1e-9)


def test_relaxed_qp_equals_the_hard_one_when_that_is_feasible() -> None:
    rng = np.random.default_rng(5)
    compared = 0
    for x0 in _random_states(rng, 40):
        target = SELECTOR.solve(tuple(rng.uniform(-8, 8, 2)), np.zeros(8)).target
        gamma = TERMINAL.gamma(target.x_ref, target.u_ref)
        last = _last_input(rng, target)
        hard = MPC.solve(x0, target, gamma, closed_form=False, last_input_n=last)
        if hard.source != "qp":
            continue
        oracle = mpc_oracle(MODEL.ad, MODEL.bd, MODEL.cd, np.zeros(8), x0, target.x_ref, target.u_ref,
                            Q, R, TERMINAL.p, gamma, CFG.horizon, move_weight=CFG.move_weight, last_input=last)
        sol = MPC.solve(x0, target, gamma, relaxed=True, last_input_n=last)
        assert sol.source == "qp_relaxed" and sol.status == "solved" and sol.relaxed is None
        np.testing.assert_allclose(sol.u_plan_n, hard.u_plan_n, atol=1e-9)
        np.testing.assert_allclose(sol.u_plan_n[0], oracle[0], atol=1e-5)
        assert sol.cost == pytest.approx(oracle[1], rel=1e-6)
        compared += 1
        if compared >= 5:
            break
    assert compared >= 5


def test_reach_bound_verdict_agrees_with_cvxpy() -> None:
    """The bound never exceeds the true minimum, so "unreachable" is never claimed for a
    reachable set; far from the boundary (true minimum >= 10, gamma at half of it) it proves
    unreachability and the MPC then applies the hard QP without the cone."""
    compared = far = 0
    for x0, target, reach_min in _reach_cases(23, 80):
        bound = MPC.reach_bound(x0, target)
        assert 0.0 <= bound <= reach_min * (1 + 1e-6) + 1e-7
        for factor in (0.5, 0.9, 0.99, 1.0, 1.01, 1.1, 2.0):
            gamma = factor * reach_min
            proven = bound > gamma * (1 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR
            assert not (proven and factor >= 1.0)
        compared += 1
        if reach_min >= 10.0:
            gamma = 0.5 * reach_min
            assert bound > gamma * (1 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR
            sol = MPC.solve(x0, target, gamma)
            assert sol.usable and sol.source == "qp_relaxed" and sol.relaxed == "terminal_set"
            e_n = sol.x_plan[-1] - target.x_ref
            assert e_n @ TERMINAL.p @ e_n > gamma
            far += 1
        if compared >= 15 and far >= 5:
            break
    assert compared >= 15 and far >= 5


def test_the_limit_of_infinite_terminal_weight_bounds_the_reach_and_proves_a_set_just_out_of_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The limit bound is a dual bound, so it can never exceed the true minimum of e_N'P e_N,
    whatever the working set: checked on the heaviest weighted QP's, with random rows added and
    signs flipped (most of those give a weaker bound, or none). With gamma 1 % and 0.1 % under
    the minimum, where the finite weights' bounds can fall short, every plan is the relaxed
    one, and wherever the limit proves the set out of reach Clarabel is not asked; where the
    last working set is not the limit's, Clarabel still is."""
    limit_bounds: list[float] = []
    plain_limit_bound = MpcSolver._limit_bound

    def recorded(self: MpcSolver, lam: np.ndarray, r0: np.ndarray) -> float:
        limit_bounds.append(plain_limit_bound(self, lam, r0))
        return limit_bounds[-1]

    plain_socp = MpcSolver._solve_socp
    clarabel_asked: list[float] = []

    def counted(self: MpcSolver, e0: np.ndarray, gamma: float, time_limit_s: float | None) -> object:
        clarabel_asked.append(gamma)
        return plain_socp(self, e0, gamma, time_limit_s)

    monkeypatch.setattr(MpcSolver, "_limit_bound", recorded)
    monkeypatch.setattr(MpcSolver, "_solve_socp", counted)
    rng = np.random.default_rng(29)  # the working sets' changes
    n_rows = MPC._qp_upper.size
    proven = random_positive = 0
    for x0, target, reach_min in _reach_cases(29, 120):
        if reach_min < 1e-3:
            continue
        for factor in (0.99, 0.999):
            limit_bounds.clear()
            asked = len(clarabel_asked)
            gamma = factor * reach_min
            sol = MPC.solve(x0, target, gamma)
            assert sol.usable and sol.source == "qp_relaxed" and sol.relaxed == "terminal_set"
            if limit_bounds and limit_bounds[-1] > gamma * (1 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR:
                assert len(clarabel_asked) == asked  # the limit proved it: Clarabel is not asked
                proven += 1
        r0 = MPC._reach_r0 @ (x0 - target.x_ref)
        flag, _, _, heavy = MPC._solve_weighted(_MAX_WEIGHT, r0, np.zeros(n_rows), 0.0, None)
        assert flag == _DAQP_OPTIMAL
        for _ in range(20):  # the heaviest weight's working set, with rows added and signs flipped
            lam = heavy.copy()
            lam[rng.choice(n_rows, size=int(rng.integers(0, 6)), replace=False)] = rng.choice((-1.0, 1.0))
            flipped = rng.choice(np.flatnonzero(lam), size=int(rng.integers(0, 3)))
            lam[flipped] = -lam[flipped]
            bound = plain_limit_bound(MPC, lam, r0)
            assert 0.0 <= bound <= reach_min * (1 + 1e-6) + 1e-7
            random_positive += bound > 0.0
    assert proven >= 5 and random_positive >= 20
