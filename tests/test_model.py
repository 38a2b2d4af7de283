"""Hover linearisation against a numerical Jacobian; exact ZOH against ODE integration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from autopilot.core.model import discretise, linearise
from autopilot.params import VehicleParams
from vehicle_sim.dynamics import derivative


@pytest.mark.parametrize("load_mass_kg", [0.1, 0.37])
def test_linearisation_equals_numerical_jacobian_at_hover(load_mass_kg: float) -> None:
    params = VehicleParams(load_mass_kg=load_mass_kg)
    model = linearise(params)
    x0, u0 = np.zeros(8), np.full(2, params.hover_thrust_n)
    h = 1e-6
    jac_x = np.column_stack([(derivative(x0 + h * e, u0, params) - derivative(x0 - h * e, u0, params))
                             / (2 * h) for e in np.eye(8)])
    jac_u = np.column_stack([(derivative(x0, u0 + h * e, params) - derivative(x0, u0 - h * e, params))
                             / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(model.a, jac_x, atol=1e-7)
    np.testing.assert_allclose(model.b, jac_u, atol=1e-7)
    # The affine term makes the linear model exact at hover: A*0 + B*u_hover + c = 0.
    np.testing.assert_allclose(model.b @ u0 + model.c, derivative(x0, u0, params), atol=1e-12)
    np.testing.assert_allclose(model.c, [0, 0, 0, 0, 0, -params.gravity_m_s2, 0, 0])


@pytest.mark.parametrize("dt_s", [0.01, 0.1, 0.25, 1.0])
def test_zoh_equals_integrated_affine_ode(dt_s: float) -> None:
    model = linearise(VehicleParams())
    disc = discretise(model, dt_s)
    rng = np.random.default_rng(7)
    for _ in range(3):
        x0 = rng.normal(size=8)
        u = rng.uniform(-20, 20, 2)
        sol = solve_ivp(lambda _t, x, u=u: model.a @ x + model.b @ u + model.c, (0.0, dt_s), x0,
                        method="DOP853", rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(disc.ad @ x0 + disc.bd @ u + disc.cd, sol.y[:, -1],
                                   rtol=1e-9, atol=1e-9)


def test_gravity_drift_reaches_position_within_a_period() -> None:
    disc = discretise(linearise(VehicleParams()), 0.1)
    g = VehicleParams().gravity_m_s2
    np.testing.assert_allclose(disc.cd, [0, -g * 0.1**2 / 2, 0, 0, 0, -g * 0.1, 0, 0], atol=1e-14)
