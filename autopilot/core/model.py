"""Linear prediction model of the controller: linearisation about a trim, exact ZOH, constraints.

Continuous model (paper, appendix VI-B), with ``u`` the absolute thruster forces (N)::

    x_dot = A x + B u + c,   c = [0, 0, 0, 0, 0, -g, 0, 0]

so that hover thrust ``u1 = u2 = (m_d + m_l) g / 2`` holds the vehicle still. The
discrete model ``x+ = Ad x + Bd u + cd`` over a period ``dt_s`` with the input held
(zero-order hold) is the exact solution of that affine ODE: the blocks of
``expm([[A, B, c], [0, 0, 0]] dt_s)``. Gravity thus enters every state it reaches within a
period (``y`` too, by ``-g dt^2 / 2``), not only ``vy``.

State order ``[x_m, y_m, psi_rad, theta_rad, vx_m_s, vy_m_s, psi_dot_rad_s,
theta_dot_rad_s]``; input order ``[u1_n, u2_n]`` (left, right thruster).

The belief's nonlinear dynamics (appendix VI-A, the simplified form) are here too, for the
force estimator's one-period prediction (:func:`predict`) and the exact steady state under
an external force (:func:`trim`). An external force ``(fx_n, fy_n)`` acts on the vehicle
as a whole: it adds ``f / (m_d + m_l)`` to ``(vx, vy)``'s rates and to nothing else, so
over a period its effect is exactly the linear :func:`force_response`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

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
    "force_response",
    "linearise",
    "predict",
    "predict_floats",
    "trim",
    "trim_horizontal_force_n",
    "trim_point",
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


def linearise(params: VehicleParams, psi_rad: float = 0.0) -> LinearModel:
    """The belief's dynamics linearised about its trim at tilt ``psi_rad``, with the affine
    term ``c`` that makes that trim a steady state; at ``0`` the hover linearisation of
    appendix VI-B, whose ``c`` is the gravity drift.

    The trim (:func:`trim_point`) is still, the load in line (``theta = psi``), the thrust
    ``ft = m g / (cos psi + (m_l / m_d) sin psi sin 2 psi)`` split equally, under the
    horizontal force that holds the tilt (:func:`trim_horizontal_force_n`, no vertical force).
    About it, with ``a = ft / m``, ``b = ft m_l / (m_d m)`` and ``k = ft / (l_r m_d)``, the
    tilt's horizontal effect is ``-(a + b) cos psi`` instead of hover's ``-(a + b)``, the
    thrust's is ``-sin psi / m`` horizontally, and the tilt and the load angle also move the
    vertical acceleration; the load's pendulum row keeps ``+-k``. At 26 degrees the tilt
    beyond the trim moves the vehicle 1.24 times as fast as the hover model says once the
    thrust holds the height.
    """
    md, ml = params.drone_mass_kg, params.load_mass_kg
    lr, ld = params.tether_length_m, params.arm_length_m
    g, inertia = params.gravity_m_s2, params.inertia_kg_m2
    m = md + ml
    sp, cp = math.sin(psi_rad), math.cos(psi_rad)
    scale = 1.0 / _thrust_share(ml / md, psi_rad)  # ft / (m g): exactly 1 at hover
    a_g, b_g = g * scale, g * ml / md * scale  # a and b of the docstring
    a = np.zeros((N_STATES, N_STATES))
    a[0:4, 4:8] = np.eye(4)
    a[4, 2] = -g * m / md * scale * cp
    a[4, 3] = b_g * cp
    a[5, 2] = (-a_g + b_g * math.cos(2.0 * psi_rad)) * sp
    a[5, 3] = b_g * math.sin(3.0 * psi_rad)
    a[7, 2] = g * m / (lr * md) * scale
    a[7, 3] = -g * m / (lr * md) * scale
    b = np.zeros((N_STATES, N_INPUTS))
    b[4, :] = -sp / m
    b[5, :] = cp / m + ml / (md * m) * sp * math.sin(2.0 * psi_rad)
    b[6, 0], b[6, 1] = -ld / inertia, ld / inertia
    # c = -(a x* + b u*): at the trim b u* adds (-a_g sin psi, g) to the accelerations
    c = np.zeros(N_STATES)
    c[4] = -(a[4, 2] + a[4, 3]) * psi_rad + a_g * sp
    c[5] = -(a[5, 2] + a[5, 3]) * psi_rad - g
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


def constraint_set(config: ControllerConfig, angle_margin_rad: float = 0.0,
                   position_margin_m: float = 0.0) -> ConstraintSet:
    """The paper's constraints (section II-C) with the limits of ``config``, the two angle
    limits less ``angle_margin_rad`` and the two positions' less ``position_margin_m`` (the
    controller passes ``config``'s margins), and the tilt rate bounded by
    ``config.tilt_rate_limit_rad_s`` too."""
    h = np.vstack([np.eye(N_STATES), np.zeros((1, N_STATES))])
    h[8, 2], h[8, 3] = 1.0, -1.0
    h_limit = np.full(N_STATES + 1, config.state_limit)
    h_limit[:2] = config.state_limit - position_margin_m
    h_limit[2] = config.psi_limit_rad - angle_margin_rad
    h_limit[6] = min(config.tilt_rate_limit_rad_s, config.state_limit)
    h_limit[8] = config.relative_angle_limit_rad - angle_margin_rad
    return ConstraintSet(h=h, h_limit=h_limit, u_limit_n=config.input_limit_n,
                         names=STATE_NAMES + ("psi - theta",), units=_STATE_UNITS + ("rad",))


def predict(params: VehicleParams, x: np.ndarray, u_n: np.ndarray, duration_s: float,
            steps: int, force_n: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The belief's nonlinear state after ``duration_s`` (s) from ``x`` under the held thrusts
    ``u_n`` (N) and the constant external force ``force_n`` (N, on the vehicle as a whole):
    ``steps`` classical RK4 steps (:func:`predict_floats`), as an array (8,).
    """
    return np.array(predict_floats(params, np.asarray(x, dtype=float).tolist(), float(u_n[0]), float(u_n[1]),
                                   duration_s, steps, float(force_n[0]), float(force_n[1])))


