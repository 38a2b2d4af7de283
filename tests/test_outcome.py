"""Source, status and fallback are enums from the MPC to the report, and the wire carries their texts.

Each solve path is driven through :meth:`Controller.step` (or ``coast``); what it reports is
checked against the path set up, as members of the enums, then filed in the timing monitor,
encoded as the Zenoh payloads are and rendered as the report: the texts are today's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import clarabel
import numpy as np
import pytest
from rich.console import Console

from autopilot.core import mpc
from autopilot.core.controller import Controller, StepResult
from autopilot.core.fault_injection import FaultPlan
from autopilot.core.model import constraint_set
from autopilot.core.outcome import Fallback, MpcStatus, Source
from autopilot.loop.deadline import CycleRecord, TimingMonitor
from autopilot.loop.payloads import cycle_payload
from autopilot.params import ControllerConfig, VehicleParams
from autopilot.ui.report_view import render_report
from autopilot.wire.sim_link import StateUnit
from autopilot.wire.zenoh_keys import to_json

TRUTH = VehicleParams()
CFG = ControllerConfig()
UNGOVERNED = CFG.with_changes(governor_distance_m=0.0)  # steps the LQR law cannot fly
MPC_ONLY = CFG.with_changes(nonlinear_replan=False)  # the MPC's own relaxed plans, flown as they are
UNGOVERNED_MPC_ONLY = UNGOVERNED.with_changes(nonlinear_replan=False)


def _state(**values: float) -> np.ndarray:
    names = ("x", "y", "psi", "theta", "vx", "vy", "psi_dot", "theta_dot")
    return np.array([values.get(name, 0.0) for name in names])


def _unconstrained() -> StepResult:
    return Controller(TRUTH, CFG).step(np.zeros(8))


def _qp() -> StepResult:
    ctl = Controller(TRUTH, UNGOVERNED)
    ctl.set_reference((5.0, 5.0))
    return ctl.step(_state(x=-7.0, y=-7.0))


def _socp() -> StepResult:
    ctl = Controller(TRUTH, UNGOVERNED)
    ctl.set_reference((9.0, 9.0))
    return ctl.step(_state(x=-9.0, y=-9.0))  # the QP's plan ends outside the ellipsoid


def _state_limits_relaxed() -> StepResult:
    return Controller(TRUTH, MPC_ONLY).step(_state(theta=-0.9))  # psi - theta = 0.9 rad > pi/6


def _replanned() -> StepResult:
    return Controller(TRUTH, CFG).step(_state(theta=-0.9))  # the same, made again on the nonlinear model


def _terminal_set_relaxed() -> StepResult:
    ctl = Controller(TRUTH, UNGOVERNED_MPC_ONLY)
    ctl.set_reference((9.0, -9.0))
    return ctl.step(_state(x=-7.0, y=-7.0, vx=-2.0, vy=-2.0))


def _both_relaxed() -> StepResult:
    ctl = Controller(TRUTH, UNGOVERNED_MPC_ONLY)
    ctl.set_reference((3.3, 2.7))
    return ctl.step(np.array([-9.0, -7.0, 0.2, 0.2, 1.4, -1.4, 2.0, 2.0]))


def _time_limit() -> StepResult:
    ctl = Controller(TRUTH, UNGOVERNED)
    ctl.set_reference((5.0, 5.0))
    return ctl.step(_state(x=-9.0, y=-9.0), time_limit_s=0.0)


def _unrecoverable() -> StepResult:
    return Controller(TRUTH, CFG).step(_state(y=500.0, vy=50.0))  # the thrust cannot bring y back


def _injected_fault() -> StepResult:
    return Controller(TRUTH, CFG, fault_plan=FaultPlan.from_cycles([0])).step(np.zeros(8))


def _coast() -> StepResult:
    return Controller(TRUTH, CFG).coast()


def _non_finite_state() -> StepResult:
    return Controller(TRUTH, CFG).step(_state(psi=math.nan))


# Each path, what it must report (source, status, fallback), and the wire texts of the latter two.
PATHS: dict[str, tuple[Callable[[], StepResult], Source, MpcStatus, Fallback | MpcStatus | None, str, str | None]] = {
    "unconstrained": (_unconstrained, Source.LQR_UNCONSTRAINED, MpcStatus.SOLVED, None, "solved", None),
    "qp": (_qp, Source.QP, MpcStatus.SOLVED, None, "solved", None),
    "socp": (_socp, Source.SOCP, MpcStatus.SOLVED, None, "solved", None),
    "state_limits_relaxed": (_state_limits_relaxed, Source.QP_RELAXED, MpcStatus.STATE_LIMITS_RELAXED,
                             Fallback.RELAXED_STATE_LIMITS, "infeasible: state limits relaxed",
                             "relaxed_state_limits"),
    "replanned": (_replanned, Source.QP_NONLINEAR, MpcStatus.STATE_LIMITS_RELAXED, Fallback.RELAXED_STATE_LIMITS,
                  "infeasible: state limits relaxed", "relaxed_state_limits"),
    "terminal_set_relaxed": (_terminal_set_relaxed, Source.QP_RELAXED, MpcStatus.TERMINAL_SET_RELAXED,
                             Fallback.RELAXED_TERMINAL_SET, "infeasible: terminal set relaxed",
                             "relaxed_terminal_set"),
    "both_relaxed": (_both_relaxed, Source.QP_RELAXED, MpcStatus.STATE_LIMITS_AND_TERMINAL_SET_RELAXED,
                     Fallback.RELAXED_STATE_LIMITS, "infeasible: state limits and terminal set relaxed",
                     "relaxed_state_limits"),
    "time_limit": (_time_limit, Source.LQR_FALLBACK, MpcStatus.TIME_LIMIT_REACHED, MpcStatus.TIME_LIMIT_REACHED,
                   "time_limit_reached", "time_limit_reached"),
    "unrecoverable": (_unrecoverable, Source.LQR_FALLBACK, MpcStatus.UNRECOVERABLE_Y, MpcStatus.UNRECOVERABLE_Y,
                      "unrecoverable: y", "unrecoverable: y"),
    "injected_fault": (_injected_fault, Source.LQR_FALLBACK, MpcStatus.INJECTED_FAULT, MpcStatus.INJECTED_FAULT,
                       "injected_fault", "injected_fault"),
    "coast": (_coast, Source.COAST_TRIM, MpcStatus.NO_STATE, MpcStatus.NO_STATE, "no_state", "no_state"),
    "non_finite_state": (_non_finite_state, Source.COAST_TRIM, MpcStatus.NON_FINITE_STATE,
                         MpcStatus.NON_FINITE_STATE, "non_finite_state", "non_finite_state"),
}


@pytest.fixture(scope="module")
def results() -> dict[str, StepResult]:
    return {name: path[0]() for name, path in PATHS.items()}


@pytest.mark.parametrize("name", list(PATHS))
def test_each_path_reports_members_of_the_enums(results: dict[str, StepResult], name: str) -> None:
    _, source, status, fallback, status_text, fallback_text = PATHS[name]
    result = results[name]
    assert type(result.source) is Source and result.source is source, result.source
    assert type(result.status) is MpcStatus and result.status is status, result.status
    assert result.fallback is fallback, result.fallback
    assert str(result.status) == status_text and (fallback_text is None or str(result.fallback) == fallback_text)
    assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= CFG.input_limit_n)


def test_the_report_and_the_payloads_carry_the_texts(results: dict[str, StepResult]) -> None:
    monitor = TimingMonitor(period_s=0.1, deadline_s=CFG.deadline_s)
    payloads = []
    for name, result in results.items():
        rec = CycleRecord(release_jitter_s=0.0, state_age_s=0.0, estimator_s=result.estimator_s,
                          ots_s=result.ots_s, mpc_s=result.mpc_s, compute_s=result.total_s,
                          response_s=result.total_s, iterations=result.iterations,
                          solver_status=result.status, source=result.source, fallback=result.fallback)
        monitor.record(rec)
        payloads.append((name, json.loads(to_json(cycle_payload(StateUnit(0, np.zeros(8)), rec, result)))))
    for name, payload in payloads:
        _, source, _, _, status_text, fallback_text = PATHS[name]
        assert (payload["source"], payload["status"], payload["fallback"]) == (str(source), status_text,
                                                                                fallback_text)
    report = json.loads(to_json(monitor.report()))
    statuses = [PATHS[name][4] for name in PATHS]
    fallbacks = [PATHS[name][5] for name in PATHS if PATHS[name][5] is not None]
    assert report["solver_status"] == {text: statuses.count(text) for text in statuses}
    assert report["fallbacks"] == {text: fallbacks.count(text) for text in fallbacks}
    assert report["fallback_cycles"] == len(fallbacks)
    console = Console(record=True, width=400)
    console.print(render_report(report))
    shown = console.export_text()
    fallback_line = next(line for line in shown.splitlines() if line.strip().startswith("fallbacks"))
    status_line = next(line for line in shown.splitlines() if line.strip().startswith("solver status"))
    for text in set(fallbacks):
        assert f"{text} {fallbacks.count(text)}" in fallback_line, (text, fallback_line)
    for text in set(statuses):
        assert f"{text} {statuses.count(text)}" in status_line, (text, status_line)


def test_every_solver_code_has_a_status() -> None:
    """Clarabel's statuses and DAQP's exit flags each map to one member (or go on to another stage)."""
    for name in dir(clarabel.SolverStatus):
        if name.startswith("_"):
            continue
        code = getattr(clarabel.SolverStatus, name)
        handled = (code in mpc._CLARABEL_OK) + (code in mpc._CLARABEL_INFEASIBLE) + (code in mpc._CLARABEL_FAILURES)
        assert handled == 1, name
    assert set(mpc._CLARABEL_FAILURES.values()) == {s for s in MpcStatus if s.startswith("socp_")} - {
        MpcStatus.SOCP_UNKNOWN_STATUS, MpcStatus.SOCP_NON_FINITE_SOLUTION, MpcStatus.SOCP_STATE_LIMIT_VIOLATED,
        MpcStatus.SOCP_OUTSIDE_TERMINAL_SET}
    for flag in range(-8, 0):
        if flag != mpc._DAQP_TIME_LIMIT:
            assert isinstance(mpc._QP_RELAXED_FAILURES[flag], MpcStatus)
            assert flag == mpc._DAQP_INFEASIBLE or isinstance(mpc._QP_FAILURES[flag], MpcStatus)
    rows = constraint_set(CFG).names
    assert {MpcStatus(f"unrecoverable: {row}") for row in rows} == {s for s in MpcStatus
                                                                  if s.startswith("unrecoverable: ")}
