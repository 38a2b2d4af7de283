"""Loop-delay compensation against an independent oracle: the simulator's own RK4 of the
nonlinear dynamics (1 ms steps) over the same command timeline."""

from __future__ import annotations

import math
import statistics

import numpy as np
import pytest

from autopilot.core.delay import DelayCompensator
from autopilot.core.estimator import VelocityForceFilter
from autopilot.params import VehicleParams
from vehicle_sim.dynamics import simulate

P = VehicleParams()
HOVER = np.full(2, P.hover_thrust_n)


def _truth(x: np.ndarray, u: np.ndarray, duration_s: float, force_n: tuple[float, float] = (0.0, 0.0)
           ) -> np.ndarray:
    return simulate(x, u, P, duration_s, step_s=duration_s / round(duration_s / 1e-3), force_n=force_n)


def test_no_latency_reported_means_no_prediction_beyond_the_own_share() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2, force_filter=_filter())
    x = np.array([1.0, 2.0, 0.1, -0.1, 0.5, -0.5, 0.2, 0.0])
    assert comp.delay_s(0.0) == 0.0
    np.testing.assert_array_equal(comp.predict(x, 1_000_000, comp.delay_s(0.0)), x)


def test_units_with_no_command_in_force_do_not_pull_the_latency_estimate_down() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2, force_filter=_filter())
    comp.record_command(100_000, HOVER, state_age_s=0.010, response_s=0.001)  # acts at 211 ms
    for k in range(5):  # start-up: the simulator has no command of ours in force yet
        comp.observe_unit(120_000 + 20_000 * k, None)
    for k in range(3):
        comp.observe_unit(220_000 + 20_000 * k, 0.111)
    assert abs(comp.link_latency_s - 0.100) < 1e-12  # not the median of 5 zeros and 3 reports


