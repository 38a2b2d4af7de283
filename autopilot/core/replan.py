"""The relaxed plan made again on the belief's nonlinear model: one sequential-QP step.

A design cell's model is linearised about one trim. Far from that trim its predictions
drift: tilting up from rest into a strong wind, the vehicle level and the cell at the
target's 24 degrees, the cell's model misses the thrust's vertical share by the difference
of the cosines, and its prediction of one period is off by tenths of a metre per second.
Near a wall the soft QP then finds no plan that keeps the box and plans past the tilt limit
instead, which the vehicle flies (docs/robustness.md traces such flights).

So when the MPC's plan is relaxed (:attr:`~autopilot.core.outcome.Source.QP_RELAXED`), the
controller hands its inputs to :class:`NonlinearReplanner`, which

1. rolls them out on the belief's nonlinear model from the cycle's state, under the
   estimated external force (:func:`~autopilot.core.model.predict_floats`, the force
   estimator's prediction, with :data:`RK4_STEPS` steps a period);
2. linearises that model along the rollout: ``x_{k+1} ~ xs_{k+1} + A_k dx_k + B_k du_k``,
   ``A_k`` and ``B_k`` by central differences of the same map, all stages in one array call
   (:func:`~autopilot.core.model.predict_batch`);
3. condenses the time-varying model (``dx_0 = 0``), and solves the MPC's soft problem on it
   (the same weights, state rows with their margins, input box and soft-row prices as
   :mod:`autopilot.core.mpc`'s path 4; the cell's terminal weight, no ellipsoid) with DAQP,
   or with the interior point where path 4 would use it, within what is left of the cycle's
   budget;
4. returns that plan (source ``qp_nonlinear``; its status says what it gives up on its own
   prediction), or None when the budget is short or the solver does not solve, and the controller
   then flies the MPC's own plan.

While the re-made plans still give something up, the next cycle re-plans along the last
plan shifted, and the MPC tries only its closed form (``closed_form_only``): a real-time
iteration of sequential quadratic programming, which costs less than the MPC's relaxed paths
it replaces there. The paper's structure stays as it is wherever the MPC meets its rows.
"""

from __future__ import annotations

from collections.abc import Callable

import daqp
import numpy as np

from autopilot.core.model import N_INPUTS, N_STATES, ConstraintSet, predict_batch, predict_floats
from autopilot.core.mpc import (  # DAQP's codes and the iteration guard: the MPC's own
    _DAQP_OPTIMAL,
    _DAQP_SOFT,
    _DAQP_SOFT_OPTIMAL,
    _QP_ITER_LIMIT,
    INTERIOR_POINT_KEEP_S,
    INTERIOR_POINT_ROWS,
    RELAXED_ROW_QUADRATIC,
    RELAXED_ROW_WEIGHT,
    STATE_TOLERANCE,
    TERMINAL_ABS_FLOOR,
    TERMINAL_REL_TOLERANCE,
    MpcSolution,
    interval_out_of_reach,
    price_soft_rows,
    soft_penalty,
)
from autopilot.core.outcome import MpcStatus, Relaxed, Source
from autopilot.core.soft_qp import SoftQp, SoftQpStatus
from autopilot.core.targets import Target
from autopilot.params import ControllerConfig, VehicleParams

__all__ = ["REPLAN_KEEP_S", "REPLAN_MIN_S", "RK4_STEPS", "NonlinearReplanner", "linearise_along"]

# What DAQP leaves of the cycle's budget: more than the MPC's SOLVER_OVERRUN_S, as its update (the
# factors of a new Hessian and rows) is not timed, on top of the 32 iterations between readings
# of its clock (docs/mpc-solver.md measures both keeps).
REPLAN_KEEP_S = 0.012
# With less left of the cycle's budget the replanner does not start: the rollout, the
# linearisation and the condensing, REPLAN_KEEP_S, and 5 ms for the solver. With 4, the
# re-plans started late ran out more often and made the longest cycles (docs/mpc-solver.md).
REPLAN_MIN_S = REPLAN_KEEP_S + 0.005
# RK4 steps a period of the rollout and its linearisation: one is within 2e-4 (state units) of
# the force estimator's two on tilted, swinging states (tests/test_replan.py), at half the cost.
RK4_STEPS = 1
_STEP_REL = 1e-5  # central-difference step, relative to the magnitude of the coordinate (at least 1)


