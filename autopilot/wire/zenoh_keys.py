"""Zenoh key expressions and payload encoding shared by the three programs (no session here).

Key expressions live under ``tethered/<system_id>/``:

========================  ==========================================================
``state``                 the state the autopilot used this cycle (autopilot, 10 Hz)
``truth``                 the simulator's ground-truth state (vehicle-sim)
``target``                active reference, target state and input, gamma
``d_hat``                 the disturbance estimate
``plan``                  predicted state and input sequence
``cycle``                 per-cycle timing (autopilot, 10 Hz)
``timing``                the deadline report (autopilot, 1 Hz)
``events``                one-line events: target accepted/refused, stale state, misses
``alive/<program>``       liveliness tokens (``autopilot``, ``vehicle-sim``, ``gcs-<pid>``)
========================  ==========================================================

Payloads are JSON objects with units in the field names (``x_m``, ``solve_time_ms``);
:data:`SCHEMAS` gives each topic's JSON schema (what MCAP recordings and the Foxglove view
declare).

By default the autopilot's session is a Zenoh *router* listening on
``tcp/127.0.0.1:<7447 + instance>``; the other programs are *peers* that connect to it and
listen on an ephemeral loopback port of their own, so that the peers can also reach each
other (the simulator's ``truth`` reaches a monitor) whichever program starts first.
Multicast scouting is off, so nothing leaves the host. A Zenoh JSON5 config file (``--zenoh-config``) replaces those
defaults wholesale, which is how telemetry joins routers on other hosts, with TLS or
access control as the file says.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import orjson

__all__ = ["KEY_PREFIX", "SCHEMAS", "ZENOH_BASE_PORT", "default_endpoint", "key", "to_json", "to_json_bytes"]

KEY_PREFIX = "tethered"
ZENOH_BASE_PORT = 7447
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def key(system_id: int, topic: str) -> str:
    """The key expression of ``topic`` for vehicle ``system_id``."""
    return f"{KEY_PREFIX}/{system_id}/{topic}"


def default_endpoint(instance: int = 0) -> str:
    """The autopilot's loopback Zenoh endpoint for vehicle instance ``instance``."""
    return f"tcp/127.0.0.1:{ZENOH_BASE_PORT + instance}"


def _clean(value: Any) -> Any:
    """Make ``value`` JSON-safe: numpy to lists, non-finite floats to None."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            value = value.astype(object)
            value[~np.isfinite(value.astype(float))] = None
        return value.tolist()  # finite floats need no further cleaning
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _encode_numpy(value: Any) -> Any:
    """The encoder's hook for what it does not take natively (a non-contiguous array, say)."""
    if isinstance(value, (np.ndarray, np.generic)):
        return _clean(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def to_json_bytes(payload: Mapping[str, Any]) -> bytes:
    """Strict JSON (non-finite numbers become null) of a payload that may hold numpy arrays, as UTF-8.

    Encoded by orjson in one pass (numpy arrays natively); on this project's telemetry it is
    8x (a state) to 70x (a plan) faster than the standard library's encoder.
    """
    return orjson.dumps(payload, default=_encode_numpy, option=_ORJSON_OPTIONS)


def to_json(payload: Mapping[str, Any]) -> str:
    """:func:`to_json_bytes` as text."""
    return to_json_bytes(payload).decode()


_NUMBER: dict[str, Any] = {"type": ["number", "null"]}  # non-finite values are written as null
_VECTOR: dict[str, Any] = {"type": "array", "items": _NUMBER}
_MATRIX: dict[str, Any] = {"type": "array", "items": _VECTOR}
_TEXT: dict[str, Any] = {"type": "string"}
_FLAG: dict[str, Any] = {"type": "boolean"}
_STATE_FIELDS = ("time_s", "x_m", "y_m", "psi_rad", "theta_rad", "vx_m_s", "vy_m_s", "psi_dot_rad_s",
                 "theta_dot_rad_s")


def _object(title: str, properties: Mapping[str, dict[str, Any]], open_ended: bool = False) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": dict(properties), "required": list(properties), "additionalProperties": open_ended}


SCHEMAS: dict[str, dict[str, Any]] = {
    "state": _object("tethered.State", {**{n: _NUMBER for n in _STATE_FIELDS}, "u_n": _VECTOR, "mode": _TEXT,
                                        "stale": _FLAG}),
    "truth": _object("tethered.Truth", {**{n: _NUMBER for n in _STATE_FIELDS}, **{n: _NUMBER for n in (
        "load_x_m", "load_y_m", "u1_n", "u2_n", "fx_n", "fy_n")}, "failsafe": _FLAG}),
    "target": _object("tethered.Target", {"reference_x_m": _NUMBER, "reference_y_m": _NUMBER, "x_ref": _VECTOR,
                                          "u_ref_n": _VECTOR, "gamma": _NUMBER, "mode": _TEXT}),
    "d_hat": _object("tethered.DisturbanceEstimate", {"time_s": _NUMBER, "d_hat": _VECTOR}),
    "plan": _object("tethered.Plan", {"time_s": _NUMBER, "dt_s": _NUMBER, "x_plan": _MATRIX, "u_plan_n": _MATRIX,
                                      "cost": _NUMBER}),
    "cycle": _object("tethered.Cycle", {
        **{n: _NUMBER for n in ("time_s", "release_jitter_ms", "state_age_ms", "loop_delay_ms", "estimator_ms",
                                "ots_ms", "mpc_ms", "compute_ms", "response_ms")},
        "iterations": {"type": ["integer", "null"]}, "status": _TEXT, "source": _TEXT,
        "fallback": {"type": ["string", "null"]}, "terminal_active": _FLAG, "gamma": _NUMBER,
        "target_status": _TEXT, "design_tilt_rad": _NUMBER}),
    "timing": _object("tethered.TimingReport", {"cycles": {"type": "integer"}, "period_ms": _NUMBER,
                                                "deadline_ms": _NUMBER, "misses": {"type": "integer"}},
                      open_ended=True),
    "events": _object("tethered.Event", {"time_s": _NUMBER, "severity": {"type": "integer"}, "text": _TEXT}),
}
