"""What the loop publishes and logs each cycle, as pure functions of what the cycle decided.

Zenoh topics (``tethered/<id>/<topic>``, JSON with units in the field names) and the flight
log's rows are built here, so the process, the tests and an in-process closed loop all
publish the same thing. They are built JSON-ready (arrays as lists, ``tolist`` once per
array, scalars as Python floats), so the encoder (:func:`autopilot.wire.zenoh_keys.to_json`,
the flight log's writer) needs one pass and no per-field recursion; it still turns a
non-finite value into null.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from autopilot.core.controller import StepResult
from autopilot.loop.deadline import CycleRecord
from autopilot.wire.sim_link import StateUnit

__all__ = ["cycle_payload", "d_hat_payload", "log_row", "plan_payload", "state_payload", "target_payload"]


def state_payload(unit: StateUnit, result: StepResult, mode: str, stale: bool) -> dict[str, Any]:
    s = unit.state
    return {"time_s": unit.time_s, "x_m": float(s[0]), "y_m": float(s[1]), "psi_rad": float(s[2]),
            "theta_rad": float(s[3]), "vx_m_s": float(s[4]), "vy_m_s": float(s[5]),
            "psi_dot_rad_s": float(s[6]), "theta_dot_rad_s": float(s[7]), "u_n": result.u_n.tolist(), "mode": mode,
            "stale": stale}


def d_hat_payload(unit: StateUnit, result: StepResult) -> dict[str, Any]:
    return {"time_s": unit.time_s, "d_hat": result.d_hat.tolist()}


def plan_payload(unit: StateUnit, result: StepResult, period_s: float) -> dict[str, Any]:
    return {"time_s": unit.time_s, "dt_s": period_s, "x_plan": result.x_plan.tolist(),
            "u_plan_n": result.u_plan.tolist(), "cost": float(result.cost)}


def cycle_payload(unit: StateUnit, rec: CycleRecord, result: StepResult) -> dict[str, Any]:
    return {"time_s": unit.time_s, "release_jitter_ms": rec.release_jitter_s * 1e3,
            "state_age_ms": rec.state_age_s * 1e3, "loop_delay_ms": rec.loop_delay_s * 1e3,
            "estimator_ms": rec.estimator_s * 1e3, "ots_ms": rec.ots_s * 1e3, "mpc_ms": rec.mpc_s * 1e3,
            "compute_ms": rec.compute_s * 1e3, "response_ms": rec.response_s * 1e3, "iterations": rec.iterations,
            "status": rec.solver_status, "source": rec.source, "fallback": rec.fallback,
            "terminal_active": bool(result.terminal_active), "gamma": float(result.gamma),
            "target_status": result.target_status, "design_tilt_rad": float(result.design_tilt_rad)}


def target_payload(reference_m: tuple[float, float], target: tuple[np.ndarray, np.ndarray], gamma: float,
                   mode: str) -> dict[str, Any]:
    x_ref, u_ref = target
    return {"reference_x_m": reference_m[0], "reference_y_m": reference_m[1], "x_ref": x_ref.tolist(),
            "u_ref_n": u_ref.tolist(), "gamma": float(gamma), "mode": mode}


def log_row(unit: StateUnit, rec: CycleRecord, result: StepResult, reference_m: tuple[float, float],
            deadline_s: float, mode: str, stale: bool) -> dict[str, Any]:
    """One flight-log row (:mod:`autopilot.links.flight_log`)."""
    return {
        "time_s": unit.time_s, "state": unit.state.tolist(), "reference_m": list(reference_m),
        "x_ref": result.x_ref.tolist(), "u_ref_n": result.u_ref.tolist(), "d_hat": result.d_hat.tolist(),
        "u_n": result.u_n.tolist(), "cost": float(result.cost), "gamma": float(result.gamma),
        "terminal_active": bool(result.terminal_active),
        "estimator_ms": rec.estimator_s * 1e3, "ots_ms": rec.ots_s * 1e3, "mpc_ms": rec.mpc_s * 1e3,
        "compute_ms": rec.compute_s * 1e3, "response_ms": rec.response_s * 1e3,
        "loop_delay_ms": rec.loop_delay_s * 1e3, "deadline_ms": deadline_s * 1e3,
        "source": rec.source, "fallback": rec.fallback, "status": rec.solver_status, "mode": mode, "stale": stale}