def test_before_a_command_of_ours_acts_the_units_bound_the_link_latency_from_below() -> None:
    """A 100 ms link (33 up, 70 down, the autopilot 9.6 ms): the first command answers the unit
    of 20 ms and acts at 133 ms. Every unit until then reports none of ours in force, so the
    link is longer than the unit's time less 20 ms less 9.6 ms; at the second release (unit of
    120 ms) that is 90.4 ms, where zero would predict its command acting a period early."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.observe_unit(0, None)  # before any command: says nothing
    assert comp.link_latency_s == 0.0
    comp.record_command(20_000, HOVER, state_age_s=0.0096, response_s=0.0)
    for unit_usec, floor_s in ((20_000, 0.0), (40_000, 0.0104), (100_000, 0.0704), (60_000, 0.0704),
                               (120_000, 0.0904)):  # a late unit does not lower it
        comp.observe_unit(unit_usec, None)
        assert comp.link_latency_s == pytest.approx(floor_s, abs=1e-9)
    assert comp.delay_s(0.0096) == pytest.approx(0.1, abs=1e-9)
    comp.observe_unit(140_000, 0.113)  # the first report: the link measured, 103.4 ms
    assert comp.link_latency_s == pytest.approx(0.1034, abs=1e-9)
    comp.observe_unit(900_000, None)  # the simulator's failsafe flies: no bound on the link
    comp.observe_unit(920_000, 0.113)
    assert comp.link_latency_s == pytest.approx(0.1034, abs=1e-9)


def test_prediction_follows_the_command_timeline() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2, force_filter=_filter())
    u_old, u_new = np.array([6.0, 5.0]), np.array([4.0, 7.0])
    # Commands answered units at 0.8 s and 0.9 s, each 10 ms after its unit's arrival plus 1 ms.
    comp.record_command(800_000, u_old, state_age_s=0.010, response_s=0.001)
    comp.record_command(900_000, u_new, state_age_s=0.010, response_s=0.001)
    for k in range(5):
        comp.observe_unit(1_020_000 + 20_000 * k, 0.111)  # link 100 ms + own 11 ms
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
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.record_command(0, HOVER, 0.01, 0.001)
    comp.observe_unit(220_000, 0.211)
    x0 = np.array([0.0, 0.0, 1.79e308, 0.0, 1.0, 0.0, 1.79e308, 0.0])  # psi overflows: sin(inf)
    np.testing.assert_array_equal(comp.predict(x0, 100_000, comp.delay_s(0.01), (1.0, 0.0)), x0)


def test_a_simulator_restart_forgets_the_old_timeline() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2, force_filter=_filter())
    comp.record_command(5_000_000, np.array([20.0, -20.0]), 0.01, 0.001)
    comp.record_command(100_000, HOVER, 0.01, 0.001)  # the clock went back
    for k in range(3):
        comp.observe_unit(120_000 + 20_000 * k, 0.011)
    x0 = np.zeros(8)
    np.testing.assert_allclose(comp.predict(x0, 200_000, comp.delay_s(0.01)), _truth(x0, HOVER, 0.021), atol=1e-6)


def _flown(x0: np.ndarray, from_usec: int, to_usec: int, acting: dict[int, np.ndarray],
           force_n: tuple[float, float]) -> np.ndarray:
    """The truth from ``x0`` at ``from_usec`` to ``to_usec`` under commands acting from their keys (us)."""
    times = sorted(t for t in acting if from_usec < t < to_usec)
    u = acting[max(t for t in acting if t <= from_usec)]
    x, t = x0, from_usec
    for switch in [*times, to_usec]:
        if switch > t:
            x = _truth(x, u, (switch - t) / 1e6, force_n)
        t = switch
        u = acting.get(switch, u)
    return x


def _filter(noise_m_s: float = 0.02, drift_n2_s: float = 0.25) -> VelocityForceFilter:
    return VelocityForceFilter(P.total_mass_kg, noise_m_s, drift_n2_s, initial_force_std_n=6.0)


def test_the_filter_reads_a_steady_force_off_the_measured_units_through_the_command_timeline() -> None:
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    commands = {k * 100_000: np.array([5.4 + 0.4 * (-1) ** k, 5.4 - 0.3 * (-1) ** k]) for k in range(12)}
    for unit_usec, u in commands.items():  # each acts 111 ms after its unit: link 100 ms + own 11 ms
        comp.record_command(unit_usec, u, state_age_s=0.010, response_s=0.001)
    acting = {0: HOVER, **{t + 111_000: u for t, u in commands.items()}}
    force = (2.0, -1.0)
    x0 = np.array([0.0, 0.0, 0.05, 0.02, 1.0, 0.0, 0.3, 0.0])
    units = {250_000 + 20_000 * k: None for k in range(45)}
    x, t = x0, 250_000
    for unit_usec in units:
        x = _flown(x, t, unit_usec, acting, force)
        units[unit_usec], t = x, unit_usec
    (first_usec, first), *rest = units.items()
    comp.observe_unit(first_usec, 0.111)  # each unit reports the command in force: the link latency is known
    comp.filter_state(first_usec, first)
    assert comp.force_estimate(first_usec) is None  # nothing to carry from yet
    for unit_usec, state in rest:
        comp.observe_unit(unit_usec, 0.111)
        comp.filter_state(unit_usec, state)
        assert comp.force_estimate(unit_usec) is not None
        assert comp.force_estimate(unit_usec - 20_000) is None  # only for the unit it stepped to
    np.testing.assert_allclose(comp.force_estimate(rest[-1][0]), force, atol=1e-3)
    comp.filter_state(*rest[-1])  # the same unit again changes nothing
    np.testing.assert_allclose(comp.force_estimate(rest[-1][0]), force, atol=1e-3)


def test_before_any_command_of_ours_acts_the_filter_carries_the_initial_thrusts() -> None:
    """The vehicle hovers on its own until the first command acts (units report no latency):
    the wind can be read off those units, so the first command already knows it."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.record_command(0, np.array([9.0, 2.0]), 0.010, 0.001)  # sent, not yet in force
    force = (-3.0, 0.4)
    x = np.zeros(8)
    for k in range(1, 26):
        x = _truth(x, HOVER, 0.02, force)
        comp.observe_unit(20_000 * k, None)
        comp.filter_state(20_000 * k, x)
    np.testing.assert_allclose(comp.force_estimate(500_000), force, atol=1e-3)


def test_a_gap_or_a_non_finite_unit_restarts_the_velocity_and_keeps_the_force() -> None:
    f = _filter()
    comp = DelayCompensator(P, HOVER, max_delay_s=0.2, force_filter=f)
    comp.record_command(0, HOVER, 0.0, 0.0)
    comp.observe_unit(100_000, 0.0)
    still = np.zeros(8)
    comp.filter_state(100_000, still)
    comp.filter_state(120_000, still)
    assert comp.force_estimate(120_000) == f.force_n
    f._fx_n = 1.5  # as if estimated
    std = f.force_std_n
    moving = np.array([0.0, 0.0, 0.0, 0.0, 0.7, -0.2, 0.0, 0.0])
    comp.filter_state(500_000, moving)  # 380 ms: over the cap, no carry bridges it
    assert comp.force_estimate(500_000) is None
    assert f.velocity == (0.7, -0.2) and f.force_n[0] == 1.5 and f.force_std_n > std
    comp.filter_state(520_000, np.full(8, np.nan))
    comp.filter_state(540_000, moving)  # the unit before was not finite: restart again
    assert comp.force_estimate(540_000) is None and f.force_n[0] == 1.5