def predict_floats(params: VehicleParams, x: Sequence[float], u1_n: float, u2_n: float, duration_s: float,
                   steps: int, fx_n: float = 0.0, fy_n: float = 0.0) -> tuple[float, ...]:
    """:func:`predict` on plain floats: the state (8 floats) after ``duration_s`` (s) from ``x``
    (8 floats) under the held thrusts ``u1_n``, ``u2_n`` and the external force ``(fx_n, fy_n)``
    (N). The callers that run every cycle use it, as a numpy call on 8 numbers costs more than
    the arithmetic.

    The tilt has a constant second derivative while the thrusts are held, so ``psi`` and
    ``psi_dot`` are exact; only the load angle is integrated, and the velocities and
    positions accumulate its stages.
    """
    return _predict(params, x, u1_n, u2_n, duration_s, steps, fx_n, fy_n, math.sin, math.cos)


def predict_batch(params: VehicleParams, x: np.ndarray, u_n: np.ndarray, duration_s: float, steps: int,
                  force_n: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """:func:`predict_floats` of many states at once: ``x`` (8, K) under the thrusts ``u_n``
    (2, K), each column held for ``duration_s`` (s); the states (8, K) at its end. The same
    arithmetic on arrays, so each column agrees with :func:`predict_floats` to rounding."""
    rows = tuple(np.array(x, dtype=float))  # copies: the steps add to them in place
    out = _predict(params, rows, u_n[0], u_n[1], duration_s, steps, float(force_n[0]), float(force_n[1]),
                   np.sin, np.cos)
    return np.array(out)


def _predict(params: VehicleParams, x: Sequence[Any], u1_n: Any, u2_n: Any, duration_s: float, steps: int,
             fx_n: float, fy_n: float, sin: Callable[[Any], Any], cos: Callable[[Any], Any]) -> tuple[Any, ...]:
    """The RK4 steps of :func:`predict_floats` on floats or on arrays, whichever ``x``, the
    thrusts and ``sin``, ``cos`` are."""
    md, ml = params.drone_mass_kg, params.load_mass_kg
    m, lr = md + ml, params.tether_length_m
    ft = u1_n + u2_n
    a, b, k, c = ft / m, ft * ml / (md * m), lr * ml / m, ft / (lr * md)
    g = params.gravity_m_s2
    fx, fy = fx_n / m, fy_n / m
    ap = (u2_n - u1_n) * params.arm_length_m / params.inertia_kg_m2
    px, py, psi, th, vx, vy, pd, td = x
    h = duration_s / steps
    half = 0.5 * h

    def accel(sp: Any, cp: Any, th_s: Any, td_s: Any) -> tuple[Any, Any, Any]:
        """(ax, ay, theta_ddot) of the drone and the load at one stage; ``sp``, ``cp``: sin and cos of psi."""
        st, ct = sin(th_s), cos(th_s)
        rel, q = sp * ct - cp * st, td_s * td_s
        return (-a * sp - b * ct * rel + k * st * q + fx,
                a * cp + b * st * (sp * ct + cp * st) - k * ct * q - g + fy, c * rel)

    sp0, cp0 = sin(psi), cos(psi)  # the tilt's sine and cosine at the start of each step
    for _ in range(steps):
        psi_mid = psi + half * pd + 0.5 * half * half * ap
        psi_end = psi + h * pd + 0.5 * h * h * ap
        sp_mid, cp_mid, sp_end, cp_end = sin(psi_mid), cos(psi_mid), sin(psi_end), cos(psi_end)
        ax1, ay1, tdd1 = accel(sp0, cp0, th, td)
        td2 = td + half * tdd1
        ax2, ay2, tdd2 = accel(sp_mid, cp_mid, th + half * td, td2)
        td3 = td + half * tdd2
        ax3, ay3, tdd3 = accel(sp_mid, cp_mid, th + half * td2, td3)
        td4 = td + h * tdd3
        ax4, ay4, tdd4 = accel(sp_end, cp_end, th + h * td3, td4)
        # Positions integrate the velocity stages v, v + h/2 a1, v + h/2 a2, v + h a3.
        px += h * vx + h * h / 6.0 * (ax1 + ax2 + ax3)
        py += h * vy + h * h / 6.0 * (ay1 + ay2 + ay3)
        th += h / 6.0 * (td + 2.0 * (td2 + td3) + td4)
        vx += h / 6.0 * (ax1 + 2.0 * (ax2 + ax3) + ax4)
        vy += h / 6.0 * (ay1 + 2.0 * (ay2 + ay3) + ay4)
        td += h / 6.0 * (tdd1 + 2.0 * (tdd2 + tdd3) + tdd4)
        psi, pd, sp0, cp0 = psi_end, pd + h * ap, sp_end, cp_end
    return px, py, psi, th, vx, vy, pd, td


def force_response(params: VehicleParams, dt_s: float) -> np.ndarray:
    """(8, 2): the state change over ``dt_s`` (s) per N of constant external force (exact)."""
    m = params.total_mass_kg
    out = np.zeros((N_STATES, 2))
    out[0, 0] = out[1, 1] = 0.5 * dt_s * dt_s / m
    out[4, 0] = out[5, 1] = dt_s / m
    return out


def trim(params: VehicleParams, force_n: np.ndarray, position_m: tuple[float, float]
         ) -> tuple[np.ndarray, np.ndarray]:
    """The belief's exact steady state at ``position_m`` under the external ``force_n`` (N):
    ``x_ref`` (8,) and ``u_ref`` (2,), N, the two parts of :func:`trim_point`."""
    xu_ref = trim_point(params, force_n, position_m)
    return xu_ref[:N_STATES], xu_ref[N_STATES:]


def trim_point(params: VehicleParams, force_n: np.ndarray, position_m: tuple[float, float]) -> np.ndarray:
    """The belief's exact steady state at ``position_m`` under the external ``force_n`` (N) and
    its trim input, in one array ``[x_ref, u_ref]`` (10,), state units and N.

    Still, with the load in line with the body (``theta = psi``) and equal thrusts ``ft / 2``:
    ``ft sin psi = fx`` and ``ft (cos psi + (m_l / m_d) sin psi sin 2 psi) = m g - fy``,
    solved by Newton's method in ``psi`` from ``atan2(fx, m g - fy)``; the tilt lies in
    (-pi/2, pi/2).
    """
    fx, fy = float(force_n[0]), float(force_n[1])
    vertical = params.total_mass_kg * params.gravity_m_s2 - fy
    r = params.load_mass_kg / params.drone_mass_kg
    psi = math.atan2(fx, vertical) if vertical > 0.0 else math.atan(fx / vertical) if vertical else 0.0
    for _ in range(8):  # f(psi) = fx (cos psi + r sin psi sin 2psi) - vertical sin psi
        sp, cp = math.sin(psi), math.cos(psi)
        f = fx * (cp + 2.0 * r * sp * sp * cp) - vertical * sp
        df = fx * (-sp + 2.0 * r * (2.0 * sp * cp * cp - sp * sp * sp)) - vertical * cp
        if df == 0.0:
            break
        step = f / df
        psi = min(max(psi - step, -1.5), 1.5)
        if abs(step) < 1e-13:
            break
    ft = vertical / _thrust_share(r, psi)
    xu_ref = np.zeros(N_STATES + N_INPUTS)
    xu_ref[0], xu_ref[1] = position_m
    xu_ref[2] = xu_ref[3] = psi
    xu_ref[N_STATES:] = 0.5 * ft
    return xu_ref


def trim_horizontal_force_n(params: VehicleParams, psi: float, fy_n: float) -> float:
    """The horizontal force (N) whose trim under the vertical force ``fy_n`` tilts by ``psi``:
    the trim equations of :func:`trim_point` solved for ``fx`` (0 when ``fy_n`` outweighs the vehicle)."""
    vertical = params.total_mass_kg * params.gravity_m_s2 - fy_n
    if vertical <= 0.0:
        return 0.0
    return vertical * math.sin(psi) / _thrust_share(params.load_mass_kg / params.drone_mass_kg, psi)


def _thrust_share(r: float, psi: float) -> float:
    """``cos psi + r sin psi sin 2 psi``: the share of the trim's total thrust that holds the
    vertical force at tilt ``psi`` with the load in line (``r = m_l / m_d``)."""
    sp, cp = math.sin(psi), math.cos(psi)
    return cp + 2.0 * r * sp * sp * cp
