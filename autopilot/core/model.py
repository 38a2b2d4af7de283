"""Linear prediction model of the controller: hover linearisation, exact ZOH, constraints.

Continuous model (paper, appendix VI-B), with ``u`` the absolute thruster forces (N)::

    x_dot = A x + B u + c,   c = [0, 0, 0, 0, 0, -g, 0, 0]

so that hover thrust ``u1 = u2 = (m_d + m_l) g / 2`` holds the vehicle still. The
discrete model ``x+ = Ad x + Bd u + cd`` over a period ``dt_s`` with the input held
(zero-order hold) is the exact solution of that affine ODE: the blocks of
``expm([[A, B, c], [0, 0, 0]] dt_s)``. Gravity thus enters every state it reaches within a
period (``y`` too, by ``-g dt^2 / 2``), not only ``vy``.

State order ``[x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s,
theta_dot_rad_s]``; input order ``[u1_n, u2_n]`` (left, right thruster).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from autopilot.params import STATE_NAMES, ControllerConfig, VehicleParams

__all__ = [
    "N_INPUTS",
    "N_OUTPUTS",
    "N_STATES",
    "ConstraintSet",
    "DiscreteModel",
    "LinearModel",
    "constraint_set",
    "discretise",
    "linearise",
]

N_STATES = 8
N_INPUTS = 2
N_OUTPUTS = 2
_STATE_UNITS = ("m", "m", "rad", "rad", "m/s", "m/s", "rad/s", "rad/s")


@dataclass(frozen=True, eq=False)
class LinearModel:
    """Continuous affine model ``x_dot = a x + b u + c``, output ``y = c_out x`` (x, y in m)."""

    a: np.ndarray  # (8, 8), 1/s
    b: np.ndarray  # (8, 2), per N
    c: np.ndarray  # (8,), gravity drift
    c_out: np.ndarray  # (2, 8)


@dataclass(frozen=True, eq=False)
class DiscreteModel:
    """Discrete affine model ``x+ = ad x + bd u + cd`` over ``dt_s``, output ``y = c_out x``."""

    ad: np.ndarray  # (8, 8)
    bd: np.ndarray  # (8, 2)
    cd: np.ndarray  # (8,)
    c_out: np.ndarray  # (2, 8)
    dt_s: float


@dataclass(frozen=True, eq=False)
class ConstraintSet:
    """Box-like limits ``|h @ x| <= h_limit`` on the state and ``|u_i| <= u_limit_n``.

    Rows of ``h``: each state (``psi`` with its own limit, every other state with the
    common box), then ``psi - theta``. ``names`` and ``units`` label the rows for messages.
    """

    h: np.ndarray  # (9, 8)
    h_limit: np.ndarray  # (9,), in the unit of each row
    u_limit_n: float
    names: tuple[str, ...]
    units: tuple[str, ...]


def linearise(params: VehicleParams) -> LinearModel:
    """The hover linearisation of appendix VI-B, with the gravity drift ``c``."""
    md, ml = params.drone_mass_kg, params.load_mass_kg
    lr, ld = params.tether_length_m, params.arm_length_m
    g, inertia = params.gravity_m_s2, params.inertia_kg_m2
    a = np.zeros((N_STATES, N_STATES))
    a[0:4, 4:8] = np.eye(4)
    a[4, 2] = -g * (md + ml) / md
    a[4, 3] = g * ml / md
    a[7, 2] = g * (md + ml) / (lr * md)
    a[7, 3] = -g * (md + ml) / (lr * md)
    b = np.zeros((N_STATES, N_INPUTS))
    b[5, :] = 1.0 / (md + ml)
    b[6, 0], b[6, 1] = -ld / inertia, ld / inertia
    c = np.zeros(N_STATES)
    c[5] = -g
    c_out = np.zeros((N_OUTPUTS, N_STATES))
    c_out[0, 0] = c_out[1, 1] = 1.0
    return LinearModel(a=a, b=b, c=c, c_out=c_out)


def discretise(model: LinearModel, dt_s: float) -> DiscreteModel:
    """Exact zero-order-hold discretisation of the affine model over ``dt_s`` (s)."""
    n, m = N_STATES, N_INPUTS
    aug = np.zeros((n + m + 1, n + m + 1))
    aug[:n, :n] = model.a
    aug[:n, n:n + m] = model.b
    aug[:n, n + m] = model.c
    phi = scipy.linalg.expm(aug * dt_s)
    return DiscreteModel(ad=phi[:n, :n], bd=phi[:n, n:n + m], cd=phi[:n, n + m].copy(),
                         c_out=model.c_out.copy(), dt_s=float(dt_s))


def constraint_set(config: ControllerConfig) -> ConstraintSet:
    """The paper's constraints (section II-C) with the limits of ``config``."""
    h = np.vstack([np.eye(N_STATES), np.zeros((1, N_STATES))])
    h[8, 2], h[8, 3] = 1.0, -1.0
    h_limit = np.full(N_STATES + 1, config.state_limit)
    h_limit[2] = config.psi_limit_rad
    h_limit[8] = config.relative_angle_limit_rad
    return ConstraintSet(h=h, h_limit=h_limit, u_limit_n=config.input_limit_n,
                         names=STATE_NAMES + ("psi - theta",), units=_STATE_UNITS + ("rad",))
