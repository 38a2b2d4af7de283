"""How a control cycle ended, as closed sets: the input's source, the MPC status, the fallback.

Each is a ``StrEnum`` whose values are exactly the texts the flight log, the Zenoh
payloads, MCAP and STATUSTEXT carry, so the wire and the report see strings and the code
sees members, from the MPC to the report, with nothing converted on the way. A solver's
own code (DAQP's exit flag, Clarabel's status, the row out of reach) is part of the
member, so a status is one value and the set of statuses is listed here in full.
"""

from __future__ import annotations

from enum import StrEnum
from typing import TypeAlias

__all__ = ["Fallback", "FallbackKind", "MpcStatus", "Relaxed", "Source"]


class Source(StrEnum):
    """Which path produced the applied input."""

    LQR_UNCONSTRAINED = "lqr_unconstrained"
    QP = "qp"
    SOCP = "socp"
    QP_RELAXED = "qp_relaxed"
    QP_NONLINEAR = "qp_nonlinear"  # a qp_relaxed plan made again on the nonlinear model (core/replan.py)
    PREVIOUS_PLAN = "previous_plan"
    LQR_FALLBACK = "lqr_fallback"
    COAST_PLAN = "coast_plan"
    COAST_TRIM = "coast_trim"


class Relaxed(StrEnum):
    """What a ``qp_relaxed`` solution gave up: it breaks only that."""

    STATE_LIMITS = "state_limits"
    TERMINAL_SET = "terminal_set"


class MpcStatus(StrEnum):
    """How the cycle's MPC solve ended, or why none ran.

    The first four come with a usable solution; every other one with an unusable one
    (the controller then applies its safe command and reports the status as the fallback).
    """

    # A usable solution.
    SOLVED = "solved"
    STATE_LIMITS_RELAXED = "infeasible: state limits relaxed"
    STATE_LIMITS_AND_TERMINAL_SET_RELAXED = "infeasible: state limits and terminal set relaxed"
    TERMINAL_SET_RELAXED = "infeasible: terminal set relaxed"
    # The shared budget was spent before a stage could finish or start.
    TIME_LIMIT_REACHED = "time_limit_reached"
    # A state row out of reach at every stage of the horizon (interval proof): no QP is solved.
    UNRECOVERABLE_X = "unrecoverable: x"
    UNRECOVERABLE_Y = "unrecoverable: y"
    UNRECOVERABLE_PSI = "unrecoverable: psi"
    UNRECOVERABLE_THETA = "unrecoverable: theta"
    UNRECOVERABLE_VX = "unrecoverable: vx"
    UNRECOVERABLE_VY = "unrecoverable: vy"
    UNRECOVERABLE_PSI_DOT = "unrecoverable: psi_dot"
    UNRECOVERABLE_THETA_DOT = "unrecoverable: theta_dot"
    UNRECOVERABLE_PSI_MINUS_THETA = "unrecoverable: psi - theta"
    # The hard QP (DAQP exit flags -2, -3, -4, -5, -6, -8, any other), then our verification.
    QP_CYCLING = "qp_cycling"
    QP_UNBOUNDED = "qp_unbounded"
    QP_ITERATION_LIMIT = "qp_iteration_limit"
    QP_NONCONVEX = "qp_nonconvex"
    QP_OVERDETERMINED_INITIAL = "qp_overdetermined_initial"
    QP_UNSUPPORTED = "qp_unsupported"
    QP_UNKNOWN_EXIT = "qp_unknown_exit"
    QP_NON_FINITE_SOLUTION = "qp_non_finite_solution"
    QP_STATE_LIMIT_VIOLATED = "qp_state_limit_violated"
    # The soft QP (DAQP exit flags -1 .. -6, -8, any other), then our verification.
    QP_RELAXED_INFEASIBLE = "qp_relaxed_infeasible"
    QP_RELAXED_CYCLING = "qp_relaxed_cycling"
    QP_RELAXED_UNBOUNDED = "qp_relaxed_unbounded"
    QP_RELAXED_ITERATION_LIMIT = "qp_relaxed_iteration_limit"
    QP_RELAXED_NONCONVEX = "qp_relaxed_nonconvex"
    QP_RELAXED_OVERDETERMINED_INITIAL = "qp_relaxed_overdetermined_initial"
    QP_RELAXED_UNSUPPORTED = "qp_relaxed_unsupported"
    QP_RELAXED_UNKNOWN_EXIT = "qp_relaxed_unknown_exit"
    QP_RELAXED_NON_FINITE_SOLUTION = "qp_relaxed_non_finite_solution"
    # The soft QP by the interior point (far outside the box): its step guard, its factorisation.
    QP_RELAXED_NOT_CONVERGED = "qp_relaxed_not_converged"
    QP_RELAXED_NUMERICAL = "qp_relaxed_numerical"
    # The SOCP (Clarabel's statuses other than solved and primal infeasible), then our verification.
    SOCP_MAX_ITERATIONS = "socp_MaxIterations"
    SOCP_MAX_TIME = "socp_MaxTime"
    SOCP_NUMERICAL_ERROR = "socp_NumericalError"
    SOCP_INSUFFICIENT_PROGRESS = "socp_InsufficientProgress"
    SOCP_DUAL_INFEASIBLE = "socp_DualInfeasible"
    SOCP_ALMOST_DUAL_INFEASIBLE = "socp_AlmostDualInfeasible"
    SOCP_UNSOLVED = "socp_Unsolved"
    SOCP_CALLBACK_TERMINATED = "socp_CallbackTerminated"
    SOCP_UNKNOWN_STATUS = "socp_unknown_status"
    SOCP_NON_FINITE_SOLUTION = "socp_non_finite_solution"
    SOCP_STATE_LIMIT_VIOLATED = "socp_state_limit_violated"
    SOCP_OUTSIDE_TERMINAL_SET = "socp_outside_terminal_set"
    # The closed form did not hold and the caller asked for nothing more (it re-plans on the
    # nonlinear model, autopilot/core/replan.py).
    DEFERRED = "deferred"
    # The controller's, when the MPC did not run or was made to fail.
    INJECTED_FAULT = "injected_fault"
    NO_STATE = "no_state"
    NON_FINITE_STATE = "non_finite_state"


class Fallback(StrEnum):
    """A fallback that is not an MPC failure: a relaxed solution applied, or the last guard."""

    RELAXED_STATE_LIMITS = "relaxed_state_limits"
    RELAXED_TERMINAL_SET = "relaxed_terminal_set"
    NON_FINITE_COMMAND = "non_finite_command"  # hover thrust sent: everything else was non-finite

    @classmethod
    def relaxed(cls, what: Relaxed) -> Fallback:
        """The fallback of an applied ``qp_relaxed`` solution that gave up ``what``."""
        return cls.RELAXED_STATE_LIMITS if what is Relaxed.STATE_LIMITS else cls.RELAXED_TERMINAL_SET


# Why the cycle did not apply the MPC's optimal solution: a Fallback, or the status of the
# unusable solve whose safe command (previous plan, LQR law, coast) was applied instead.
FallbackKind: TypeAlias = Fallback | MpcStatus
