"""The force disturbance model against the simulator's dynamics, the trim target, the governor,
the presets, and the flight that the paper's estimator loses (rest at (-8, -8) to (8, 8) in 3 N)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from autopilot.core.controller import Controller
from autopilot.core.estimator import DisturbanceEstimator, ForceEstimator
from autopilot.core.governor import MIN_DISTANCE_SHARE, governed_reference, governor_distance
from autopilot.core.model import constraint_set, discretise, force_response, linearise, predict, trim
from autopilot.core.targets import TrimTargetSelector
from autopilot.params import ControllerConfig, ParameterError, VehicleParams, load_toml
from vehicle_sim.disturbances import Wind
from vehicle_sim.dynamics import derivative, simulate
from vehicle_sim.sim import Simulator

BELIEF = VehicleParams()
CFG = ControllerConfig()


def test_nonlinear_prediction_matches_the_simulator() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        x = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-0.6, 0.6, 2), rng.uniform(-4, 4, 2),
                  rng.uniform(-2, 2, 2)]
        u = rng.uniform(-20, 20, 2)
        force = (float(rng.uniform(-5, 5)), float(rng.uniform(-5, 5)))
        # 1e-3 m/s of velocity over a period is 0.011 N of force on this vehicle.
        np.testing.assert_allclose(predict(BELIEF, x, u, 0.1, 2), simulate(x, u, BELIEF, 0.1), atol=1e-3)
        np.testing.assert_allclose(predict(BELIEF, x, u, 0.1, 2, force), simulate(x, u, BELIEF, 0.1, force_n=force),
                                   atol=1e-3)


def test_force_response_is_exact_on_the_simulator() -> None:
    x = np.array([1.0, -2.0, 0.3, -0.2, 1.5, -0.5, 0.4, -1.0])
    u = np.array([7.0, 3.0])
    force = (2.5, -1.5)
    moved = simulate(x, u, BELIEF, 0.1, force_n=force) - simulate(x, u, BELIEF, 0.1)
    np.testing.assert_allclose(moved, force_response(BELIEF, 0.1) @ force, atol=1e-12)


@pytest.mark.parametrize("force", [(0.0, 0.0), (3.0, 0.0), (-4.4, 0.0), (2.0, 3.0), (-1.0, -2.5)])
def test_trim_is_a_steady_state_of_the_truth(force: tuple[float, float]) -> None:
    x_ref, u_ref = trim(BELIEF, np.array(force), (2.0, -3.0))
    np.testing.assert_allclose(derivative(x_ref, u_ref, BELIEF, force), 0.0, atol=1e-12)
    assert x_ref[2] == x_ref[3] and u_ref[0] == u_ref[1]
    np.testing.assert_array_equal(x_ref[:2], [2.0, -3.0])


def test_trim_target_is_a_steady_state_of_the_linear_model_too() -> None:
    selector = TrimTargetSelector(BELIEF, constraint_set(CFG))
    force = np.array([3.0, 0.5])
    solution = selector.solve((1.0, 1.0), force)
    assert solution.admissible and solution.target is not None
    t = solution.target
    assert 16.0 < math.degrees(t.x_ref[2]) < 17.0  # tilted into the wind (atan(3 / 10.3) = 16.2)
    # The d a controller reports makes that target a steady state of the model it flies: the hover
    # one without the schedule, the one about 16 degrees with it.
    for config, psi in ((CFG.with_changes(tilt_schedule_step_rad=0.0), 0.0), (CFG, math.radians(16.0))):
        ctl = Controller(BELIEF, config)
        assert ctl.set_reference((1.0, 1.0)).accepted
        result = ctl.step(t.x_ref, delayed=True, force_estimate_n=(3.0, 0.5))  # the estimate taken as it is
        np.testing.assert_allclose(result.x_ref, t.x_ref, atol=1e-12)
        assert result.design_tilt_rad == pytest.approx(psi)
        model = discretise(linearise(BELIEF, psi), 0.1)
        np.testing.assert_allclose(model.ad @ t.x_ref + model.bd @ t.u_ref + model.cd + result.d_hat, t.x_ref,
                                   atol=1e-12)
    refused = selector.solve((1.0, 1.0), np.array([8.0, 0.0]))
    assert not refused.admissible and refused.reason.startswith("psi = 0.6")
    assert refused.reason.endswith("outside |psi| <= 0.523599 rad")


def test_a_force_past_the_tilt_limit_is_capped_to_the_trim_at_the_limit() -> None:
    limits = constraint_set(CFG, CFG.angle_margin_rad)
    tilt_limit = float(limits.h_limit[2])
    selector = TrimTargetSelector(BELIEF, limits)
    for force in ([7.5, 0.5], [-9.0, -2.0], [6.0, 3.0]):
        full = selector.solve((2.0, -1.0), np.array(force))
        assert not full.admissible and full.reason.startswith("psi = ")
        capped = selector.tilt_capped((2.0, -1.0), np.array(force))
        assert capped.admissible and capped.target is not None
        x_ref, u_ref = capped.target.x_ref, capped.target.u_ref
        assert abs(x_ref[2]) == pytest.approx(tilt_limit, abs=1e-8) and abs(x_ref[2]) <= tilt_limit
        assert math.copysign(1.0, x_ref[2]) == math.copysign(1.0, force[0])  # into the wind
        np.testing.assert_array_equal(x_ref[:2], [2.0, -1.0])
        # The simulator's dynamics (the oracle): still under the horizontal force the limit holds
        # and the same vertical one, drifting under the whole force.
        fx_held = scipy.optimize.brentq(
            lambda fx, fy, tilt: abs(trim(BELIEF, np.array([fx, fy]), (0.0, 0.0))[0][2]) - tilt,
            0.0, force[0], args=(force[1], abs(x_ref[2])), xtol=1e-12)
        np.testing.assert_allclose(derivative(x_ref, u_ref, BELIEF, (fx_held, force[1])), 0.0, atol=1e-9)
        assert abs(derivative(x_ref, u_ref, BELIEF, tuple(force))[4]) > 0.5
    held = np.array([3.0, 0.5])  # within the limit: the trim itself
    np.testing.assert_array_equal(selector.tilt_capped((1.0, 1.0), held).target.xu_ref,
                                  selector.solve((1.0, 1.0), held).target.xu_ref)
    lifted = selector.tilt_capped((1.0, 1.0), np.array([8.0, 12.0]))  # an updraft above the weight
    assert not lifted.admissible
    outside = selector.tilt_capped((12.0, 0.0), np.array([8.0, 0.0]))
    assert not outside.admissible and outside.reason.startswith("x = 12")


def test_the_controller_flies_the_capped_trim_not_the_target_it_held() -> None:
    state = np.zeros(8)
    robust = Controller(BELIEF, CFG)
    robust.set_reference((0.0, 0.0))
    result = robust.step(state, delayed=True, force_estimate_n=(7.0, 0.0))
    assert result.target_status.startswith("tilt_capped: psi = ")
    assert result.x_ref[2] == pytest.approx(CFG.psi_limit_rad - CFG.angle_margin_rad, abs=1e-8)
    assert result.u_n[1] > result.u_n[0] and result.x_plan[1, 2] > 0.0  # it starts the tilt into the wind
    next_cycle = robust.step(state, delayed=True, force_estimate_n=(3.0, 0.0))
    assert next_cycle.target_status == "ok"  # a force the limit holds: its own trim again
    np.testing.assert_allclose(next_cycle.x_ref, trim(BELIEF, np.array([3.0, 0.0]), (0.0, 0.0))[0], atol=1e-12)


def _manoeuvre(force: tuple[float, float]) -> list[tuple[np.ndarray, np.ndarray]]:
    """(state, input) each period of a hard climb-and-tilt sequence on the truth with ``force``."""
    sim = Simulator(BELIEF, np.zeros(8), np.random.default_rng(0), wind=Wind(constant_n=force))
    out = []
    for k in range(40):
        u = np.array([18.0, 12.0]) if k < 5 else np.array([3.0, 4.0]) if k < 15 else np.array([6.0, 5.0])
        out.append((sim.state, u))
        sim.set_command(u)
        sim.advance(0.1)
    return out


def test_force_estimate_is_the_force_through_a_large_manoeuvre() -> None:
    est = ForceEstimator(BELIEF, CFG)
    for k, (x, u) in enumerate(_manoeuvre((3.0, -1.0))):
        f = est.update(x)
        est.remember(x, u)
        if k >= 25:
            np.testing.assert_allclose(f, [3.0, -1.0], atol=1e-3)


def test_paper_estimate_takes_the_manoeuvre_for_a_disturbance_the_force_estimate_does_not() -> None:
    model = discretise(linearise(BELIEF), 0.1)
    paper, force = DisturbanceEstimator(model, 0.4), ForceEstimator(BELIEF, CFG)
    worst_paper = worst_force = 0.0
    for x, u in _manoeuvre((0.0, 0.0)):
        worst_paper = max(worst_paper, float(np.abs(paper.update(x)[4:6]).max()))
        worst_force = max(worst_force, float(np.abs(force.update(x)).max()))
        paper.remember(x, u)
        force.remember(x, u)
    # 0.1 m/s per period is 1.1 N: the paper's estimate swings by more, ours stays at rounding.
    assert worst_paper > 0.1 and worst_force < 1e-3


def test_governor_keeps_the_reference_on_the_segment_within_its_distance() -> None:
    assert governed_reference((0.0, 0.0), (3.0, 4.0), 6.0) == (3.0, 4.0)
    assert governed_reference((0.0, 0.0), (3.0, 4.0), 0.0) == (3.0, 4.0)  # off
    gx, gy = governed_reference((1.0, 1.0), (7.0, 9.0), 5.0)
    assert math.hypot(gx - 1.0, gy - 1.0) == pytest.approx(5.0)
    assert (gx - 1.0) * 8.0 == pytest.approx((gy - 1.0) * 6.0)  # on the segment


def test_governor_distance_shrinks_with_the_tilt_left() -> None:
    limit = math.radians(28.0)
    assert governor_distance(6.0, 0.0, limit) == 6.0
    assert governor_distance(6.0, -limit / 2, limit) == pytest.approx(3.0)
    assert governor_distance(6.0, math.radians(27.0), limit) == pytest.approx(6.0 * MIN_DISTANCE_SHARE)


def test_presets_and_their_validation(tmp_path) -> None:
    paper = ControllerConfig.preset("paper")
    assert (paper.disturbance_model, paper.governor_distance_m, paper.angle_margin_rad) == ("state", 0.0, 0.0)
    assert paper.position_margin_m == 0.0  # the paper's box is the state limit itself
    assert ControllerConfig.preset("robust") == ControllerConfig()
    with pytest.raises(ParameterError, match="unknown controller preset 'fast'; known: paper, robust"):
        ControllerConfig.preset("fast")
    with pytest.raises(ParameterError, match="disturbance_model = 'wind' must be one of force, state"):
        ControllerConfig(disturbance_model="wind")
    with pytest.raises(ParameterError, match="governor_distance_m = -1"):
        ControllerConfig(governor_distance_m=-1.0)
    with pytest.raises(ParameterError, match="angle_margin_rad = 0.6 must be >= 0 and below"):
        ControllerConfig(angle_margin_rad=0.6)
    with pytest.raises(ParameterError, match="position_margin_m = 2 must be >= 0 and below state_limit = 2"):
        ControllerConfig(state_limit=2.0, position_margin_m=2)
    path = tmp_path / "p.toml"
    path.write_text('[controller]\npreset = "paper"\nhorizon = 30\n')
    _, cfg = load_toml(path)
    assert cfg == ControllerConfig.preset("paper", horizon=30)


def _diagonal_flight(config: ControllerConfig) -> tuple[bool, bool, float]:
    """(arrived, left the box, largest angle excess over its limit in degrees) from rest at
    (-8, -8) to (8, 8) under a steady 3 N along +x within 30 s, the truth checked every 1 ms
    (the default arrives in 21 s, 19.5 s with the hover design alone)."""
    start = np.zeros(8)
    start[:2] = -8.0
    sim = Simulator(BELIEF, start, np.random.default_rng(0), wind=Wind(constant_n=(3.0, 0.0)))
    ctl = Controller(BELIEF, config)
    assert ctl.set_reference((8.0, 8.0)).accepted
    excess, left, settled = -math.inf, False, 0
    for _ in range(300):
        result = ctl.step(sim.state)
        assert np.all(np.isfinite(result.u_n))
        sim.set_command(result.u_n)
        for _ in range(100):
            sim.advance_steps(1)
            x = sim.state
            excess = max(excess, abs(x[2]) - config.psi_limit_rad, abs(x[2] - x[3]) - config.relative_angle_limit_rad)
            left = left or max(abs(x[0]), abs(x[1])) > 10.0
        if abs(x[2]) > math.pi / 2 or left:
            return False, left, math.degrees(excess)
        near = math.hypot(x[0] - 8.0, x[1] - 8.0) < 0.1 and math.hypot(x[4], x[5]) < 0.05
        settled = settled + 1 if near else 0
        if settled >= 5:
            return True, left, math.degrees(excess)
    return False, left, math.degrees(excess)


def test_long_step_in_wind_arrives_within_the_limits_and_the_paper_preset_does_not() -> None:
    arrived, left, excess_deg = _diagonal_flight(CFG)
    assert arrived and not left and excess_deg <= 1.0, (arrived, left, excess_deg)
    arrived, left, excess_deg = _diagonal_flight(ControllerConfig.preset("paper"))
    assert not arrived and (left or excess_deg > 1.0)


def test_a_delayed_cycle_takes_the_loops_force_estimate_instead_of_comparing_states() -> None:
    ctl = Controller(BELIEF, CFG)
    hover = np.zeros(8)
    ctl.step(hover, delayed=True, force_estimate_n=(3.0, -0.5))
    assert ctl.external_force_n == (3.0, -0.5)  # taken as it is: the loop's filter has filtered it
    for _ in range(5):  # none: the estimate holds, whatever the predicted states do
        ctl.step(hover + 0.3, delayed=True, force_estimate_n=None)
    np.testing.assert_allclose(ctl.external_force_n, (3.0, -0.5), atol=1e-6)
    paper = Controller(BELIEF, ControllerConfig.preset("paper"))
    assert paper.external_force_n == (0.0, 0.0)


def test_the_tilt_rate_limit_holds_the_plan_that_tilts_into_a_strong_wind() -> None:
    """At rest in a 4 N wind, tilted 0.3 rad away from it: bounded only by the paper's 10 rad/s,
    the plan tilts into the wind faster than the default limit, and with the default every
    planned tilt rate is within it (the row binds). Level at rest, 0.6 rad/s binds too."""
    tilted_away = np.zeros(8)
    tilted_away[2] = -0.3
    plans = {}
    for rate, start in ((10.0, tilted_away), (CFG.tilt_rate_limit_rad_s, tilted_away), (0.6, np.zeros(8))):
        ctl = Controller(BELIEF, CFG.with_changes(tilt_rate_limit_rad_s=rate))
        assert ctl.set_reference((0.0, 0.0)).accepted
        result = ctl.step(start, delayed=True, force_estimate_n=(4.0, 0.0))
        assert result.fallback is None, result.status
        plans[rate] = float(np.abs(result.x_plan[1:, 6]).max())
    assert plans[10.0] > CFG.tilt_rate_limit_rad_s + 0.1, plans
    assert plans[CFG.tilt_rate_limit_rad_s] == pytest.approx(CFG.tilt_rate_limit_rad_s, abs=1e-6), plans
    assert plans[0.6] == pytest.approx(0.6, abs=1e-6), plans
    assert constraint_set(CFG.with_changes(tilt_rate_limit_rad_s=0.6)).h_limit[6] == 0.6
    assert constraint_set(CFG.with_changes(state_limit=0.5)).h_limit[6] == 0.5  # the box bounds it too
    with pytest.raises(ParameterError, match="tilt_rate_limit_rad_s"):
        ControllerConfig(tilt_rate_limit_rad_s=0.0)
