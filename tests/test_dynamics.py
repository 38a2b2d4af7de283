"""The nonlinear model against the paper's appendix: equation (7) verbatim, and A, B of VI-B."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.params import VehicleParams
from vehicle_sim.dynamics import derivative

P = VehicleParams()


def _equation_7_verbatim(x: np.ndarray, u: np.ndarray, p: VehicleParams) -> np.ndarray:
    """Appendix VI-A transcribed term by term, denominators and cancelling terms included."""
    _, _, psi, th, vx, vy, psid, thd = x
    f1, f2 = u
    ft = f1 + f2
    md, ml, lr, ld, g, i_d = (p.drone_mass_kg, p.load_mass_kg, p.tether_length_m,
                              p.arm_length_m, p.gravity_m_s2, p.inertia_kg_m2)
    s, c = math.sin, math.cos
    dxy = (-md**2 + md * ml * s(th)**2 + md * ml * c(th)**2 - 2 * md * ml
           + ml**2 * s(th)**2 + ml**2 * c(th)**2 - ml**2)
    xdd = (ft * md * s(psi) - ft * ml * s(psi) * s(th)**2 + ft * ml * s(psi)
           - ft * ml * s(th) * c(psi) * c(th) - lr * md * ml * s(th) * thd**2
           + lr * ml**2 * s(th)**3 * thd**2 + lr * ml**2 * s(th) * c(th)**2 * thd**2
           - lr * ml**2 * s(th) * thd**2) / dxy
    ydd = (-ft * md * c(psi) - ft * ml * s(psi) * s(th) * c(th)
           + ft * ml * c(psi) * c(th)**2 - ft * ml * c(psi)
           + g * md**2 - g * md * ml * s(th)**2
           - g * md * ml * c(th)**2 + 2 * g * md * ml
           - g * ml**2 * s(th)**2 - g * ml**2 * c(th)**2
           + g * ml**2 + lr * md * ml * c(th) * thd**2
           - lr * ml**2 * s(th)**2 * c(th) * thd**2
           - lr * ml**2 * c(th)**3 * thd**2
           + lr * ml**2 * c(th) * thd**2) / dxy
    psidd = (-f1 * ld + f2 * ld) / i_d
    dth = -lr * md + lr * ml * s(th)**2 + lr * ml * c(th)**2 - lr * ml
    thdd = (-f1 * s(psi) * c(th) + f1 * s(th) * c(psi)
            - f2 * s(psi) * c(th) + f2 * s(th) * c(psi)) / dth
    return np.array([vx, vy, psid, thd, xdd, ydd, psidd, thdd])


def _paper_ab(p: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    md, ml, lr, ld, g, i_d = (p.drone_mass_kg, p.load_mass_kg, p.tether_length_m,
                              p.arm_length_m, p.gravity_m_s2, p.inertia_kg_m2)
    a = np.zeros((8, 8))
    a[0:4, 4:8] = np.eye(4)
    a[4, 2] = g * (-md - ml) / md
    a[4, 3] = g * ml / md
    a[7, 2] = g * (md + ml) / (lr * md)
    a[7, 3] = -g * (md + ml) / (lr * md)
    b = np.zeros((8, 2))
    b[5, :] = 1.0 / (md + ml)
    b[6, 0], b[6, 1] = -ld / i_d, ld / i_d
    return a, b


@pytest.mark.parametrize("seed", range(20))
def test_simplified_form_equals_equation_7(seed: int) -> None:
    rng = np.random.default_rng(seed)
    params = P.with_changes(load_mass_kg=float(rng.uniform(0.05, 0.5)),
                            tether_length_m=float(rng.uniform(0.5, 3.0)))
    x = rng.uniform(-1.0, 1.0, 8) * np.array([10, 10, 0.5, 1.2, 5, 5, 3, 3])
    u = rng.uniform(-20.0, 20.0, 2)
    np.testing.assert_allclose(derivative(x, u, params), _equation_7_verbatim(x, u, params),
                               rtol=1e-12, atol=1e-12)


def test_jacobian_at_hover_equals_appendix_vi_b() -> None:
    x0 = np.zeros(8)
    u0 = np.full(2, P.hover_thrust_n)
    assert np.allclose(derivative(x0, u0, P), 0.0, atol=1e-12)  # hover is an equilibrium
    h = 1e-6
    jac_x = np.column_stack([(derivative(x0 + h * e, u0, P) - derivative(x0 - h * e, u0, P)) / (2 * h)
                             for e in np.eye(8)])
    jac_u = np.column_stack([(derivative(x0, u0 + h * e, P) - derivative(x0, u0 - h * e, P)) / (2 * h)
                             for e in np.eye(2)])
    a, b = _paper_ab(P)
    np.testing.assert_allclose(jac_x, a, atol=1e-7)
    np.testing.assert_allclose(jac_u, b, atol=1e-7)


def test_external_force_accelerates_the_whole_vehicle() -> None:
    x0 = np.zeros(8)
    u0 = np.full(2, P.hover_thrust_n)
    d = derivative(x0, u0, P, force_n=(1.1, -2.2))
    np.testing.assert_allclose(d[4:6], [1.1 / P.total_mass_kg, -2.2 / P.total_mass_kg], atol=1e-12)
    assert d[6] == 0.0 and d[7] == 0.0
