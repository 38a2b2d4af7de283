"""The always-feasible MPC: optimal for its documented soft problem, and one budget for every path."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from oracles import SoftMpcOracle

from autopilot.core.controller import Controller, Source
from autopilot.core.model import constraint_set, discretise, linearise
from autopilot.core.mpc import (
    INTERIOR_POINT_ROWS,
    RELAXED_ROW_QUADRATIC,
    RELAXED_ROW_WEIGHT,
    SOLVER_OVERRUN_S,
    MpcSolver,
)
from autopilot.core.outcome import MpcStatus
from autopilot.core.targets import TargetSelector
from autopilot.core.terminal_set import terminal_set
from autopilot.params import ControllerConfig, VehicleParams

CFG = ControllerConfig(move_weight=1.0)  # the first move priced too (the default's weight is 0)
MODEL = discretise(linearise(VehicleParams()), CFG.dt_s)
LIMITS = constraint_set(CFG)
TERMINAL = terminal_set(MODEL, LIMITS, CFG)
MPC = MpcSolver(MODEL, LIMITS, TERMINAL, CFG)
SELECTOR = TargetSelector(MODEL, LIMITS)
Q, R = np.diag(CFG.q_diag), np.diag(CFG.r_diag)
_BOX = np.array([10.0, 10.0, math.pi / 6, 10.0, 10.0, 10.0, CFG.tilt_rate_limit_rad_s, 10.0])


def _outside_box(rng: np.random.Generator) -> np.ndarray:
    """A state with one row 0.2-4 (or 0.02-0.4 rad) past its limit, the others within."""
    x = rng.uniform(-0.8, 0.8, 8) * _BOX
    x[3] = x[2] + rng.uniform(-0.4, 0.4)
    row, sign = int(rng.integers(0, 9)), rng.choice([-1.0, 1.0])
    if row == 8:
        x[3] = x[2] - sign * (math.pi / 6 + rng.uniform(0.02, 0.4))
    elif row == 2:
        x[2] = sign * (math.pi / 6 + rng.uniform(0.02, 0.4))
    else:
        x[row] = sign * (_BOX[row] + rng.uniform(0.2, 4.0))
    return x


def test_outside_box_plans_are_optimal_for_the_soft_problem() -> None:
    oracle = SoftMpcOracle(MODEL.ad, MODEL.bd, MODEL.cd, Q, R, TERMINAL.p, CFG.horizon,
                           RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC, move_weight=CFG.move_weight)
    rng = np.random.default_rng(1400)
    checked = 0
    while checked < 100:
        x0 = _outside_box(rng)
        target = SELECTOR.solve(tuple(rng.uniform(-8, 8, 2)), np.zeros(8)).target
        last = rng.uniform(-CFG.input_limit_n, CFG.input_limit_n, 2)  # the command in force
        sol = MPC.solve(x0, target, TERMINAL.gamma(target.x_ref, target.u_ref), last_input_n=last)
        assert sol.usable, sol.status  # no iteration-limit (or any other) fallback
        assert np.all(np.abs(sol.u_plan_n) <= CFG.input_limit_n)
        if sol.relaxed != "state_limits":
            continue  # the rows can be met: the hard paths, checked against cvxpy in test_mpc
        cost, violation = oracle.solve(x0, target.x_ref, target.u_ref, np.zeros(8), last)
        assert violation > 1e-6  # the oracle agrees that the rows cannot be met
        assert sol.cost == pytest.approx(cost, rel=1e-3), sol.status
        checked += 1


def _far(rng: np.random.Generator) -> np.ndarray:
    """A state up to 1 km out and 100 m/s, any attitude, rates up to 100 rad/s (as
    ``benchmarks/controller_wcet.py``'s far class)."""
    x = np.empty(8)
    x[:2] = rng.uniform(-1.0, 1.0, 2) * 1000.0 / math.sqrt(2.0)
    x[2:4] = rng.uniform(-math.pi, math.pi, 2)
    x[4:6] = rng.uniform(-1.0, 1.0, 2) * 100.0 / math.sqrt(2.0)
    x[6:8] = rng.uniform(-100.0, 100.0, 2)
    return x


def test_far_states_get_the_soft_optimum_from_the_interior_point() -> None:
    """Far outside the box, where the interval proof puts many rows out of reach, path 4 is the
    interior point, and its plan is the soft problem's optimum as an independent conic solve of
    it (states, inputs and slacks as variables) finds it."""
    oracle = SoftMpcOracle(MODEL.ad, MODEL.bd, MODEL.cd, Q, R, TERMINAL.p, CFG.horizon,
                           RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC, move_weight=CFG.move_weight)
    rng = np.random.default_rng(1402)
    checked = drawn = 0
    while checked < 100:
        drawn += 1
        assert drawn <= 1000  # a quarter of the far states reach the interior point (the benchmark's share)
        x0 = _far(rng)
        target = SELECTOR.solve(tuple(rng.uniform(-8, 8, 2)), np.zeros(8)).target
        out = MPC.rows_out_of_reach(x0, target)
        if out.all(axis=0).any() or out.sum() < INTERIOR_POINT_ROWS:
            continue  # unrecoverable (no QP), or DAQP's soft QP (the test above)
        last = rng.uniform(-CFG.input_limit_n, CFG.input_limit_n, 2)
        sol = MPC.solve(x0, target, TERMINAL.gamma(target.x_ref, target.u_ref), last_input_n=last)
        assert sol.usable and sol.relaxed == "state_limits", sol.status
        assert np.all(np.abs(sol.u_plan_n) <= CFG.input_limit_n)
        cost, violation = oracle.solve(x0, target.x_ref, target.u_ref, np.zeros(8), last)
        assert violation > 1e-6
        assert sol.cost == pytest.approx(cost, rel=1e-6), (sol.status, sol.cost, cost)
        checked += 1


def test_the_interior_point_stops_within_a_step_of_its_deadline() -> None:
    rng = np.random.default_rng(1403)
    target = SELECTOR.solve((2.0, -3.0), np.zeros(8)).target
    for _ in range(100):  # a quarter of the far states take the interior point
        x0 = _far(rng)
        out = MPC.rows_out_of_reach(x0, target)
        if not out.all(axis=0).any() and out.sum() >= INTERIOR_POINT_ROWS:
            break
    else:
        pytest.fail("no far state of 100 takes the interior point")
    gamma = TERMINAL.gamma(target.x_ref, target.u_ref)
    for budget_s in (0.0005, 0.003, 0.006):
        timer = _SteppingTimer(2e-4, 0)  # every read advances 0.2 ms
        sol = MPC.solve(x0, target, gamma, time_limit_s=budget_s, timer=timer)
        assert not sol.usable and sol.status is MpcStatus.TIME_LIMIT_REACHED
        assert timer.now_s <= budget_s + 1e-3  # stopped by the deadline, not after it
    sol = MPC.solve(x0, target, gamma, time_limit_s=1.0, timer=_SteppingTimer(2e-4, 0))
    assert sol.usable and sol.relaxed == "state_limits"


def _row_extremes(x0: np.ndarray, stage: int, row: int) -> tuple[float, float]:
    """Least and largest value of state row ``row`` at ``stage`` over every input sequence
    within the limits, by simulating the two extreme vertices of the input box (the row is
    affine in the inputs, so they attain its range)."""
    h = LIMITS.h[row]
    gain = [h @ np.linalg.matrix_power(MODEL.ad, stage - 1 - j) @ MODEL.bd for j in range(stage)]
    values = []
    for sign in (-1.0, 1.0):
        x = x0.copy()
        for j in range(stage):
            x = MODEL.ad @ x + MODEL.bd @ (sign * CFG.input_limit_n * np.sign(gain[j])) + MODEL.cd
        values.append(float(h @ x))
    return values[0], values[1]


def test_rows_proven_out_of_reach_cannot_be_met() -> None:
    rng = np.random.default_rng(1401)
    target = SELECTOR.solve((2.0, -3.0), np.zeros(8)).target
    proven = 0
    for _ in range(40):
        x0 = _outside_box(rng)
        out = MPC.rows_out_of_reach(x0, target)
        for k, i in zip(*np.nonzero(out), strict=True):
            low, high = _row_extremes(x0, int(k) + 1, int(i))
            limit = LIMITS.h_limit[i]
            assert low > limit or high < -limit, (k, i, low, high, limit)
            proven += 1
    assert proven >= 40  # the proof fires on these states


def test_unrecoverable_states_get_the_safe_command_without_a_solve() -> None:
    ctl = Controller(VehicleParams(), CFG)
    x = np.zeros(8)
    x[1], x[5] = 500.0, 50.0  # 500 m up, climbing at 50 m/s: the thrust cannot bring y back
    assert MPC.rows_out_of_reach(x, ctl._target)[:, 1].all()  # row 1 of H is y
    result = ctl.step(x)
    assert result.source is Source.LQR_FALLBACK and result.iterations == 0
    assert result.fallback is result.status is MpcStatus.UNRECOVERABLE_Y
    assert result.fallback == f"unrecoverable: {LIMITS.names[1]}"  # the text the wire carries
    x_ref, u_ref = ctl.target
    expected = np.clip(u_ref - TERMINAL.k @ (x - x_ref), -CFG.input_limit_n, CFG.input_limit_n)
    np.testing.assert_allclose(result.u_n, expected)


class _SteppingTimer:
    """A fake clock: each read advances ``tick_s``; after ``jump_after`` reads it jumps by 1 s."""

    def __init__(self, tick_s: float, jump_after: int) -> None:
        self.now_s, self.tick_s, self.reads, self.jump_after = 0.0, tick_s, 0, jump_after

    def __call__(self) -> float:
        self.reads += 1
        self.now_s += self.tick_s + (1.0 if self.reads == self.jump_after else 0.0)
        return self.now_s


def _spied(ctl: Controller, timer: _SteppingTimer, deadline_s: float) -> list[tuple[str, bool, int]]:
    """Record each iterative stage of ``ctl``'s MPC: name, whether the budget was spent when
    it was entered, iterations it ran."""
    calls: list[tuple[str, bool, int]] = []
    mpc = ctl._mpc
    solve_qp, solve_socp = mpc._solve_qp, mpc._solve_socp

    def qp(*args, **kwargs):
        spent = timer.now_s >= deadline_s
        out = solve_qp(*args, **kwargs)
        calls.append(("qp", spent, out[2]))
        return out

    def socp(e0, gamma, time_limit_s):
        calls.append(("socp", timer.now_s >= deadline_s, 0))
        assert time_limit_s is not None and time_limit_s > 0.0
        return solve_socp(e0, gamma, time_limit_s)

    mpc._solve_qp, mpc._solve_socp = qp, socp
    return calls


@pytest.mark.parametrize("kind", ["hard_qp", "soft_qp"])
def test_every_path_is_abandoned_when_the_budget_is_spent(kind: str) -> None:
    tick_s = 1e-5  # far below the budget, so only the jump spends it
    for jump_after in range(2, 14):  # read 1 is the cycle's start
        timer = _SteppingTimer(tick_s, jump_after)
        ctl = Controller(VehicleParams(), CFG, timer=timer)
        x = np.zeros(8)
        if kind == "hard_qp":  # the hard QP binds rows
            assert ctl.set_reference((5.0, 5.0)).accepted
            x[:2] = -9.0
        else:  # psi - theta out of reach at stage 1: the interval proof skips the hard QP
            x[3] = -0.9
        start_s = timer.now_s
        calls = _spied(ctl, timer, start_s + tick_s + CFG.deadline_s)
        result = ctl.step(x, time_limit_s=CFG.deadline_s)
        assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= CFG.input_limit_n)
        for _, spent, iterations in calls:
            assert not spent or iterations == 0  # no stage runs on a spent budget
        assert not any(name == "socp" and spent for name, spent, _ in calls)
        if timer.now_s - start_s > CFG.deadline_s:  # the clock jumped inside the cycle
            ran = [c for c in calls if not c[1]]
            finished = result.fallback is None or result.fallback.startswith("relaxed_")
            if finished:  # the MPC was done before the jump
                assert all(not spent for _, spent, _ in calls)
            else:
                assert result.source is Source.LQR_FALLBACK
                assert result.fallback == "time_limit_reached", (jump_after, result.status, ran)


