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

:func:`derivative` and :func:`rk4_step` are the readable reference on numpy arrays;
:func:`integrate` is the simulator's hot path (:func:`rk4_steps`): the same RK4 stages on
scalars, with the terms that do not depend on the state hoisted out of the loop (x, y, vx
and vy feed nothing back, so their stage values are never formed). The programs run it
interpreted; an in-process campaign runs it compiled by numba (:mod:`vehicle_sim.compiled`),
with the same numbers.
It agrees with repeated :func:`rk4_step` to rounding.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, MutableSequence, Sequence

import numpy as np

from autopilot.params import VehicleParams

__all__ = ["State", "derivative", "integrate", "rk4_step", "simulate"]

State = tuple[float, float, float, float, float, float, float, float]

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


def rk4_steps(state: State, thrust_n: tuple[float, float], force_n: tuple[float, float],
              vehicle: tuple[float, float, float, float, float, float], h: float, steps: int,
              forces: Sequence[Sequence[float]], trace: MutableSequence[float]) -> State:
    """The loop of :func:`integrate`: interpreted by the programs, compiled by numba in a campaign
    (:mod:`vehicle_sim.compiled`). ``vehicle`` is (drone mass, load mass, tether, g, arm,
    inertia); ``forces`` (steps, 2) N or empty (``force_n`` held); ``trace`` (8 steps) is
    filled with the state after each step, or empty."""
    x, y, psi, th, vx, vy, pd, td = state
    f1, f2 = thrust_n
    fx, fy = force_n
    md, ml, lr, g, arm, inertia = vehicle
    m = md + ml
    ft = f1 + f2
    # ax = gx - a sin(psi) - b cos(th) sin(psi - th) + k sin(th) th_dot^2
    # ay = gy + a cos(psi) + b sin(th) sin(psi + th) - k cos(th) th_dot^2
    # th_ddot = c sin(psi - th);  psi_ddot = ap (constant while the thrusts are held)
    a, b, k, c = ft / m, ft * ml / (md * m), lr * ml / m, ft / (lr * md)
    gx, gy = fx / m, fy / m - g
    ap = (f2 - f1) * arm / inertia
    h2, h6 = 0.5 * h, h / 6.0
    hh6, h2ap, hap, hh2ap = h * h6, h2 * ap, h * ap, h * h2 * ap
    sin, cos = math.sin, math.cos
    gusty, traced = len(forces) > 0, len(trace) > 0
    for i in range(steps):
        if gusty:
            gx, gy = forces[i][0] / m, forces[i][1] / m - g
        sp, cp, st, ct = sin(psi), cos(psi), sin(th), cos(th)
        u, v, q = sp * ct, cp * st, td * td
        tdd1 = c * (u - v)
        ax1 = gx - a * sp - b * ct * (u - v) + k * st * q
        ay1 = gy + a * cp + b * st * (u + v) - k * ct * q
        pd2 = pd + h2ap
        psi2, th2, td2 = psi + h2 * pd, th + h2 * td, td + h2 * tdd1
        sp, cp, st, ct = sin(psi2), cos(psi2), sin(th2), cos(th2)
        u, v, q = sp * ct, cp * st, td2 * td2
        tdd2 = c * (u - v)
        ax2 = gx - a * sp - b * ct * (u - v) + k * st * q
        ay2 = gy + a * cp + b * st * (u + v) - k * ct * q
        psi3, th3, td3 = psi + h2 * pd2, th + h2 * td2, td + h2 * tdd2
        sp, cp, st, ct = sin(psi3), cos(psi3), sin(th3), cos(th3)
        u, v, q = sp * ct, cp * st, td3 * td3
        tdd3 = c * (u - v)
        ax3 = gx - a * sp - b * ct * (u - v) + k * st * q
        ay3 = gy + a * cp + b * st * (u + v) - k * ct * q
        psi4, th4, td4 = psi + h * pd2, th + h * td3, td + h * tdd3
        sp, cp, st, ct = sin(psi4), cos(psi4), sin(th4), cos(th4)
        u, v, q = sp * ct, cp * st, td4 * td4
        tdd4 = c * (u - v)
        ax4 = gx - a * sp - b * ct * (u - v) + k * st * q
        ay4 = gy + a * cp + b * st * (u + v) - k * ct * q
        # The RK4 update with the velocity stages substituted (v_i = v + h_i * a_(i-1)).
        x += h * vx + hh6 * (ax1 + ax2 + ax3)
        y += h * vy + hh6 * (ay1 + ay2 + ay3)
        th += h * td + hh6 * (tdd1 + tdd2 + tdd3)
        vx += h6 * (ax1 + 2.0 * (ax2 + ax3) + ax4)
        vy += h6 * (ay1 + 2.0 * (ay2 + ay3) + ay4)
        td += h6 * (tdd1 + 2.0 * (tdd2 + tdd3) + tdd4)
        psi += h * pd + hh2ap
        pd += hap
        if traced:
            j = 8 * i
            trace[j], trace[j + 1], trace[j + 2], trace[j + 3] = x, y, psi, th
            trace[j + 4], trace[j + 5], trace[j + 6], trace[j + 7] = vx, vy, pd, td
    return (x, y, psi, th, vx, vy, pd, td)


