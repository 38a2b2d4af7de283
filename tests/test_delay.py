"""Loop-delay compensation against an independent oracle: the simulator's own RK4 of the
nonlinear dynamics (1 ms steps) over the same command timeline."""

from __future__ import annotations

import statistics

import numpy as np

from autopilot.core.delay import DelayCompensator
from autopilot.params import VehicleParams
from vehicle_sim.dynamics import simulate

P = VehicleParams()
HOVER = np.full(2, P.hover_thrust_n)


def _truth(x: np.ndarray, u: np.ndarray, duration_s: float, force_n: tuple[float, float] = (0.0, 0.0)
           ) -> np.ndarray:
    return simulate(x, u, P, duration_s, step_s=duration_s / round(duration_s / 1e-3), force_n=force_n)


def test_no_latency_reported_means_no_prediction_beyond_the_own_share() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2)
    x = np.array([1.0, 2.0, 0.1, -0.1, 0.5, -0.5, 0.2, 0.0])
    assert comp.delay_s(0.0) == 0.0
    np.testing.assert_array_equal(comp.predict(x, 1_000_000, comp.delay_s(0.0)), x)


def test_units_with_no_command_in_force_do_not_pull_the_latency_estimate_down() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2)
    comp.record_command(100_000, HOVER, state_age_s=0.010, response_s=0.001)
    for _ in range(15):  # start-up: the simulator has no command of ours in force yet
        comp.observe_unit(None)
    assert comp.link_latency_s == 0.0
    for _ in range(3):
        comp.observe_unit(0.111)
    assert abs(comp.link_latency_s - 0.100) < 1e-12  # not the median of 15 zeros and 3 reports


def test_prediction_follows_the_command_timeline() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2)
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
    want = _truth(_truth(x0, u_old, 0.061), u_new, 0.060)
    np.testing.assert_allclose(got, want, atol=1e-6)
    # Under a steady external force, the same timeline with the force estimate: 4 N moves the
    # vehicle 0.44 m/s in 121 ms, which the prediction must carry.
    force = (4.0, -1.5)
    got = comp.predict(x0, 950_000, comp.delay_s(0.020), force)
    want = _truth(_truth(x0, u_old, 0.061, force), u_new, 0.060, force)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert abs(got[4] - comp.predict(x0, 950_000, comp.delay_s(0.020))[4]) > 0.4


def test_an_absurd_state_is_handed_on_unpredicted_not_overflowed() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4)
    comp.record_command(0, HOVER, 0.01, 0.001)
    comp.observe_unit(0.211)
    x0 = np.array([0.0, 0.0, 1.79e308, 0.0, 1.0, 0.0, 1.79e308, 0.0])  # psi overflows: sin(inf)
    np.testing.assert_array_equal(comp.predict(x0, 100_000, comp.delay_s(0.01), (1.0, 0.0)), x0)


def test_a_simulator_restart_forgets_the_old_timeline() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2)
    comp.record_command(5_000_000, np.array([20.0, -20.0]), 0.01, 0.001)
    comp.record_command(100_000, HOVER, 0.01, 0.001)  # the clock went back
    for _ in range(3):
        comp.observe_unit(0.011)
    x0 = np.zeros(8)
    np.testing.assert_allclose(comp.predict(x0, 200_000, comp.delay_s(0.01)), _truth(x0, HOVER, 0.021), atol=1e-6)


def test_the_force_sample_reads_a_steady_force_off_two_measured_states() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4)
    commands = {0: np.array([6.0, 5.0]), 100_000: np.array([4.0, 7.0]), 200_000: np.array([5.5, 5.2])}
    for unit_usec, u in commands.items():  # each acts 111 ms after its unit: link 100 ms + own 11 ms
        comp.record_command(unit_usec, u, state_age_s=0.010, response_s=0.001)
    force = (2.0, -1.0)
    x0 = np.array([0.0, 0.0, 0.05, 0.02, 1.0, 0.0, 0.3, 0.0])
    # From 0.25 s to 0.35 s: the 100 ms unit's command until 0.311 s, then the 200 ms one's.
    x1 = _truth(_truth(x0, commands[100_000], 0.061, force), commands[200_000], 0.039, force)
    assert comp.force_sample(250_000, x0) is None  # no previous measurement
    assert comp.force_sample(350_000, x1) is None  # the link latency is not known yet: no timeline
    comp.observe_unit(0.111)
    comp.force_sample(250_000, x0)
    np.testing.assert_allclose(comp.force_sample(350_000, x1), force, atol=1e-3)
    assert comp.force_sample(350_000, x1) is None  # the same unit again: no time passed


