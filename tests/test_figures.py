"""The numbers behind the paper's figures (``benchmarks/paper_figures.py --quick``), and the PNGs.

One quick run of the script's ``main`` feeds every test (module fixture); a few properties
are checked again directly against the core.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pytest

from autopilot.core.controller import Controller
from autopilot.core.model import constraint_set, discretise, linearise
from autopilot.core.terminal_set import terminal_set
from autopilot.params import ControllerConfig, VehicleParams
from benchmarks import paper_figures
from tests.images import assert_real_png


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, str, Path]:
    out = tmp_path_factory.mktemp("figures")
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        # In this process (no pool): the test tier shares the cores already.
        assert paper_figures.main(["--quick", "--samples", "40", "--workers", "1", "--out", str(out)]) == 0
    return json.loads((out / "paper_figures.json").read_text()), printed.getvalue(), out


def test_fig4_tuned_weights_settle_faster_than_identity(run: tuple[dict, str, Path]) -> None:
    f4 = run[0]["fig4"]
    assert f4["tuned"]["settle_s"] is not None and f4["identity"]["settle_s"] is not None
    assert f4["tuned"]["settle_s"] < f4["identity"]["settle_s"]


def test_fig5_mpc_is_offset_free_and_the_paper_target_leaves_lqr_off(run: tuple[dict, str, Path]) -> None:
    offsets = run[0]["fig5"]["offsets_at_end_m"]
    for case in ("nominal", "mismatch"):
        assert offsets[case]["mpc"]["norm_m"] < 0.01
        assert offsets[case]["lqr_paper_target"]["norm_m"] > 0.2
    assert offsets["nominal"]["lqr_exact_target"]["norm_m"] < 1e-3  # exact target: no artefact
    assert offsets["mismatch"]["lqr_exact_target"]["norm_m"] > 0.2  # but no disturbance rejection
    predicted = run[0]["fig5"]["paper_target_offset_predicted_m"]["y_m"]
    assert offsets["nominal"]["lqr_paper_target"]["y_m"] == pytest.approx(predicted, abs=1e-3)


def test_fig5_paper_target_has_vy_of_minus_g_dt_over_2() -> None:
    params = VehicleParams()
    x_ref, u_ref = paper_figures.paper_target(params, (2.0, 2.0))
    assert x_ref[5] == pytest.approx(-params.gravity_m_s2 * 0.1 / 2, rel=1e-9)
    np.testing.assert_allclose(x_ref[:2], [2.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(u_ref, params.hover_thrust_n, rtol=1e-9)


def test_fig5_explanation_is_in_the_json_and_printed(run: tuple[dict, str, Path]) -> None:
    report, printed, _ = run
    text = report["fig5_explanation"]
    assert text in printed and "-0.490 m/s" in text and "0.5 m" in text


def test_fig3_lyapunov_difference_is_minus_l_inside_the_terminal_set(run: tuple[dict, str, Path]) -> None:
    f3 = run[0]["fig3"]
    assert f3["linear_model"]["first_step_in_terminal_set"] is not None
    assert f3["linear_model"]["max_residual_inside"] <= 1e-9
    assert f3["sampled_in_terminal_set"]["max_abs_residual"] <= 1e-9
    assert f3["nonlinear_truth"]["max_residual_inside"] < 0.1  # close, not exact, off the model


def test_fig2_admissible_set_contains_the_terminal_set_and_not_the_outside() -> None:
    params, config = VehicleParams(), ControllerConfig.preset("paper", horizon=20)
    ctl = Controller(params, config)
    p = terminal_set(discretise(linearise(params), 0.1), constraint_set(config), config).p
    angle = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
    for radius in (0.3, 0.99):
        for a in angle:
            d = np.array([math.cos(a), math.sin(a)])
            xy = d * radius * math.sqrt(ctl.gamma / (d @ p[:2, :2] @ d))
            assert ctl.is_admissible(np.r_[xy, np.zeros(6)]), xy
    assert not ctl.is_admissible(np.r_[10.5, 0.0, np.zeros(6)])
    assert not ctl.is_admissible(np.r_[-9.5, 9.5, np.zeros(6)])  # in the box, too far for N = 20


def test_fig2_rates_and_the_scs_baseline_agree(run: tuple[dict, str, Path]) -> None:
    f2 = run[0]["fig2"]
    assert f2["pool_workers"] == 1
    n40, n20 = f2["horizons"]["40"], f2["horizons"]["20"]
    assert n40["admissible_fraction"] > n20["admissible_fraction"] > 0.0
    assert n40["baseline"]["agreement"] == 1.0 and n40["baseline"]["samples"] >= 2
    assert n40["speedup"] > 1.0


@pytest.mark.parametrize("name", ["fig2_admissible.png", "fig3_lyapunov.png", "fig4_weights.png",
                                  "fig5_lqr.png"])
def test_each_figure_is_a_real_png(run: tuple[dict, str, Path], name: str) -> None:
    assert_real_png(run[2] / name, min_bytes=20_000)
