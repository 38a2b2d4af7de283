"""Physics of the truth model: load pendulum period, free fall, RK4 convergence, hot path = reference,
compiled hot path = its Python source bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.params import VehicleParams
from vehicle_sim.compiled import kernels
from vehicle_sim.disturbances import gauss_markov
from vehicle_sim.dynamics import integrate, rk4_step, rk4_steps, simulate
from vehicle_sim.sim import DEFAULT_STEP_S, Simulator

P = VehicleParams()


@pytest.mark.parametrize("seed", range(5))
def test_float_hot_path_equals_the_numpy_reference(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, 8) * np.array([5, 5, 0.5, 1.0, 2, 2, 2, 3])
    u = rng.uniform(0.0, 12.0, 2)
    force = (float(rng.normal()), float(rng.normal()))
    ref = x.copy()
    for _ in range(200):
        ref = rk4_step(ref, u, P, 2e-3, force)
    fast = integrate(tuple(x), (float(u[0]), float(u[1])), P, 2e-3, 200, force)
    np.testing.assert_allclose(fast, ref, rtol=0.0, atol=1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_loops_give_the_numbers_of_their_interpreted_source(seed: int) -> None:
    # numba compiles the loops without fastmath: the same IEEE operations in the same order and
    # libm's sin and cos, so every step must equal the interpreted source (what vehicle-sim runs).
    rk4, gust = kernels()
    rng = np.random.default_rng(seed)
    steps = 300
    x = tuple(float(v) for v in rng.uniform(-1.0, 1.0, 8) * np.array([5, 5, 1.5, 3.0, 4, 4, 6, 8]))
    f1, f2, fx, fy = (float(v) for v in rng.uniform(-20.0, 20.0, 4))
    scalars = (x, (f1, f2), (fx, fy), (1.0, 0.1 * float(rng.uniform(0.5, 1.5)), 1.5, 9.81, 1.0, 0.8), 1e-3, steps)
    forces = rng.normal(size=(steps, 2))
    for gusts in (forces, np.empty((0, 2))):
        compiled_trace, python_trace = np.empty(8 * steps), [0.0] * (8 * steps)
        compiled = rk4(*scalars, gusts, compiled_trace)
        assert compiled == rk4_steps(*scalars, gusts.tolist(), python_trace)
        assert compiled_trace.tolist() == python_trace
        assert python_trace[-8:] == list(compiled)
    white = rng.standard_normal((steps, 2))
    rows = white.tolist()
    gust_end = gust(white, 0.999, 0.02, 0.3, -0.1, 1.5, 0.5, white)  # in place, as GustProcess does
    assert gust_end == gauss_markov(rows, 0.999, 0.02, 0.3, -0.1, 1.5, 0.5, rows)
    assert white.tolist() == rows


def _zero_crossings(t: np.ndarray, v: np.ndarray) -> np.ndarray:
    i = np.nonzero(np.signbit(v[:-1]) != np.signbit(v[1:]))[0]
    return t[i] - v[i] * (t[i + 1] - t[i]) / (v[i + 1] - v[i])


def test_load_swing_period_matches_the_small_angle_value_of_the_model() -> None:
    # theta_ddot = F sin(psi - theta) / (l_r m_d). Held level (psi = 0, equal thrusts) at
    # hover, F = (m_d + m_l) g, so theta_ddot ~ -(m_d + m_l) g theta / (l_r m_d): the
    # load swings like a simple pendulum of length l_r m_d / (m_d + m_l), about the
    # common centre of mass, since the drone is free to move sideways.
    omega = math.sqrt(P.total_mass_kg * P.gravity_m_s2 / (P.tether_length_m * P.drone_mass_kg))
    sim = Simulator(P, (0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0), np.random.default_rng(0))
    sim.set_command((P.hover_thrust_n, P.hover_thrust_n))
    times, thetas = [], []
    for _ in range(1200):
        sim.advance(0.01)
        times.append(sim.time_s)
        thetas.append(sim.state[3])
    assert np.all(sim.state[[2, 6]] == 0.0)  # equal thrusts keep the drone exactly level
    crossings = _zero_crossings(np.array(times), np.array(thetas))
    assert len(crossings) >= 8
    measured_period_s = 2.0 * float(np.mean(np.diff(crossings)))
    assert measured_period_s == pytest.approx(2.0 * math.pi / omega, rel=1e-4)


def test_zero_thrust_is_free_fall_at_g() -> None:
    start = np.array([1.0, 50.0, 0.2, 0.1, 0.0, 0.0, 0.0, 0.0])
    end = simulate(start, np.zeros(2), P, 2.0)
    np.testing.assert_allclose(end[:2], [1.0, 50.0 - 0.5 * P.gravity_m_s2 * 4.0], atol=1e-9)
    np.testing.assert_allclose(end[4:6], [0.0, -P.gravity_m_s2 * 2.0], atol=1e-9)
    np.testing.assert_allclose(end[[2, 3, 6, 7]], start[[2, 3, 6, 7]], atol=1e-12)


def _drone_and_load_m(s: np.ndarray) -> np.ndarray:
    lr = P.tether_length_m
    return np.array([s[0], s[1], s[0] + lr * math.sin(s[3]), s[1] - lr * math.cos(s[3])])


def test_halving_the_default_step_changes_a_10_s_trajectory_by_under_a_micrometre() -> None:
    start = np.array([0.0, 0.0, 0.02, 0.2, 0.1, 0.0, 0.01, 0.0])
    u = np.array([P.hover_thrust_n + 0.002, P.hover_thrust_n - 0.001])
    coarse, fine = start.copy(), start.copy()
    worst_m = 0.0
    for _ in range(100):  # compare every 0.1 s over 10 s
        coarse = simulate(coarse, u, P, 0.1, DEFAULT_STEP_S)
        fine = simulate(fine, u, P, 0.1, DEFAULT_STEP_S / 2)
        worst_m = max(worst_m, float(np.max(np.abs(_drone_and_load_m(coarse) - _drone_and_load_m(fine)))))
    assert abs(coarse[3]) > 0.05  # the load really swings
    assert worst_m < 1e-6
