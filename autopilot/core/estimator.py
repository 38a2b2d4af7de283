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
the external force on the vehicle, 2 numbers in N. The belief's *nonlinear* dynamics
(:func:`~autopilot.core.model.predict_floats`) carry the previous state over the interval
under the thrusts in force; its accelerations do not depend on the velocity, so a constant
force adds exactly ``tau / m`` times itself to the carried velocity, and the measured
velocity is a direct, noisy reading of it. :class:`VelocityForceFilter` is the Kalman
filter of that reading: per axis, the velocity and the force, the force a random walk
(intensity ``force_drift_n2_s``, N^2/s) and the velocity measured with noise
``velocity_noise_m_s``. The carry starts from the filtered velocity, not the measured one,
so no measurement is differenced twice.

During a large manoeuvre the hover linearisation is metres per second wrong per period
(thrust changes on a tilted body accelerate it sideways); the 8-dimensional residual of
the linear model took that for a disturbance and moved the target with it. The nonlinear
residual holds only what the model does not know (wind, gusts, a heavier load, noise),
and a force cannot ask for a moving target. The first-order filter of one-period samples
it replaced passed the velocity noise through as force (a velocity difference over 0.1 s
scales it by ``m / dt``); the Kalman filter runs on every state unit in the loop
(:meth:`~autopilot.core.delay.DelayCompensator.filter_state`). docs/robustness.md measures
both.
"""

from __future__ import annotations

import math

import numpy as np

from autopilot.core.model import N_STATES, DiscreteModel, predict_floats
from autopilot.params import ControllerConfig, VehicleParams

__all__ = ["DisturbanceEstimator", "ForceEstimator", "VelocityForceFilter", "velocity_force_filter"]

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


class VelocityForceFilter:
    """Kalman filter of the velocity (m/s) and the external force (N) on the vehicle, per axis.

    Over an interval ``tau`` the velocity moves by what the thrusts do (the carry, supplied
    by the caller from :meth:`velocity`) plus ``tau / m`` times the force; the force is a
    random walk of intensity ``drift_n2_s``; each measured velocity has noise of standard
    deviation ``noise_m_s``. Both axes share the model and the noise, so one 2 x 2
    covariance serves both. Plain floats: it runs on every state unit.
    """

    def __init__(self, mass_kg: float, noise_m_s: float, drift_n2_s: float, initial_force_std_n: float,
                 force_n: np.ndarray | None = None) -> None:
        self._mass_kg = float(mass_kg)
        self.configure(noise_m_s, drift_n2_s)
        self._initial_force_var = float(initial_force_std_n) ** 2
        self._fx_n, self._fy_n = (0.0, 0.0) if force_n is None else (float(force_n[0]), float(force_n[1]))
        self._vx, self._vy = 0.0, 0.0
        self._p_vv, self._p_vf, self._p_ff = self._noise_var, 0.0, self._initial_force_var

    def configure(self, noise_m_s: float, drift_n2_s: float) -> None:
        """Set the velocity noise (m/s, > 0) and the force drift (N^2/s, >= 0)."""
        self._noise_var = float(noise_m_s) ** 2
        self._drift = float(drift_n2_s)

    @property
    def velocity(self) -> tuple[float, float]:
        """Filtered velocity ``(vx, vy)``, m/s (the last measured one before the first step)."""
        return self._vx, self._vy

    @property
    def force_n(self) -> tuple[float, float]:
        """Estimated external force ``(fx_n, fy_n)``, N."""
        return self._fx_n, self._fy_n

    @property
    def force_std_n(self) -> float:
        """The filter's standard deviation of each force component's error, N."""
        return math.sqrt(self._p_ff)

    def restart(self, vx_m_s: float, vy_m_s: float, gap_s: float = 0.0) -> None:
        """Take the measured velocity as it is (no carry bridges the gap to it); the force
        estimate stays, its variance grown by ``gap_s`` of drift."""
        self._vx, self._vy = vx_m_s, vy_m_s
        self._p_vv, self._p_vf = self._noise_var, 0.0
        self._p_ff += self._drift * gap_s

    def step(self, tau_s: float, carried_vx: float, carried_vy: float, measured_vx: float,
             measured_vy: float) -> bool:
        """One interval of ``tau_s`` (s): ``carried_v*`` is :meth:`velocity` carried by the
        thrusts alone, ``measured_v*`` the velocity measured at its end. False (and no
        change) when a number is not finite."""
        b = tau_s / self._mass_kg
        vx = carried_vx + b * self._fx_n
        vy = carried_vy + b * self._fy_n
        # P- = F P F' + diag(0, drift tau), F = [[1, b], [0, 1]]
        p_vv = self._p_vv + 2.0 * b * self._p_vf + b * b * self._p_ff
        p_vf = self._p_vf + b * self._p_ff
        p_ff = self._p_ff + self._drift * tau_s
        s = p_vv + self._noise_var
        k_v, k_f = p_vv / s, p_vf / s
        ix, iy = measured_vx - vx, measured_vy - vy
        out = (vx + k_v * ix, vy + k_v * iy, self._fx_n + k_f * ix, self._fy_n + k_f * iy)
        if not all(map(math.isfinite, out)):
            return False
        self._vx, self._vy, self._fx_n, self._fy_n = out
        self._p_vv, self._p_vf, self._p_ff = (1.0 - k_v) * p_vv, (1.0 - k_v) * p_vf, p_ff - k_f * p_vf
        return True


def velocity_force_filter(params: VehicleParams, config: ControllerConfig,
                          force_n: np.ndarray | tuple[float, float] | None = None) -> VelocityForceFilter:
    """The filter ``config`` tunes for ``params``, starting from ``force_n`` (None: zero) with
    the force that the tilt limit holds, ``m g tan(psi_limit)``, as its standard deviation."""
    holdable_n = params.total_mass_kg * params.gravity_m_s2 * math.tan(config.psi_limit_rad)
    return VelocityForceFilter(params.total_mass_kg, config.velocity_noise_m_s, config.force_drift_n2_s,
                               holdable_n, None if force_n is None else np.asarray(force_n, dtype=float))


class ForceEstimator(_OnePeriodMemory):
    """The external force (N) that the nonlinear prediction misses, by a :class:`VelocityForceFilter`.

    :meth:`update` filters one period per cycle (lockstep: one state per period, no loop
    delay); with a loop delay the loop filters every state unit through the commands'
    timeline and the controller takes that estimate (:meth:`fold`).
    """

    def __init__(self, params: VehicleParams, config: ControllerConfig, force_n: np.ndarray | None = None) -> None:
        super().__init__()
        self._params = params
        self._dt_s = float(config.dt_s)
        self._filter = velocity_force_filter(params, config, force_n)
        self._fx_n, self._fy_n = self._filter.force_n
        self._force = np.array((self._fx_n, self._fy_n))

    @property
    def estimate(self) -> np.ndarray:
        """Current estimate ``(fx_n, fy_n)`` (a copy), N, planar frame."""
        return self._force.copy()

    @property
    def force_n(self) -> tuple[float, float]:
        """Current estimate ``(fx_n, fy_n)`` as floats, N, planar frame."""
        return self._fx_n, self._fy_n

    def fold(self, estimate_n: tuple[float, float] | None) -> np.ndarray:
        """Take the loop's estimate (N; None: none this cycle, the estimate holds) and return
        the estimate (not a copy). The loop filters the measured states itself when it
        predicts over a loop delay (:meth:`~autopilot.core.delay.DelayCompensator.force_estimate`)."""
        if estimate_n is not None:
            self._fx_n, self._fy_n = float(estimate_n[0]), float(estimate_n[1])
            self._force = np.array((self._fx_n, self._fy_n))
        return self._force

    def update(self, x0: np.ndarray) -> np.ndarray:
        """Filter the measured state ``x0`` (finite) and return the estimate (not a copy)."""
        f = self._filter
        if self._x_prev is None:
            f.restart(float(x0[4]), float(x0[5]))
            return self._force
        start = self._x_prev.tolist()
        start[4], start[5] = f.velocity
        carried = predict_floats(self._params, start, float(self._u_prev[0]), float(self._u_prev[1]),
                                 self._dt_s, PREDICTION_STEPS)
        # Float arithmetic: an absurd state may overflow the prediction to inf or NaN, silently;
        # the filter then refuses the step, nothing absurd enters and the velocity restarts.
        if f.step(self._dt_s, carried[4], carried[5], float(x0[4]), float(x0[5])):
            self._fx_n, self._fy_n = f.force_n
            self._force = np.array((self._fx_n, self._fy_n))
        else:
            f.restart(float(x0[4]), float(x0[5]), self._dt_s)
        return self._force
