"""The autopilot's tunable parameters as the MAVLink parameter protocol sees them.

Each parameter maps to one field (or one element of a tuple field) of
:class:`autopilot.params.ControllerConfig`, and declares a unit, a minimum and a maximum,
as PX4's parameters do. :func:`apply` range-checks a new value and returns a new, validated
config; a refused value raises :class:`ParamRefused` naming the limit, and leaves nothing
changed. Values travel as MAVLink REAL32 (``MAV_PARAM_TYPE_REAL32``), the horizon included.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from autopilot.errors import TetheredError
from autopilot.params import ControllerConfig, ParameterError

__all__ = ["PARAMS", "ParamRefused", "ParamSpec", "apply", "read", "spec"]


class ParamRefused(TetheredError, ValueError):
    """A parameter name is unknown or its value is outside the declared range."""


@dataclass(frozen=True)
class ParamSpec:
    name: str  # MAVLink param_id, at most 16 characters
    field: str  # ControllerConfig field
    index: int | None  # element of a tuple field, else None
    unit: str
    minimum: float
    maximum: float
    scale: float = 1.0  # param value = field value * scale (e.g. seconds shown as ms)
    integer: bool = False
    description: str = ""


_STATE_NAMES = ("X", "Y", "PSI", "THETA", "VX", "VY", "PSI_DOT", "THETA_DOT")

PARAMS: tuple[ParamSpec, ...] = (
    *(ParamSpec(f"MPC_Q_{n}", "q_diag", i, "1", 0.0, 1e4, description=f"state weight on {n.lower()}")
      for i, n in enumerate(_STATE_NAMES)),
    ParamSpec("MPC_R_U1", "r_diag", 0, "1/N^2", 1e-4, 1e3, description="input weight on u1"),
    ParamSpec("MPC_R_U2", "r_diag", 1, "1/N^2", 1e-4, 1e3, description="input weight on u2"),
    ParamSpec("MPC_R_MOVE", "move_weight", None, "1/N^2", 0.0, 1e3,
              description="weight of the first input's change from the command in force (0: off)"),
    ParamSpec("MPC_HORIZON", "horizon", None, "steps", 5, 100, integer=True, description="prediction horizon N"),
    ParamSpec("MPC_DIST_ALPHA", "filter_coefficient", None, "1", 0.0, 0.99,
              description="filter coefficient alpha_d of the paper's state disturbance estimate"),
    ParamSpec("MPC_KF_VEL_NOISE", "velocity_noise_m_s", None, "m/s", 1e-4, 1.0,
              description="velocity noise the force estimate's Kalman filter assumes"),
    ParamSpec("MPC_KF_F_DRIFT", "force_drift_n2_s", None, "N^2/s", 0.0, 100.0,
              description="random-walk intensity of the external force in that filter"),
    ParamSpec("MPC_DEADLINE_MS", "deadline_s", None, "ms", 1.0, 90.0, scale=1e3,
              description="release-to-command deadline"),
    ParamSpec("MPC_LIM_STATE", "state_limit", None, "m, m/s, rad/s", 0.5, 10.0,
              description="box limit of every state without its own limit"),
    ParamSpec("MPC_LIM_PSI_DEG", "psi_limit_rad", None, "deg", 1.0, 45.0, scale=180.0 / math.pi,
              description="body tilt limit |psi|"),
    ParamSpec("MPC_LIM_REL_DEG", "relative_angle_limit_rad", None, "deg", 1.0, 45.0, scale=180.0 / math.pi,
              description="body-to-load angle limit |psi - theta|"),
    ParamSpec("MPC_LIM_PSID_DEG", "tilt_rate_limit_rad_s", None, "deg/s", 5.0, 573.0, scale=180.0 / math.pi,
              description="body tilt rate limit |psi_dot| (MPC_LIM_STATE bounds it too)"),
    ParamSpec("MPC_LIM_U_N", "input_limit_n", None, "N", 6.0, 20.0,
              description="thruster limit used by the MPC (at most the vehicle's)"),
)
_BY_NAME = {p.name: p for p in PARAMS}


def spec(name: str) -> ParamSpec:
    try:
        return _BY_NAME[name]
    except KeyError:
        raise ParamRefused(f"unknown parameter {name!r}") from None


def read(config: ControllerConfig, name: str) -> float:
    """The parameter's current value, in its declared unit."""
    p = spec(name)
    value = getattr(config, p.field)
    if p.index is not None:
        value = value[p.index]
    return float(value) * p.scale


def apply(config: ControllerConfig, name: str, value: float) -> ControllerConfig:
    """A new config with parameter ``name`` set to ``value`` (its unit); raises ParamRefused."""
    p = spec(name)
    if not math.isfinite(value):
        raise ParamRefused(f"{name} = {value} is not a finite number")
    if not p.minimum <= value <= p.maximum:
        raise ParamRefused(f"{name} = {value:g} {p.unit} is outside [{p.minimum:g}, {p.maximum:g}] {p.unit}")
    if p.integer:
        if value != round(value):
            raise ParamRefused(f"{name} = {value:g} must be a whole number")
        field_value: object = int(round(value))
    else:
        field_value = value / p.scale
    if p.index is not None:
        items = list(getattr(config, p.field))
        items[p.index] = field_value
        field_value = tuple(items)
    try:
        return config.with_changes(**{p.field: field_value})
    except ParameterError as exc:
        raise ParamRefused(f"{name} = {value:g} {p.unit}: {exc}") from exc