def test_the_filter_is_as_uncertain_as_it_says() -> None:
    """Consistency against the process the filter assumes: a force that random-walks with the
    filter's intensity, a velocity it drives, measured with the filter's noise. The error of
    the estimate must have the variance the filter reports (20000 steps: within 5 %)."""
    noise, drift, tau = 0.02, 0.25, 0.02
    f = _filter(noise, drift)
    rng = np.random.default_rng(7)
    b = tau / P.total_mass_kg
    v, force = 0.3, 1.0
    f.restart(v + noise * rng.standard_normal(), 0.0)
    errors, variances = [], []
    for k in range(22000):
        v += b * force
        force += math.sqrt(drift * tau) * rng.standard_normal()
        measured = v + noise * rng.standard_normal()
        assert f.step(tau, f.velocity[0], f.velocity[1], measured, 0.0)
        if k >= 2000:
            errors.append(f.force_n[0] - force)
            variances.append(f.force_std_n ** 2)
    assert statistics.fmean(np.square(errors)) == pytest.approx(statistics.fmean(variances), rel=0.05)
    assert abs(statistics.fmean(errors)) < 0.2 * f.force_std_n  # unbiased


def test_the_filter_refuses_a_step_that_is_not_finite() -> None:
    f = _filter()
    f.restart(0.1, 0.2)
    before = (f.velocity, f.force_n, f.force_std_n)
    assert not f.step(0.02, math.inf, 0.2, 0.1, 0.2)
    assert (f.velocity, f.force_n, f.force_std_n) == before


def test_the_delay_follows_every_new_report_and_command_after_being_read() -> None:
    """The window medians are kept between reads: each new report or command must still move them."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    links, response = [], [0.001]
    comp.record_command(100_000, HOVER, state_age_s=0.010, response_s=0.001)  # own share 11 ms
    unit_usec = 600_000
    for step in range(6):
        want_link = max(0.0, statistics.median(links)) if links else 0.0
        assert comp.link_latency_s == want_link
        assert comp.delay_s(0.02) == pytest.approx(comp.link_latency_s + 0.02 + statistics.median(response))
        if step % 2:
            links.append(0.1 + 0.05 * step)
            comp.observe_unit(unit_usec, links[-1] + 0.011)  # reports the command answering 100 ms
            unit_usec += 20_000
        else:
            response.append(0.002 + 0.001 * step)
            comp.record_command(2_000_000 + step, HOVER, state_age_s=0.0, response_s=response[-1])


@pytest.mark.parametrize("link_ms", [0, 50])
def test_state_ages_that_mix_do_not_bias_the_link_latency(link_ms: int) -> None:
    """Releases every 100 ms answer the newest 50 Hz unit: 0 ms old, or 20 ms old when the one
    at the release was lost. Each command is reported by the units while it is in force, so
    the reports and the own shares are different populations; paired, each report gives the
    link exactly. (Taken apart, the medians read 20 ms here for a link without delay.)"""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    link_usec = link_ms * 1000
    ages = [0] * 16 + [20_000] * 5  # the latest commands answered older units
    for k, age_usec in enumerate(ages):
        release_usec = 1_000_000 + 100_000 * k
        comp.record_command(release_usec - age_usec, HOVER, state_age_s=age_usec / 1e6, response_s=0.0)
        acts_usec = release_usec + link_usec
        for unit_usec in range(acts_usec + 20_000, acts_usec + 100_000, 20_000):
            comp.observe_unit(unit_usec, (acts_usec - (release_usec - age_usec)) / 1e6)
    assert comp.link_latency_s == pytest.approx(link_ms / 1000, abs=1e-9)
    assert comp.delay_s(0.0) == pytest.approx(link_ms / 1000, abs=1e-9)


def test_a_report_that_may_be_about_either_of_two_commands_of_one_unit_is_filed_only_when_one_reading_can_be() -> None:
    """With no newer unit, two releases answer the same one (own shares 0 and 100 ms). A report
    names no command, so one reporting either reads as a link of ``L`` or ``L - 0.1 s``. It is
    filed when the other reading is impossible (a negative link) and not otherwise."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    link_usec = 60_000
    comp.record_command(1_000_000, HOVER, state_age_s=0.0, response_s=0.0)
    comp.record_command(1_000_000, HOVER, state_age_s=0.1, response_s=0.0)  # no newer unit came
    for unit_usec in (1_080_000, 1_100_000, 1_120_000, 1_140_000):  # the first in force: 60 or -40 ms
        comp.observe_unit(unit_usec, link_usec / 1e6)
    assert comp.link_latency_s == pytest.approx(0.06, abs=1e-9)
    for unit_usec in range(1_180_000, 1_280_000, 20_000):  # the second: 160 ms or 60 ms, five times
        comp.observe_unit(unit_usec, (100_000 + link_usec) / 1e6)
    assert comp.link_latency_s == pytest.approx(0.06, abs=1e-9)  # four 60s; filed, five would read 160


