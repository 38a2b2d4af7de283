"""Loop-delay compensation against an independent oracle: RK4 of the linear model over the same timeline."""

from __future__ import annotations

import numpy as np

from autopilot.core.delay import DelayCompensator
from autopilot.core.model import linearise
from autopilot.params import VehicleParams

P = VehicleParams()
LIN = linearise(P)
HOVER = np.full(2, P.hover_thrust_n)


def _rk4(x: np.ndarray, u: np.ndarray, duration_s: float, steps: int = 2000) -> np.ndarray:
    h = duration_s / steps
    f = lambda z: LIN.a @ z + LIN.b @ u + LIN.c  # noqa: E731
    for _ in range(steps):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_no_latency_reported_means_no_prediction_beyond_the_own_share() -> None:
    comp = DelayCompensator(LIN, HOVER, max_delay_s=0.2)
    x = np.array([1.0, 2.0, 0.1, -0.1, 0.5, -0.5, 0.2, 0.0])
    assert comp.delay_s(0.0) == 0.0
    np.testing.assert_array_equal(comp.predict(x, 1_000_000, comp.delay_s(0.0)), x)


def test_units_with_no_command_in_force_do_not_pull_the_latency_estimate_down() -> None:
    comp = DelayCompensator(LIN, HOVER, max_delay_s=0.2)
    comp.record_command(100_000, HOVER, state_age_s=0.010, response_s=0.001)
    for _ in range(15):  # start-up: the simulator has no command of ours in force yet
        comp.observe_unit(None)
    assert comp.link_latency_s == 0.0
    for _ in range(3):
        comp.observe_unit(0.111)
    assert abs(comp.link_latency_s - 0.100) < 1e-12  # not the median of 15 zeros and 3 reports


def test_prediction_follows_the_command_timeline() -> None:
    comp = DelayCompensator(LIN, HOVER, max_delay_s=0.2)
    u_old, u_new = np.array([6.0, 5.0]), np.array([4.0, 7.0])
    # Commands answered units at 0.8 s and 0.9 s, each 10 ms after its unit's arrival plus 1 ms.
    comp.record_command(800_000, u_old, state_age_s=0.010, response_s=0.001)
    comp.record_command(900_000, u_new, state_age_s=0.010, response_s=0.001)
    for _ in range(5):
        comp.observe_unit(0.111)  # link 100 ms + own 11 ms
    assert abs(comp.link_latency_s - 0.100) < 1e-12
    # A unit measured at 0.95 s, 20 ms old at the release: its command acts at 0.95 + 0.1 + 0.021 s.
    x0 = np.array([0.0, 0.0, 0.05, 0.0, 1.0, 0.0, 0.3, 0.0])
    got = comp.predict(x0, 950_000, comp.delay_s(0.020))
    # u_new acts from 0.9 + 0.111 = 1.011 s: so u_old for 61 ms, then u_new for 60 ms.
    want = _rk4(_rk4(x0, u_old, 0.061), u_new, 0.060)
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_a_simulator_restart_forgets_the_old_timeline() -> None:
    comp = DelayCompensator(LIN, HOVER, max_delay_s=0.2)
    comp.record_command(5_000_000, np.array([20.0, -20.0]), 0.01, 0.001)
    comp.record_command(100_000, HOVER, 0.01, 0.001)  # the clock went back
    for _ in range(3):
        comp.observe_unit(0.011)
    x0 = np.zeros(8)
    np.testing.assert_allclose(comp.predict(x0, 200_000, comp.delay_s(0.01)), _rk4(x0, HOVER, 0.021), atol=1e-9)
