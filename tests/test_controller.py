"""Closed loop on the nonlinear model (in-process), offset-free tracking, fallbacks."""

from __future__ import annotations

import gc
import math
import weakref
from array import array

import numpy as np
import pytest

from autopilot.core.controller import Controller, ControllerError, Source, controller_design, new_design
from autopilot.core.model import constraint_set, discretise, linearise
from autopilot.core.mpc import STATE_TOLERANCE, MpcSolver
from autopilot.core.targets import TargetSelector
from autopilot.core.terminal_set import terminal_set
from autopilot.params import ControllerConfig, VehicleParams
from vehicle_sim.dynamics import integrate

TRUTH = VehicleParams()
CFG = ControllerConfig()


def _fly(step, x0, seconds, params=TRUTH, force=(0.0, 0.0)):
    """Run the loop at 10 Hz, 1 ms RK4 between samples (the simulator's integrator); returns
    samples and the worst angles over every integration step."""
    x = np.array(x0, dtype=float)
    samples = []
    steps = array("d")  # the state after every 1 ms step
    for _ in range(int(round(seconds / CFG.dt_s))):
        u = step(x)
        assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= CFG.input_limit_n)
        samples.append(x.copy())
        thrust = tuple(float(v) for v in np.clip(u, -20, 20))
        x = np.array(integrate(tuple(float(v) for v in x), thrust, params, 1e-3, 100, force, trace=steps))
    samples.append(x.copy())
    every = np.frombuffer(steps, dtype=float).reshape(-1, 8)
    return np.array(samples), float(np.max(np.abs(every[:, 2]))), float(np.max(np.abs(every[:, 2] - every[:, 3])))


@pytest.mark.parametrize(("preset", "settle_s"), [("paper", 5.0), ("robust", 5.5)])
def test_step_to_5_5_within_5_cm_and_angles_kept(preset: str, settle_s: float) -> None:
    """The paper's tuning settles by 5 s; the default's governor caps the 7.1 m step at 6 m."""
    ctl = Controller(TRUTH, ControllerConfig.preset(preset))
    assert ctl.set_reference((5.0, 5.0)).accepted
    samples, worst_psi, worst_rel = _fly(lambda x: ctl.step(x).u_n, np.zeros(8), 10.0)
    within = np.linalg.norm(samples[:, :2] - [5.0, 5.0], axis=1) < 0.05
    first = int(np.argmax(within))
    assert within[first] and first * CFG.dt_s <= settle_s and np.all(within[first:])
    assert worst_psi <= math.pi / 6 and worst_rel <= math.pi / 6


def test_the_move_weight_prices_the_change_from_the_command_returned_last() -> None:
    """Each cycle's MPC is given the command the controller returned the cycle before (the one
    in force until the new one acts); with a move weight the plan depends on it."""
    ctl = Controller(TRUTH, ControllerConfig(move_weight=2.0))
    assert ctl.set_reference((2.0, 1.0)).accepted
    x = np.zeros(8)
    for _ in range(3):
        last = ctl.step(x).u_n
        x = x + np.array([0.05, 0.02, 0.01, 0.0, 0.1, 0.05, 0.02, 0.0])
    result = ctl.step(x)
    mpc, target, gamma = ctl._mpc, ctl._target, ctl._gamma
    priced = mpc.solve(x, target, gamma, last_input_n=last)
    assert priced.source == result.source
    np.testing.assert_allclose(result.u_plan, priced.u_plan_n, atol=1e-12)
    from_trim = mpc.solve(x, target, gamma)  # no command in force: the move from the trim input
    assert np.abs(from_trim.u_plan_n[0] - result.u_n).max() > 1e-3


def test_a_design_is_shared_while_flown_or_asked_for_last_and_then_freed() -> None:
    old_tuning, new_tuning = (CFG.with_changes(q_diag=(q, 1, 20, 20, 1, 1, 5, 5)) for q in (1.234, 1.235))
    flying = Controller(TRUTH, old_tuning)
    assert controller_design(TRUTH, old_tuning) is flying.design  # shared while a controller flies it
    old = weakref.ref(flying.design)
    assert controller_design(TRUTH, new_tuning) is controller_design(TRUTH, new_tuning)  # the last asked for
    assert old() is flying.design
    flying = flying.reconfigure(new_tuning)  # as the flight loop retunes: nothing holds the old design now
    gc.collect()
    assert old() is None and flying.design is controller_design(TRUTH, new_tuning)


