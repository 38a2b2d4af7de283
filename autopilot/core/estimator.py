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
"""

from __future__ import annotations

import numpy as np

from autopilot.core.model import N_STATES, DiscreteModel

__all__ = ["DisturbanceEstimator"]


class DisturbanceEstimator:
    """First-order filter of one-step prediction residuals (state units per period)."""

    def __init__(self, model: DiscreteModel, alpha: float, d_hat: np.ndarray | None = None) -> None:
        self._ad, self._bd, self._cd = model.ad, model.bd, model.cd
        self._alpha = float(alpha)
        self._d_hat = np.zeros(N_STATES) if d_hat is None else np.array(d_hat, dtype=float)
        self._x_prev: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None

    @property
    def d_hat(self) -> np.ndarray:
        """Current estimate (a copy), state units per period."""
        return self._d_hat.copy()

    @property
    def has_memory(self) -> bool:
        """Whether the next :meth:`update` has a one-period-old state and input to predict from."""
        return self._x_prev is not None

    def update(self, x0: np.ndarray) -> np.ndarray:
        """Fold in the measured state ``x0`` (finite) and return the estimate (not a copy)."""
        if self._x_prev is not None:
            d_raw = x0 - (self._ad @ self._x_prev + self._bd @ self._u_prev + self._cd)
            self._d_hat = self._alpha * self._d_hat + (1.0 - self._alpha) * d_raw
        return self._d_hat

    def remember(self, x0: np.ndarray, u_applied_n: np.ndarray) -> None:
        """Store the state and the input applied over the coming period (N)."""
        self._x_prev = x0.copy()
        self._u_prev = u_applied_n.copy()

    def invalidate(self) -> None:
        """Forget the previous state and input (a period passed without a state)."""
        self._x_prev = None
        self._u_prev = None
