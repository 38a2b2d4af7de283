"""Disturbances on the truth vehicle: external force (constant plus gust) and noise on the emitted state.

Both are off by default, and every random draw comes from a ``numpy.random.Generator`` the
caller owns (seeded from ``--seed``), so a run is reproducible.

* :class:`Wind`: the external force in N on the vehicle as a whole, planar frame
  (x horizontal, y up): a constant part plus a gust. Each gust component is an
  independent first-order Gauss-Markov process with stationary standard deviation
  ``gust_std_n`` and correlation time ``gust_tau_s``, discretised exactly at the
  integration step (``g_{k+1} = a g_k + std sqrt(1 - a^2) w_k``, ``a = exp(-step / tau)``),
  started from its stationary distribution and held within each step.
* :class:`StateNoise`: zero-mean Gaussian noise added to each *emitted* state unit, one
  standard deviation per component group; the truth is never perturbed.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, MutableSequence, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from autopilot.errors import TetheredError

__all__ = ["DisturbanceError", "GustProcess", "StateNoise", "Wind"]


class DisturbanceError(TetheredError, ValueError):
    """A disturbance setting is out of range."""


def _check_finite(name: str, value: float, minimum: float | None = None) -> None:
    if not math.isfinite(value) or (minimum is not None and value < minimum):
        bound = "" if minimum is None else f" >= {minimum}"
        raise DisturbanceError(f"{name} = {value!r} must be a finite number{bound}")


@dataclass(frozen=True)
class Wind:
    """External force on the vehicle (N, planar frame): constant plus Gauss-Markov gust."""

    constant_n: tuple[float, float] = (0.0, 0.0)  # (fx_n, fy_n)
    gust_std_n: float = 0.0  # stationary std of each gust component
    gust_tau_s: float = 2.0  # gust correlation time

    def __post_init__(self) -> None:
        for value in self.constant_n:
            _check_finite("constant wind force (N)", value)
        _check_finite("gust_std_n", self.gust_std_n, 0.0)
        _check_finite("gust_tau_s", self.gust_tau_s, 0.0)
        if self.gust_tau_s == 0.0:
            raise DisturbanceError("gust_tau_s must be > 0")

    @property
    def gusty(self) -> bool:
        return self.gust_std_n > 0.0


class GustProcess:
    """The gust of a :class:`Wind`, sampled once per integration step of ``step_s``.

    The force does not depend on the vehicle, so it is drawn ahead in blocks of
    :data:`BLOCK_STEPS` steps (the same draws, in the same order, as one step at a time)
    and handed out in whatever pieces the simulator integrates.
    """

    def __init__(self, wind: Wind, step_s: float, rng: np.random.Generator) -> None:
        self._wind = wind
        self._rng = rng
        self._a = math.exp(-step_s / wind.gust_tau_s)
        self._b = wind.gust_std_n * math.sqrt(1.0 - self._a * self._a)
        gx, gy = wind.gust_std_n * rng.standard_normal(2)
        self._gust = (float(gx), float(gy))  # after the block drawn so far
        self._block: Any = _NO_BLOCK  # total force of each step drawn ahead, (n, 2)
        self._used = 0  # steps of the block handed out

    @property
    def force_n(self) -> tuple[float, float]:
        """Total external force (N) acting during the current step."""
        if self._used < len(self._block):
            fx, fy = self._block[self._used]
            return (float(fx), float(fy))
        cx, cy = self._wind.constant_n
        return (cx + self._gust[0], cy + self._gust[1])

    def forces_n(self, steps: int) -> Sequence[Sequence[float]]:
        """Total force (N) for each of the next ``steps`` steps, (steps, 2); the process moves on by ``steps``."""
        start, end = self._used, self._used + steps
        if end <= len(self._block):
            self._used = end
            return self._block[start:end]  # type: ignore[no-any-return]
        rest = self._block[start:]
        self._block, self._used = self._draw(max(BLOCK_STEPS, steps - len(rest))), steps - len(rest)
        fresh = self._block[:self._used]
        if not len(rest):
            return fresh  # type: ignore[no-any-return]
        return np.concatenate((rest, fresh)) if _compiled is not None else rest + fresh  # type: ignore[no-any-return]

    def _draw(self, steps: int) -> Any:
        """The next ``steps`` steps of force (an array compiled, else a list of rows)."""
        cx, cy = self._wind.constant_n
        white = self._rng.standard_normal((steps, 2))
        if _compiled is None:
            rows = white.tolist()
            self._gust = gauss_markov(rows, self._a, self._b, *self._gust, cx, cy, rows)
            return rows
        self._gust = _compiled(white, self._a, self._b, *self._gust, cx, cy, white)
        return white


BLOCK_STEPS = 1024  # gust steps drawn at a time (1 s at the default 1 ms step)
_NO_BLOCK: list[list[float]] = []
_compiled: Callable[..., tuple[float, float]] | None = None  # gauss_markov compiled (vehicle_sim.compiled)


def use_compiled(kernel: Callable[..., tuple[float, float]]) -> None:
    """Run :func:`gauss_markov` as ``kernel`` (its numba compilation) from now on, in this process."""
    global _compiled
    _compiled = kernel


def gauss_markov(white: Sequence[Sequence[float]], a: float, b: float, gx: float, gy: float, cx: float, cy: float,
                 out: MutableSequence[MutableSequence[float]]) -> tuple[float, float]:
    """Write into ``out`` the constant plus the gust at each step of ``white`` (steps, 2; ``out`` may be
    ``white`` itself: a row is read before it is written); returns the gust after them."""
    for i in range(len(white)):
        wx, wy = white[i][0], white[i][1]
        out[i][0], out[i][1] = cx + gx, cy + gy
        gx, gy = a * gx + b * wx, a * gy + b * wy
    return gx, gy


@dataclass(frozen=True)
class StateNoise:
    """Standard deviations of the noise on emitted states, per component group."""

    position_m: float = 0.0  # x, y
    angle_rad: float = 0.0  # psi, theta
    velocity_m_s: float = 0.0  # vx, vy
    rate_rad_s: float = 0.0  # psi_dot, theta_dot

    def __post_init__(self) -> None:
        for name in ("position_m", "angle_rad", "velocity_m_s", "rate_rad_s"):
            _check_finite(f"noise std {name}", getattr(self, name), 0.0)

    @functools.cached_property
    def active(self) -> bool:
        return any((self.position_m, self.angle_rad, self.velocity_m_s, self.rate_rad_s))

    def std_vector(self) -> np.ndarray:
        """Per-component std in state order ``[x, y, psi, theta, vx, vy, psi_dot, theta_dot]``."""
        return self._std.copy()

    @functools.cached_property
    def _std(self) -> np.ndarray:
        p, a, v, r = self.position_m, self.angle_rad, self.velocity_m_s, self.rate_rad_s
        return np.array([p, p, a, a, v, v, r, r])

    def apply(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A noisy copy of ``state``; draws nothing when the noise is off."""
        if not self.active:
            return np.array(state, dtype=float)
        return np.asarray(state, dtype=float) + self._std * rng.standard_normal(8)