def test_controllers_sharing_one_design_fly_as_a_controller_built_alone() -> None:
    """The design holds no state: a controller built from it after another one flew (and while
    that one still flies, interleaved) gives the commands of a controller that built its own."""
    cfg = ControllerConfig.preset("robust")
    design = controller_design(TRUTH, cfg)
    start = np.zeros(8)
    start[3] = -0.9  # the relaxed QP, then the constrained paths on the way back

    def commands(ctl: Controller, other: Controller | None = None) -> list[bytes]:
        assert ctl.set_reference((5.0, 5.0)).accepted
        sources: set[Source] = set()

        def step(x: np.ndarray) -> np.ndarray:
            if other is not None:
                other.step(x + 0.3)  # the other controller solves different problems in between
            result = ctl.step(x)
            sources.add(result.source)
            out.append(result.u_n.tobytes() + result.x_plan.tobytes())
            return result.u_n

        out: list[bytes] = []
        _fly(step, start, 4.0)
        assert {Source.QP_NONLINEAR, Source.LQR_UNCONSTRAINED} <= sources  # each has its own replanner
        return out

    alone = commands(Controller(TRUTH, cfg, design=new_design(TRUTH, cfg)))  # unshared
    first = Controller(TRUTH, cfg, design=design)
    assert commands(first) == alone
    assert commands(Controller(TRUTH, cfg, design=design), other=first) == alone
    with pytest.raises(ControllerError, match="another belief or configuration"):
        Controller(TRUTH, ControllerConfig.preset("paper"), design=design)
    with pytest.raises(ValueError, match="read-only"):
        design.hover.terminal.k[0, 0] = 1.0  # shared pieces cannot be changed by one controller


@pytest.mark.parametrize(("replan", "source"), [(False, Source.QP_RELAXED), (True, Source.QP_NONLINEAR)])
def test_swung_load_is_flown_back_with_the_relaxed_qp(replan: bool, source: Source) -> None:
    config = CFG.with_changes(nonlinear_replan=replan)
    ctl = Controller(TRUTH, config)
    x = np.zeros(8)
    x[3] = -0.9  # psi - theta = 0.9 rad, over the pi/6 limit
    result = ctl.step(x)
    assert result.source is source and result.fallback == "relaxed_state_limits"
    assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= CFG.input_limit_n)
    samples, _, _ = _fly(lambda s: ctl.step(s).u_n, x, 10.0)
    assert np.all(np.abs(samples[-20:, 2] - samples[-20:, 3]) <= math.pi / 6)
    assert np.linalg.norm(samples[-1][:2]) < 0.05


def test_offset_free_under_force_and_mass_mismatch() -> None:
    heavy = TRUTH.with_changes(load_mass_kg=0.15)
    force = (1.0, 0.0)
    ctl = Controller(TRUTH, CFG)
    ctl.set_reference((2.0, 2.0))
    samples, _, _ = _fly(lambda x: ctl.step(x).u_n, np.zeros(8), 20.0, heavy, force)
    assert np.linalg.norm(samples[-1][:2] - [2.0, 2.0]) < 0.01

    # The paper's code: target chosen once at start-up, never updated with the estimate.
    model = discretise(linearise(TRUTH), CFG.dt_s)
    limits = constraint_set(CFG)
    terminal = terminal_set(model, limits, CFG)
    target = TargetSelector(model, limits).solve((2.0, 2.0), np.zeros(8)).target
    mpc = MpcSolver(model, limits, terminal, CFG)
    gamma = terminal.gamma(target.x_ref, target.u_ref)
    frozen, _, _ = _fly(lambda x: mpc.solve(x, target, gamma).u_plan_n[0], np.zeros(8), 20.0,
                        heavy, force)
    assert np.linalg.norm(frozen[-1][:2] - [2.0, 2.0]) > 0.05


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_state_gives_a_finite_fallback(bad: float) -> None:
    ctl = Controller(TRUTH, CFG)
    state = np.zeros(8)
    state[3] = bad
    result = ctl.step(state)
    assert result.status == "non_finite_state" and result.source is Source.COAST_TRIM
    assert np.all(np.isfinite(result.u_n))
    ctl.step(np.zeros(8))
    result = ctl.step(state)
    assert result.source is Source.COAST_PLAN and np.all(np.isfinite(result.u_n))


def test_reference_refusals_keep_the_target() -> None:
    ctl = Controller(TRUTH, CFG)
    before = ctl.target
    for ref in [(12.0, 0.0), (float("nan"), 0.0), (0.0, float("inf"))]:
        decision = ctl.set_reference(ref)
        assert not decision.accepted and decision.reference_m == (0.0, 0.0)
    assert "outside |x| <= 9.9 m" in ctl.set_reference((12.0, 0.0)).reason
    np.testing.assert_array_equal(ctl.target[0], before[0])