def test_the_start_up_floor_tells_which_of_two_commands_of_one_unit_a_report_is_about() -> None:
    """The start of a delayed flight (the link 103.4 ms, as above) in which every unit between
    the releases was lost, so the second and third releases both answered the unit of 120 ms:
    a report of 113 ms reads 103.4 ms or 3.4 ms of link, and the floor of 90.4 ms rules out
    the second; one of 218 ms reads 108.4 or 208.4 ms, both above it, and is not filed."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.record_command(20_000, HOVER, state_age_s=0.0096, response_s=0.0)
    for unit_usec in range(20_000, 140_000, 20_000):
        comp.observe_unit(unit_usec, None)
    comp.record_command(120_000, HOVER, state_age_s=0.0096, response_s=0.0)
    comp.record_command(120_000, HOVER, state_age_s=0.1096, response_s=0.0)
    comp.observe_unit(300_000, 0.113)  # the first of the two in force since 233 ms
    assert comp.link_latency_s == pytest.approx(0.1034, abs=1e-9)
    for unit_usec in range(340_000, 440_000, 20_000):  # the second, in force since 338 ms
        comp.observe_unit(unit_usec, 0.218)
    assert comp.link_latency_s == pytest.approx(0.1034, abs=1e-9)  # filed, five would read 108.4 or 208.4


def test_two_latencies_reported_about_the_commands_of_one_unit_tell_them_apart() -> None:
    """The start of a flight on a 120 ms link in which the units from 40 to 180 ms were lost, so
    no unit raised the floor and the first two releases answered the unit of 20 ms (own shares
    26.5 and 126.5 ms; the commands act at 166 and 266 ms). A report of 146 ms reads 19.5 or
    119.5 ms of link: not filed, but the link is at least 19.5 ms. Then one of 246 ms: a
    command's latency is the same in every report of it and the earlier release acts first, so
    146 ms is the first command's and 246 the second's, both 119.5 ms of link."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.observe_unit(20_000, None)  # before any command: says nothing
    comp.record_command(20_000, HOVER, state_age_s=0.0265, response_s=0.0)
    comp.record_command(20_000, HOVER, state_age_s=0.1265, response_s=0.0)
    for unit_usec in (200_000, 220_000, 260_000):
        comp.observe_unit(unit_usec, 0.146)
    assert comp.link_latency_s == pytest.approx(0.0195, abs=1e-9)
    comp.record_command(220_000, HOVER, state_age_s=0.0265, response_s=0.0)
    comp.observe_unit(340_000, 0.246)
    assert comp.link_latency_s == pytest.approx(0.1195, abs=1e-9)
    assert comp.delay_s(0.0065) == pytest.approx(0.126, abs=1e-9)


def test_two_reports_that_two_links_fit_are_not_filed() -> None:
    """As above, but the second report is 5 ms later than the first: it reads 24.5 or 124.5 ms,
    each within a few milliseconds of one of the first's 19.5 and 119.5, so two links fit both
    reports and nothing is filed; the link is at least the smaller reading of either, 24.5 ms."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.record_command(20_000, HOVER, state_age_s=0.0265, response_s=0.0)
    comp.record_command(20_000, HOVER, state_age_s=0.1265, response_s=0.0)
    comp.observe_unit(200_000, 0.146)
    comp.observe_unit(220_000, 0.151)
    assert comp.link_latency_s == pytest.approx(0.0245, abs=1e-9)


def test_a_report_is_read_against_the_command_in_force_not_the_latest_that_answered_an_older_unit() -> None:
    """The start of a flight on a 133 ms link: the first release answers the unit of 0 ms (own
    share 12.8 ms) and acts at 145 ms; the second, with no newer unit, answers that of 20 ms
    (92.8 ms). The unit of 120 ms reports none in force, so the link exceeds 107.2 ms. The unit
    of 180 ms reports 145 ms: the second command would read it as 52.2 ms, below the floor, so it
    is about the first, 132.2 ms (the latest command that fits read 52.2)."""
    comp = DelayCompensator(P, HOVER, max_delay_s=0.4, force_filter=_filter())
    comp.record_command(0, HOVER, state_age_s=0.0128, response_s=0.0)
    comp.observe_unit(20_000, None)
    comp.record_command(20_000, HOVER, state_age_s=0.0928, response_s=0.0)
    comp.observe_unit(120_000, None)
    assert comp.link_latency_s == pytest.approx(0.1072, abs=1e-9)
    for unit_usec in (160_000, 180_000, 200_000):
        comp.observe_unit(unit_usec, 0.145)
    assert comp.link_latency_s == pytest.approx(0.1322, abs=1e-9)  # three samples of it