def _primed_pair() -> tuple[DelayCompensator, DelayCompensator, np.ndarray, np.ndarray]:
    """Two compensators with one history (commands, a reported latency, a first measured state)."""
    pair = []
    for _ in range(2):
        comp = DelayCompensator(P, HOVER, max_delay_s=0.4)
        for unit_usec, u in ((0, [6.0, 5.0]), (100_000, [4.0, 7.0]), (200_000, [5.5, 5.2])):
            comp.record_command(unit_usec, np.array(u), state_age_s=0.010, response_s=0.001)
        comp.observe_unit(0.111)
        comp.force_sample(250_000, np.array([0.0, 0.0, 0.05, 0.02, 1.0, 0.0, 0.3, 0.0]))
        pair.append(comp)
    x1 = np.array([0.11, 0.0, 0.04, 0.03, 1.1, 0.05, 0.2, 0.1])
    x2 = x1 + 0.01
    return pair[0], pair[1], x1, x2


def test_a_force_sample_prepared_on_arrival_is_the_one_the_release_would_compute() -> None:
    prepared, plain, x1, _ = _primed_pair()
    prepared.prepare_force_sample(350_000, x1)
    computed = []
    prepared._sample = lambda *args: computed.append(args)  # type: ignore[method-assign]
    np.testing.assert_array_equal(prepared.force_sample(350_000, x1), plain.force_sample(350_000, x1))
    assert computed == []  # nothing integrated at the release


def test_a_prepared_force_sample_is_not_used_once_what_it_depends_on_has_changed() -> None:
    changes = {
        "a newer report": lambda c: c.observe_unit(0.130),
        "a command": lambda c: c.record_command(300_000, np.array([5.0, 5.0]), 0.010, 0.001),
        "the delay cap": lambda c: setattr(c, "max_delay_s", 0.3),
    }
    for why, change in changes.items():
        prepared, plain, x1, _ = _primed_pair()
        prepared.prepare_force_sample(350_000, x1)
        change(prepared)
        change(plain)
        expected = plain.force_sample(350_000, x1)
        assert expected is not None, why
        np.testing.assert_array_equal(prepared.force_sample(350_000, x1), expected, err_msg=why)
    for why, unit_usec in {"another unit": 360_000, "another state": 350_000}.items():
        prepared, plain, x1, x2 = _primed_pair()
        prepared.prepare_force_sample(350_000, x1)
        state = x2 if why == "another state" else x1
        np.testing.assert_array_equal(prepared.force_sample(unit_usec, state), plain.force_sample(unit_usec, state),
                                      err_msg=why)
    prepared, plain, x1, _ = _primed_pair()  # a prepared sample is used once: the state is then the previous
    prepared.prepare_force_sample(350_000, x1)
    prepared.force_sample(350_000, x1)
    plain.force_sample(350_000, x1)
    assert prepared.force_sample(350_000, x1) is None and plain.force_sample(350_000, x1) is None


def test_the_delay_follows_every_new_report_and_command_after_being_read() -> None:
    """The window medians are kept between reads: each new report or command must still move them."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4)
    reported, own, response = [0.111, 0.121], [0.010 + 0.001], [0.001]
    comp.record_command(100_000, HOVER, state_age_s=0.010, response_s=0.001)
    for latency in reported:
        comp.observe_unit(latency)
    for step in range(4):
        want_link = max(0.0, statistics.median(reported) - statistics.median(own))
        assert comp.link_latency_s == want_link
        assert comp.delay_s(0.02) == want_link + 0.02 + statistics.median(response)
        if step % 2:
            reported.append(0.2 + 0.05 * step)
            comp.observe_unit(reported[-1])
        else:
            age_s, response_s = 0.03 + 0.01 * step, 0.002 + 0.001 * step
            own.append(age_s + response_s)
            response.append(response_s)
            comp.record_command(200_000 + step, HOVER, state_age_s=age_s, response_s=response_s)