def test_the_budget_counts_from_the_start_of_the_cycle_and_none_means_no_limit() -> None:
    timer = _SteppingTimer(CFG.deadline_s - SOLVER_OVERRUN_S, 0)  # one read spends the rest
    ctl = Controller(VehicleParams(), CFG.with_changes(nonlinear_replan=False), timer=timer)  # the MPC's paths
    x = np.zeros(8)
    x[3] = -0.9
    result = ctl.step(x, time_limit_s=CFG.deadline_s)
    assert result.source is Source.LQR_FALLBACK and result.fallback == "time_limit_reached"
    assert ctl.step(x).source is Source.QP_RELAXED
    assert ctl.step(x, time_limit_s=math.inf).source is Source.QP_RELAXED


_FLOATS = st.floats(min_value=-1e300, max_value=1e300, allow_nan=False, allow_infinity=False)
_PLAUSIBLE = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
_RANDOM_CTL = Controller(VehicleParams(), CFG)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, 8, elements=st.one_of(_PLAUSIBLE, _FLOATS)))
def test_random_finite_states_give_finite_commands_within_limits(state: np.ndarray) -> None:
    result = _RANDOM_CTL.step(state)
    assert np.all(np.isfinite(result.u_n)), (state, result.status)
    assert np.all(np.abs(result.u_n) <= CFG.input_limit_n)
