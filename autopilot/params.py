"""Physical parameters of the tethered-load vehicle, and the controller's configuration.

One parameter type serves both sides: the simulator's truth and the autopilot's belief
are two instances of :class:`VehicleParams`, so a test (or a user) can make them differ
on purpose. Both types are frozen, validated on construction and loadable from TOML:

.. code-block:: toml

    [vehicle]              # every key optional; paper defaults otherwise
    load_mass_kg = 0.15

    [controller]
    preset = "paper"       # optional: start from a named tuning (PRESETS), then override
    horizon = 40
    q_diag = [1, 1, 20, 20, 1, 1, 5, 5]

Unknown tables or keys are rejected with :class:`ParameterError`, never ignored.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from autopilot.errors import TetheredError

__all__ = [
    "DISTURBANCE_MODELS",
    "PRESETS",
    "STATE_NAMES",
    "ControllerConfig",
    "ParameterError",
    "VehicleParams",
    "controller_from_table",
    "from_mapping",
    "load_toml",
]


STATE_NAMES = ("x", "y", "psi", "theta", "vx", "vy", "psi_dot", "theta_dot")  # the state vector's order


class ParameterError(TetheredError, ValueError):
    """A parameter is unknown, of the wrong type, or outside its valid range."""


def _check_positive(name: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
        raise ParameterError(f"{name} = {value!r} must be a finite number > 0")


@dataclass(frozen=True)
class VehicleParams:
    """The planar drone with a suspended load (paper, appendix VI; defaults from design.md).

    Frame: x horizontal, y up. ``u1`` acts on the left arm (-x side), ``u2`` on the right.
    """

    drone_mass_kg: float = 1.0
    load_mass_kg: float = 0.1
    inertia_kg_m2: float = 0.8
    arm_length_m: float = 1.0  # centre to each rotor; rotor spacing is twice this
    tether_length_m: float = 1.5
    gravity_m_s2: float = 9.81
    thrust_limit_n: float = 20.0  # each thruster saturates at +-thrust_limit_n

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            _check_positive(f.name, getattr(self, f.name))

    @property
    def total_mass_kg(self) -> float:
        return self.drone_mass_kg + self.load_mass_kg

    @property
    def hover_thrust_n(self) -> float:
        """Thrust per thruster that holds the vehicle level and still (N)."""
        return self.total_mass_kg * self.gravity_m_s2 / 2.0

    def with_changes(self, **changes: float) -> VehicleParams:
        """A validated copy with some fields replaced (unknown names rejected)."""
        return from_mapping(VehicleParams, {**dataclasses.asdict(self), **changes})


@dataclass(frozen=True)
class ControllerConfig:
    """Tuning and limits of the MPC (paper section II; defaults from design.md).

    State order is ``[x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s,
    theta_dot_rad_s]``; inputs ``[u1_n, u2_n]``.
    """

    horizon: int = 40
    dt_s: float = 0.1
    q_diag: tuple[float, ...] = (1.0, 1.0, 20.0, 20.0, 1.0, 1.0, 5.0, 5.0)
    r_diag: tuple[float, ...] = (1.0, 1.0)  # the paper's 0.1 chattered at the tilt limit with a loop delay
    # Weight (1/N^2) of the first input's change from the command in force, 0.5 w |u_0 - u_prev|^2;
    # 0, the paper's cost: on the envelope it moved the bad flights rather than removing them, and
    # cost arrivals (docs/robustness.md, "Flights no tuning looked at, and a move weight").
    move_weight: float = 0.0
    state_limit: float = 10.0  # |x_i| <= state_limit for every state without its own limit
    psi_limit_rad: float = math.pi / 6.0  # |psi| <= psi_limit_rad
    relative_angle_limit_rad: float = math.pi / 6.0  # |psi - theta| <= this
    input_limit_n: float = 20.0  # |u_i| <= input_limit_n
    # |psi_dot| <= min(this, state_limit); the paper bounds every rate by state_limit (its
    # preset keeps that). docs/robustness.md measures this limit on the envelope.
    tilt_rate_limit_rad_s: float = 2.0
    filter_coefficient: float = 0.4  # the "state" estimate's filter alpha_d in [0, 1)
    # The "force" estimate's Kalman filter: velocity noise of the state units (the realistic
    # level, README) and the force's random-walk intensity, 2 sigma^2 / tau of the envelope's
    # strongest gust (0.5 N std, 2 s).
    velocity_noise_m_s: float = 0.02
    force_drift_n2_s: float = 0.25
    deadline_s: float = 0.020  # release-to-command bound of the 10 Hz loop
    # "force": the external force (N) from the nonlinear prediction, exact trim target;
    # "state": the paper's 8-dimensional residual of the linear model, linear target.
    disturbance_model: str = "force"
    governor_distance_m: float = 6.0  # MPC reference at most this far from the vehicle; 0: off
    angle_margin_rad: float = 0.035  # the MPC and the target keep both angle limits less this
    position_margin_m: float = 0.1  # ... and |x|, |y| within the state limit less this
    # With "force": the MPC's model, terminal set and safe law are linearised about the trims at
    # every this much tilt within the tilt limit, and each cycle flies the one nearest its target's
    # tilt (the controller's docstring); 0: the hover linearisation only, as the paper.
    tilt_schedule_step_rad: float = math.radians(2.0)
    # With "force": a plan the MPC relaxes is made again on the belief's nonlinear model,
    # linearised along it (one sequential-QP step, autopilot/core/replan.py); False: applied as it is.
    nonlinear_replan: bool = True

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and 1 <= self.horizon <= 500):
            raise ParameterError(f"horizon = {self.horizon!r} must be an integer in [1, 500]")
        for name in ("dt_s", "state_limit", "psi_limit_rad", "relative_angle_limit_rad",
                     "input_limit_n", "deadline_s", "velocity_noise_m_s", "tilt_rate_limit_rad_s"):
            _check_positive(name, getattr(self, name))
        if self.psi_limit_rad >= math.pi / 2 or self.relative_angle_limit_rad >= math.pi / 2:
            raise ParameterError("angle limits must be below pi/2 rad")
        if self.deadline_s >= self.dt_s:
            raise ParameterError(
                f"deadline_s = {self.deadline_s} must be below the period dt_s = {self.dt_s}"
            )
        if not (isinstance(self.governor_distance_m, (int, float))
                and math.isfinite(self.governor_distance_m) and self.governor_distance_m >= 0.0):
            raise ParameterError(f"governor_distance_m = {self.governor_distance_m!r} must be a "
                                 "finite number >= 0 (0 turns the governor off)")
        if not (isinstance(self.position_margin_m, (int, float)) and math.isfinite(self.position_margin_m)
                and 0.0 <= self.position_margin_m < self.state_limit):
            raise ParameterError(f"position_margin_m = {self.position_margin_m!r} must be >= 0 and below "
                                 f"state_limit = {self.state_limit!r}")
        if not (isinstance(self.angle_margin_rad, (int, float)) and math.isfinite(self.angle_margin_rad)
                and 0.0 <= self.angle_margin_rad < min(self.psi_limit_rad, self.relative_angle_limit_rad)):
            raise ParameterError(f"angle_margin_rad = {self.angle_margin_rad!r} must be >= 0 and below "
                                 "both angle limits")
        if not (isinstance(self.tilt_schedule_step_rad, (int, float)) and math.isfinite(self.tilt_schedule_step_rad)
                and 0.0 <= self.tilt_schedule_step_rad <= self.psi_limit_rad):
            raise ParameterError(f"tilt_schedule_step_rad = {self.tilt_schedule_step_rad!r} must be >= 0 (0: hover "
                                 f"only) and at most the tilt limit {self.psi_limit_rad:g} rad")
        if not isinstance(self.nonlinear_replan, bool):
            raise ParameterError(f"nonlinear_replan = {self.nonlinear_replan!r} must be true or false")
        if self.disturbance_model not in DISTURBANCE_MODELS:
            raise ParameterError(f"disturbance_model = {self.disturbance_model!r} must be one of "
                                 f"{', '.join(DISTURBANCE_MODELS)}")
        if not (isinstance(self.force_drift_n2_s, (int, float)) and math.isfinite(self.force_drift_n2_s)
                and self.force_drift_n2_s >= 0.0):
            raise ParameterError(f"force_drift_n2_s = {self.force_drift_n2_s!r} must be a finite number >= 0")
        if not (isinstance(self.move_weight, (int, float)) and math.isfinite(self.move_weight)
                and self.move_weight >= 0.0):
            raise ParameterError(f"move_weight = {self.move_weight!r} must be a finite number >= 0 (0: off)")
        if not (0.0 <= self.filter_coefficient < 1.0):
            raise ParameterError(
                f"filter_coefficient = {self.filter_coefficient!r} must lie in [0, 1)"
            )
        object.__setattr__(self, "q_diag", tuple(float(v) for v in self.q_diag))
        object.__setattr__(self, "r_diag", tuple(float(v) for v in self.r_diag))
        if len(self.q_diag) != 8 or not all(math.isfinite(v) and v >= 0 for v in self.q_diag):
            raise ParameterError(f"q_diag = {self.q_diag!r} must be 8 finite values >= 0")
        if len(self.r_diag) != 2 or not all(math.isfinite(v) and v > 0 for v in self.r_diag):
            raise ParameterError(f"r_diag = {self.r_diag!r} must be 2 finite values > 0")

    def with_changes(self, **changes: Any) -> ControllerConfig:
        """A validated copy with some fields replaced (unknown names rejected)."""
        return from_mapping(ControllerConfig, {**dataclasses.asdict(self), **changes})

    @classmethod
    def preset(cls, name: str, **changes: Any) -> ControllerConfig:
        """The named tuning (see ``PRESETS``) with some fields replaced."""
        if name not in PRESETS:
            raise ParameterError(f"unknown controller preset {name!r}; known: {', '.join(sorted(PRESETS))}")
        return from_mapping(cls, {**PRESETS[name], **changes})


DISTURBANCE_MODELS = ("force", "state")

# Named tunings: "robust" is the default (ControllerConfig()), "paper" the paper's own.
PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"disturbance_model": "state", "filter_coefficient": 0.4, "governor_distance_m": 0.0,
              "angle_margin_rad": 0.0, "position_margin_m": 0.0, "r_diag": (0.1, 0.1), "tilt_rate_limit_rad_s": 10.0,
              "tilt_schedule_step_rad": 0.0, "nonlinear_replan": False},
    "robust": {},
}


T = TypeVar("T")


def from_mapping(cls: type[T], data: Mapping[str, Any]) -> T:
    """Build the frozen dataclass ``cls`` from ``data``, rejecting unknown keys."""
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ParameterError(
            f"unknown {cls.__name__} key(s) {', '.join(unknown)}; known: {', '.join(sorted(names))}"
        )
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except TypeError as exc:  # e.g. a string where a number belongs
        raise ParameterError(f"{cls.__name__}: {exc}") from exc


def controller_from_table(table: Mapping[str, Any]) -> ControllerConfig:
    """A ``[controller]`` table: an optional ``preset`` (default "robust"), then its overrides."""
    changes = dict(table)
    preset = changes.pop("preset", "robust")
    if not isinstance(preset, str):
        raise ParameterError(f"preset = {preset!r} must be a string")
    return ControllerConfig.preset(preset, **changes)


def load_toml(path: str | Path) -> tuple[VehicleParams, ControllerConfig]:
    """Read ``[vehicle]`` and ``[controller]`` tables from a TOML file (both optional)."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            doc = tomllib.load(fh)
    except OSError as exc:
        raise ParameterError(f"cannot read parameter file {path}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError(f"{path} is not valid TOML: {exc}") from exc
    unknown = sorted(set(doc) - {"vehicle", "controller"})
    if unknown:
        raise ParameterError(f"{path}: unknown table(s) {', '.join(unknown)}; known: controller, vehicle")
    try:
        vehicle = from_mapping(VehicleParams, doc.get("vehicle", {}))
        controller = controller_from_table(doc.get("controller", {}))
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from exc
    return vehicle, controller

