"""Optimal target selection (paper II-E), re-solved every cycle with the disturbance estimate.

The offset-free target (Pannocchia & Rawlings 2003) satisfies::

    (I - Ad) x_ref - Bd u_ref = cd + d_hat,   C x_ref = y_ref

plus the state and input limits; the paper's objective is ``|x_ref|^2 + |u_ref|^2``. For
this model the equalities are 10 equations in 10 unknowns with a nonsingular matrix (hover
is the only steady state at a given position), so the feasible set is one point and the
objective plays no part: the target is one LU solve (factored once; LAPACK ``getrs``
called directly, as ``scipy.linalg.lu_solve`` does after its input checks), then a limit
check.
:class:`TargetSelector` verifies that structure when it is built and raises
:class:`~autopilot.errors.ModelStructureError` otherwise. That is the paper's target, fed
by the 8-dimensional estimate (preset ``"paper"``).

:class:`TrimTargetSelector` (the default) takes the estimated external force instead and
returns the belief's *exact* nonlinear steady state under it (:func:`~autopilot.core.model.trim_point`:
tilted into the wind, the load in line, the thrust that holds it), with the same limit
check. Against any linear model that trim is a steady state of ``x+ = Ad x + Bd u + cd + d``
for one ``d`` (the controller reports it as ``d_hat``), so the MPC's deviation model is
exact at the target; the linear target under 4.4 N of wind is 1.2 degrees and 0.9 N of
thrust away from the true one, which a tracking loop would hold as an offset.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from autopilot.core.model import (
    N_INPUTS,
    N_OUTPUTS,
    N_STATES,
    ConstraintSet,
    DiscreteModel,
    trim_horizontal_force_n,
    trim_point,
)
from autopilot.errors import ModelStructureError
from autopilot.params import VehicleParams

__all__ = ["Target", "TargetSelector", "TargetSolution", "TrimTargetSelector", "check_limits"]

_MAX_CONDITION = 1e10


@dataclass(frozen=True, eq=False)
class Target:
    """A steady state ``x_ref`` (state units) with its trim input ``u_ref`` (N) for ``y_ref_m``:
    the two parts (views) of ``xu_ref``, which the matrices acting on both take at once."""

    xu_ref: np.ndarray  # (10,): [x_ref, u_ref]
    y_ref_m: tuple[float, float]
    x_ref: np.ndarray = field(init=False)  # (8,)
    u_ref: np.ndarray = field(init=False)  # (2,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_ref", self.xu_ref[:N_STATES])
        object.__setattr__(self, "u_ref", self.xu_ref[N_STATES:])


@dataclass(frozen=True, eq=False)
class TargetSolution:
    """Outcome of one target selection; ``target`` is the steady state even when inadmissible."""

    admissible: bool
    reason: str  # "" when admissible, else names the violated limit
    target: Target | None  # None only for a non-finite reference


class TargetSelector:
    """Solves the target equalities by a precomputed LU factor and checks the limits."""

    def __init__(self, model: DiscreteModel, limits: ConstraintSet) -> None:
        n, m, p = N_STATES, N_INPUTS, N_OUTPUTS
        lhs = np.zeros((n + p, n + m))
        lhs[:n, :n] = np.eye(n) - model.ad
        lhs[:n, n:] = -model.bd
        lhs[n:, :n] = model.c_out
        if lhs.shape[0] != lhs.shape[1]:
            raise ModelStructureError(
                f"target system has {lhs.shape[0]} equations for {lhs.shape[1]} unknowns; "
                "the LU path needs a square system")
        condition = np.linalg.cond(lhs)
        if not condition < _MAX_CONDITION:
            raise ModelStructureError(
                f"target system is singular (condition number {condition:.3g}); "
                "the steady state for a reference is not unique")
        self._lu, self._piv = scipy.linalg.lu_factor(lhs)
        (self._getrs,) = scipy.linalg.get_lapack_funcs(("getrs",), (self._lu,))
        self._rhs = np.zeros(n + p)
        self._cd = model.cd.copy()
        self._limits = limits

    def solve(self, y_ref_m: tuple[float, float], d_hat: np.ndarray) -> TargetSolution:
        """The target for output ``y_ref_m`` (m) under disturbance ``d_hat`` (state units per period)."""
        y0, y1 = float(y_ref_m[0]), float(y_ref_m[1])
        if not (math.isfinite(y0) and math.isfinite(y1)):
            return TargetSolution(False, f"reference ({y0}, {y1}) m is not finite", None)
        rhs = self._rhs
        rhs[:N_STATES] = self._cd + d_hat
        rhs[N_STATES] = y0
        rhs[N_STATES + 1] = y1
        z, info = self._getrs(self._lu, self._piv, rhs)
        if info != 0:
            raise ModelStructureError(f"LAPACK getrs failed (info {info})")
        target = Target(xu_ref=z, y_ref_m=(y0, y1))
        return TargetSolution(*check_limits(self._limits, target), target)


class TrimTargetSelector:
    """The exact steady state under the estimated external force, and its limit check."""

    def __init__(self, params: VehicleParams, limits: ConstraintSet) -> None:
        self._params = params
        self._limits = limits
        self._tilt_limit_rad = float(limits.h_limit[limits.names.index("psi")])

    def solve(self, y_ref_m: tuple[float, float], force_n: np.ndarray) -> TargetSolution:
        """The target for output ``y_ref_m`` (m) under the external force ``force_n`` (N)."""
        y0, y1 = float(y_ref_m[0]), float(y_ref_m[1])
        if not (math.isfinite(y0) and math.isfinite(y1)):
            return TargetSolution(False, f"reference ({y0}, {y1}) m is not finite", None)
        target = Target(xu_ref=trim_point(self._params, force_n, (y0, y1)), y_ref_m=(y0, y1))
        return TargetSolution(*check_limits(self._limits, target), target)

    def tilt_capped(self, y_ref_m: tuple[float, float], force_n: np.ndarray) -> TargetSolution:
        """The trim under ``force_n`` with its horizontal part cut to what the tilt limit holds.

        When the estimated force would tilt the trim past the limit, no steady state holds
        the vehicle still, and the nearest admissible one leans into the wind at the limit:
        ``fx`` becomes the one whose trim tilts by the psi row's limit
        (:func:`~autopilot.core.model.trim_horizontal_force_n`), ``fy`` stays. That is where a
        tilt-limited autopilot saturates its attitude setpoint. Inadmissible (with the limit it
        breaks) when the capped trim still breaks one, e.g. the reference outside the box or an
        updraft above the weight.
        """
        fx, fy = float(force_n[0]), float(force_n[1])
        if self._params.total_mass_kg * self._params.gravity_m_s2 > fy:
            # Newton's last step in trim_point must not cross the limit: aim just inside it
            fx_cap = trim_horizontal_force_n(self._params, self._tilt_limit_rad * (1.0 - 1e-9), fy)
            fx = min(max(fx, -fx_cap), fx_cap)
        return self.solve(y_ref_m, np.array([fx, fy]))


def check_limits(lim: ConstraintSet, target: Target) -> tuple[bool, str]:
    """Whether ``target`` meets every state and input limit; else the first limit it breaks."""
    xu_ref: list[float] = target.xu_ref.tolist()
    if not all(map(math.isfinite, xu_ref)):
        return False, "the target is not finite (nor is the disturbance estimate it was solved with)"
    rows = (lim.h @ target.x_ref).tolist()
    for i, (row, row_limit) in enumerate(zip(rows, lim.h_limit.tolist(), strict=True)):
        if abs(row) > row_limit:
            name, unit = lim.names[i], lim.units[i]
            return False, (f"{name} = {row:.4g} {unit} at the target is outside "
                           f"|{name}| <= {row_limit:g} {unit}")
    for j, u in enumerate(xu_ref[N_STATES:]):
        if abs(u) > lim.u_limit_n:
            return False, f"u{j + 1} = {u:.2f} N at the target exceeds |u| <= {lim.u_limit_n:g} N"
    return True, ""
