"""The design scheduled on the trim tilt: the linearisation about a tilted trim against the
simulator's own dynamics, the cells a design holds, and the controller flying the cell of its
target's tilt under a steady wind."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.core.controller import Controller, controller_design, new_design
from autopilot.core.model import discretise, linearise, trim_horizontal_force_n, trim_point
from autopilot.params import ControllerConfig, VehicleParams
from vehicle_sim.disturbances import Wind
from vehicle_sim.dynamics import derivative, simulate
from vehicle_sim.sim import Simulator

BELIEF = VehicleParams()
CFG = ControllerConfig()


def _trim_at(params: VehicleParams, psi: float) -> tuple[np.ndarray, np.ndarray, tuple[float, float]]:
    force = (trim_horizontal_force_n(params, psi, 0.0), 0.0)
    xu = trim_point(params, np.array(force), (1.0, -2.0))
    return xu[:8], xu[8:], force


@pytest.mark.parametrize("params", [BELIEF, BELIEF.with_changes(load_mass_kg=0.4, tether_length_m=0.7)])
@pytest.mark.parametrize("psi_deg", [-24.0, 0.0, 8.0, 26.0])
def test_the_linearisation_about_a_tilted_trim_is_the_simulators_jacobian(params: VehicleParams,
                                                                         psi_deg: float) -> None:
    x, u, force = _trim_at(params, math.radians(psi_deg))
    np.testing.assert_allclose(derivative(x, u, params, force), 0.0, atol=1e-12)  # a trim of the truth
    model = linearise(params, math.radians(psi_deg))
    step = 1e-6
    for j in range(8):  # central differences of the simulator's dynamics (an independent implementation)
        e = np.zeros(8)
        e[j] = step
        column = (derivative(x + e, u, params, force) - derivative(x - e, u, params, force)) / (2 * step)
        np.testing.assert_allclose(model.a[:, j], column, atol=1e-7)
    for j in range(2):
        e = np.zeros(2)
        e[j] = step
        column = (derivative(x, u + e, params, force) - derivative(x, u - e, params, force)) / (2 * step)
        np.testing.assert_allclose(model.b[:, j], column, atol=1e-7)
    np.testing.assert_allclose(model.a @ x + model.b @ u + model.c, 0.0, atol=1e-12)  # the trim is its steady state


def test_about_a_tilted_trim_the_cell_predicts_the_truth_and_hover_does_not() -> None:
    """One period from states near the 24 degree trim, against the simulator's integration."""
    psi = math.radians(24.0)
    x_trim, u_trim, force = _trim_at(BELIEF, psi)
    cell, hover = discretise(linearise(BELIEF, psi), 0.1), discretise(linearise(BELIEF), 0.1)
    rng = np.random.default_rng(3)
    errors: dict[str, list[float]] = {"cell": [], "hover": []}
    for _ in range(20):
        x = x_trim + np.r_[0.0, 0.0, rng.uniform(-0.05, 0.05, 2), rng.uniform(-0.3, 0.3, 2), rng.uniform(-0.2, 0.2, 2)]
        u = u_trim + rng.uniform(-1.0, 1.0, 2)
        truth = simulate(x, u, BELIEF, 0.1, force_n=force)
        for name, model in (("cell", cell), ("hover", hover)):
            # each model with the disturbance that makes the trim its steady state, as the controller has it
            d = x_trim - (model.ad @ x_trim + model.bd @ u_trim + model.cd)
            predicted = model.ad @ x + model.bd @ u + model.cd + d
            errors[name].append(float(np.abs(predicted[4:6] - truth[4:6]).max()))
    cell_err, hover_err = max(errors["cell"]), max(errors["hover"])
    assert cell_err < 1e-2 and hover_err > 8 * cell_err, (cell_err, hover_err)


