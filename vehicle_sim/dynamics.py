"""Full nonlinear dynamics of the planar drone with a suspended load (paper, appendix VI-A).

State ``x = [x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s, theta_dot_rad_s]``,
input ``u = [u1_n, u2_n]`` (left, right thruster). Frame: x horizontal, y up; ``psi`` is
the body's counter-clockwise tilt, ``theta`` the load's angle from hanging straight down,
positive towards +x. Drag is neglected, as in the paper.

The appendix writes each acceleration over a common denominator with terms that cancel
(``sin^2 + cos^2``). This module uses the simplified, algebraically identical form, which
is cheaper and better conditioned; ``tests/test_dynamics.py`` checks it against a literal
transcription of equation (7).

An external force ``(fx_n, fy_n)`` (wind, a push) acts on the vehicle as a whole: it adds
``f / (m_d + m_l)`` to the drone's translational acceleration and leaves the attitude and
the load angle equations unchanged.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.params import VehicleParams

__all__ = ["derivative", "rk4_step", "simulate"]

_NO_FORCE = (0.0, 0.0)


def derivative(
    state: np.ndarray,
    thrust_n: np.ndarray,
    params: VehicleParams,
    force_n: tuple[float, float] = _NO_FORCE,
) -> np.ndarray:
    """Time derivative of ``state`` under thrusts ``thrust_n`` (N) and an external force (N)."""
    _, _, psi, theta, vx, vy, psi_dot, theta_dot = state
    f1, f2 = float(thrust_n[0]), float(thrust_n[1])
    md, ml = params.drone_mass_kg, params.load_mass_kg
    lr, ld = params.tether_length_m, params.arm_length_m
    g, inertia = params.gravity_m_s2, params.inertia_kg_m2
    ft = f1 + f2
    sp, cp = math.sin(psi), math.cos(psi)
    st, ct = math.sin(theta), math.cos(theta)
    m = md + ml
    # Equation (7) with D_xy = -m_d (m_d + m_l) and D_theta = -l_r m_d.
    ax = -(ft * sp * (md + ml * ct * ct) - ft * ml * st * ct * cp - lr * md * ml * st * theta_dot**2) / (md * m)
    ay = (ft * cp / m + ft * ml * st * math.sin(psi + theta) / (md * m) - g
          - lr * ml * ct * theta_dot**2 / m)
    psi_ddot = (f2 - f1) * ld / inertia
    theta_ddot = ft * math.sin(psi - theta) / (lr * md)
    fx, fy = force_n
    return np.array([vx, vy, psi_dot, theta_dot, ax + fx / m, ay + fy / m, psi_ddot, theta_ddot])


def rk4_step(
    state: np.ndarray,
    thrust_n: np.ndarray,
    params: VehicleParams,
    dt_s: float,
    force_n: tuple[float, float] = _NO_FORCE,
) -> np.ndarray:
    """One classical Runge-Kutta step of ``dt_s`` with the inputs held (zero-order hold)."""
    k1 = derivative(state, thrust_n, params, force_n)
    k2 = derivative(state + 0.5 * dt_s * k1, thrust_n, params, force_n)
    k3 = derivative(state + 0.5 * dt_s * k2, thrust_n, params, force_n)
    k4 = derivative(state + dt_s * k3, thrust_n, params, force_n)
    return state + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def simulate(
    state: np.ndarray,
    thrust_n: np.ndarray,
    params: VehicleParams,
    duration_s: float,
    step_s: float = 1e-3,
    force_n: tuple[float, float] = _NO_FORCE,
) -> np.ndarray:
    """Integrate ``duration_s`` with fixed RK4 steps of ``step_s``, inputs held; returns the end state.

    Thrusts are saturated at ``params.thrust_limit_n`` before they act.
    """
    limit = params.thrust_limit_n
    u = np.clip(np.asarray(thrust_n, dtype=float), -limit, limit)
    steps = int(round(duration_s / step_s))
    if steps < 0 or not math.isclose(steps * step_s, duration_s, rel_tol=0.0, abs_tol=1e-9):
        raise ValueError(f"duration_s = {duration_s} is not a whole number of steps of {step_s} s")
    x = np.asarray(state, dtype=float)
    for _ in range(steps):
        x = rk4_step(x, u, params, step_s, force_n)
    return x