_NO_FORCES = np.empty((0, 2))
_NO_TRACE = np.empty(0)
_compiled: Callable[..., State] | None = None  # rk4_steps compiled, once vehicle_sim.compiled.enable() ran


def use_compiled(kernel: Callable[..., State]) -> None:
    """Run :func:`rk4_steps` as ``kernel`` (its numba compilation) from now on, in this process."""
    global _compiled
    _compiled = kernel


def integrate(
    state: State,
    thrust_n: tuple[float, float],
    params: VehicleParams,
    step_s: float,
    steps: int,
    force_n: tuple[float, float] = _NO_FORCE,
    trace: array[float] | None = None,
    forces_n: Sequence[Sequence[float]] | None = None,
) -> State:
    """``steps`` RK4 steps of ``step_s`` from ``state`` with thrusts and force held; floats in, floats out.

    No saturation here: the caller passes the thrusts that act. ``forces_n`` (steps, 2), when
    given, is the external force of each step (a gust), replacing ``force_n``; the result is
    the same as one call per step. With ``trace`` (an ``array("d")``), the eight numbers of
    the state after every step are appended to it (what a campaign checks its limits against).
    """
    args = (tuple(state), (float(thrust_n[0]), float(thrust_n[1])), (float(force_n[0]), float(force_n[1])),
            (params.drone_mass_kg, params.load_mass_kg, params.tether_length_m, params.gravity_m_s2,
             params.arm_length_m, params.inertia_kg_m2), float(step_s), int(steps))
    if _compiled is None:
        out_list = [0.0] * (8 * steps) if trace is not None and steps > 0 else []
        end = rk4_steps(*args, () if forces_n is None else forces_n, out_list)
        if trace is not None:
            trace.extend(out_list)
        return end
    forces = _NO_FORCES if forces_n is None else np.ascontiguousarray(forces_n, dtype=float).reshape(steps, 2)
    out = _NO_TRACE if trace is None or steps <= 0 else np.empty(8 * steps)
    end = _compiled(*args, forces, out)
    if trace is not None:
        trace.frombytes(out.tobytes())
    return end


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
    u1, u2 = (min(max(float(v), -limit), limit) for v in thrust_n)
    steps = int(round(duration_s / step_s))
    if steps < 0 or not math.isclose(steps * step_s, duration_s, rel_tol=0.0, abs_tol=1e-9):
        raise ValueError(f"duration_s = {duration_s} is not a whole number of steps of {step_s} s")
    start = tuple(float(v) for v in state)
    force = (float(force_n[0]), float(force_n[1]))
    return np.array(integrate(start, (u1, u2), params, step_s, steps, force))  # type: ignore[arg-type]