@pytest.mark.parametrize("step_deg", [2.0, 7.0])
def test_a_design_holds_a_cell_every_step_of_tilt_and_makes_them_when_asked(step_deg: float) -> None:
    config = CFG.with_changes(tilt_schedule_step_rad=math.radians(step_deg))
    design = new_design(BELIEF, config)  # unshared, so that no other test made its cells
    step, limit = config.tilt_schedule_step_rad, config.psi_limit_rad - config.angle_margin_rad
    tilts = np.array(design.tilts_rad)
    np.testing.assert_allclose(np.diff(tilts), step, rtol=1e-12)
    assert tilts[-1] >= limit > tilts[-1] - step and tilts[0] == -tilts[-1] and 0.0 in design.tilts_rad
    hover = design.tilts_rad.index(0.0)
    assert design.unmade == len(tilts) and not any(design.is_made(i) for i in range(len(tilts)))
    assert design.make_next() and design.is_made(hover) and design.unmade == len(tilts) - 1  # hover first
    assert design.make_next() and design.make_next()
    assert design.is_made(hover - 1) and design.is_made(hover + 1) and design.unmade == len(tilts) - 3  # outwards
    assert design.cell_index(math.radians(15.2)) == design.tilts_rad.index(0.0) + round(15.2 / step_deg)
    assert design.cell_index(math.radians(-40.0)) == 0 and design.cell_index(math.nan) == design.tilts_rad.index(0.0)
    cell = design.cell(design.cell_index(math.radians(14.5)))
    assert cell.tilt_rad == pytest.approx(math.radians(round(14.5 / step_deg) * step_deg))
    assert not np.allclose(cell.terminal.k, design.hover.terminal.k)
    if step_deg > 2.0:  # the default's 29 take 3 s
        design.prepare()
        assert all(design.is_made(i) for i in range(len(tilts))) and design.unmade == 0
        assert not design.make_next()
    for config in (ControllerConfig.preset("paper"), CFG.with_changes(tilt_schedule_step_rad=0.0),
                   CFG.with_changes(disturbance_model="state")):
        assert controller_design(BELIEF, config).tilts_rad == (0.0,)


def test_under_a_steady_wind_the_controller_flies_the_cell_of_its_targets_tilt() -> None:
    sim = Simulator(BELIEF, np.zeros(8), np.random.default_rng(0), wind=Wind(constant_n=(-4.0, 0.0)))
    ctl = Controller(BELIEF, CFG)
    hover = Controller(BELIEF, CFG.with_changes(tilt_schedule_step_rad=0.0))
    assert ctl.set_reference((3.0, 2.0)).accepted
    tilts, d_cell, d_hover = [], [], []
    for _ in range(150):
        result = ctl.step(sim.state)
        target_tilt = float(result.x_ref[2])
        assert abs(result.design_tilt_rad - target_tilt) <= CFG.tilt_schedule_step_rad / 2 + 1e-12
        assert ctl.terminal is ctl.design.cell(ctl.design.cell_index(target_tilt)).terminal
        tilts.append(result.design_tilt_rad)
        hover.step(sim.state)
        d_cell.append(np.abs(result.d_hat[4:6]).max())
        d_hover.append(np.abs(hover.d_hat[4:6]).max())
        sim.set_command(result.u_n)
        sim.advance_steps(100)
    assert np.linalg.norm(sim.state[:2] - [3.0, 2.0]) < 0.02 and np.abs(sim.state[4:6]).max() < 0.01
    # 4 N against the vehicle: the trim leans 20 degrees into it, and so does the cell once the estimate has it
    assert tilts[0] == 0.0 and target_tilt < math.radians(-19.0) and tilts[-1] == pytest.approx(math.radians(-20.0))
    # the model's residual at the target is what the linearisation misses: a twentieth of hover's there
    assert d_cell[-1] < d_hover[-1] / 20, (d_cell[-1], d_hover[-1])
    assert hover.design_tilt_rad == 0.0


def test_controllers_sharing_the_cells_in_wind_fly_as_controllers_with_cells_of_their_own() -> None:
    def commands(ctl: Controller, other: Controller | None = None) -> list[bytes]:
        sim = Simulator(BELIEF, np.zeros(8), np.random.default_rng(1), wind=Wind(constant_n=(3.5, 0.5),
                                                                                      gust_std_n=0.5))
        assert ctl.set_reference((-4.0, 3.0)).accepted
        out, cells = [], set()
        for _ in range(60):
            if other is not None:
                other.step(sim.state[::-1].copy() * 0.1)  # another problem on the same solvers in between
            result = ctl.step(sim.state)
            cells.add(result.design_tilt_rad)
            out.append(result.u_n.tobytes() + result.x_plan.tobytes())
            sim.set_command(result.u_n)
            sim.advance_steps(100)
        assert len(cells) >= 3
        return out

    alone = commands(Controller(BELIEF, CFG, design=new_design(BELIEF, CFG)))
    shared = controller_design(BELIEF, CFG)
    first = Controller(BELIEF, CFG, design=shared)
    assert commands(first) == alone
    assert commands(Controller(BELIEF, CFG, design=shared), other=first) == alone
