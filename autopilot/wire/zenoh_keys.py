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

Payloads are JSON objects with units in the field names (``x_m``, ``solve_time_ms``).

By default the autopilot's session is a Zenoh *router* listening on
``tcp/127.0.0.1:<7447 + instance>``; the other programs are *peers* that connect to it and
listen on an ephemeral loopback port of their own, so that the peers can also reach each
other (the simulator's ``truth`` reaches a monitor) whichever program starts first.
Multicast scouting is off, so nothing leaves the host. A Zenoh JSON5 config file (``--zenoh-config``) replaces those
defaults wholesale, which is how telemetry joins routers on other hosts, with TLS or
access control as the file says.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["KEY_PREFIX", "ZENOH_BASE_PORT", "default_endpoint", "key", "to_json"]

KEY_PREFIX = "tethered"
ZENOH_BASE_PORT = 7447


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
            value = np.where(np.isfinite(value), value, None)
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


def to_json(payload: Mapping[str, Any]) -> str:
    """Strict JSON (no NaN) of a payload that may hold numpy arrays."""
    return json.dumps(_clean(payload), allow_nan=False, separators=(",", ":"))