def linearise_along(params: VehicleParams, x0: np.ndarray, u_plan_n: np.ndarray, dt_s: float,
                    force_n: tuple[float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The belief's nonlinear rollout from ``x0`` (8,) under ``u_plan_n`` (N, 2) held a period
    ``dt_s`` each, with the external force ``force_n`` (N): states ``xs`` (N+1, 8) and the
    Jacobians of each period's map at ``(xs[k], u_plan_n[k])``, ``a`` (N, 8, 8) and ``b`` (N, 8, 2).

    Position and velocity feed nothing back, so their columns are exact (identity, and ``dt``
    from the velocity to the position); the other six coordinates are differentiated
    centrally, every stage in one call.
    """
    horizon = u_plan_n.shape[0]
    xs = np.empty((horizon + 1, N_STATES))
    xs[0] = x0
    fx, fy = float(force_n[0]), float(force_n[1])
    state: tuple[float, ...] = tuple(x0.tolist())
    for k, (u1, u2) in enumerate(u_plan_n.tolist()):
        state = predict_floats(params, state, u1, u2, dt_s, RK4_STEPS, fx, fy)
        xs[k + 1] = state
    # Columns: for each stage, + and - of psi, theta, psi_dot, theta_dot, u1, u2 (12 per stage).
    moved = (2, 3, 6, 7)
    n_dir = len(moved) + N_INPUTS
    base_x = np.repeat(xs[:-1], 2 * n_dir, axis=0)  # (N * 12, 8)
    base_u = np.repeat(u_plan_n, 2 * n_dir, axis=0)  # (N * 12, 2)
    steps = np.empty((horizon, n_dir))
    steps[:, :len(moved)] = _STEP_REL * np.maximum(1.0, np.abs(xs[:-1, list(moved)]))
    steps[:, len(moved):] = _STEP_REL * np.maximum(1.0, np.abs(u_plan_n))
    signed = np.stack((steps, -steps), axis=2).reshape(horizon, 2 * n_dir)  # +h, -h per direction
    rows = np.arange(horizon * 2 * n_dir).reshape(horizon, n_dir, 2)
    for j, i in enumerate(moved):
        base_x[rows[:, j].ravel(), i] += signed[:, 2 * j:2 * j + 2].ravel()
    for j in range(N_INPUTS):
        d = len(moved) + j
        base_u[rows[:, d].ravel(), j] += signed[:, 2 * d:2 * d + 2].ravel()
    out = predict_batch(params, base_x.T, base_u.T, dt_s, RK4_STEPS, (fx, fy)).T
    out = out.reshape(horizon, n_dir, 2, N_STATES)
    slope = (out[:, :, 0] - out[:, :, 1]) / (2.0 * steps[:, :, None])  # (N, 6, 8): d x_{k+1} / d direction
    a = np.zeros((horizon, N_STATES, N_STATES))
    a[:, [0, 1, 4, 5], [0, 1, 4, 5]] = 1.0
    a[:, 0, 4] = a[:, 1, 5] = dt_s
    a[:, :, list(moved)] = slope[:, :len(moved)].transpose(0, 2, 1)
    b = slope[:, len(moved):].transpose(0, 2, 1).copy()
    return xs, a, b


class NonlinearReplanner:
    """The MPC's soft problem on the belief's nonlinear model linearised along a plan (module
    docstring). One per controller; it keeps one DAQP workspace and one interior point of the horizon's size."""

    def __init__(self, params: VehicleParams, config: ControllerConfig, limits: ConstraintSet,
                 timer: Callable[[], float]) -> None:
        self._params = params
        self._dt_s = float(config.dt_s)
        self._horizon = horizon = int(config.horizon)
        self._h, self._h_limit = limits.h, limits.h_limit
        self._limit_stages = np.tile(limits.h_limit, horizon)
        self._u_limit_n = float(limits.u_limit_n)
        self._timer = timer
        self._n_h = n_h = limits.h.shape[0]
        self._q = np.asarray(config.q_diag, dtype=float)
        self._q_stages = np.tile(self._q, horizon - 1)
        self._r_weights = np.tile(np.asarray(config.r_diag, dtype=float), horizon)
        self._move_weight = float(config.move_weight)
        n_v = horizon * N_INPUTS
        self._diagonal = np.diag_indices(n_v)
        self._sense = np.zeros(n_v + horizon * n_h, dtype=np.int32)
        self._sense[n_v:] = _DAQP_SOFT
        self._qp: daqp.Model | None = None
        self._time_limit_s = -1.0
        self._soft_interior = SoftQp(n_v, horizon * n_h, RELAXED_ROW_WEIGHT, RELAXED_ROW_QUADRATIC, stages=horizon)

    def solve(self, x0: np.ndarray, u_plan_n: np.ndarray, target: Target, gamma: float,
              force_n: tuple[float, float], p_sqrt_t: np.ndarray, time_limit_s: float | None,
              start_s: float, last_input_n: np.ndarray | None = None) -> MpcSolution | None:
        """The plan from ``x0`` on the nonlinear model linearised along ``u_plan_n`` (N, 2), N,
        towards ``target`` under ``force_n`` (N), with the terminal weight ``P = L L'``
        (``p_sqrt_t = L'``); its status says what it gives up on its own prediction (the rows,
        the ellipsoid of size ``gamma``). None when the budget (``time_limit_s`` from
        ``start_s`` on the timer; None: no limit) leaves too little or DAQP does not solve. The
        first input's change from ``last_input_n`` (None: the target's trim input) is priced by
        the move weight, as in the MPC."""
        if time_limit_s is not None and time_limit_s - (self._timer() - start_s) < REPLAN_MIN_S:
            return None
        horizon, n, m, n_h = self._horizon, N_STATES, N_INPUTS, self._n_h
        n_v = horizon * m
        with np.errstate(over="ignore", invalid="ignore"):  # an absurd state overflows: nothing to solve
            xs, a, b = linearise_along(self._params, x0, u_plan_n, self._dt_s, force_n)
        if not (np.isfinite(xs).all() and np.isfinite(a).all() and np.isfinite(b).all()):
            return None
        # dx_{k+1} = A_k dx_k + B_k du_k, dx_0 = 0: s[k] maps du to dx_{k+1}.
        s = np.zeros((horizon, n, n_v))  # block lower-triangular: stage k depends on du_0..du_k
        s[0, :, :m] = b[0]
        for k in range(1, horizon):
            np.matmul(a[k], s[k - 1, :, :k * m], out=s[k, :, :k * m])
            s[k, :, k * m:(k + 1) * m] = b[k]
        e = xs[1:] - target.x_ref  # the rollout's deviation from the target, stages 1..N
        v = u_plan_n - target.u_ref
        stages = s[:-1].reshape((horizon - 1) * n, n_v)
        weighted_t = (stages * self._q_stages[:, None]).T  # S' Q over stages 1..N-1
        terminal = p_sqrt_t @ s[-1]  # L' S_N
        hessian = weighted_t @ stages + terminal.T @ terminal
        hessian[self._diagonal] += self._r_weights
        f = (weighted_t @ e[:-1].ravel() + terminal.T @ (p_sqrt_t @ e[-1]) + self._r_weights * v.ravel())
        last = target.u_ref if last_input_n is None else last_input_n
        if self._move_weight > 0.0:  # 0.5 w |u_0 - last|^2, u_0 = u_plan_0 + du_0
            hessian[:m, :m] += self._move_weight * np.eye(m)
            f[:m] += self._move_weight * (u_plan_n[0] - last)
        rows = np.matmul(self._h, s).reshape(horizon * n_h, n_v)  # H dx_{k+1}
        at_rollout = (xs[1:] @ self._h.T).ravel()
        upper = np.concatenate(((self._u_limit_n - u_plan_n).ravel(), self._limit_stages - at_rollout))
        lower = np.concatenate(((-self._u_limit_n - u_plan_n).ravel(), -self._limit_stages - at_rollout))
        du, iterations = self._solve_qp(0.5 * (hessian + hessian.T), f, rows, upper, lower,
                                        time_limit_s, start_s)
        if du is None or not np.all(np.isfinite(du)):
            return None
        u_new = np.clip(u_plan_n + du.reshape(horizon, m), -self._u_limit_n, self._u_limit_n)
        du = (u_new - u_plan_n).ravel()
        x_plan = np.empty((horizon + 1, n))
        x_plan[0] = x0
        x_plan[1:] = xs[1:] + (s @ du)
        violation = np.maximum(np.abs(x_plan[1:] @ self._h.T) - self._h_limit, 0.0)
        rows_met = violation.max() <= STATE_TOLERANCE
        r = p_sqrt_t @ (x_plan[-1] - target.x_ref)
        terminal_value = float(r @ r)
        inside = terminal_value <= gamma * (1.0 + TERMINAL_REL_TOLERANCE) + TERMINAL_ABS_FLOOR
        status: MpcStatus
        relaxed: Relaxed | None
        if rows_met:
            status, relaxed = ((MpcStatus.SOLVED, None) if inside
                               else (MpcStatus.TERMINAL_SET_RELAXED, Relaxed.TERMINAL_SET))
        else:
            status = (MpcStatus.STATE_LIMITS_RELAXED if inside
                      else MpcStatus.STATE_LIMITS_AND_TERMINAL_SET_RELAXED)
            relaxed = Relaxed.STATE_LIMITS
        return MpcSolution(True, Source.QP_NONLINEAR, status, relaxed, x_plan, u_new, False, iterations,
                           self._cost(x_plan, u_new, target, terminal_value, violation, last))

    def _solve_qp(self, hessian: np.ndarray, f: np.ndarray, rows: np.ndarray, upper: np.ndarray,
                  lower: np.ndarray, time_limit_s: float | None, start_s: float) -> tuple[np.ndarray | None, int]:
        """The soft QP's optimum (None if not solved within the budget) and its iterations: the
        interior point where the interval proof puts INTERIOR_POINT_ROWS rows or more out of
        reach, as in the MPC's path 4, else DAQP."""
        n_v = f.size
        mid, half = 0.5 * (upper[:n_v] + lower[:n_v]), 0.5 * (upper[:n_v] - lower[:n_v])
        out = interval_out_of_reach(rows @ mid, np.abs(rows) @ half, lower[n_v:], upper[n_v:])
        if np.count_nonzero(out) >= INTERIOR_POINT_ROWS:
            deadline_s = None if time_limit_s is None else start_s + time_limit_s - INTERIOR_POINT_KEEP_S
            soft = self._soft_interior.solve(hessian, f, rows, lower, upper, deadline_s, self._timer)
            return (soft.v if soft.status is SoftQpStatus.OPTIMAL else None), soft.steps
        limit_s = 0.0 if time_limit_s is None else time_limit_s - (self._timer() - start_s) - REPLAN_KEEP_S
        if time_limit_s is not None and limit_s <= 0.0:
            return None, 0
        sense = self._sense.copy()  # cold: the relaxed plan's working set measured no better
        if self._qp is None:
            self._qp = daqp.Model()
            self._qp.setup(hessian, f, rows, upper, lower, sense)
            price_soft_rows(self._qp, upper.size)
        else:
            self._qp.update(H=hessian, f=f, A=rows, bupper=upper, blower=lower, sense=sense)
        if limit_s != self._time_limit_s:
            self._qp.settings = {"time_limit": limit_s, "iter_limit": _QP_ITER_LIMIT}
            self._time_limit_s = limit_s
        du, _, flag, info = self._qp.solve()
        return (du if int(flag) in (_DAQP_OPTIMAL, _DAQP_SOFT_OPTIMAL) else None), int(info["iterations"])

    def _cost(self, x_plan: np.ndarray, u_plan_n: np.ndarray, target: Target, terminal_value: float,
              violation: np.ndarray, last_input_n: np.ndarray) -> float:
        """The soft problem's objective of the plan on its own prediction (``terminal_value``
        ``e_N'P e_N``, ``violation`` of each state row at stages 1..N, the first move from
        ``last_input_n``)."""
        e = x_plan - target.x_ref
        v = (u_plan_n - target.u_ref).ravel()
        move = u_plan_n[0] - last_input_n
        return (0.5 * (float(np.sum(self._q * e[:-1] * e[:-1])) + float(self._r_weights @ (v * v))
                       + terminal_value + self._move_weight * float(move @ move)) + soft_penalty(violation))