def test_the_position_margin_keeps_targets_and_plans_inside_the_box_less_it() -> None:
    assert CFG.position_margin_m == pytest.approx(0.1) and CFG.state_limit == 10.0
    ctl = Controller(TRUTH, CFG)
    assert ctl.set_reference((9.85, 0.0)).accepted
    assert ctl.set_reference((9.95, 0.0)).reason == "x = 9.95 m at the target is outside |x| <= 9.9 m"
    x = np.zeros(8)
    x[0], x[4] = 9.0, 1.5  # 0.9 m inside the margin, flying towards the wall at 1.5 m/s
    result = ctl.step(x)
    assert result.source in (Source.QP, Source.SOCP, Source.QP_RELAXED) and result.fallback is None
    assert np.abs(result.x_plan[:, 0]).max() <= 9.9 + STATE_TOLERANCE  # the plan brakes short of 9.9 m
    assert np.abs(result.x_plan[:, 0]).max() > 9.85  # and needs most of the room: the margin binds


def test_zero_time_limit_falls_back_within_limits() -> None:
    ctl = Controller(TRUTH, CFG.with_changes(governor_distance_m=0.0))  # a step the LQR law cannot fly
    ctl.set_reference((5.0, 5.0))
    x = np.zeros(8)
    x[:2] = -9.0
    result = ctl.step(x, time_limit_s=0.0)
    assert result.source is Source.LQR_FALLBACK and result.fallback == "time_limit_reached"
    assert np.all(np.abs(result.u_n) <= CFG.input_limit_n)
    # the published plan is the model's prediction under the held input, not x repeated
    m = ctl.model
    np.testing.assert_allclose(result.x_plan[0], x)
    np.testing.assert_allclose(result.x_plan[1], m.ad @ x + m.bd @ result.u_n + m.cd + result.d_hat,
                               atol=1e-9)
    good = ctl.step(x, time_limit_s=math.inf)  # the SOCP, whatever the machine load
    assert good.fallback is None
    again = ctl.step(x, time_limit_s=0.0)
    assert again.source is Source.PREVIOUS_PLAN
    np.testing.assert_allclose(again.u_n, good.u_plan[1])


def test_coast_invalidates_the_estimator_and_uses_the_plan() -> None:
    ctl = Controller(TRUTH, CFG)
    ctl.set_reference((1.0, 1.0))
    first = ctl.step(np.zeros(8))
    coast = ctl.coast()
    assert coast.source is Source.COAST_PLAN
    np.testing.assert_allclose(coast.u_n, first.u_plan[1])
    jumped = np.zeros(8)
    jumped[0] = 3.0  # a large jump after a gap must not enter the estimate
    ctl.step(jumped)
    np.testing.assert_array_equal(ctl.disturbance_estimate, 0.0)


def test_admissibility_and_reconfigure() -> None:
    ctl = Controller(TRUTH, CFG)
    ctl.set_reference((5.0, 5.0))
    assert ctl.is_admissible(np.zeros(8))
    far = np.zeros(8)
    far[4] = 9.9  # 9.9 m/s towards the box edge cannot be stopped
    far[0] = 9.5
    assert not ctl.is_admissible(far)
    ctl.step(np.zeros(8))
    new = ctl.reconfigure(CFG.with_changes(q_diag=(2, 2, 20, 20, 1, 1, 5, 5)))
    assert new.reference_m == (5.0, 5.0)
    np.testing.assert_array_equal(new.disturbance_estimate, ctl.disturbance_estimate)
    np.testing.assert_array_equal(new.d_hat, ctl.d_hat)


@pytest.mark.parametrize("preset", ["robust", "paper"])
def test_an_absurd_state_leaves_nothing_non_finite_behind(preset: str) -> None:
    """States near the float range (no plausibility gate in front of the core here) neither
    give a non-finite command nor poison the estimate or the target for the cycles after."""
    ctl = Controller(VehicleParams(), ControllerConfig.preset(preset))
    assert ctl.set_reference((1.0, 1.0)).accepted
    for x in (np.zeros(8), np.full(8, 1e300), np.array([1e300, -1e300, 1.0, -1.0, 1e300, 1e300, -1e300, 1e300]),
              np.zeros(8), np.zeros(8)):
        result = ctl.step(x)
        assert np.all(np.isfinite(result.u_n)) and np.all(np.abs(result.u_n) <= ctl.config.input_limit_n), result
    assert np.all(np.isfinite(result.x_ref)) and np.all(np.isfinite(result.d_hat))
