"""Constant-disturbance estimator (paper II-F) for the exact affine model.

The model is ``x+ = Ad x + Bd u + cd + d``. Each cycle the one-step prediction from the
previous state and applied input, *without* the estimate, is compared with the measured
state; the residual is a direct sample of ``d`` and is low-pass filtered::

    x_pred = Ad x_prev + Bd u_prev + cd
    d_raw  = x0 - x_pred
    d_est  = alpha d_est + (1 - alpha) d_raw

(Adding ``d_est`` to ``x_pred`` would make ``d_raw`` the *error* of the estimate, and
filtering that would drive the estimate back to zero.) ``cd`` belongs in the prediction:
gravity is part of the model, not a disturbance. The memory ``(x_prev, u_prev)`` holds one
period only; :meth:`DisturbanceEstimator.invalidate` must be called whenever a period
passes without a state, so the estimate is never updated from a multi-period prediction.
That is the paper's estimator (preset ``"paper"``).

:class:`ForceEstimator` (the default, ``disturbance_model = "force"``) estimates instead
the external force on the vehicle, 2 numbers in N: the one-period prediction is the
belief's *nonlinear* dynamics (:func:`~autopilot.core.model.predict_floats`), and the velocity
residual is exactly ``dt / m`` times a constant force, so::

    f_raw = (m / dt) (v0 - v_pred),   f_est = alpha f_est + (1 - alpha) f_raw

During a large manoeuvre the hover linearisation is metres per second wrong per period
(thrust changes on a tilted body accelerate it sideways); the 8-dimensional residual of
the linear model took that for a disturbance and moved the target with it. The nonlinear
residual holds only what the model does not know (wind, gusts, a heavier load, noise),
and a force cannot ask for a moving target.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.core.model import N_STATES, DiscreteModel, predict_floats
from autopilot.params import VehicleParams

__all__ = ["DisturbanceEstimator", "ForceEstimator"]

PREDICTION_STEPS = 2  # RK4 steps per period of the nonlinear prediction (6e-7 off 1 ms RK4)


class _OnePeriodMemory:
    """The state and input of the previous period, which the next update predicts from."""

    def __init__(self) -> None:
        self._x_prev: np.ndarray | None = None
        self._u_prev = np.zeros(2)

    @property
    def has_memory(self) -> bool:
        """Whether the next :meth:`update` has a one-period-old state and input to predict from."""
        return self._x_prev is not None

    def remember(self, x0: np.ndarray, u_applied_n: np.ndarray) -> None:
        """Store the state and the input applied over the coming period (N)."""
        self._x_prev = x0.copy()
        self._u_prev = u_applied_n.copy()

    def invalidate(self) -> None:
        """Forget the previous state and input (a period passed without a state)."""
        self._x_prev = None


class DisturbanceEstimator(_OnePeriodMemory):
    """First-order filter of one-step prediction residuals (state units per period)."""

    def __init__(self, model: DiscreteModel, alpha: float, d_hat: np.ndarray | None = None) -> None:
        super().__init__()
        self._ad, self._bd, self._cd = model.ad, model.bd, model.cd
        self._alpha = float(alpha)
        self._d_hat = np.zeros(N_STATES) if d_hat is None else np.array(d_hat, dtype=float)

    @property
    def estimate(self) -> np.ndarray:
        """Current estimate ``d_hat`` (a copy), state units per period."""
        return self._d_hat.copy()

    def update(self, x0: np.ndarray) -> np.ndarray:
        """Fold in the measured state ``x0`` (finite) and return the estimate (not a copy)."""
        if self._x_prev is not None:
            d_raw = x0 - (self._ad @ self._x_prev + self._bd @ self._u_prev + self._cd)
            self._d_hat = self._alpha * self._d_hat + (1.0 - self._alpha) * d_raw
        return self._d_hat


class ForceEstimator(_OnePeriodMemory):
    """First-order filter of the external force (N) that the nonlinear prediction misses."""

    def __init__(self, params: VehicleParams, dt_s: float, alpha: float,
                 force_n: np.ndarray | None = None) -> None:
        super().__init__()
        self._params = params
        self._dt_s = float(dt_s)
        self._scale = params.total_mass_kg / self._dt_s
        self._alpha = float(alpha)
        self._force = np.zeros(2) if force_n is None else np.array(force_n, dtype=float)
        self._fx_n, self._fy_n = float(self._force[0]), float(self._force[1])  # the same, as floats

    @property
    def estimate(self) -> np.ndarray:
        """Current estimate ``(fx_n, fy_n)`` (a copy), N, planar frame."""
        return self._force.copy()

    @property
    def force_n(self) -> tuple[float, float]:
        """Current estimate ``(fx_n, fy_n)`` as floats, N, planar frame."""
        return self._fx_n, self._fy_n

    def fold(self, sample_n: np.ndarray | None) -> np.ndarray:
        """Fold in a force sample taken elsewhere (N; None: none this cycle, the estimate holds)
        and return the estimate (not a copy). The loop takes its samples on the measured
        states when it predicts over a loop delay
        (:meth:`~autopilot.core.delay.DelayCompensator.force_sample`)."""
        if sample_n is not None:
            self._filter(float(sample_n[0]), float(sample_n[1]))
        return self._force

    def update(self, x0: np.ndarray) -> np.ndarray:
        """Fold in the measured state ``x0`` (finite) and return the estimate (not a copy)."""
        if self._x_prev is not None:
            x_pred = predict_floats(self._params, self._x_prev.tolist(), float(self._u_prev[0]),
                                    float(self._u_prev[1]), self._dt_s, PREDICTION_STEPS)
            # Float arithmetic: an absurd state may overflow the prediction to inf or NaN, silently.
            raw_x = self._scale * (float(x0[4]) - x_pred[4])
            raw_y = self._scale * (float(x0[5]) - x_pred[5])
            if math.isfinite(raw_x) and math.isfinite(raw_y):  # else the estimate stays: nothing absurd enters
                self._filter(raw_x, raw_y)
        return self._force

    def _filter(self, raw_x_n: float, raw_y_n: float) -> None:
        """One step of the filter towards the sample ``(raw_x_n, raw_y_n)`` (N); a new estimate array."""
        alpha = self._alpha
        self._fx_n = alpha * self._fx_n + (1.0 - alpha) * raw_x_n
        self._fy_n = alpha * self._fy_n + (1.0 - alpha) * raw_y_n
        self._force = np.array((self._fx_n, self._fy_n))
